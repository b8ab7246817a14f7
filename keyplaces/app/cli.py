"""The `keyplaces` command: thin glue over the library. Only this module prints."""

from __future__ import annotations

import functools
import signal
import sys
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer
import typer.core
from rich.console import Console
from rich.markup import escape
from rich.table import Table

import keyplaces
from keyplaces.core.errors import KeyplacesError, os_error_message
from keyplaces.core.logs import setup_logging


def _type_of_valued_options(self, ctx):
    """typer's help shows a flag's type (`--quiet <bool>`, `-v <int>`); a flag takes no value, so none."""
    return None if self.is_flag or self.count else _display_type_rich(self, ctx)


# Releases of typer before display_type_rich show no type for flags, so there is nothing to mend.
_display_type_rich = getattr(typer.core.TyperOption, "display_type_rich", None)
if _display_type_rich is not None:
    typer.core.TyperOption.display_type_rich = _type_of_valued_options

app = typer.Typer(
    name="keyplaces",
    help="Incremental unsupervised topological place discovery and sparse loop closure for visual SLAM.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
console = Console()
err_console = Console(stderr=True)
quiet_mode = {"on": False}  # --quiet also leaves out the end-of-command summary tables

DataArg = Annotated[Path, typer.Argument(help="dataset folder, video or bag; the formats: `keyplaces info --help`")]
FormatOpt = Annotated[Optional[str], typer.Option("--format", "-f", help="loader name; detected when omitted")]
CalibOpt = Annotated[Optional[Path], typer.Option(
    "--calib", help="calibration YAML (fx, fy, cx, cy, optional distortion, rate_hz, timestamps) for an image "
    "folder, video, rosbag without CameraInfo or TUM sequence")]


def _more_verbose(value: int) -> int:
    if value:
        setup_logging(value)
    return value


VerboseOpt = Annotated[int, typer.Option("--verbose", "-v", count=True, callback=_more_verbose,
                                         help="more log output (-vv: debug), here or before the command")]
RunCalibOpt = Annotated[Optional[Path], typer.Option(
    "--calib", help="the run's calibration YAML, where it has moved since the run (default: the one config.yaml "
    "records)")]
LoaderOpt = Annotated[Optional[list[str]], typer.Option(
    "--option", "-O", help="loader option KEY=VALUE, repeatable (e.g. -O left_topic=/cam0/image_raw)")]


def _loader_options(calib: Path | None, pairs: list[str] | None) -> dict:
    """`--calib` and `-O KEY=VALUE` pairs -> loader options; VALUE is read as YAML (numbers, true/false)."""
    import yaml

    from keyplaces.core.errors import ConfigError

    options = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--option {pair!r}: expected KEY=VALUE")
        try:
            options[key.strip()] = yaml.safe_load(value) if value.strip() else None
        except yaml.YAMLError:
            options[key.strip()] = value
    if calib is not None:
        options["calibration"] = str(calib)
    return options


def user_errors(fn):
    """Turn a KeyplacesError, or an operating-system error about a named file (unreadable, not
    writable, a file where a folder should be, a full disk), into one line on stderr and exit
    status 2. Anything else is a bug and raises."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except KeyplacesError as exc:
            message = str(exc)
        except OSError as exc:
            message = os_error_message(exc)
            if message is None:
                raise
        err_console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
        raise typer.Exit(2) from None

    return wrapper


def _version(value: bool) -> None:
    if value:
        console.print(f"keyplaces {keyplaces.__version__}")
        raise typer.Exit()


@app.callback()
def root(
    verbose: Annotated[int, typer.Option("--verbose", "-v", count=True, help="more log output (-vv: debug)")] = 0,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="errors only")] = False,
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="print the version and exit")] = False,
) -> None:
    setup_logging(-1 if quiet else verbose)
    quiet_mode["on"] = quiet


@app.command()
@user_errors
def info(
    data: Annotated[Path, typer.Argument(help="dataset folder, video or bag (the formats are listed above)")],
    format: FormatOpt = None, calib: CalibOpt = None, option: LoaderOpt = None, verbose: VerboseOpt = 0,
) -> None:
    """Describe a sequence: format, frames, resolution, rate, calibration, ground truth.

    Formats: kitti (sequences/NN with calib.txt), tum (rgb.txt, depth.txt), euroc (mav0/cam0),
    images (a folder of images + calibration YAML), video, rosbag (ROS 1 .bag or ROS 2 folder).
    """
    from keyplaces.datasets import open_sequence

    seq = open_sequence(data, format, **_loader_options(calib, option))
    table = Table(title=f"{seq.name}", show_header=False)
    table.add_row("format", seq.format_name)
    table.add_row("source", seq.source or str(data))
    table.add_row("frames", str(len(seq)))
    rate = seq.rate_hz
    table.add_row("rate", f"{rate:.2f} Hz" if rate else "-")
    table.add_row("duration", f"{seq.timestamps[-1] - seq.timestamps[0]:.2f} s")
    for key, value in seq.calibration.summary().items():
        table.add_row(key, f"{value:.6g}" if isinstance(value, float) else str(value))
    table.add_row("ground-truth poses", "yes" if seq.gt_poses is not None else "no")
    if seq.gt_poses is not None:
        length = float(np.linalg.norm(np.diff(seq.gt_poses[:, :3, 3], axis=0), axis=1).sum())
        table.add_row("path length", f"{length:.1f} m")
    table.add_row("ground-truth places", "yes" if seq.gt_place_labels is not None else "no")
    console.print(table)


@app.command()
@user_errors
def run(
    data: Annotated[Optional[Path], typer.Argument(help="dataset folder, video or bag; omitted: the synthetic "
                                                   "world (config section `synthetic`)")] = None,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="results folder to write; default "
                                                "results/<timestamp>, linked from results/latest")] = None,
    config: Annotated[Optional[Path], typer.Option("--config", "-c", help="YAML config file")] = None,
    format: FormatOpt = None,
    start: Annotated[Optional[int], typer.Option(help="first frame")] = None,
    stride: Annotated[Optional[int], typer.Option(help="every n-th frame")] = None,
    limit: Annotated[Optional[int], typer.Option(help="at most n frames")] = None,
    progress: Annotated[bool, typer.Option(help="show a progress bar")] = True,
    calib: CalibOpt = None,
    option: LoaderOpt = None,
    live: Annotated[Optional[str], typer.Option(
        "--live", help='live view with rerun (extra keyplaces\\[viz]): "spawn" a viewer, "grpc" / a rerun+http:// '
        "URL of a running one, or FILE.rrd")] = None,
    checkpoint_every: Annotated[Optional[int], typer.Option(
        "--checkpoint-every", min=1, help="write OUT/map.kpmap (atomically) every N frames and after the last")] = None,
    resume: Annotated[Optional[Path], typer.Option(
        "--resume", help="continue the run saved in this map file (its config) with the frames after its last; "
        "the frames are the ones --start/--stride/--limit select now (default: all)")] = None,
    overwrite: Annotated[bool, typer.Option(
        "--overwrite", help="replace the earlier run in --out (its files are removed only once this run has "
        "succeeded); without it such a folder is refused")] = False,
    keep_descriptors: Annotated[bool, typer.Option(
        "--keep-descriptors", help="keep every frame's descriptors and write their bags to OUT/frame_words.npz "
        "for `keyplaces compression` (memory grows with the frames)")] = False,
    one_thread: Annotated[bool, typer.Option(
        "--one-thread", help="map each frame right after tracking it, on one thread, instead of on a thread "
        "behind the front end (for debugging; the results are the same)")] = False,
    verbose: VerboseOpt = 0,
) -> None:
    """Run keyplaces on a sequence and write a results folder."""
    from keyplaces.mapping.config import load_config
    from keyplaces.app.pipeline import Pipeline

    dataset = {k: v for k, v in {"format": format, "start": start, "stride": stride, "limit": limit}.items()
               if v is not None}
    options = _loader_options(calib, option)
    if "calibration" in options:
        dataset["calibration"] = options.pop("calibration")
    if options:
        dataset["options"] = options
    if data is None:
        dataset["format"] = "synthetic"
    if resume is not None:
        cfg = _resume_config(resume, config, dataset)
    else:
        cfg = load_config(config, {"dataset": dataset} if dataset else None)
    timestamped = out is None
    if timestamped:
        out = timestamped_results_dir(Path("results"))
    from keyplaces.app.liveview import LiveView

    live_view = LiveView(enabled=live is not None, sink=live or "spawn")
    result = Pipeline(data if data is not None else Path("synthetic"), out, cfg, progress=progress,
                      live_view=live_view, checkpoint_every=checkpoint_every, resume=resume,
                      overwrite=overwrite, keep_descriptors=keep_descriptors, back_end_thread=not one_thread).run()
    if timestamped:
        link_latest(result.out_dir)
    if not quiet_mode["on"]:
        from keyplaces.evaluation.report import run_summary_table

        console.print(run_summary_table(result.summary))
    console.print(f"results written to {result.out_dir}")


def _resume_config(resume: Path, config: Path | None, dataset: dict):
    """The config saved in a map file, with the frame selection given now: --start and --stride
    (default 0 and 1) must be the map's, as the frames before its last one must be the same frames;
    --limit is the one given, none for all the frames (check_resume_data refuses one that ends before the
    map's last frame)."""
    from keyplaces.mapping.config import config_from_dict
    from keyplaces.core.errors import ConfigError
    from keyplaces.mapping.map_state import read_map_header

    if config is not None:
        raise ConfigError(f"--resume {resume}: the run continues with the config saved in the map; drop --config")
    saved = read_map_header(resume)["config"]
    for key, value in dataset.items():
        if key not in ("start", "stride", "limit") and saved["dataset"].get(key) != value:
            raise ConfigError(f"--resume {resume}: dataset {key} {value!r} differs from the saved run's "
                              f"{saved['dataset'].get(key)!r}")
    for key, default in (("start", 0), ("stride", 1)):
        given, before = dataset.get(key, default), saved["dataset"].get(key) or default
        if given != before:
            raise ConfigError(f"--resume {resume}: --{key} {given} selects other frames than the map's "
                              f"--{key} {before}; give --{key} {before}")
    saved["dataset"]["limit"] = dataset.get("limit")
    return config_from_dict(saved, f"{resume} (saved config)")


def timestamped_results_dir(root: Path) -> Path:
    """root/<YYYYmmdd-HHMMSS> (with -2, -3, ... when that exists already), not yet created."""
    import time

    stem = time.strftime("%Y%m%d-%H%M%S")
    candidate, n = root / stem, 1
    while candidate.exists():
        n += 1
        candidate = root / f"{stem}-{n}"
    return candidate


def link_latest(run_dir: Path) -> Path:
    """Point <run_dir's parent>/latest at run_dir (a relative symlink, replaced atomically)."""
    import os

    link = run_dir.parent / "latest"
    tmp = run_dir.parent / f".latest.{os.getpid()}"
    tmp.unlink(missing_ok=True)
    tmp.symlink_to(run_dir.name, target_is_directory=True)
    os.replace(tmp, link)
    return link


@app.command()
@user_errors
def synth(
    out: Annotated[Path, typer.Option("--out", "-o", help="folder to write the KITTI layout into")],
    config: Annotated[Optional[Path], typer.Option("--config", "-c", help="YAML config; its `synthetic` "
                                                   "section is the base")] = None,
    frames: Annotated[Optional[int], typer.Option(help="frames (default: the whole route)")] = None,
    seed: Annotated[Optional[int], typer.Option(help="world seed")] = None,
    route: Annotated[Optional[str], typer.Option(help='"office", "static" or "trajectory"')] = None,
    trajectory_file: Annotated[Optional[Path], typer.Option(help="trajectory route: KITTI pose file to drive "
                                                            "and build the town along")] = None,
    width: Annotated[Optional[int], typer.Option(help="image width")] = None,
    height: Annotated[Optional[int], typer.Option(help="image height")] = None,
    areas: Annotated[Optional[int], typer.Option(help="office areas")] = None,
    laps: Annotated[Optional[int], typer.Option(help="office laps")] = None,
    illumination: Annotated[Optional[str], typer.Option(help='"constant" or "daynight"')] = None,
    noise: Annotated[Optional[float], typer.Option(help="sensor noise sigma, grey levels")] = None,
    depth: Annotated[bool, typer.Option(help="write depth/ (16-bit PNG, millimetres)")] = True,
    verbose: VerboseOpt = 0,
) -> None:
    """Render the synthetic world into the KITTI layout (images, calib, times, poses, place labels, depth)."""
    from rich.progress import Progress

    from keyplaces.mapping.config import load_config
    from keyplaces.datasets.synthetic import contact_sheet, open_synthetic, write_kitti_layout

    given = {"frames": frames, "seed": seed, "route": route, "width": width, "height": height, "areas": areas,
             "laps": laps, "illumination": illumination, "noise_sigma": noise,
             "trajectory_file": str(trajectory_file) if trajectory_file is not None else None}
    if trajectory_file is not None and route is None:
        given["route"] = "trajectory"
    cfg = load_config(config, {"synthetic": {k: v for k, v in given.items() if v is not None}})
    sequence = open_synthetic(config=cfg.synthetic)
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task("rendering", total=len(sequence))
        write_kitti_layout(sequence, out, with_depth=depth, progress=lambda i, n: bar.update(task, completed=i))
    sheet = contact_sheet(sequence, out / "contact_sheet.png")
    console.print(f"{len(sequence)} frames written to {out / 'sequences' / '00'}; contact sheet {sheet}")


@app.command("eval")
@user_errors
def eval_results(
    results: Annotated[Path, typer.Argument(help="results folder written by `keyplaces run`")],
    gt: Annotated[Optional[Path], typer.Option("--gt", help="ground-truth trajectory (KITTI, TUM or EuRoC); "
                                               "default: the run's sequence")] = None,
    align: Annotated[str, typer.Option(help="auto (sim3 for mono, else se3), se3, sim3, origin or none")] = "auto",
    allow_partial: Annotated[bool, typer.Option(
        "--allow-partial", help="score an estimate that pairs with ground truth at under 90 % of the run's frames "
        "(a cut file) instead of refusing it; a warning says so")] = False,
    calib: RunCalibOpt = None,
    verbose: VerboseOpt = 0,
) -> None:
    """Score a results folder against ground truth (ATE, RPE, KITTI metric) and write eval.json.

    Without ground truth (a folder of images, a video) it gives the run's own figures (key-places,
    loops, memory, time) and says that the trajectory errors need --gt FILE."""
    from keyplaces.evaluation.config import EvaluationConfig
    from keyplaces.evaluation.report import evaluation_table, run_figures_table
    from keyplaces.evaluation.results_folder import evaluate_results_folder
    from keyplaces.core.atomic_io import write_json

    if align not in ("auto", "se3", "sim3", "origin", "none"):
        raise typer.BadParameter(f"--align {align!r}: expected auto, se3, sim3, origin or none")
    report = evaluate_results_folder(results, gt, EvaluationConfig(alignment=align, allow_partial=allow_partial),
                                     write=False, calibration=calib)
    if report["trajectories"]:
        console.print(evaluation_table(report))
    else:
        console.print(f"no trajectory errors: {report['ground_truth_note']}", highlight=False, soft_wrap=True)
    console.print(run_figures_table(report))
    # written after printing: a folder that cannot be written to keeps the figures on the screen
    write_json(results / "eval.json", report)
    console.print(f"written {results / 'eval.json'}")


@app.command()
@user_errors
def report(
    results: Annotated[Path, typer.Argument(help="results folder written by `keyplaces run`")],
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="HTML file (default RESULTS/report.html)")] = None,
    gt: Annotated[Optional[Path], typer.Option("--gt", help="ground-truth trajectory (default: the folder's "
                                               "groundtruth.*, else the run's sequence)")] = None,
    calib: RunCalibOpt = None,
    verbose: VerboseOpt = 0,
) -> None:
    """Write one self-contained HTML page: trajectory, place recognition, topics, key-places, times, Tables I-II."""
    from keyplaces.app.report import build_report

    console.print(f"written {build_report(results, out, gt, calibration=calib)}")


def _split_list(values: list[str] | None) -> list[str]:
    return [item.strip() for value in values or [] for item in value.split(",") if item.strip()]


def _seed_list(text: str | None) -> list[int]:
    """"0,1,2" or "0-4" (or both, comma separated) -> world seeds."""
    from keyplaces.core.errors import ConfigError

    seeds = []
    for item in _split_list([text] if text else []):
        low, dash, high = item.partition("-")
        try:
            first, last = (int(low), int(high)) if dash else (int(item), int(item))
        except ValueError:
            raise ConfigError(f"--world-seeds {text}: expected integers like 0,1,2 or a range like 0-4") from None
        if last < first:
            raise ConfigError(f"--world-seeds {text}: the range {item} is empty (expected low-high, low <= high)")
        seeds += range(first, last + 1)
    return seeds


@app.command()
@user_errors
def bench(
    sequences: Annotated[Optional[list[str]], typer.Option(
        "--sequences", "-s", help='dataset paths or "synthetic", repeatable or comma separated')] = None,
    variants: Annotated[Optional[list[str]], typer.Option(
        "--variants", "--configs", help="system variants to compare: ours, fixed-interval, kmeans-vocabulary, "
        "lda-topics (default: all), repeatable or comma separated (--configs: the old spelling)")] = None,
    config: Annotated[Optional[Path], typer.Option("--config", "-c", help="YAML config every run starts from")] = None,
    world_seeds: Annotated[Optional[str], typer.Option(
        "--world-seeds", help='run "synthetic" once per world seed, e.g. 0,1,2 or 0-4, and print mean and '
        "spread over them")] = None,
    jobs: Annotated[Optional[int], typer.Option("--jobs", "-j", min=1, help="parallel runs (default: one per core)")] = None,
    ray: Annotated[Optional[str], typer.Option("--ray", help='Ray cluster address, or "local" to start a local '
                                               "instance (needs the extra keyplaces\\[ray])")] = None,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="bench folder (default results/bench/<timestamp>)")] = None,
    verbose: VerboseOpt = 0,
) -> None:
    """Run sequences x configurations, print one comparison table, write bench.csv and bench.json."""
    from keyplaces.app.bench import (CONFIGURATIONS, bench_table, check_sequences, over_world_seeds, run_bench,
                                     spread_table, with_world_seeds)
    from keyplaces.mapping.config import load_config

    sequence_list = with_world_seeds(_split_list(sequences) or ["synthetic"], _seed_list(world_seeds))
    check_sequences(sequence_list)
    base = {}
    if config is not None:
        load_config(config)  # a bad file is a one-line error here, not in a worker
        import yaml

        base = yaml.safe_load(config.read_text()) or {}
    out = out if out is not None else timestamped_results_dir(Path("results") / "bench")
    if out.is_dir() and any(out.iterdir()):
        from keyplaces.core.errors import ConfigError

        raise ConfigError(f"--out {out}: holds an earlier bench (its runs would be refused one by one); "
                          "give another --out")

    def done(job: dict) -> None:
        if not quiet_mode["on"]:
            err_console.print(f"done: {job['sequence']} under {job['run_configuration']} -> {job['out_dir']}")

    rows = run_bench(sequence_list, _split_list(variants) or list(CONFIGURATIONS), out, base, jobs, ray, done)
    # piped into a file the table keeps its columns instead of squeezing into 80 characters
    printer = console if console.is_terminal else Console(width=200)
    printer.print(bench_table(rows))
    spread = over_world_seeds(rows)
    if spread:
        printer.print(spread_table(spread))
    console.print(f"written {out / 'bench.csv'} and {out / 'bench.json'}")


@app.command("config")
@user_errors
def config_command(
    dump: Annotated[bool, typer.Option("--dump", help="print the default configuration, documented")] = False,
    config: Annotated[Optional[Path], typer.Option("--config", "-c", help="print this YAML config resolved "
                                                   "over the defaults")] = None,
    verbose: VerboseOpt = 0,
) -> None:
    """Print the configuration: the documented defaults (--dump) or a file resolved over them (-c)."""
    from keyplaces.mapping.config import load_config
    from keyplaces.app.config_docs import documented_default_config, documented_yaml

    if config is not None:
        print(documented_yaml(load_config(config), f"{config} resolved over the defaults"), end="")
    elif dump:
        print(documented_default_config(), end="")
    else:
        raise typer.BadParameter("give --dump (the defaults) or --config FILE (a file resolved over them)")


# ---------------------------------------------------------------------------- compression


@app.command()
@user_errors
def compression(
    results: Annotated[Path, typer.Argument(help="results folder of `keyplaces run --keep-descriptors`")],
    gt: Annotated[Optional[Path], typer.Option("--gt", help="ground-truth trajectory (KITTI, TUM or EuRoC); default: "
                                               "the folder's groundtruth.*, else the run's sequence")] = None,
    loops_gt: Annotated[Optional[Path], typer.Option(
        "--loops-gt", help="labelled loops instead of poses: a .npy (N, N) matrix or (M, 2) pairs, or a text file "
        "of `i j` frame pairs, one a line")] = None,
    distance_m: Annotated[Optional[float], typer.Option(
        "--distance-m", help="a revisit: ground-truth cameras within this distance (default 5 m)")] = None,
    angle_deg: Annotated[Optional[float], typer.Option(
        "--angle-deg", help="... and optical axes within this angle (default 45 deg)")] = None,
    min_gap: Annotated[int, typer.Option("--min-gap", help="a query claims entries at least this many frames "
                                         "older")] = 100,
) -> None:
    """Map compression (the paper's Fig. 3): place recognition with all frames, keyframes, key-places,
    fixed-interval frames and fixed-length segments; writes compression.json and compression.png."""
    from keyplaces.evaluation.compression_folder import FIGURE_NAME, JSON_NAME, evaluate_compression

    report = evaluate_compression(results, gt, loops_gt, distance_m, angle_deg, min_gap)
    if not quiet_mode["on"]:
        (console if console.is_terminal else Console(width=160)).print(_compression_table(report))
    for note in [report["note"], *report["map_notes"]]:
        if note:
            console.print(f"[bold yellow]note:[/] {note}", highlight=False)
    versus = report.get("key_places_vs_segments")
    if versus:
        at_entry = report.get("key_places_vs_segments_at_entry") or {}
        console.print(f"key-places minus segments of the same count and length: AP "
                      f"{versus['average_precision_difference']:+.3f}, recall at 100 % precision "
                      f"{versus['recall_at_100_precision_difference']:+.3f}; judged at the entry frame: AP "
                      f"{at_entry.get('average_precision_difference', float('nan')):+.3f}", highlight=False)
    written = [JSON_NAME] + ([FIGURE_NAME] if (results / FIGURE_NAME).exists() and report["positives"] else [])
    console.print(f"written {', '.join(str(results / name) for name in written)}")


def _compression_table(report: dict) -> Table:
    truth = report["truth"]
    what = (f"within {truth['max_distance_m']:g} m and {truth['max_angle_deg']:g} deg" if truth["kind"] == "poses"
            else f"{truth['pairs']} labelled pairs")
    table = Table(title=f"map compression: {report['queries']} queries, {report['positives']} revisit a place "
                        f"({what}, >= {report['min_gap_frames']} frames earlier)")
    for header in ("map", "entries", "member frames", "AP", "R@100P", "bags MB", "loop data MB", "total MB",
                   "x all frames", "ms/query"):
        table.add_column(header, justify="left" if header == "map" else "right")

    def fmt(value, spec):
        return "-" if value is None else format(value, spec)

    for name, row in report["maps"].items():
        size = row["bytes"]
        table.add_row(name, str(row["entries"]), str(row["member_frames"]), fmt(row.get("average_precision"), ".3f"),
                      fmt(row.get("max_recall_at_100_precision"), ".3f"), f"{size['bags'] / 1e6:.2f}",
                      f"{size['loop_closure'] / 1e6:.2f}", f"{size['total'] / 1e6:.2f}",
                      fmt(row.get("bytes_vs_all_frames"), ".4f"), fmt(row.get("query_ms"), ".3f"))
    return table


def _exit_on_sigterm(signum, frame) -> None:
    # SystemExit unwinds the stack, so temporary files and folders are removed on the way out.
    raise SystemExit(128 + signum)


def main() -> None:
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    sys.exit(app())




"""`keyplaces bench`: sequences x configurations, each run into its own results folder and scored.

A job is one sequence under one run configuration: it runs `Pipeline`, evaluates the folder
(`keyplaces.evaluation.results_folder`) and returns flat rows of figures, one per configuration
it answers for (a post-processing baseline such as fixed-interval keyframes is computed from
the run it derives from, inside the same job). Every run keeps its frames' bags
(`frame_words.npz`) for the map-compression columns (`keyplaces compression`: key-places against
fixed-length segments of the same count and aggregation). Jobs run in this process (jobs=1), in local
processes (`concurrent.futures.ProcessPoolExecutor`), or as Ray tasks when given a Ray address
(the optional extra `ray`; "local" starts a local Ray instance). On a Ray cluster every node
needs keyplaces installed and the output folder on storage they share.

Rows hold plain numbers and strings, so they are the same whichever way the jobs ran, except the
timing columns (TIMING_COLUMNS), which measure the machine.
"""

from __future__ import annotations

import logging
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from keyplaces.core.errors import ConfigError

log = logging.getLogger(__name__)

SYNTHETIC = "synthetic"


@dataclass(frozen=True)
class BenchConfiguration:
    """A configuration to compare: config overrides for its run, or a baseline derived from another's run."""

    name: str
    description: str
    overrides: dict = field(default_factory=dict)
    derived_from: str | None = None


CONFIGURATIONS: dict[str, BenchConfiguration] = {c.name: c for c in (
    BenchConfiguration("ours", "OVV vocabulary, IpLSI topics, DBSCAN key-places (the paper)"),
    BenchConfiguration("fixed-interval", "keyframes at fixed frame intervals, as many as ours select",
                       derived_from="ours"),
    BenchConfiguration("kmeans-vocabulary", "static k-means vocabulary trained on another synthetic world",
                       {"vocabulary": {"kind": "kmeans"}}),
    BenchConfiguration("lda-topics", "scikit-learn LatentDirichletAllocation in place of IpLSI",
                       {"topics": {"model": "lda"}}),
)}

# Columns in table order; the timing ones differ between runs of the same job.
COLUMNS = ("sequence", "configuration", "available", "frames", "key_places", "kept_percent", "coverage_percent",
           "places_covered", "places", "visits_covered", "visits", "ari", "nmi", "homogeneity", "completeness",
           "ari_in_view", "loops_accepted", "loops_rejected", "loop_precision", "loop_recall", "revisit_precision",
           "revisit_recall", "pr_average_precision", "compression_ap_keyplaces", "compression_ap_segments",
           "compression_r100p_keyplaces", "compression_r100p_segments", "ate_odometry_m", "ate_optimised_m",
           "kitti_t_err_percent", "map_memory_bytes", "vocabulary_words", "ms_per_frame", "wall_time_s", "note", "results")
TIMING_COLUMNS = frozenset({"ms_per_frame", "wall_time_s"})


def merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for key, value in extra.items():
        out[key] = merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def resolve_configurations(names: list[str]) -> list[BenchConfiguration]:
    unknown = [n for n in names if n not in CONFIGURATIONS]
    if unknown:
        raise ConfigError(f"--variants {', '.join(unknown)}: expected some of {', '.join(CONFIGURATIONS)}")
    return [CONFIGURATIONS[n] for n in names]


def availability(configuration: BenchConfiguration, base_config: dict) -> str | None:
    """None when the system supports the configuration, else why not (its config switch is missing)."""
    from keyplaces.mapping.config import config_from_dict

    if not configuration.overrides:
        return None
    try:
        config_from_dict(merge(base_config, configuration.overrides), f"bench configuration {configuration.name}")
    except ConfigError as exc:
        return f"not available: the system has no such switch ({exc})"
    return None


def world_seed(sequence: str) -> int | None:
    """N of a "synthetic@N" sequence (the synthetic world built from seed N), else None."""
    name, at, seed = sequence.partition("@")
    if name != SYNTHETIC or not at:
        return None
    try:
        return int(seed)
    except ValueError:
        raise ConfigError(f'bench sequence {sequence}: expected "synthetic@N" with N an integer world seed') from None


def is_synthetic(sequence: str) -> bool:
    return sequence == SYNTHETIC or world_seed(sequence) is not None


def with_world_seeds(sequences: list[str], seeds: list[int]) -> list[str]:
    """Each "synthetic" of `sequences` as one "synthetic@N" per world seed (none given: unchanged)."""
    out = []
    for sequence in sequences:
        out += [f"{SYNTHETIC}@{seed}" for seed in seeds] if sequence == SYNTHETIC and seeds else [sequence]
    return out


def sequence_label(sequence: str) -> str:
    if sequence == SYNTHETIC:
        return SYNTHETIC
    seed = world_seed(sequence)
    return f"{SYNTHETIC}-seed{seed}" if seed is not None else Path(sequence).name or sequence


@dataclass
class BenchJob:
    """One sequence under one run configuration; `answers` names the configurations its rows are for."""

    sequence: str
    run_configuration: str
    answers: list[str]
    base_config: dict
    out_dir: str

    def to_dict(self) -> dict:
        return {"sequence": self.sequence, "run_configuration": self.run_configuration, "answers": self.answers,
                "base_config": self.base_config, "out_dir": self.out_dir}


def plan_jobs(sequences: list[str], configurations: list[BenchConfiguration], base_config: dict,
              out_dir: Path) -> tuple[list[BenchJob], list[dict]]:
    """(jobs to run, rows of the configurations that are not available) for sequences x configurations."""
    jobs, unavailable = [], []
    for index, sequence in enumerate(sequences):
        by_run: dict[str, list[str]] = {}
        for configuration in configurations:
            run_name = configuration.derived_from or configuration.name
            reason = availability(CONFIGURATIONS[run_name], base_config)
            if reason is not None:
                unavailable.append({"sequence": sequence_label(sequence), "configuration": configuration.name,
                                    "available": False, "note": reason})
                continue
            by_run.setdefault(run_name, []).append(configuration.name)
        for run_name, answers in by_run.items():
            folder = out_dir / f"{index:02d}-{sequence_label(sequence)}" / run_name
            jobs.append(BenchJob(sequence, run_name, answers, base_config, str(folder)))
    return jobs, unavailable


# ---------------------------------------------------------------------------- figures


def selection_coverage(gt_poses: np.ndarray, selected: np.ndarray, max_distance_m: float,
                       max_angle_deg: float) -> float | None:
    """Percentage of frames whose ground-truth camera is within the revisit thresholds of a selected
    frame's (a map of the selected frames "sees" them). gt_poses: (N, 4, 4) float64 T_w_c; selected:
    (K,) int frame indices. None without finite poses."""
    finite = np.isfinite(gt_poses).all(axis=(1, 2))
    selected = np.asarray([s for s in selected if 0 <= s < len(gt_poses) and finite[s]], dtype=np.int64)
    if not finite.any():
        return None
    if len(selected) == 0:
        return 0.0
    frames = np.flatnonzero(finite)
    tree = cKDTree(gt_poses[selected, :3, 3])
    neighbours = tree.query_ball_point(gt_poses[frames, :3, 3], max_distance_m)
    cos_limit = np.cos(np.radians(max_angle_deg))
    covered = 0
    for frame, near in zip(frames, neighbours):
        if near and np.any(gt_poses[selected[near], :3, 2] @ gt_poses[frame, :3, 2] >= cos_limit - 1e-12):
            covered += 1
    return 100.0 * covered / len(frames)


def nearest_selected_labels(n_frames: int, selected: np.ndarray) -> np.ndarray:
    """(n_frames,) int64: each frame labelled by the selected frame nearest to it in time."""
    selected = np.sort(np.asarray(selected, dtype=np.int64))
    if len(selected) == 0:
        return np.zeros(n_frames, dtype=np.int64)
    frames = np.arange(n_frames)
    right = np.clip(np.searchsorted(selected, frames), 0, len(selected) - 1)
    left = np.clip(right - 1, 0, len(selected) - 1)
    return np.where(np.abs(frames - selected[left]) <= np.abs(selected[right] - frames), left, right)


def fixed_interval_frames(n_frames: int, count: int) -> np.ndarray:
    """(count,) int64 frames at fixed intervals: the middle of each of `count` equal spans."""
    return ((np.arange(count) + 0.5) * n_frames / max(count, 1)).astype(np.int64)


def selection_figures(selected: np.ndarray, n_frames: int, gt_poses: np.ndarray | None,
                      gt_labels: np.ndarray | None, max_distance_m: float, max_angle_deg: float) -> dict:
    """Sparsity and coverage of a set of selected frames, the same for every configuration."""
    selected = np.asarray(selected, dtype=np.int64)
    out = {"key_places": int(len(selected)), "kept_percent": 100.0 * len(selected) / n_frames if n_frames else None}
    if gt_poses is not None:
        out["coverage_percent"] = selection_coverage(gt_poses, selected, max_distance_m, max_angle_deg)
    if gt_labels is not None:
        labels = np.asarray(gt_labels)
        places = np.unique(labels[labels >= 0])
        out["places"] = int(len(places))
        out["places_covered"] = int(len(np.intersect1d(places, labels[selected]))) if len(selected) else 0
        from keyplaces.evaluation import visits_with_selection

        visits = visits_with_selection(labels, selected)
        out["visits"], out["visits_covered"] = visits["visits"], visits["with_selected"]
    return out


def run_figures(report: dict | None, summary: dict) -> dict:
    """The columns shared by every run: loops, trajectory errors, memory, time."""
    frames = int(summary.get("frames") or 0)
    truth = summary.get("ground_truth") or {}
    loops = summary.get("loops") or {}
    stages = summary.get("time_per_stage") or {}
    # loop_precision / loop_recall as the run judges them (an accepted loop is false when its measured
    # relative pose is wrong); revisit_* as `keyplaces eval` does (the two cameras within the revisit
    # distance and angle), which also counts a correct loop between views a few metres apart as false.
    out = {"frames": frames, "loops_accepted": loops.get("accepted"), "loops_rejected": loops.get("rejected"),
           "loop_precision": truth.get("loop_precision"),
           "loop_recall": (truth.get("loop_recall") or {}).get("recall"),
           "ate_odometry_m": truth.get("ate_odometry_m"), "ate_optimised_m": truth.get("ate_optimised_m"),
           "map_memory_bytes": summary.get("map_memory_bytes"),
           "vocabulary_words": (summary.get("vocabulary") or {}).get("words"),
           "ms_per_frame": (1e3 * sum(s["total_s"] for s in stages.values()) / frames) if frames else None,
           "wall_time_s": summary.get("wall_time_s")}
    out.update(segmentation_columns(truth.get("segmentation"), truth.get("segmentation_in_view")))
    if report is not None:
        trajectory = report.get("trajectories", {}).get("trajectory", {})
        out["ate_optimised_m"] = trajectory.get("ate_m", {}).get("rmse", out["ate_optimised_m"])
        out["ate_odometry_m"] = report.get("trajectories", {}).get("odometry", {}).get("ate_m", {}).get(
            "rmse", out["ate_odometry_m"])
        out["kitti_t_err_percent"] = trajectory.get("kitti", {}).get("t_err_percent")
        pr = report.get("place_recognition") or {}
        out["revisit_precision"] = pr.get("accepted_precision")
        out["revisit_recall"] = pr.get("accepted_recall")
        out["pr_average_precision"] = (pr.get("curve") or {}).get("average_precision")
    return out


def compression_columns(results_dir: Path) -> dict:
    """AP and recall at 100 % precision of the key-place and the segment maps (`keyplaces compression`,
    which writes compression.json into the folder); None where the run has no revisits or key-places."""
    from keyplaces.evaluation.compression_folder import evaluate_compression
    from keyplaces.evaluation.errors import EvaluationError

    try:
        maps = evaluate_compression(results_dir)["maps"]
    except EvaluationError as exc:
        log.warning("bench: no map-compression figures for %s: %s", results_dir, exc)
        maps = {}
    return {f"compression_{figure}_{column}": (maps.get(name) or {}).get(key)
            for figure, key in (("ap", "average_precision"), ("r100p", "max_recall_at_100_precision"))
            for column, name in (("keyplaces", "key-places"), ("segments", "segments"))}


def segmentation_columns(scores: dict | None, in_view: dict | None) -> dict:
    """The bench's segmentation columns from segmentation_scores' dicts (None: not measured)."""
    scores = scores or {}
    return {"ari": scores.get("ari"), "nmi": scores.get("nmi"), "homogeneity": scores.get("homogeneity"),
            "completeness": scores.get("completeness"), "ari_in_view": (in_view or {}).get("ari")}


def run_job(job: dict) -> list[dict]:
    """Run one BenchJob (as a dict, so it crosses process and Ray boundaries) -> its rows.

    The job runs single-threaded (BLAS/OpenMP pools and OpenCV): one job per core is the
    parallelism, and the figures then do not depend on how many threads the worker was given
    (Ray workers get one, a local process all cores; float reductions differ between the two).
    """
    import cv2
    from threadpoolctl import threadpool_limits

    previous = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with threadpool_limits(limits=1):
            return _run_job(job)
    finally:
        cv2.setNumThreads(previous)


def _run_job(job: dict) -> list[dict]:
    from keyplaces.mapping.config import config_from_dict
    from keyplaces.evaluation.config import EvaluationConfig
    from keyplaces.evaluation.errors import EvaluationError
    from keyplaces.evaluation.results_folder import evaluate_results_folder, read_keyplaces
    from keyplaces.app.pipeline import Pipeline

    configuration = CONFIGURATIONS[job["run_configuration"]]
    settings = merge(job["base_config"], configuration.overrides)
    sequence = job["sequence"]
    synthetic, seed = is_synthetic(sequence), world_seed(sequence)
    if synthetic:
        settings = merge(settings, {"dataset": {"format": SYNTHETIC}})
    if seed is not None:
        settings = merge(settings, {"synthetic": {"seed": seed}})
    config = config_from_dict(settings, f"bench configuration {configuration.name}")
    out_dir = Path(job["out_dir"])
    label = sequence_label(sequence)
    log.info("bench: %s under %s -> %s", label, configuration.name, out_dir)
    pipeline = Pipeline(Path(SYNTHETIC if synthetic else sequence), out_dir, config, progress=False,
                        keep_descriptors=True)
    summary = pipeline.run().summary
    evaluation = EvaluationConfig()
    try:
        report, note = evaluate_results_folder(out_dir, config=evaluation), ""
    except EvaluationError as exc:
        report, note = None, f"not evaluated: {exc}"
    compression = compression_columns(out_dir)
    seq = pipeline.sequence
    n = len(seq)
    ours = np.array([k["representative_frame"] for k in read_keyplaces(out_dir) or []], dtype=np.int64)
    shared = {**run_figures(report, summary), **compression}
    rows = []
    for name in job["answers"]:
        row = {"sequence": label, "configuration": name, "available": True, "note": note, "results": str(out_dir),
               **shared}
        if name == "fixed-interval":
            selected = fixed_interval_frames(n, len(ours))
            for key in ("loops_accepted", "loops_rejected", "loop_precision", "loop_recall", "revisit_precision",
                        "revisit_recall", "pr_average_precision", "ate_optimised_m", *compression):
                row[key] = None  # the baseline only selects frames; no loop closure runs over them
            row["note"] = (note + "; " if note else "") + "selection metrics only, from the frames of ours"
            row.update(segmentation_columns(None, None))
            if seq.gt_place_labels is not None:
                from keyplaces.evaluation import segmentation_scores

                labels = nearest_selected_labels(n, selected)
                row.update(segmentation_columns(
                    segmentation_scores(labels, seq.gt_place_labels),
                    None if seq.gt_view_labels is None else segmentation_scores(labels, seq.gt_view_labels)))
        else:
            selected = ours
        row.update(selection_figures(selected, n, seq.gt_poses, seq.gt_place_labels,
                                     evaluation.revisit_max_distance_m, evaluation.revisit_max_angle_deg))
        rows.append({column: row.get(column) for column in COLUMNS})
    return rows


# ---------------------------------------------------------------------------- running


def _run_local(jobs: list[BenchJob], workers: int, on_done: Callable[[dict], None] | None) -> list[list[dict]]:
    results: list[list[dict] | None] = [None] * len(jobs)
    if workers <= 1:
        for i, job in enumerate(jobs):
            results[i] = run_job(job.to_dict())
            if on_done:
                on_done(job.to_dict())
        return results
    import multiprocessing

    # spawn: a forked child would inherit the parent's OpenCV / BLAS thread state
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(run_job, job.to_dict()): i for i, job in enumerate(jobs)}
        for future in as_completed(futures):
            results[futures[future]] = future.result()
            if on_done:
                on_done(jobs[futures[future]].to_dict())
    return results


def _run_ray(jobs: list[BenchJob], address: str, workers: int | None,
             on_done: Callable[[dict], None] | None) -> list[list[dict]]:
    try:
        import ray
    except ImportError:
        raise ConfigError("--ray needs Ray: pip install 'keyplaces[ray]'") from None
    started_here = not ray.is_initialized()
    if started_here:
        if address == "local":
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, configure_logging=False)
        else:
            ray.init(address=address, log_to_driver=False, configure_logging=False)
    try:
        task = ray.remote(num_cpus=1)(run_job)
        pending = {task.remote(job.to_dict()): i for i, job in enumerate(jobs)}
        results: list[list[dict] | None] = [None] * len(jobs)
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            i = pending.pop(done[0])
            results[i] = ray.get(done[0])
            if on_done:
                on_done(jobs[i].to_dict())
        return results
    finally:
        if started_here:
            ray.shutdown()


def run_bench(sequences: list[str], configuration_names: list[str], out_dir: str | Path,
              base_config: dict | None = None, jobs: int | None = None, ray_address: str | None = None,
              on_done: Callable[[dict], None] | None = None) -> list[dict]:
    """Run sequences x configurations; write `bench.json` and `bench.csv` into out_dir; return the rows.

    sequences: dataset paths, or "synthetic" for the synthetic world of base_config's `synthetic`
    section. base_config: a nested dict of config keys every run starts from. jobs: local worker
    processes (default: one per core; with Ray, the CPUs of a local instance).
    """
    out_dir = Path(out_dir)
    if not sequences:
        raise ConfigError("bench: no sequences given")
    base_config = base_config or {}
    configurations = resolve_configurations(configuration_names)
    planned, unavailable = plan_jobs(sequences, configurations, base_config, out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if ray_address:
        job_rows = _run_ray(planned, ray_address, jobs, on_done)
    else:
        job_rows = _run_local(planned, jobs or os.cpu_count() or 1, on_done)
    rows = [row for rows in job_rows for row in rows] + [{c: r.get(c) for c in COLUMNS} for r in unavailable]
    order = {(sequence_label(s), c.name): (i, j) for i, s in enumerate(sequences) for j, c in enumerate(configurations)}
    rows.sort(key=lambda r: order.get((r["sequence"], r["configuration"]), (len(order), 0)))
    write_bench_files(out_dir, rows, {"sequences": sequences, "configurations": configuration_names,
                                      "base_config": base_config, "ray": ray_address, "jobs": jobs})
    return rows


SPREAD_COLUMNS = ("kept_percent", "visits_covered", "ari", "nmi", "homogeneity", "completeness", "ari_in_view",
                  "loop_precision", "loop_recall", "compression_ap_keyplaces", "compression_ap_segments",
                  "compression_r100p_keyplaces", "compression_r100p_segments", "ate_optimised_m")


def over_world_seeds(rows: list[dict]) -> list[dict]:
    """Per configuration run on two or more synthetic world seeds: each SPREAD_COLUMNS figure's mean,
    standard deviation (ddof 0), min and max over the seeds (columns no seed has are left out)."""
    by_configuration: dict[str, list[dict]] = {}
    for row in rows:
        if row.get("available") and row["sequence"].startswith(f"{SYNTHETIC}-seed"):
            by_configuration.setdefault(row["configuration"], []).append(row)
    out = []
    for name, seeded in by_configuration.items():
        if len(seeded) < 2:
            continue
        entry = {"configuration": name, "seeds": len(seeded)}
        for column in SPREAD_COLUMNS:
            values = np.array([r[column] for r in seeded if r.get(column) is not None], dtype=np.float64)
            if values.size:
                entry[column] = {"mean": float(values.mean()), "sd": float(values.std()), "min": float(values.min()),
                                 "max": float(values.max()), "runs": int(values.size)}
        out.append(entry)
    return out


def write_bench_files(out_dir: Path, rows: list[dict], settings: dict) -> None:
    import csv
    import io

    from keyplaces.core.atomic_io import atomic_write_text, write_json

    write_json(out_dir / "bench.json", {"settings": settings, "columns": list(COLUMNS),
                                        "timing_columns": sorted(TIMING_COLUMNS),
                                        "configurations": {n: c.description for n, c in CONFIGURATIONS.items()},
                                        "rows": rows, "over_world_seeds": over_world_seeds(rows)})
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(COLUMNS), lineterminator="\n")
    writer.writeheader()
    writer.writerows([{k: ("" if v is None else v) for k, v in row.items()} for row in rows])
    atomic_write_text(out_dir / "bench.csv", buffer.getvalue())


def comparable(rows: list[dict]) -> list[dict]:
    """The rows without timing columns and results paths: what two runs of the same bench must share."""
    return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS and k != "results"} for row in rows]


def bench_table(rows: list[dict]):
    """A rich Table of the rows, one line per sequence x configuration."""
    from rich.table import Table

    def fmt(value, digits=3):
        if value is None:
            return "-"
        if isinstance(value, bool):
            return "yes" if value else "no"
        if isinstance(value, float):
            return f"{value:.{digits}g}"
        return str(value)

    table = Table(title="keyplaces bench")
    headers = [("sequence", "sequence"), ("configuration", "configuration"), ("key_places", "key-places"),
               ("kept_percent", "kept %"), ("coverage_percent", "coverage %"), ("places_covered", "places"),
               ("visits_covered", "visits"),
               ("ari", "ARI"), ("nmi", "NMI"), ("ari_in_view", "ARI view"), ("loops_accepted", "loops acc"), ("loop_precision", "loop prec"),
               ("loop_recall", "loop rec"),
               ("pr_average_precision", "PR AP"), ("compression_ap_keyplaces", "AP kp"),
               ("compression_ap_segments", "AP seg"), ("compression_r100p_keyplaces", "R100P kp"),
               ("compression_r100p_segments", "R100P seg"), ("ate_optimised_m", "ATE opt m"),
               ("ate_odometry_m", "ATE odo m"), ("map_memory_bytes", "map MB"), ("ms_per_frame", "ms/frame")]
    for key, header in headers:
        table.add_column(header, justify="left" if key in ("sequence", "configuration") else "right")
    notes = []
    for row in rows:
        if not row.get("available"):
            table.add_row(row["sequence"], row["configuration"], *["n/a"] * (len(headers) - 2))
            notes.append(f"{row['configuration']}: {row['note']}")
            continue
        values = []
        for key, _ in headers:
            value = row.get(key)
            if key == "map_memory_bytes" and value is not None:
                value = value / 2**20
            if key == "places_covered" and row.get("places") is not None:
                value = f"{value}/{row['places']}"
            values.append(fmt(value))
        table.add_row(*values)
    if notes:
        table.caption = "; ".join(sorted(set(notes)))
    return table


def spread_table(spread: list[dict]):
    """A rich Table of `over_world_seeds`: mean ± sd (min-max) of each figure, a line per configuration."""
    from rich.table import Table

    table = Table(title="over world seeds: mean ± sd (min-max)")
    table.add_column("configuration")
    table.add_column("seeds", justify="right")
    for column in SPREAD_COLUMNS:
        table.add_column(column.replace("_", " "), justify="right")
    for entry in spread:
        cells = [f"{s['mean']:.3g} ± {s['sd']:.2g} ({s['min']:.3g}-{s['max']:.3g})" if (s := entry.get(c)) else "-"
                 for c in SPREAD_COLUMNS]
        table.add_row(entry["configuration"], str(entry["seeds"]), *cells)
    return table


def check_sequences(sequences: list[str]) -> None:
    for sequence in sequences:
        if not is_synthetic(sequence) and not Path(sequence).exists():
            raise ConfigError(f"bench sequence {sequence}: no such file or folder (or \"synthetic\", \"synthetic@N\")")

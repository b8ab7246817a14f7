"""A new user's first hour: every command works on what `run` wrote (a run that needed --calib
too), files are readable by others under umask 022, the end-of-run table says why no key-place
was found, the stage times exclude numba's one-off compile, and the help reads as it should."""

import json
import logging
import os
import stat
import subprocess
import sys

import cv2
import numpy as np
import pytest
from rich.console import Console
from typer.testing import CliRunner

from keyplaces.app.cli import app
from keyplaces.app.pipeline import no_keyplace_reason
from keyplaces.core.atomic_io import atomic_write_bytes
from keyplaces.evaluation.report import evaluation_table, run_summary_table


def keyplaces(*args, umask=0o022):
    return subprocess.run([sys.executable, "-m", "keyplaces", *map(str, args)], capture_output=True, text=True,
                          preexec_fn=lambda: os.umask(umask))


def rendered(table) -> str:
    console = Console(width=200, record=True)
    console.print(table)
    return console.export_text()


@pytest.fixture(scope="module")
def image_folder(tmp_path_factory):
    """40 left images of the synthetic office (a mono image folder) and its calibration in a
    separate file, cam.yaml, as one passes it with --calib."""
    from keyplaces.datasets.synthetic import open_synthetic
    from keyplaces.datasets.synthetic.config import SyntheticConfig

    root = tmp_path_factory.mktemp("first_hour")
    sequence = open_synthetic(config=SyntheticConfig(width=160, height=120, frames=40))
    folder = root / "frames"
    folder.mkdir()
    for i in range(len(sequence)):
        cv2.imwrite(str(folder / f"{i:04d}.png"), sequence[i].left)
    cal = sequence.calibration
    (root / "cam.yaml").write_text(f"fx: {cal.fx}\nfy: {cal.fy}\ncx: {cal.cx}\ncy: {cal.cy}\nrate_hz: 10\n")
    return folder, root / "cam.yaml"


@pytest.mark.slow
def test_eval_and_report_work_on_a_run_that_needed_calib_and_every_file_is_readable(image_folder, tmp_path):
    folder, calib = image_folder
    out = tmp_path / "R"
    proc = keyplaces("run", folder, "--calib", calib, "--out", out, "--no-progress")
    assert proc.returncode == 0, proc.stderr
    proc = keyplaces("eval", out)
    assert proc.returncode == 0, proc.stderr
    assert "has no ground-truth poses; pass them with --gt FILE" in proc.stdout
    evaluation = json.loads((out / "eval.json").read_text())
    assert evaluation["ground_truth"] is None and evaluation["sparsity"]["frames"] == 40
    proc = keyplaces("report", out)
    assert proc.returncode == 0, proc.stderr
    assert "no ground-truth poses" in (out / "report.html").read_text()
    for path in out.iterdir():
        assert stat.S_IMODE(path.stat().st_mode) == 0o644, path.name

    moved = tmp_path / "moved.yaml"
    calib.rename(moved)
    try:
        proc = keyplaces("eval", out)
        assert proc.returncode == 2 and "cam.yaml" in proc.stderr and "Traceback" not in proc.stderr
        proc = keyplaces("eval", out, "--calib", moved)
        assert proc.returncode == 0, proc.stderr
        proc = keyplaces("report", out, "--calib", moved)
        assert proc.returncode == 0, proc.stderr
    finally:
        moved.rename(calib)


def test_files_take_the_process_umask_and_topics_png_is_written_atomically(tmp_path):
    from keyplaces.places.discovery import WindowSnapshot
    from keyplaces.places.figures import plot_windows

    rng = np.random.default_rng(0)
    snapshots = [WindowSnapshot(w, np.arange(10 * w, 10 * w + 30), rng.dirichlet(np.ones(4), 30),
                                np.repeat([0, -1, 1], 10), (1, 11), [10 * w + 5]) for w in range(3)]
    previous = os.umask(0o022)
    try:
        atomic_write_bytes(tmp_path / "a.bin", b"x")
        plot_windows(snapshots, tmp_path / "topics.png")
        os.umask(0o077)
        atomic_write_bytes(tmp_path / "b.bin", b"x")
    finally:
        os.umask(previous)
    assert stat.S_IMODE((tmp_path / "a.bin").stat().st_mode) == 0o644
    assert stat.S_IMODE((tmp_path / "topics.png").stat().st_mode) == 0o644
    assert stat.S_IMODE((tmp_path / "b.bin").stat().st_mode) == 0o600
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin", "b.bin", "topics.png"]  # no temporary file
    assert cv2.imread(str(tmp_path / "topics.png")) is not None


def test_the_reason_for_no_key_place_names_the_stage_that_stopped():
    def reason(frames, keyframes, windows, window=500):
        return no_keyplace_reason(frames, keyframes, windows, window, "hdbscan", "too few keypoints")

    assert reason(80, 0, []) == "no keyframe in 80 frames: too few keypoints"
    assert reason(160, 30, [{"window": 0, "documents": 160, "classes": 0}]) == (
        "window 0: HDBSCAN left all 160 documents as noise; the sequence is shorter than one topic window "
        "(160 of 500 frames)")
    noise = [{"window": w, "documents": 500, "classes": 0} for w in range(15)]
    assert reason(1200, 300, noise) == "all 15 windows: HDBSCAN left every document as noise"
    assert reason(12, 3, []) == ("the topic model completed no window in 12 frames; the sequence is shorter "
                                 "than one topic window (12 of 500 frames)")
    assert reason(1200, 300, noise[:2] + [{"window": 2, "documents": 500, "classes": 3}]).startswith(
        "1 of 3 windows found classes (3 in all), but none was selected")

    text = rendered(run_summary_table({"frames": 80, "keyframes": 21, "key_places": 0,
                                       "no_key_place_reason": "window 0: HDBSCAN left all 80 documents as noise"}))
    assert "why none" in text and "HDBSCAN left all 80 documents as noise" in text


@pytest.mark.slow
def test_a_run_without_key_places_says_why_in_its_summary(image_folder, tmp_path):
    from keyplaces.mapping.config import config_from_dict
    from keyplaces.app.pipeline import Pipeline

    folder, calib = image_folder
    config = config_from_dict({"dataset": {"calibration": str(calib)}, "topics": {"window": 20, "fold_in": 10},
                               "places": {"min_cluster_size": 100}})
    summary = Pipeline(folder, tmp_path / "R", config, progress=False).run().summary
    assert summary["key_places"] == 0 and summary["keyframes"] > 0
    windows = summary["place_windows"]
    assert len(windows) == summary["topic_windows"] >= 2 and all(w["classes"] == 0 for w in windows)
    assert summary["no_key_place_reason"] == f"all {len(windows)} windows: HDBSCAN left every document as noise"


def test_verbose_after_the_command(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"{i}.png"), np.full((48, 64), 20 * i, np.uint8))
    (folder / "calibration.yaml").write_text("fx: 50\nfy: 50\ncx: 32\ncy: 24\n")
    root = logging.getLogger()
    level, handlers = root.level, list(root.handlers)
    try:
        result = CliRunner().invoke(app, ["info", "-v", str(folder)])
        assert result.exit_code == 0, result.output
        assert root.level == logging.INFO
        result = CliRunner().invoke(app, ["info", "-vv", str(folder)])
        assert result.exit_code == 0 and root.level == logging.DEBUG
    finally:
        root.setLevel(level)
        root.handlers[:] = handlers


def test_help_shows_no_type_for_flags_and_names_things_once():
    runner = CliRunner()
    for command in ([], ["run"], ["eval"], ["bench"]):
        text = runner.invoke(app, [*command, "--help"], terminal_width=200).output
        assert "<bool>" not in text and "--verbose" in text, command
        assert "<int>" not in text.split("--verbose")[1].splitlines()[0], command
    info = runner.invoke(app, ["info", "--help"], terminal_width=200).output
    assert "keyplaces info --help" not in info
    bench = runner.invoke(app, ["bench", "--help"], terminal_width=200).output
    assert "--variants" in bench


def test_bench_variants_and_the_old_spelling(tmp_path):
    for spelling in ("--variants", "--configs"):
        result = CliRunner().invoke(app, ["bench", spelling, "ours,nope", "--out", str(tmp_path / "b")])
        assert result.exit_code == 2 and "--variants nope: expected some of ours" in result.output, result.output
    used = tmp_path / "used"
    used.mkdir()
    (used / "bench.json").write_text("{}")
    result = CliRunner().invoke(app, ["bench", "--variants", "ours", "--out", str(used)])
    assert result.exit_code == 2 and "holds an earlier bench" in result.output, result.output


def test_kitti_metric_does_not_apply_to_a_path_shorter_than_its_shortest_segment():
    def report(path_length_m):
        kitti = {"t_err_percent": 27.8, "r_err_deg_per_100m": 3.0, "path_length_m": path_length_m,
                 "note": "segments of 0.0017..0.014 m were used"}
        return {"results": "R", "ground_truth": "gt", "trajectories": {"trajectory": {"file": "trajectory.tum",
                                                                                      "kitti": kitti}}}

    short = rendered(evaluation_table(report(0.017)))
    assert "27.8" not in short and "n/a: path 0.017 m < 100 m" in short
    assert "27.8" in rendered(evaluation_table(report(250.0)))


def test_a_loop_rejected_by_the_graph_has_a_category_and_its_figure_apart():
    from test_loopcloser import PlantedWorld, closer, drifting_graph, square_route

    from keyplaces.loopclosure.closer import KeyPlaceEntry
    from keyplaces.loopclosure.verification import INCONSISTENT_WITH_GRAPH, KeyframeData

    gt = square_route()
    world, graph, lc = PlantedWorld(), drifting_graph(gt), closer(max_translation_sigma_m=0.1)
    for keyplace_id, node in enumerate((0, 15, 25)):
        data, bag = world.view(gt[node], node)
        lc.close(KeyPlaceEntry(keyplace_id, node, node, data, bag), graph)
    look_alike = world.view(gt[0], 40)[0]  # node 0's surroundings, seen from the opposite corner
    look_alike = KeyframeData(look_alike.keypoints, look_alike.descriptors, look_alike.points_c, frame_id=40)
    results = lc.close(KeyPlaceEntry(3, 40, 40, look_alike, world.view(gt[0], 0)[1]), graph)
    verified = [c.to_json() for c in results if c.n_inliers >= 30]
    assert verified
    for row in verified:
        assert row["reason"] == INCONSISTENT_WITH_GRAPH and row["chi2"] > lc.innovation_chi2


WARM_UP_CHECK = """
import json, sys
import numba
import keyplaces.app.pipeline as pipeline
import keyplaces.places.clustering as clustering
import keyplaces.topics.kernels as kernels
from keyplaces.mapping.config import config_from_dict

def compiled():
    return {f"{m.__name__}.{n}": len(f.signatures) for m in (kernels, clustering) for n, f in vars(m).items()
            if isinstance(f, numba.core.registry.CPUDispatcher)}

after_warm_up = {}
real_warm_up = pipeline.warm_up_kernels
def recording_warm_up(config):
    real_warm_up(config)
    after_warm_up.update(compiled())
pipeline.warm_up_kernels = recording_warm_up
config = config_from_dict({"dataset": {"format": "synthetic"}, "synthetic": {"width": 160, "height": 120,
                           "frames": 70}, "frontend": {"features": {"n_features": 300}},
                           "topics": {"window": 40, "fold_in": 10}})
summary = pipeline.Pipeline("synthetic", sys.argv[1], config, progress=False).run().summary
print(json.dumps({"after_warm_up": after_warm_up, "after_run": compiled(), "summary": summary}))
"""


@pytest.mark.slow
def test_the_kernels_compile_before_the_timed_stages(tmp_path):
    """In a fresh process, every numba kernel the run calls is compiled (or loaded from the cache)
    by the warm-up, outside the timed stages: none compiles during a fold-in."""
    proc = subprocess.run([sys.executable, "-c", WARM_UP_CHECK, str(tmp_path / "R")], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    seen = json.loads(proc.stdout.splitlines()[-1])
    assert seen["after_warm_up"], "the warm-up never ran"
    assert seen["after_run"] == seen["after_warm_up"]
    for kernel in ("e_step_with_words", "fold_in_documents", "prim_order"):
        assert any(kernel in name and n > 0 for name, n in seen["after_warm_up"].items()), kernel
    summary = seen["summary"]
    assert [u["kind"] for u in summary["topic_updates"]][:2] == ["initial", "fold_in"]
    assert summary["warm_up_s"] > 0


def test_the_system_keeps_windows_evenly_spaced_over_the_whole_run():
    from types import SimpleNamespace

    from keyplaces.places.discovery import WindowSnapshot
    from keyplaces.places.figures import evenly_chosen
    from keyplaces.mapping.system import MappingSystem

    current = {"window": 0}
    discovery = SimpleNamespace(window_snapshot=lambda: WindowSnapshot(current["window"], np.arange(3),
                                                                       np.ones((3, 2)) / 2, np.zeros(3, int),
                                                                       (0, 1), []))
    system = SimpleNamespace(snapshots_=[], snapshot_windows=12, discovery=discovery)
    for window in range(40):
        current["window"] = window
        MappingSystem._keep_snapshot(system)
    kept = [s.window_index for s in system.snapshots_]
    spacing = np.diff(kept)
    assert kept[0] == 0 and len(kept) <= 12 and (spacing == spacing[0]).all()
    assert kept[-1] >= 40 - spacing[0]  # the last stretch of the run is shown too, not only its start

    picked = [s.window_index for s in evenly_chosen(system.snapshots_ * 2, 5)]
    assert len(picked) == 5 and picked[0] == 0 and picked[-1] == kept[-1]


def test_keyplace_captions_carry_the_place_group():
    from types import SimpleNamespace

    from keyplaces.app.pipeline import keyplace_captions

    records = [SimpleNamespace(keyplace=SimpleNamespace(id=i, representative_id=f))
               for i, f in enumerate((12, 80, 612))]
    assert keyplace_captions(records, np.array([0, 1, 0])) == ["#0 place 0 frame 12", "#1 place 1 frame 80",
                                                                "#2 place 0 frame 612"]

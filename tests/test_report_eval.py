"""`keyplaces eval` on a results folder's loops, key-places and summary; the run's summary table;
the documented config dump; timestamped results folders."""

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml
from rich.console import Console

from keyplaces.core.atomic_io import atomic_write_text, write_json
from keyplaces.core.trajectory_io import format_kitti_poses, format_tum_trajectory
from keyplaces.evaluation.report import run_figures_table, run_summary_table
from keyplaces.evaluation.results_folder import evaluate_results_folder
from keyplaces.mapping.config import KeyplacesConfig, load_config

LAP = 100


def two_laps(n=2 * LAP, radius=20.0):
    """Two laps of a circle, looking along it: frame i and i + LAP have the same pose."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        a = 2 * np.pi * i / LAP
        forward = np.array([-np.sin(a), 0.0, np.cos(a)])
        right = np.array([np.cos(a), 0.0, np.sin(a)])
        poses[i, :3, 0], poses[i, :3, 1], poses[i, :3, 2] = right, np.cross(forward, right), forward
        poses[i, :3, 3] = radius * np.array([np.cos(a), 0.0, np.sin(a)])
    return poses


KEYPLACE_FRAMES = [10, 40, 70, 110, 140, 170]
# (query frame, earlier frame, similarity, accepted): two true accepted, one false accepted, one true rejected
CANDIDATES = [(110, 10, 0.9, True), (140, 40, 0.8, True), (170, 10, 0.7, True), (170, 70, 0.3, False)]


def write_results_folder(folder, gt_files=("tum", "kitti")):
    n = 2 * LAP
    times = 0.1 * np.arange(n)
    gt = two_laps(n)
    folder.mkdir(parents=True)
    atomic_write_text(folder / "trajectory.tum", format_tum_trajectory(times, gt))
    atomic_write_text(folder / "trajectory.kitti", format_kitti_poses(gt))
    if "tum" in gt_files:
        atomic_write_text(folder / "groundtruth.tum", format_tum_trajectory(times, gt))
    if "kitti" in gt_files:
        atomic_write_text(folder / "groundtruth.kitti", format_kitti_poses(gt))
    ids = {f: k for k, f in enumerate(KEYPLACE_FRAMES)}
    write_json(folder / "keyplaces.json", {"key_places": [
        {"id": k, "representative_frame": f, "timestamp": float(times[f]), "node_id": k, "T_w_c": gt[f].tolist()}
        for f, k in ids.items()]})
    write_json(folder / "loops.json", {"candidates": [
        {"query_keyplace": ids[q], "candidate_keyplace": ids[c], "query_frame": q, "candidate_frame": c,
         "similarity": s, "accepted": a} for q, c, s, a in CANDIDATES]})
    summary = {"frames": n, "key_places": len(KEYPLACE_FRAMES), "topic_windows": 4, "map_memory_bytes": 2**20,
               "vocabulary": {"words": 300, "memory_bytes": 3 * 2**20},
               "sequence": {"name": "two-laps", "source": "", "sensor": "stereo"},
               "loops": {"candidates": 4, "accepted": 3, "rejected": 1}, "keyframes": 50,
               "kept_percent": 3.0, "ground_truth": {"ate_odometry_m": 0.5, "ate_optimised_m": 0.25,
                                                      "segmentation": {"ari": 0.5, "nmi": 0.75, "frames": n}},
               "time_per_stage": {"frontend": {"calls": n, "total_s": 2.0, "mean_ms": 10.0, "median_ms": 9.0,
                                               "max_ms": 30.0}}}
    write_json(folder / "summary.json", summary)
    return folder


@pytest.mark.parametrize("gt_files", [("tum", "kitti"), ("tum",), ("kitti",)])
def test_eval_scores_the_loops_against_revisits_in_the_folders_ground_truth(tmp_path, gt_files):
    run = write_results_folder(tmp_path / "run", gt_files)
    report = evaluate_results_folder(run)
    assert report["ground_truth"].endswith("groundtruth." + gt_files[0])
    pr = report["place_recognition"]
    assert pr["queries"] == 6 and pr["queries_with_revisit"] == 3 and pr["candidates"] == 4
    assert pr["accepted"] == 3 and pr["accepted_true"] == 2
    assert pr["accepted_precision"] == pytest.approx(2 / 3) and pr["accepted_recall"] == pytest.approx(2 / 3)
    assert [c["true_revisit"] for c in pr["per_candidate"]] == [True, True, False, True]
    curve = pr["curve"]
    assert curve["precision"] == pytest.approx([1.0, 1.0, 2 / 3]) and curve["recall"] == pytest.approx([1 / 3, 2 / 3, 2 / 3])
    assert curve["average_precision"] == pytest.approx(2 / 3)
    assert report["sparsity"] == {"kept": 6, "frames": 200, "kept_percent": 3.0, "key_places_in_graph": 6,
                                  "topic_windows": 4}
    assert report["segmentation"]["nmi"] == 0.75
    assert report["memory"] == {"map_bytes": 2**20, "vocabulary_bytes": 3 * 2**20, "vocabulary_words": 300}
    assert report["time_per_stage"]["frontend"]["ms_per_frame"] == pytest.approx(10.0)
    assert report["trajectories"]["trajectory"]["ate_m"]["rmse"] < 1e-6
    assert json.loads((run / "eval.json").read_text())["place_recognition"]["accepted_true"] == 2


def test_eval_with_a_timestamped_gt_file_maps_loop_frames_by_timestamp(tmp_path):
    run = write_results_folder(tmp_path / "run", gt_files=())
    gt = two_laps()
    # a ground truth at twice the frame rate, starting half a frame early: indices differ from frames
    times = 0.05 * np.arange(4 * LAP + 1) - 0.05
    dense = np.concatenate([gt[:1], np.repeat(gt, 2, axis=0)])
    atomic_write_text(tmp_path / "gt.tum", format_tum_trajectory(times, dense))
    pr = evaluate_results_folder(run, tmp_path / "gt.tum", write=False)["place_recognition"]
    assert pr["accepted_true"] == 2 and pr["accepted"] == 3 and pr["without_ground_truth"] == 0


def test_tables_of_the_eval_report_and_of_the_run_summary(tmp_path):
    run = write_results_folder(tmp_path / "run")
    console = Console(width=120, record=True)
    console.print(run_figures_table(evaluate_results_folder(run, write=False)))
    console.print(run_summary_table(json.loads((run / "summary.json").read_text())))
    text = console.export_text()
    for expected in ("accepted precision", "66.7 %", "6 / 200 (3.00 % kept)", "0.500 / 0.750", "1.00 MB",
                     "10 ms/frame", "ATE optimised", "0.250 m", "3 / 1"):
        assert expected in text, expected


def keyplaces(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "keyplaces", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd)


def test_config_dump_is_the_documented_defaults_and_loads_back(tmp_path):
    proc = keyplaces("config", "--dump")
    assert proc.returncode == 0, proc.stderr
    assert yaml.safe_load(proc.stdout) == KeyplacesConfig().model_dump(mode="json")
    (tmp_path / "c.yaml").write_text(proc.stdout)
    assert load_config(tmp_path / "c.yaml") == KeyplacesConfig()
    for field in (KeyplacesConfig.model_fields["seed"], type(KeyplacesConfig().topics).model_fields["window"]):
        words = " ".join(field.description.split())[:40]
        assert any(words in " ".join(line.lstrip("# ").split()) for line in proc.stdout.splitlines()
                   if line.lstrip().startswith("#")), words


def test_timestamped_results_folders_and_the_latest_link(tmp_path):
    from keyplaces.app.cli import link_latest, timestamped_results_dir

    first = timestamped_results_dir(tmp_path / "results")
    first.mkdir(parents=True)
    second = timestamped_results_dir(tmp_path / "results")
    assert second != first and second.parent == first.parent
    second.mkdir()
    link_latest(first)
    link = link_latest(second)
    assert link.is_symlink() and link.resolve() == second.resolve()
    assert not link.readlink().is_absolute()

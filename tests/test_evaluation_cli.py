"""`keyplaces eval` and the results-folder evaluation, on made-up and on real-clip results folders."""

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import shared_path
from scipy.spatial.transform import Rotation

from keyplaces.core.atomic_io import atomic_write_text, write_json
from keyplaces.core.trajectory_io import format_kitti_poses, format_tum_trajectory
from keyplaces.evaluation.config import EvaluationConfig
from keyplaces.evaluation.results_folder import evaluate_results_folder


def moved(poses: np.ndarray, scale: float = 1.0, seed: int = 0) -> np.ndarray:
    """The poses in another world frame (random rotation and offset), positions scaled."""
    rotation = Rotation.random(random_state=seed).as_matrix()
    out = poses.copy()
    out[:, :3, :3] = rotation @ poses[:, :3, :3]
    out[:, :3, 3] = scale * poses[:, :3, 3] @ rotation.T + np.array([3.0, -2.0, 7.0])
    return out


def write_run(folder, times, poses, sensor="stereo", source="", odometry=None):
    folder.mkdir(parents=True)
    atomic_write_text(folder / "trajectory.tum", format_tum_trajectory(times, poses))
    atomic_write_text(folder / "trajectory.kitti", format_kitti_poses(poses))
    if odometry is not None:
        atomic_write_text(folder / "trajectory_odometry.tum", format_tum_trajectory(times, odometry))
    write_json(folder / "summary.json", {"sequence": {"source": source, "format": "kitti", "sensor": sensor}})
    return folder


def wandering(n, seed=0):
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    for i in range(1, n):
        step = np.eye(4)
        step[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.03, 3)).as_matrix()
        step[:3, 3] = [0, 0, 1.5]
        poses[i] = poses[i - 1] @ step
    return poses


def test_eval_of_a_folder_with_a_tum_ground_truth_file(tmp_path):
    n = 120
    times = 0.1 * np.arange(n)
    gt = wandering(n)
    odometry = gt.copy()
    odometry[:, :3, 3] *= 1.03  # drifting scale: only the odometry has it
    run = write_run(tmp_path / "run", times + 0.002, moved(gt), odometry=odometry)
    atomic_write_text(tmp_path / "gt.tum", format_tum_trajectory(times, gt))
    report = evaluate_results_folder(run, tmp_path / "gt.tum")
    assert json.loads((run / "eval.json").read_text()) == json.loads(json.dumps(report))
    optimised, odo = report["trajectories"]["trajectory"], report["trajectories"]["odometry"]
    assert optimised["association"] == {"method": "timestamp", "pairs": n, "estimated_poses": n,
                                        "reference_poses": n, "max_time_diff_s": 0.01}
    assert optimised["alignment"]["kind"] == "se3"
    assert optimised["ate_m"]["rmse"] < 1e-5 and optimised["rpe"]["translation_m"]["rmse"] < 1e-5
    assert optimised["kitti"]["t_err_percent"] < 1e-3
    assert odo["ate_m"]["rmse"] > 0.5
    assert odo["rpe"]["translation_m"]["mean"] == pytest.approx(0.03 * 1.5, rel=1e-3)
    assert odo["kitti"]["t_err_percent"] > 1.0


def test_eval_of_a_mono_run_on_the_real_kitti_00_clip_aligns_sim3(tmp_path):
    from keyplaces.datasets import open_sequence

    seq_dir = shared_path("kitti", "sequences", "00")
    seq = open_sequence(seq_dir)
    assert seq.calibration.summary()["sensor"] == "mono"
    estimate = moved(seq.gt_poses, scale=0.25, seed=3)  # a mono run: right up to an unknown scale
    run = write_run(tmp_path / "run", seq.timestamps, estimate, sensor="mono", source=str(seq_dir))
    report = evaluate_results_folder(run)
    result = report["trajectories"]["trajectory"]
    assert result["alignment"]["kind"] == "sim3"
    assert result["alignment"]["scale"] == pytest.approx(4.0, rel=1e-6)
    assert result["ate_m"]["max"] < 1e-4
    assert result["kitti"]["t_err_percent"] < 1e-3
    forced = evaluate_results_folder(run, config=EvaluationConfig(alignment="se3"), write=False)
    assert forced["trajectories"]["trajectory"]["ate_m"]["rmse"] > 10


def test_eval_of_the_short_kitti_06_clip_says_it_used_shorter_segments(tmp_path):
    from keyplaces.datasets import open_sequence

    seq_dir = shared_path("kitti", "sequences", "06")
    seq = open_sequence(seq_dir)
    estimate = seq.gt_poses.copy()
    estimate[:, :3, 3] *= 1.01
    run = write_run(tmp_path / "run", seq.timestamps, estimate, sensor="stereo", source=str(seq_dir))
    kitti = evaluate_results_folder(run)["trajectories"]["trajectory"]["kitti"]
    assert kitti["standard_lengths"] is False and "shorter than the standard 100 m" in kitti["note"]
    assert kitti["t_err_percent"] == pytest.approx(1.0, rel=0.05)


def keyplaces(*args):
    return subprocess.run([sys.executable, "-m", "keyplaces", *map(str, args)], capture_output=True, text=True)


@pytest.mark.slow
def test_eval_command_prints_the_table_and_reports_user_errors(tmp_path):
    n = 40
    times = 0.1 * np.arange(n)
    gt = wandering(n, seed=2)
    run = write_run(tmp_path / "run", times, gt)
    atomic_write_text(tmp_path / "gt.kitti", format_kitti_poses(gt))
    proc = keyplaces("eval", run, "--gt", tmp_path / "gt.kitti")
    assert proc.returncode == 0, proc.stderr
    assert "ATE rmse (m)" in proc.stdout and "by index" in proc.stdout and "KITTI t_err" in proc.stdout
    assert (run / "eval.json").exists()
    (tmp_path / "empty").mkdir()
    proc = keyplaces("eval", tmp_path / "empty", "--gt", tmp_path / "gt.kitti")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "no trajectory.tum or trajectory.kitti" in proc.stderr
    proc = keyplaces("eval", run)  # the summary names no sequence
    assert proc.returncode == 2 and "--gt" in proc.stderr and "Traceback" not in proc.stderr

"""ATE and RPE against evo (an independent implementation, a test dependency only) on the
published KITTI 00 estimates of ORB-SLAM and S-PTAM, and the KITTI metric on them."""

import copy

import numpy as np
import pytest
from conftest import shared_path

from keyplaces.core.trajectory_io import read_kitti_poses
from keyplaces.evaluation import absolute_trajectory_error, kitti_odometry_error, relative_pose_error

evo_metrics = pytest.importorskip("evo.core.metrics", reason="evo not installed (pip install evo)")
evo_files = pytest.importorskip("evo.tools.file_interface")

SYSTEMS = ["orbslam", "sptam"]
STATS = ("rmse", "mean", "median", "std", "min", "max")


def paths(system):
    return (shared_path("trajectories", f"kitti_00_{system}_estimate.txt"),
            shared_path("trajectories", "kitti_00_gt_poses.txt"))


def assert_stats_equal(ours, theirs):
    for name in STATS:
        assert getattr(ours, name) == pytest.approx(theirs[name], abs=1e-6), name


@pytest.mark.parametrize("system", SYSTEMS)
@pytest.mark.parametrize("correct_scale", [False, True])
def test_ate_equals_evo_ape(system, correct_scale):
    est_path, gt_path = paths(system)
    ref, est = evo_files.read_kitti_poses_file(gt_path), evo_files.read_kitti_poses_file(est_path)
    est.align(ref, correct_scale=correct_scale)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    ours = absolute_trajectory_error(read_kitti_poses(est_path), read_kitti_poses(gt_path),
                                     "sim3" if correct_scale else "se3")
    assert_stats_equal(ours.stats, ape.get_all_statistics())
    np.testing.assert_allclose(ours.errors_m, ape.error, atol=1e-6)


@pytest.mark.parametrize("system", SYSTEMS)
@pytest.mark.parametrize("delta,unit,all_pairs", [(1, "frames", True), (10, "frames", False), (100, "m", True),
                                                  (100, "m", False)])
def test_rpe_equals_evo_rpe(system, delta, unit, all_pairs):
    est_path, gt_path = paths(system)
    ref, est = evo_files.read_kitti_poses_file(gt_path), evo_files.read_kitti_poses_file(est_path)
    evo_unit = evo_metrics.Unit.frames if unit == "frames" else evo_metrics.Unit.meters
    ours = relative_pose_error(read_kitti_poses(est_path), read_kitti_poses(gt_path), delta, unit,
                               all_pairs=all_pairs)
    for relation, stats in ((evo_metrics.PoseRelation.translation_part, ours.translation),
                            (evo_metrics.PoseRelation.rotation_angle_deg, ours.rotation)):
        rpe = evo_metrics.RPE(relation, delta, evo_unit, all_pairs=all_pairs)
        rpe.process_data((copy.deepcopy(ref), copy.deepcopy(est)))
        assert stats.count == len(rpe.error)
        assert_stats_equal(stats, rpe.get_all_statistics())


@pytest.mark.parametrize("system,published", [
    # ORB-SLAM2 (Mur-Artal & Tardos, IEEE T-RO 33(5), 2017), Table I, stereo, KITTI 00: t_rel 0.70 %,
    # r_rel 0.25 deg/100 m, t_abs (ATE RMSE) 1.3 m. S-PTAM's own KITTI 00 figures were not found to compare with.
    ("orbslam", {"t_err_percent": 0.70, "r_err_deg_per_100m": 0.25, "ate_rmse_m": 1.3}),
])
def test_kitti_metric_beside_published_figures(system, published):
    est_path, gt_path = paths(system)
    estimate, reference = read_kitti_poses(est_path), read_kitti_poses(gt_path)
    kitti = kitti_odometry_error(estimate, reference)
    ate = absolute_trajectory_error(estimate, reference, "se3")
    assert kitti.standard_lengths and len(kitti.per_length) == 8
    assert kitti.t_err_percent == pytest.approx(published["t_err_percent"], abs=0.01)
    assert kitti.r_err_deg_per_100m == pytest.approx(published["r_err_deg_per_100m"], abs=0.01)
    assert ate.stats.rmse == pytest.approx(published["ate_rmse_m"], abs=0.05)


@pytest.mark.parametrize("system", SYSTEMS)
def test_origin_aligned_ate_equals_evo(system):
    est_path, gt_path = paths(system)
    ref, est = evo_files.read_kitti_poses_file(gt_path), evo_files.read_kitti_poses_file(est_path)
    est.align_origin(ref)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    ours = absolute_trajectory_error(read_kitti_poses(est_path), read_kitti_poses(gt_path), "origin")
    assert_stats_equal(ours.stats, ape.get_all_statistics())

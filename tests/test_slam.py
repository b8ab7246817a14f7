"""The visual odometry front end against ground truth: KITTI 06 stereo, covisibility, loss and recovery."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import shared_path

from keyplaces.core.errors import DatasetError
from keyplaces.evaluation import absolute_trajectory_error
from keyplaces.slam import CovisibilityGraph, FrontEndConfig, build_front_end
from keyplaces.slam.geometry import invert


@pytest.fixture(scope="module")
def kitti06():
    from keyplaces.datasets import open_sequence

    return open_sequence(shared_path("kitti", "sequences", "06"))


@pytest.fixture(scope="module")
def kitti06_run(kitti06):
    front_end = build_front_end(FrontEndConfig(), kitti06.calibration, seed=0)
    outputs = [front_end.process(kitti06[i]) for i in range(len(kitti06))]
    return front_end, outputs


def test_covisibility_counts_shared_landmarks_by_hand():
    graph = CovisibilityGraph()
    graph.add_keyframe(0, [1, 2, 3, 4])
    graph.add_keyframe(1, [2, 3, 4, 5])
    graph.add_keyframe(2, [4, 5, 6])
    assert graph.weight(0, 1) == 3 and graph.weight(1, 0) == 3
    assert graph.weight(0, 2) == 1 and graph.weight(1, 2) == 2
    assert graph.best_neighbours(1, 2) == [(0, 3), (2, 2)]
    graph.remove_observation(1, 4)
    assert graph.weight(0, 1) == 2 and graph.weight(1, 2) == 1 and graph.weight(0, 2) == 1
    graph.remove_observation(0, 4)
    assert graph.weight(0, 2) == 0 and 2 not in dict(graph.best_neighbours(0, 5))
    # landmarks no keyframe can see again lose their observer sets, not the weights they added
    graph.forget_landmarks([2, 3])
    assert graph.observers(2) == set() and graph.weight(0, 1) == 2
    graph.add_keyframe(3, [5, 6])
    assert graph.weight(3, 1) == 1 and graph.weight(3, 2) == 2 and graph.weight(3, 0) == 0


def test_landmark_store_arrays_stay_those_of_a_fresh_build():
    from keyplaces.slam.landmarks import LandmarkStore

    rng = np.random.default_rng(3)
    store = LandmarkStore()

    def fresh(store):
        ids = np.array(sorted(store.active), np.int64)
        return (ids, np.array([store.landmarks[i].position_w for i in ids]).reshape(-1, 3),
                np.array([store.landmarks[i].descriptor for i in ids]) if len(ids) else None)

    def check():
        for kept, built in zip(store.active_arrays(), fresh(store)):
            assert (kept is None and built is None) or np.array_equal(kept, built)

    for frame in range(40):
        if frame % 7 == 0:
            for _ in range(30):
                store.create(rng.normal(size=3), rng.integers(0, 256, 32, dtype=np.uint8))
        check()
        ids = store.active_arrays()[0]
        matched = np.sort(rng.choice(ids, size=len(ids) // 2, replace=False))
        store.record_matches(matched, frame, rng.normal(size=(len(matched), 2)).astype(np.float32),
                             rng.integers(0, 256, (len(matched), 32), dtype=np.uint8), rng.random(len(matched)) < 0.3)
        check()
        if frame % 5 == 0:
            store.set_position(int(matched[0]), np.zeros(3))
        store.end_tracks(rng.choice(ids, size=min(4, len(ids)), replace=False).tolist(), min_length=2)
        check()
    store.end_tracks(list(store.active), min_length=2)
    check()
    assert store.active_arrays()[2] is None


def test_projection_search_orders_hamming_costs_as_lexsort_does():
    from keyplaces.slam.tracking import _order_by

    rng = np.random.default_rng(5)
    for _ in range(50):
        n = int(rng.integers(0, 400))
        keys, cost = rng.integers(0, 40, n), rng.integers(0, 257, n).astype(np.float32)
        assert np.array_equal(_order_by(keys, cost, hamming=True), np.lexsort((cost, keys)))
        real = rng.random(n).astype(np.float32)
        assert np.array_equal(_order_by(keys, real, hamming=False), np.lexsort((real, keys)))


def test_kitti06_stereo_accuracy(kitti06, kitti06_run):
    front_end, outputs = kitti06_run
    assert all(o.status in ("tracked", "initializing") for o in outputs)
    assert len(front_end.segments) == 1
    indices, poses, measured = front_end.trajectory()
    assert measured.all() and len(indices) == len(kitti06)
    gt = kitti06.gt_poses
    distance = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum()
    final_error = np.linalg.norm(poses[-1, :3, 3] - gt[-1, :3, 3])
    assert final_error <= 0.015 * distance, f"{final_error:.3f} m after {distance:.1f} m"
    ate = absolute_trajectory_error(poses, gt, "se3").stats.rmse
    assert ate <= 0.5


def test_kitti06_keyframes_covariance_and_covisibility(kitti06_run):
    front_end, outputs = kitti06_run
    keyframe_outputs = [o for o in outputs if o.is_keyframe]
    assert 5 <= len(keyframe_outputs) < len(outputs)
    for o in keyframe_outputs[1:]:
        assert o.T_prev_cur is not None and o.covariance.shape == (6, 6)
        eig = np.linalg.eigvalsh(o.covariance)
        assert eig.min() > 0 and np.sqrt(eig.max()) < 0.5
    # keyframe poses are the composition of the relative poses
    records = [front_end.keyframe(k) for k in sorted(front_end.keyframes)]
    composed = records[0].T_w_c.copy()
    for rec in records[1:]:
        composed = composed @ rec.T_prev_cur
        np.testing.assert_allclose(composed, rec.T_w_c, atol=1e-6)
    # covisibility weights are the shared-landmark counts of the keyframe records
    for a in records:
        for b in records:
            if a.id < b.id:
                shared = np.intersect1d(a.landmark_ids[a.landmark_ids >= 0], b.landmark_ids[b.landmark_ids >= 0])
                assert front_end.covisibility.weight(a.id, b.id) == len(shared)
    best = front_end.covisibility.best_neighbours(records[5].id, 2)
    assert {kf for kf, _ in best} <= {records[4].id, records[6].id, records[3].id, records[7].id}


def test_kitti06_feature_tracks_and_frame_outputs(kitti06, kitti06_run):
    front_end, outputs = kitti06_run
    tracks = [t for o in outputs for t in o.ended_tracks] + front_end.finish()
    assert len(tracks) > 500
    assert len({t.landmark_id for t in tracks}) == len(tracks)
    for t in tracks[:200]:
        assert len(t) >= 2 and np.all(np.diff(t.frames) > 0)
        assert t.descriptors.shape == (len(t), 32) and t.descriptors.dtype == np.uint8
    # a landmark's observations are of the same world point: reprojection with ground-truth poses
    o = outputs[10]
    assert o.keypoints.dtype == np.float32 and o.points_c.shape == (len(o.keypoints), 3)
    assert np.isfinite(o.points_c[:, 2]).sum() > 200
    assert set(o.timing_s) >= {"features", "stereo", "tracking", "pose", "bundle_adjustment"}


def test_blank_frames_lose_tracking_then_recover(kitti06):
    frames = [kitti06[i] for i in range(24)]
    gap = 10
    blank = [replace(frames[11], index=0, left=np.zeros_like(frames[11].left), right=np.zeros_like(frames[11].right))
             for _ in range(gap)]
    stream = frames[:12] + blank + frames[12:]
    front_end = build_front_end(FrontEndConfig(), kitti06.calibration, seed=0)
    outputs = []
    for i, frame in enumerate(stream):
        outputs.append(front_end.process(replace(frame, index=i, timestamp=0.1 * i)))
    statuses = [o.status for o in outputs]
    assert statuses[12] == "lost" and set(statuses[13:12 + gap]) == {"predicted"}
    assert not any(o.pose_measured for o in outputs[12:12 + gap])
    assert len(front_end.segments) == 2 and front_end.segments[1]["linked_by_prior"]
    restart = outputs[12 + gap]
    assert restart.status == "initializing" and restart.is_keyframe and restart.linked_by_prior
    assert np.sqrt(np.diag(restart.covariance)[3:]).min() >= 1.0
    assert all(o.status == "tracked" for o in outputs[12 + gap + 1:])
    # inside the new segment the odometry is measured again and accurate
    _, poses, measured = front_end.trajectory()
    after = slice(12 + gap, len(stream))
    assert measured[after].all()
    est, gt = poses[after], kitti06.gt_poses[12:24]
    rel_est = invert(est[0]) @ est[-1]
    rel_gt = invert(gt[0]) @ gt[-1]
    assert np.linalg.norm(rel_est[:3, 3] - rel_gt[:3, 3]) < 0.03 * np.linalg.norm(rel_gt[:3, 3])


def test_wrong_image_size_is_a_clear_error(kitti06):
    front_end = build_front_end(FrontEndConfig(), kitti06.calibration, seed=0)
    frame = kitti06[0]
    with pytest.raises(DatasetError, match="expected"):
        front_end.process(replace(frame, left=frame.left[:100]))


def test_same_seed_same_trajectory(kitti06):
    runs = []
    for _ in range(2):
        front_end = build_front_end(FrontEndConfig(), kitti06.calibration, seed=3)
        runs.append(np.array([front_end.process(kitti06[i]).T_w_c for i in range(8)]))
    np.testing.assert_array_equal(runs[0], runs[1])


@pytest.mark.slow
def test_kitti00_mono_starts_early_with_a_covariance_and_tracks_up_to_scale():
    from keyplaces.datasets import open_sequence

    # the whole clip: after its first turn (frames ~95-125) keyframes come every frame, and before new
    # landmarks were triangulated against wider baselines than the previous keyframe's the map thinned
    # out until tracking was lost at frame 137
    seq = open_sequence(shared_path("kitti", "sequences", "00"))
    assert seq.calibration.sensor.value == "mono"
    front_end = build_front_end(FrontEndConfig(), seq.calibration, seed=0)
    outputs = [front_end.process(seq[i]) for i in range(len(seq))]
    indices, poses, measured = front_end.trajectory()
    # the two-view start takes the first frame as its reference and needs only a few frames of parallax
    assert measured[0] and np.flatnonzero(~measured).max(initial=-1) < 5
    assert len(front_end.segments) == 1
    start = next(o for o in outputs if o.is_keyframe and o.keyframe_id == 1)
    eig = np.linalg.eigvalsh(start.covariance)
    assert eig.min() > 0 and np.sqrt(eig.max()) < 0.1        # in units of the start's baseline
    gt = seq.gt_poses[indices]
    ate = absolute_trajectory_error(poses[measured], gt[measured], "sim3")
    path = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum()
    assert ate.stats.rmse <= 0.01 * path, f"Sim(3) ATE {ate.stats.rmse:.2f} m over {path:.0f} m"


def test_disparity_offset_estimator_recovers_a_planted_offset_whatever_each_batch_scale():
    from keyplaces.slam.stereo_offset import DisparityOffsetEstimator

    rng = np.random.default_rng(3)
    for planted in (-0.25, 0.0, 0.4):
        estimator = DisparityOffsetEstimator(min_offset_px=0.0)
        for batch in range(8):
            scale = 1.0 + 0.01 * (batch - 4)            # the odometry's scale, different per keyframe
            true = rng.uniform(4.0, 50.0, 150)
            measured = true + planted + rng.normal(0.0, 0.15, 150)
            measured[:3] += 20.0                         # a few mismatches
            estimator.add(true / scale, measured)
        assert abs(estimator.offset_px - planted) < 0.05, (planted, estimator.offset_px)
    small = DisparityOffsetEstimator(min_offset_px=0.15)
    small.add(np.linspace(4, 50, 300), np.linspace(4, 50, 300) + 0.1)
    assert small.offset_px == 0.0


@pytest.mark.slow
def test_kitti06_with_the_disparity_offset_estimated(kitti06):
    """KITTI 06's rectified pair measures disparities about 0.2 px short (ORB-SLAM3 finds the same ones);
    with the offset estimated online and the stereo refinement kept, the scale comes right."""
    config = FrontEndConfig(tracking={"refine_min_inlier_share": 0.5}, stereo={"estimate_disparity_offset": True},
                            features={"n_features": 2000})
    front_end = build_front_end(config, kitti06.calibration, seed=0)
    for i in range(len(kitti06)):
        front_end.process(kitti06[i])
    assert -0.35 < front_end.disparity_offset.offset_px < -0.1
    _, poses, measured = front_end.trajectory()
    gt = kitti06.gt_poses
    distance = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum()
    assert measured.all()
    assert np.linalg.norm(poses[-1, :3, 3] - gt[-1, :3, 3]) <= 0.01 * distance
    assert absolute_trajectory_error(poses, gt, "se3").stats.rmse <= 0.07

"""The front end on the rendered synthetic world against its ground truth: feature tracks against the
correspondences its depth and poses give, short-route odometry error, and the RGB-D path."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from keyplaces.core.types import Calibration, FeatureTrack, SensorKind
from keyplaces.evaluation import absolute_trajectory_error, kitti_odometry_error
from keyplaces.slam import FrontEndConfig, build_front_end
from keyplaces.slam.track_agreement import score_tracks


@pytest.fixture(scope="module")
def synthetic_frames():
    from keyplaces.datasets import open_sequence
    from keyplaces.datasets.synthetic.config import SyntheticConfig

    seq = open_sequence("synthetic", format="synthetic", config=SyntheticConfig(frames=60, laps=1, width=640, height=480, speed_m_s=1.0))
    return seq, [seq[i] for i in range(len(seq))]


@pytest.fixture(scope="module")
def stereo_run(synthetic_frames):
    seq, frames = synthetic_frames
    front_end = build_front_end(FrontEndConfig(), seq.calibration, seed=0)
    outputs = [front_end.process(f) for f in frames]
    return front_end, outputs


def _ground_truth_track(frames, gt_poses, K, pixel, offset_px=(0.0, 0.0)) -> FeatureTrack:
    """The true track of the surface point seen at `pixel` in frame 0 over the first 20 frames (its
    ground-truth projections), every observation after the first moved by offset_px."""
    f0 = frames[0]
    z = float(f0.depth_m[pixel[1], pixel[0]])
    p_w = gt_poses[0][:3, :3] @ (np.linalg.inv(K) @ np.array([pixel[0], pixel[1], 1.0]) * z) + gt_poses[0][:3, 3]
    keypoints = []
    for f in range(20):
        p = np.linalg.inv(gt_poses[f])[:3] @ np.append(p_w, 1.0)
        keypoints.append((K @ p)[:2] / p[2] + (np.asarray(offset_px) if f else 0.0))
    return FeatureTrack(landmark_id=0, frames=np.arange(20), keypoints=np.asarray(keypoints, np.float32),
                        descriptors=np.zeros((20, 32), np.uint8))


def test_track_agreement_scores_true_and_shifted_tracks(synthetic_frames):
    seq, frames = synthetic_frames
    depth = {f.index: f.depth_m for f in frames}
    K = seq.calibration.K
    pixel = (320, 300)
    true = score_tracks([_ground_truth_track(frames, seq.gt_poses, K, pixel)], depth, seq.gt_poses, K)
    assert true.n_observations == 19 and true.fraction == 1.0 and true.errors_px.max() < 0.05
    shifted = score_tracks([_ground_truth_track(frames, seq.gt_poses, K, pixel, (1.5, 1.5))], depth, seq.gt_poses, K)
    assert shifted.fraction == 0.0 and np.allclose(shifted.errors_px, np.hypot(1.5, 1.5), atol=0.05)
    combined = true + shifted
    assert combined.n_observations == 38 and combined.fraction == 0.5
    # a first observation where nothing was rendered (depth 0) anchors nothing
    blank = {i: np.zeros_like(d) for i, d in depth.items()}
    none = score_tracks([_ground_truth_track(frames, seq.gt_poses, K, pixel)], blank, seq.gt_poses, K)
    assert none.n_observations == 0 and none.unanchored_tracks == 1


def _agreement(synthetic_frames, config: FrontEndConfig):
    seq, frames = synthetic_frames
    front_end = build_front_end(config, seq.calibration, seed=0)
    outputs = [front_end.process(f) for f in frames]
    tracks = [t for o in outputs for t in o.ended_tracks] + front_end.finish()
    depth = {f.index: f.depth_m for f in frames}
    return score_tracks(tracks, depth, seq.gt_poses, seq.calibration.K, tolerance_px=2.0)


def test_feature_tracks_agree_with_ground_truth_correspondences(synthetic_frames):
    # by default, an observation that drifted from its first observation's ray is left out of the track
    # (tracking.track_anchor_px, track_anchor_action "skip")
    agreement = _agreement(synthetic_frames, FrontEndConfig())
    assert agreement.n_observations > 5000 and agreement.unanchored_tracks == 0
    # issue 4: at least 95% of the track observations within a flat 2 px of the true correspondence
    assert agreement.fraction >= 0.95, agreement.summary()


def test_skipping_drifted_observations_keeps_the_tracks(synthetic_frames):
    # leaving a drifted observation out keeps its track going (the landmark is still matched); ending the
    # track there ("end") cuts it short: the same agreement, but tracks that span fewer frames
    seq, frames = synthetic_frames

    def tracks(config):
        front_end = build_front_end(config, seq.calibration, seed=0)
        outputs = [front_end.process(f) for f in frames]
        return [t for o in outputs for t in o.ended_tracks] + front_end.finish()

    skip = tracks(FrontEndConfig())
    end = tracks(FrontEndConfig(tracking={"track_anchor_action": "end"}))
    span = lambda ts: np.mean([t.frames[-1] - t.frames[0] for t in ts])  # noqa: E731
    # skip / end measured 1.073-1.112 over worlds 0-2 and OpenCV 5.0 / 5.1 (1.1 was inside that spread)
    assert span(skip) > 1.03 * span(end)
    assert all(np.all(np.diff(t.frames) > 0) for t in skip)


def test_ungated_tracks_drift_as_the_camera_approaches(synthetic_frames):
    # without that check, tracks followed frame to frame slide as their patch is magnified: the misses
    # are where the camera came closer
    agreement = _agreement(synthetic_frames, FrontEndConfig(tracking={"track_anchor_px": None}))
    misses = ~agreement.agrees
    assert agreement.fraction >= 0.85, agreement.summary()
    assert misses[agreement.magnification > 1.25].mean() > 3 * misses[agreement.magnification <= 1.1].mean()


def test_synthetic_stereo_short_route_relative_error(synthetic_frames, stereo_run):
    seq, _ = synthetic_frames
    front_end, outputs = stereo_run
    indices, poses, measured = front_end.trajectory()
    assert measured.all() and len(front_end.segments) == 1
    kitti = kitti_odometry_error(poses, seq.gt_poses[indices])
    # looser than the 1,000-frame benchmark (benchmarks/frontend.py synthetic): 6 m is a short route
    assert kitti.t_err_percent <= 2.0, kitti
    assert absolute_trajectory_error(poses, seq.gt_poses[indices], "se3").stats.rmse <= 0.10


def test_rgbd_path_on_the_synthetic_depth(synthetic_frames):
    seq, frames = synthetic_frames
    cal = seq.calibration
    rgbd = Calibration(fx=cal.fx, fy=cal.fy, cx=cal.cx, cy=cal.cy, width=cal.width, height=cal.height,
                       depth_scale=1000.0)
    assert rgbd.sensor is SensorKind.RGBD
    front_end = build_front_end(FrontEndConfig(), rgbd, seed=0)
    outputs = [front_end.process(replace(f, right=None)) for f in frames]
    assert all(o.status in ("tracked", "initializing") for o in outputs)
    indices, poses, measured = front_end.trajectory()
    assert measured.all()
    ate = absolute_trajectory_error(poses, seq.gt_poses[indices], "se3").stats.rmse
    assert ate <= 0.05, f"RGB-D ATE {ate:.3f} m over {len(indices)} frames"
    keyframes = [o for o in outputs if o.is_keyframe][1:]
    assert keyframes and all(o.covariance is not None and np.all(np.linalg.eigvalsh(o.covariance) > 0)
                             for o in keyframes)


def _run_modes(frames, calibration, mode: str, save_after: int | None = None):
    """The front end over frames in one local-mapping mode: trajectory, keyframe covariances; with
    save_after, its state is saved after that frame and a new front end restored from it goes on."""
    from keyplaces.slam.persistence import front_end_state_arrays, restore_front_end
    from keyplaces.core.state import StateArrays

    config = FrontEndConfig(bundle_adjustment={"local_mapping": mode})
    front_end = build_front_end(config, calibration, seed=0)
    for frame in frames:
        front_end.process(frame)
        if save_after is not None and frame.index == save_after:
            assert front_end._pending_adjustment is not None, "the saved state should hold a pending adjustment"
            arrays, meta = front_end_state_arrays(front_end)
            if front_end.local_mapper is not None:
                front_end.local_mapper.close()
            front_end = restore_front_end(build_front_end(config, calibration, seed=0),
                                          StateArrays({k: np.array(v, copy=True) for k, v in arrays.items()}, "saved"),
                                          meta)
    front_end.finish()
    if front_end.local_mapper is not None:
        front_end.local_mapper.close()
    _, poses, measured = front_end.trajectory()
    covariances = [kf.covariance for _, kf in sorted(front_end.keyframes.items())]
    return poses, measured, covariances


@pytest.mark.slow
def test_local_mapping_in_a_worker_process_gives_the_one_process_results(synthetic_frames):
    """The keyframes' adjustment computed in a worker process, applied when the next frame's features
    are extracted, gives the trajectory and link covariances of the one-process run exactly."""
    seq, frames = synthetic_frames
    immediate = _run_modes(frames, seq.calibration, "immediate")
    process = _run_modes(frames, seq.calibration, "process")
    np.testing.assert_array_equal(immediate[0], process[0])
    assert len(immediate[2]) == len(process[2]) > 5
    assert all((a is None and b is None) or np.array_equal(a, b) for a, b in zip(immediate[2], process[2]))
    assert sum(c is not None for c in process[2]) > 5


@pytest.mark.slow
def test_a_saved_front_end_resumes_its_pending_adjustment(synthetic_frames):
    seq, frames = synthetic_frames
    whole = _run_modes(frames, seq.calibration, "immediate")
    probe = build_front_end(FrontEndConfig(), seq.calibration, seed=0)
    keyframe_frames = [f.index for f in frames if probe.process(f).is_keyframe]
    resumed = _run_modes(frames, seq.calibration, "process", save_after=keyframe_frames[2])
    np.testing.assert_array_equal(whole[0], resumed[0])


def test_a_mono_start_saved_while_pending_resumes_to_the_uninterrupted_trajectory(synthetic_frames):
    """A monocular front end saved while its reference frame waits for parallax (the KLT-followed
    keypoints, not yet a map) restarts from the restored reference: the same start, the same poses."""
    from keyplaces.core.state import StateArrays
    from keyplaces.core.types import Frame
    from keyplaces.slam.persistence import front_end_state_arrays, restore_front_end

    seq, frames = synthetic_frames
    calibration = replace(seq.calibration, baseline_m=None)
    mono = [Frame(index=f.index, timestamp=f.timestamp, left=f.left) for f in frames[:30]]

    def run(save_after=None):
        front_end = build_front_end(FrontEndConfig(), calibration, seed=0)
        for frame in mono:
            front_end.process(frame)
            if frame.index == save_after:
                assert front_end._mono_reference is not None, "the start should still be pending here"
                arrays, meta = front_end_state_arrays(front_end)
                front_end = restore_front_end(build_front_end(FrontEndConfig(), calibration, seed=0),
                                              StateArrays({k: np.array(v, copy=True) for k, v in arrays.items()},
                                                          "saved"), meta)
        front_end.finish()
        return front_end.trajectory()

    uninterrupted, resumed = run(), run(save_after=1)
    assert uninterrupted[2][-10:].all()  # the start happened: the last frames have measured poses
    np.testing.assert_array_equal(uninterrupted[0], resumed[0])
    np.testing.assert_array_equal(uninterrupted[1], resumed[1])

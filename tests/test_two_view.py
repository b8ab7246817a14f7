"""Two-view geometry without 3D points: the same-place check of loop closure and the appearance
tracks of the front end, on planted views with known correspondences."""

import numpy as np
import pytest

from keyplaces.core.types import Calibration
from keyplaces.loopclosure.verification import (
    LOW_INLIER_RATIO,
    NARROW_INLIERS,
    SAME_PLACE_TWO_VIEW,
    TOO_FEW_INLIERS,
    TOO_FEW_MATCHES,
    KeyframeData,
    TwoViewVerifier,
)
from keyplaces.slam.appearance import AppearanceTracker
from keyplaces.slam.config import AppearanceConfig

W, H = 640, 480
CAMERA = Calibration(fx=500.0, fy=500.0, cx=319.5, cy=239.5, width=W, height=H)


def pose(yaw_deg: float, x: float, z: float) -> np.ndarray:
    """T_w_c of a camera at (x, 0, z) turned yaw_deg about the vertical (y) axis."""
    a = np.radians(yaw_deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = [x, 0.0, z]
    return T


def scene(rng, n=600):
    """n points 4-12 m in front of the origin, spread over the view, each with its own descriptor."""
    z = rng.uniform(4.0, 12.0, n)
    points = np.column_stack([rng.uniform(-0.6, 0.6, n) * z, rng.uniform(-0.45, 0.45, n) * z, z])
    return points, rng.integers(0, 256, (n, 32), dtype=np.uint8)


def noisy(descriptors, rng, bits=6):
    """The descriptors with `bits` random bits of each flipped (another view of the same corner)."""
    out = np.unpackbits(descriptors, axis=1)
    rows = np.repeat(np.arange(len(out)), bits)
    out[rows, rng.integers(0, out.shape[1], rows.size)] ^= 1
    return np.packbits(out, axis=1)


def view(points_w, descriptors, T_w_c, rng, pixel_sigma=0.5):
    """The keypoints (in the image, in front) and descriptors of a camera at T_w_c, and which points they are."""
    T_c_w = np.linalg.inv(T_w_c)
    pc = points_w @ T_c_w[:3, :3].T + T_c_w[:3, 3]
    uv = pc[:, :2] / pc[:, 2:3] * 500.0 + [319.5, 239.5] + rng.normal(0, pixel_sigma, (len(pc), 2))
    seen = (pc[:, 2] > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    ids = np.flatnonzero(seen)
    return uv[ids].astype(np.float32), noisy(descriptors[ids], rng), ids


def keyframe(keypoints, descriptors):
    return KeyframeData(keypoints, descriptors, np.full((len(keypoints), 3), np.nan, np.float32))


def test_two_views_of_one_scene_are_one_place_and_another_scene_is_not():
    rng = np.random.default_rng(3)
    points, descriptors = scene(rng)
    first = keyframe(*view(points, descriptors, pose(0, 0, 0), rng)[:2])
    again = keyframe(*view(points, descriptors, pose(8, 0.7, 0.5), rng)[:2])
    other_points, other_descriptors = scene(rng)
    elsewhere = keyframe(*view(other_points, other_descriptors, pose(8, 0.7, 0.5), rng)[:2])
    verifier = TwoViewVerifier()
    for calibration in (CAMERA, None):  # essential matrix; fundamental matrix without a calibration
        same = verifier.verify(again, first, calibration)
        assert same.accepted and same.reason == SAME_PLACE_TWO_VIEW, calibration
        assert same.n_inliers >= 0.9 * len(again) and same.T_candidate_query is None  # no metric pose
        different = verifier.verify(elsewhere, first, calibration)
        assert not different.accepted and different.reason == TOO_FEW_MATCHES


def test_matching_descriptors_that_no_camera_motion_explains_are_rejected():
    """The descriptors of one scene at keypoints scattered at random: the matches are there, the
    epipolar geometry is not; with a quarter of them in place, the inliers are too small a share."""
    rng = np.random.default_rng(5)
    points, descriptors = scene(rng)
    first = keyframe(*view(points, descriptors, pose(0, 0, 0), rng)[:2])
    keypoints, view_descriptors, _ = view(points, descriptors, pose(8, 0.7, 0.5), rng)
    for kept, reasons in ((0.0, (TOO_FEW_INLIERS, LOW_INLIER_RATIO)), (0.25, (LOW_INLIER_RATIO,))):
        scattered = keypoints.copy()
        moved = rng.random(len(keypoints)) >= kept
        scattered[moved] = rng.uniform([0, 0], [W, H], (moved.sum(), 2))
        check = TwoViewVerifier().verify(keyframe(scattered, view_descriptors), first, CAMERA)
        assert not check.accepted and check.reason in reasons and check.n_matches >= 0.9 * len(keypoints), kept


def test_inliers_in_one_corner_of_the_image_are_not_a_place():
    """One shared poster matched on itself: all the matches in one quarter of both views."""
    rng = np.random.default_rng(7)
    n = 600
    z = rng.uniform(4.0, 6.0, n)
    points = np.column_stack([rng.uniform(-0.6, -0.1, n) * z, rng.uniform(-0.45, -0.1, n) * z, z])
    descriptors = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    first = view(points, descriptors, pose(0, 0, 0), rng)
    again = view(points, descriptors, pose(2, 0.1, 0.1), rng)
    corner = lambda v: (v[0][:, 0] < W / 2) & (v[0][:, 1] < H / 2)
    a, b = corner(first), corner(again)
    check = TwoViewVerifier().verify(keyframe(again[0][b], again[1][b]), keyframe(first[0][a], first[1][a]), CAMERA)
    assert check.n_inliers >= 100 and not check.accepted and check.reason == NARROW_INLIERS


def test_appearance_tracks_follow_the_scene_and_leave_out_matches_the_geometry_rejects():
    rng = np.random.default_rng(11)
    points, descriptors = scene(rng, 800)
    tracker = AppearanceTracker(AppearanceConfig(), min_track_length=2)
    ended, point_of = [], {}
    for frame, T_w_c in enumerate([pose(0, 0, 0), pose(3, 0.3, 0.6), pose(6, 0.6, 1.2), pose(9, 0.9, 1.8)]):
        keypoints, frame_descriptors, ids = view(points, descriptors, T_w_c, rng)
        if frame == 2:
            # a fifth of the corners detected far from where the scene puts them (a mismatch by appearance)
            moved = rng.random(len(ids)) < 0.2
            keypoints[moved] = rng.uniform([0, 0], [W, H], (moved.sum(), 2))
            ids = np.where(moved, -1, ids)
        point_of.update({(frame, tuple(k)): i for k, i in zip(keypoints.tolist(), ids.tolist())})
        ended += tracker.process(frame, keypoints, frame_descriptors, pose_measured=False)
    ended += tracker.finish()
    assert tracker.n_frames_tracked_ == 3
    in_every_frame = set(range(len(points)))
    for frame in range(4):
        in_every_frame &= {i for (f, _), i in point_of.items() if f == frame}
    assert sum(len(t) == 4 for t in ended) >= 0.9 * len(in_every_frame)
    n_moved = sum(i == -1 for (f, _), i in point_of.items() if f == 2)
    moved_in_tracks = 0
    for track in ended:
        assert np.all(np.diff(track.frames) == 1) and track.landmark_id < 0 and len(track.descriptors) == len(track)
        sources = [point_of[(int(f), tuple(k))] for f, k in zip(track.frames, track.keypoints.tolist())]
        moved_in_tracks += sources.count(-1)
        assert len(set(sources) - {-1}) == 1  # one scene point along the whole track
    # a moved corner survives the epipolar check only where it happens to land within 2 px of its epipolar line
    assert moved_in_tracks <= 0.05 * n_moved


@pytest.mark.parametrize("measured", [[True, True, True], [False, True, False]])
def test_frames_with_a_pose_hand_on_no_appearance_track(measured):
    rng = np.random.default_rng(13)
    points, descriptors = scene(rng)
    tracker = AppearanceTracker(AppearanceConfig(), min_track_length=2)
    ended = []
    for frame, T_w_c in enumerate([pose(0, 0, 0), pose(3, 0.3, 0.6), pose(6, 0.6, 1.2)]):
        keypoints, frame_descriptors, _ = view(points, descriptors, T_w_c, rng)
        ended += tracker.process(frame, keypoints, frame_descriptors, pose_measured=measured[frame])
    ended += tracker.finish()
    # a measured frame ends the open tracks and extends none: only a frame without a pose links to its predecessor
    expected = sum(not m for m in measured[1:])
    assert tracker.n_frames_tracked_ == expected
    assert (len(ended) > 0) == (expected > 0) and all(len(t) == 2 for t in ended)

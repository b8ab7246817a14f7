"""The trajectory route: a town built along KITTI 06's ground truth, driven level, labelled by block."""

import cv2
import numpy as np
import pytest
from conftest import sampson_errors, shared_path
from scipy.spatial import cKDTree

from keyplaces.core.errors import ConfigError, DatasetError, KeyplacesError
from keyplaces.core.trajectory_io import read_kitti_poses
from keyplaces.datasets import open_sequence
from keyplaces.datasets.synthetic import SyntheticConfig, SyntheticSequence


def kitti06(**options) -> SyntheticSequence:
    options = {"width": 320, "height": 240, **options}
    return SyntheticSequence(SyntheticConfig(route="trajectory", trajectory_file=str(
        shared_path("trajectories", "kitti_06_gt_poses.txt")), **options))


def revisits(xz: np.ndarray, yaw: np.ndarray, radius_m: float = 2.0, gap: int = 100) -> np.ndarray:
    """(P, 2) pairs (earlier, later) of poses within `radius_m`, at least `gap` poses apart, heading
    the same way (within 30 degrees)."""
    pairs = cKDTree(xz).query_pairs(radius_m, output_type="ndarray")
    pairs = np.sort(pairs, axis=1)
    pairs = pairs[pairs[:, 1] - pairs[:, 0] >= gap]
    turn = np.abs((yaw[pairs[:, 0]] - yaw[pairs[:, 1]] + np.pi) % (2 * np.pi) - np.pi)
    return pairs[turn < np.radians(30)]


def epipolar_matches(seq: SyntheticSequence, i: int, j: int) -> tuple[int, int]:
    """ORB matches between the left images of frames i and j, and how many of them lie within 1.5 px
    (Sampson) of the epipolar geometry of the two frames' ground-truth relative pose."""
    orb = cv2.ORB_create(nfeatures=1500)
    ka, da = orb.detectAndCompute(seq[i].left, None)
    kb, db = orb.detectAndCompute(seq[j].left, None)
    if da is None or db is None:
        return 0, 0
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(da, db)
    pa = np.array([ka[m.queryIdx].pt for m in matches]).reshape(-1, 2)
    pb = np.array([kb[m.trainIdx].pt for m in matches]).reshape(-1, 2)
    sampson = sampson_errors(pa, pb, np.linalg.inv(seq.gt_poses[j]) @ seq.gt_poses[i], seq.calibration.K)
    return len(matches), int(np.sum(sampson < 1.5))


def test_poses_are_the_level_projection_of_the_file_with_stride_and_times():
    times_file = shared_path("trajectories", "kitti_06_times.txt")
    seq = kitti06(trajectory_start=10, trajectory_stride=3, frames=200, trajectory_times_file=str(times_file))
    file_poses = read_kitti_poses(shared_path("trajectories", "kitti_06_gt_poses.txt"))
    taken = 10 + 3 * np.arange(200)
    np.testing.assert_array_equal(seq.file_indices, taken)
    world = seq.T_world_first[None] @ seq.gt_poses  # back in the file's frame (level)
    np.testing.assert_allclose(world[:, [0, 2], 3], file_poses[taken][:, [0, 2], 3], atol=1e-9)
    np.testing.assert_allclose(world[:, 1, 3], -1.65, atol=1e-12)  # one height: the file's y is dropped
    np.testing.assert_allclose(world[:, :3, 1], np.tile([0.0, 1.0, 0.0], (200, 1)), atol=1e-12)  # level
    forward = file_poses[taken][:, [0, 2], 2]
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    np.testing.assert_allclose(world[:, [0, 2], 2], forward, atol=1e-9)
    np.testing.assert_allclose(seq.gt_poses[0], np.eye(4), atol=1e-12)
    times = np.loadtxt(times_file)
    np.testing.assert_allclose(seq.timestamps, times[taken] - times[10], atol=1e-12)
    speed = np.linalg.norm(np.diff(world[:, [0, 2], 3], axis=0), axis=1) / np.diff(seq.timestamps)
    assert 2.0 < np.median(speed) < 20.0  # a car's, from the file's own timing


def test_revisited_streets_look_the_same_and_carry_the_same_label():
    seq = kitti06()
    pairs = revisits(seq.track[:, :2], seq.track[:, 2])
    assert len(pairs) > 50
    picks = pairs[np.linspace(0, len(pairs) - 1, 4).round().astype(int)]
    for i, j in picks:
        n_matches, consistent = epipolar_matches(seq, int(i), int(j))
        assert consistent >= 80 and consistent >= 0.4 * n_matches, (i, j, n_matches, consistent)
    # the check can fail: frames of streets 150 m apart share few geometrically consistent matches
    far = np.flatnonzero(np.linalg.norm(seq.track[:, :2] - seq.track[picks[0, 0], :2], axis=1) > 150)[::97][:3]
    for k in far:
        n_matches, consistent = epipolar_matches(seq, int(picks[0, 0]), int(k))
        assert consistent < 0.2 * n_matches, (k, n_matches, consistent)
    block = seq.config.block_m
    grid = (seq.track[:, :2] - np.asarray(seq.world.origin)) / block
    inside = np.min(np.abs(grid - np.round(grid)), axis=1) * block > 3.0  # away from block edges
    both = inside[pairs[:, 0]] & inside[pairs[:, 1]]
    np.testing.assert_array_equal(seq.gt_place_labels[pairs[both, 0]], seq.gt_place_labels[pairs[both, 1]])


def test_labels_switch_where_the_camera_crosses_into_the_next_block():
    seq = kitti06(width=64, height=48)
    labels = seq.gt_place_labels
    assert seq.world.n_areas >= 5 and len(np.unique(labels)) >= 5
    square = np.floor((seq.track[:, :2] - np.asarray(seq.world.origin)) / seq.config.block_m).astype(int)
    changed = labels[1:] != labels[:-1]
    moved = np.any(square[1:] != square[:-1], axis=1)
    # the road inside one grid square of this route is one block: the label changes exactly at the squares' edges
    np.testing.assert_array_equal(changed, moved)
    np.testing.assert_array_equal(labels, seq.world.area_at(seq.track[:, 0], seq.track[:, 1]))
    # every façade is themed by the block of the road in front of it
    walls = seq.world.walls
    mid = walls.start + walls.tangent * (walls.length[:, None] / 2) + walls.normal * 1.0
    in_front = seq.world.area_at(mid[:, 0], mid[:, 1])
    assert np.mean(in_front == walls.area) > 0.95


def test_view_culling_keeps_every_face_a_ray_can_hit_and_depth_is_consistent():
    seq = kitti06()
    r = seq.renderer
    for i in (0, 250, 600, 900):
        x, z, yaw, h = seq.track[i]
        right, forward = np.array([np.cos(yaw), -np.sin(yaw)]), np.array([np.sin(yaw), np.cos(yaw)])
        direction = r.x_over_z[:, None] * right[None] + forward[None]
        origin = np.array([x, z])
        t_all, _, _ = r.cast_columns(origin, direction)
        t_culled, _, _ = r.cast_columns(origin, direction, r.visible_walls(origin, forward, right))
        near = t_all < seq.world.view_distance_m * 0.7
        assert near.mean() > 0.3
        np.testing.assert_allclose(t_culled[near], t_all[near])
        depth = seq[i].depth_m
        cal = seq.calibration
        v = np.arange(cal.height)[:, None].astype(float)
        height_above_road = h - depth * (v - cal.cy) / cal.fy
        ground = (depth > 0) & (np.arange(cal.height)[:, None] > cal.cy + 5)
        assert np.all(height_above_road[ground] > -1e-3)
        assert np.all(height_above_road[depth > 0] < seq.world.wall_height_m + 1e-2)
        assert np.all(depth[0][depth[0] > 0] < seq.world.view_distance_m + 50)


def test_same_seed_same_bytes_other_seed_other_town():
    a, b, c = kitti06(frames=40, seed=1), kitti06(frames=40, seed=1), kitti06(frames=40, seed=2)
    for i in (0, 33):
        assert a[i].left.tobytes() == b[i].left.tobytes() and a[i].right.tobytes() == b[i].right.tobytes()
    np.testing.assert_array_equal(a.gt_poses, c.gt_poses)
    assert np.mean(np.abs(a[10].left.astype(int) - c[10].left.astype(int))) > 10


def test_a_part_of_the_route_renders_the_same_town():
    whole, part = kitti06(width=96, height=72), kitti06(width=96, height=72, trajectory_start=500, frames=5)
    assert part[2].left.tobytes() == whole[502].left.tobytes()


@pytest.mark.parametrize("content, expected", [
    (None, "not found"),
    ("1 0 0 0 0 1 0 0 0 0 1\n", "12"),
    ("a b c\n", "expected numbers"),
    ("1 0 0 0 0 1 0 0 0 0 1 0\n", "at least 2 poses"),
    ("2 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 1 0 1 0 0 0 0 1 0\n", "not a rotation"),
    ("1 0 0 0 0 0 1 0 0 -1 0 0\n1 0 0 1 0 0 1 0 0 -1 0 0\n", "degrees up or down"),
])
def test_bad_trajectory_file_is_a_clear_error_naming_it(tmp_path, content, expected):
    path = tmp_path / "poses.txt"
    if content is not None:
        path.write_text(content)
    with pytest.raises(DatasetError, match=expected) as info:
        open_sequence("synthetic", format="synthetic", route="trajectory", trajectory_file=str(path))
    assert str(path) in str(info.value)


def test_trajectory_route_without_a_file_or_past_its_end_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="trajectory_file"):
        SyntheticSequence(SyntheticConfig(route="trajectory"))
    path = tmp_path / "poses.txt"
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 1\n")
    with pytest.raises(KeyplacesError, match="trajectory_start"):
        SyntheticSequence(SyntheticConfig(route="trajectory", trajectory_file=str(path), trajectory_start=5))
    times = tmp_path / "times.txt"
    times.write_text("0\n")
    with pytest.raises(DatasetError, match="1 times for the 2 poses"):
        SyntheticSequence(SyntheticConfig(route="trajectory", trajectory_file=str(path),
                                          trajectory_times_file=str(times)))

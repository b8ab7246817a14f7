import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from keyplaces.core.atomic_io import write_trajectories
from keyplaces.core.errors import DatasetError
from keyplaces.core.trajectory_io import (format_kitti_poses, format_tum_trajectory, read_kitti_poses, read_trajectory,
                                          read_tum_trajectory)


def random_poses(seed, n):
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.normal(scale=100, size=(n, 3))
    return poses


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 30))
def test_kitti_and_tum_round_trip(tmp_path_factory, seed, n):
    tmp = tmp_path_factory.mktemp("traj")
    poses = random_poses(seed, n)
    stamps = np.cumsum(np.random.default_rng(seed).uniform(0.01, 1, n)) + 1.4e9
    (tmp / "a.kitti").write_text(format_kitti_poses(poses))
    (tmp / "a.tum").write_text(format_tum_trajectory(stamps, poses))
    assert np.allclose(read_kitti_poses(tmp / "a.kitti"), poses, atol=1e-6)
    t, p = read_tum_trajectory(tmp / "a.tum")
    assert np.allclose(t, stamps, atol=1e-6) and np.allclose(p, poses, atol=1e-6)
    assert np.allclose(read_trajectory(tmp / "a.tum")[1], poses, atol=1e-6)


@given(st.text(alphabet="0123456789.e- x\n", max_size=200))
def test_kitti_reader_never_returns_garbage(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("junk") / "poses.txt"
    path.write_text(text)
    try:
        poses = read_kitti_poses(path)
    except DatasetError as exc:
        assert str(path) in str(exc)
    else:
        assert poses.shape[1:] == (4, 4) and np.all(np.isfinite(poses))


def test_tum_reader_names_line(tmp_path):
    path = tmp_path / "gt.txt"
    path.write_text("# t x y z qx qy qz qw\n1 0 0 0 0 0 0 1\n2 0 0 zero 0 0 0 1\n")
    with pytest.raises(DatasetError, match=r"gt\.txt:3: expected numbers"):
        read_tum_trajectory(path)


def test_euroc_csv(tmp_path):
    path = tmp_path / "data.csv"
    path.write_text("#timestamp, p_x, p_y, p_z, q_w, q_x, q_y, q_z, v_x\n"
                    "1403715273262142976,1,2,3,0.7071068,0.7071068,0,0,0\n")
    t, poses = read_trajectory(path)
    assert t[0] == pytest.approx(1403715273.262143)
    assert np.allclose(poses[0, :3, 3], [1, 2, 3])
    assert np.allclose(poses[0, :3, :3], Rotation.from_euler("x", 90, degrees=True).as_matrix(), atol=1e-6)


def test_write_trajectories_never_fakes_missing_frames(tmp_path):
    poses = random_poses(1, 5)
    valid = np.array([True, True, False, True, True])
    write_trajectories(tmp_path, "trajectory", np.arange(5.0), poses, valid)
    assert len(read_kitti_poses(tmp_path / "trajectory.kitti")) == 2
    t, p = read_tum_trajectory(tmp_path / "trajectory.tum")
    assert np.array_equal(t, [0, 1, 3, 4]) and np.allclose(p, poses[valid], atol=1e-6)
    assert not list(tmp_path.glob(".*tmp"))

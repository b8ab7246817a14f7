import cv2
import numpy as np
import pytest

from keyplaces.core.errors import CalibrationError, DatasetError
from keyplaces.datasets import detect_format, open_sequence
from keyplaces.datasets.tum import TUM_INTRINSICS, tum_camera_from_name


def make_tum(root, n=5, depth_offset=0.004, size=(640, 480), rgb_times=None, gt=True, calibration=None):
    """A TUM folder: rgb at 30 Hz, depth `depth_offset` s later, depth i * 1000 + 5000 units."""
    rng = np.random.default_rng(1)
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_times = rgb_times if rgb_times is not None else [100.0 + i / 30 for i in range(n)]
    rgb_lines, depth_lines = ["# color images", "# file: 'x.bag'", "# timestamp filename"], ["# depth"]
    for i, t in enumerate(rgb_times):
        pattern = np.tile(rng.integers(0, 255, (16, 16, 3), dtype=np.uint8), (size[1] // 16, size[0] // 16, 1))
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), pattern)
        td = t + depth_offset
        cv2.imwrite(str(root / "depth" / f"{td:.6f}.png"), np.full(size[::-1], 5000 + 1000 * i, np.uint16))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{td:.6f} depth/{td:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    if gt:
        # Camera moves along z at 2 m/s, sampled at 100 Hz.
        times = np.arange(99.9, 100.5, 0.01)
        (root / "groundtruth.txt").write_text(
            "# timestamp tx ty tz qx qy qz qw\n" + "".join(f"{t:.4f} 0 0 {2 * (t - 100):.6f} 0 0 0 1\n" for t in times))
    if calibration is not None:
        (root / "calibration.yaml").write_text(calibration)
    return root


def test_tum_association_depth_and_ground_truth(tmp_path):
    root = make_tum(tmp_path / "rgbd_dataset_freiburg3_test")
    assert detect_format(root) == "tum"
    seq = open_sequence(root)
    assert len(seq) == 5 and seq.calibration.depth_scale == 5000 and seq.calibration.sensor.value == "rgbd"
    assert seq.calibration.fx == TUM_INTRINSICS["fr3"].fx and seq.calibration.distortion == ()
    for i in range(5):
        frame = seq[i]
        assert frame.depth_m.dtype == np.float32 and frame.left.dtype == np.uint8
        assert frame.depth_m[10, 10] == pytest.approx(1.0 + 0.2 * i)
        assert frame.T_w_c[2, 3] == pytest.approx(2 * (seq.timestamps[i] - 100), abs=1e-6)


def test_tum_fr1_intrinsics_undistort_rgb_and_depth_together(tmp_path):
    root = make_tum(tmp_path / "rgbd_dataset_freiburg1_xyz", n=2, gt=False)
    seq = open_sequence(root)
    cal = seq.calibration
    assert cal.distortion == () and cal.fx != TUM_INTRINSICS["fr1"].fx  # new pinhole camera after undistortion
    frame = seq[1]
    assert np.all(frame.depth_m == np.float32(1.2))  # nearest-neighbour remap keeps raw values, alpha=0: no holes
    raw = open_sequence(root, undistort=False)
    assert raw.calibration.distortion == TUM_INTRINSICS["fr1"].distortion


def test_tum_rgb_without_depth_partner_is_dropped(tmp_path):
    root = make_tum(tmp_path / "fr2_desk")
    lines = (root / "depth.txt").read_text().splitlines()
    (root / "depth.txt").write_text("\n".join(lines[:3] + lines[4:]) + "\n")  # drop the depth of frame 2
    seq = open_sequence(root, tolerance=0.01)
    assert len(seq) == 4
    assert seq[2].extras["rgb_file"].endswith(f"{100 + 3 / 30:.6f}.png")


def test_tum_camera_from_name():
    from pathlib import Path

    assert tum_camera_from_name(Path("/d/rgbd_dataset_freiburg2_pioneer_360")) == "fr2"
    assert tum_camera_from_name(Path("/d/fr1_desk")) == "fr1"
    assert tum_camera_from_name(Path("/d/my_frames")) is None


def test_tum_calibration_yaml_beside_it(tmp_path):
    root = make_tum(tmp_path / "kinect", calibration="fx: 500\nfy: 501\ncx: 31.5\ncy: 23.5\ndepth_scale: 1000\n")
    seq = open_sequence(root)
    assert (seq.calibration.fx, seq.calibration.depth_scale) == (500, 1000)
    assert seq[0].depth_m[0, 0] == pytest.approx(5.0)


def test_tum_bad_input(tmp_path):
    with pytest.raises(CalibrationError, match="cannot tell the TUM sensor"):
        open_sequence(make_tum(tmp_path / "kinect", gt=False))
    with pytest.raises(DatasetError, match=r"depth.txt: no depth image within 0.02 s of any of the 5 images"):
        open_sequence(make_tum(tmp_path / "fr1_far", depth_offset=0.5, gt=False))
    with pytest.raises(DatasetError, match=r"rgb.txt: timestamp of frame 2 .* repeats"):
        open_sequence(make_tum(tmp_path / "fr1_rep", rgb_times=[1.0, 2.0, 2.0], gt=False))
    root = make_tum(tmp_path / "fr1_empty", gt=False)
    (root / "rgb.txt").write_text("# nothing\n")
    with pytest.raises(DatasetError, match="rgb.txt: lists no images"):
        open_sequence(root)
    root = make_tum(tmp_path / "fr3_bad_line", gt=False)
    (root / "rgb.txt").write_text("1.0\n")
    with pytest.raises(DatasetError, match=r"rgb.txt:1: expected 'timestamp filename'"):
        open_sequence(root)
    root = make_tum(tmp_path / "fr3_size", calibration="fx: 5\nfy: 5\ncx: 1\ncy: 1\nwidth: 320\nheight: 240\n")
    with pytest.raises(CalibrationError, match="calibration.yaml: calibration is for 320x240 images but .* is 640x480"):
        open_sequence(root)
    root = make_tum(tmp_path / "fr3_depth", gt=False)
    depth = sorted((root / "depth").glob("*.png"))[1]
    cv2.imwrite(str(depth), np.zeros((480, 640), np.uint8))
    with pytest.raises(DatasetError, match=f"{depth.name}: depth image is uint8"):
        open_sequence(root)[1]
    cv2.imwrite(str(depth), np.zeros((400, 640), np.uint16))
    with pytest.raises(DatasetError, match="depth image is 640x400 but .* is 640x480"):
        open_sequence(root)[1]

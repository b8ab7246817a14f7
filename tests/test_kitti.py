import numpy as np
import pytest

from keyplaces.core.errors import CalibrationError, DatasetError
from keyplaces.datasets import detect_format, open_sequence

from conftest import shared_path


def test_kitti_06_stereo():
    seq = open_sequence(shared_path("kitti", "sequences", "06"))
    assert seq.format_name == "kitti" and len(seq) == 51
    cal = seq.calibration
    assert (cal.width, cal.height) == (1226, 370)
    assert cal.baseline_m == pytest.approx(0.537, abs=0.01)
    frame = seq[50]
    assert frame.left.shape == (370, 1226) and frame.right.shape == (370, 1226) and frame.left.dtype == np.uint8
    # Frame 50 is about 60 m ahead (camera z forward) of frame 0.
    ahead = np.linalg.inv(seq.gt_poses[0]) @ seq.gt_poses[50]
    assert ahead[2, 3] == pytest.approx(60, abs=3)


def test_kitti_00_mono_and_view():
    seq = open_sequence(shared_path("kitti", "sequences", "00"), start=10, stride=3, limit=20)
    assert len(seq) == 20 and seq.calibration.baseline_m is None
    assert (seq.calibration.width, seq.calibration.height) == (1241, 376)
    assert seq[0].extras["source_index"] == 10 and seq[0].right is None


def test_kitti_dataset_root_with_one_sequence_is_detected(tmp_path):
    make_kitti(tmp_path / "sequences" / "03", n=3)
    assert detect_format(tmp_path) == "kitti"
    assert len(open_sequence(tmp_path)) == 3


def make_kitti(seq_dir, n=3, size=(40, 30), right=True, times=None, calib=None):
    import cv2

    seq_dir.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for cam in ("image_0", "image_1") if right else ("image_0",):
        (seq_dir / cam).mkdir()
        for i in range(n):
            cv2.imwrite(str(seq_dir / cam / f"{i:06d}.png"), rng.integers(0, 255, size[::-1], dtype=np.uint8))
    p0 = "P0: 100 0 20 0 0 100 15 0 0 0 1 0"
    p1 = "P1: 100 0 20 -50 0 100 15 0 0 0 1 0"
    (seq_dir / "calib.txt").write_text(calib if calib is not None else f"{p0}\n{p1}\n")
    (seq_dir / "times.txt").write_text(times if times is not None else "".join(f"{0.1 * i}\n" for i in range(n)))
    return seq_dir


def test_kitti_synthetic_layout(tmp_path):
    seq = open_sequence(make_kitti(tmp_path / "s"))
    assert seq.calibration.baseline_m == pytest.approx(0.5)
    assert seq[2].right.shape == (30, 40)


@pytest.mark.parametrize("calib,message", [
    ("P0: 100 0 20 0 0 100 15 0 0 0 1\nP1: 100 0 20 -50 0 100 15 0 0 0 1 0\n", "P0 has 11 numbers"),
    ("P0: 100 0 20 0 0 100 15 0 0 0 1 0\n", "no P1 line"),
    ("P0: 100 0 20 0 0 100 15 0 0 0 1 0\nP1: 100 0 20 50 0 100 15 0 0 0 1 0\n", "baseline"),
    ("P0: a b\n", "not a number"),
])
def test_kitti_bad_calibration(tmp_path, calib, message):
    with pytest.raises(CalibrationError, match=message) as info:
        open_sequence(make_kitti(tmp_path / "s", calib=calib))
    assert "calib.txt" in str(info.value)


def test_kitti_bad_times(tmp_path):
    with pytest.raises(DatasetError, match="frame 2 .* goes backwards"):
        open_sequence(make_kitti(tmp_path / "a", times="0\n1\n0.5\n"))
    with pytest.raises(DatasetError, match="2 timestamps for 3 images"):
        open_sequence(make_kitti(tmp_path / "b", times="0\n1\n"))


def test_kitti_truncated_and_mismatched_images(tmp_path):
    import cv2

    seq_dir = make_kitti(tmp_path / "s")
    img = seq_dir / "image_0" / "000001.png"
    img.write_bytes(img.read_bytes()[:40])
    seq = open_sequence(seq_dir)
    with pytest.raises(DatasetError, match="000001.png: unreadable or truncated"):
        seq[1]
    cv2.imwrite(str(seq_dir / "image_1" / "000002.png"), np.zeros((20, 40), np.uint8))
    with pytest.raises(DatasetError, match="image_1/000002.png: stereo image is 40x20"):
        seq[2]

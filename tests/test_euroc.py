import cv2
import numpy as np
import pytest
import yaml

from keyplaces.core.errors import CalibrationError, DatasetError
from keyplaces.core.trajectory_io import read_tum_trajectory
from keyplaces.datasets import detect_format, open_sequence
from keyplaces.datasets.images import read_gray

from conftest import shared_path

SENSOR_YAML = """%YAML:1.0
sensor_type: camera
T_BS:
  cols: 4
  rows: 4
  data: [1.0, 0.0, 0.0, {x}, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
rate_hz: 20
resolution: [{w}, {h}]
camera_model: pinhole
intrinsics: [100.0, 100.0, 40.0, 30.0]
distortion_model: radial-tangential
distortion_coefficients: [-0.1, 0.01, 0.0, 0.0]
"""


def make_euroc(root, n=3, size=(80, 60), right_size=None, stamps=None, sensor0=None, gt=True):
    rng = np.random.default_rng(0)
    mav0 = root / "mav0"
    stamps = stamps if stamps is not None else [1_000_000_000 + 50_000_000 * i for i in range(n)]
    for cam, x, sz in (("cam0", 0.0, size), ("cam1", 0.1, right_size or size)):
        (mav0 / cam / "data").mkdir(parents=True)
        lines = ["#timestamp [ns],filename"]
        for t in stamps:
            cv2.imwrite(str(mav0 / cam / "data" / f"{t}.png"), rng.integers(0, 255, sz[::-1], dtype=np.uint8))
            lines.append(f"{t},{t}.png")
        (mav0 / cam / "data.csv").write_text("\n".join(lines) + "\n")
        text = sensor0 if (cam == "cam0" and sensor0 is not None) else SENSOR_YAML.format(x=x, w=size[0], h=size[1])
        (mav0 / cam / "sensor.yaml").write_text(text)
    if gt:
        times = np.arange(0.9, 1.3, 0.01)
        rows = [f"{t:.6f} {t:.6f} 0 0 0 0 0 1" for t in times]
        (root / "groundtruth_body_tum.txt").write_text("\n".join(rows) + "\n")
    return root


def test_euroc_v1_01_stereo_counts_and_baseline():
    root = shared_path("euroc", "V1_01_easy_micro")
    for path in (root, root / "mav0"):
        assert detect_format(path) == "euroc"
        seq = open_sequence(path)
        assert len(seq) == 95
        cal = seq.calibration
        assert (cal.width, cal.height) == (752, 480) and cal.distortion == ()
        assert cal.baseline_m == pytest.approx(0.110, abs=0.003)
        assert seq.rate_hz == pytest.approx(20, rel=0.01)


def _median_row_offset(left, right):
    orb = cv2.ORB_create(2000)
    kl, dl = orb.detectAndCompute(left, None)
    kr, dr = orb.detectAndCompute(right, None)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(dl, dr)
    assert len(matches) > 200
    return float(np.median([abs(kl[m.queryIdx].pt[1] - kr[m.trainIdx].pt[1]) for m in matches]))


def test_euroc_v1_01_rectification_puts_matches_on_one_row():
    seq = open_sequence(shared_path("euroc", "V1_01_easy_micro"))
    for i in (0, 94):
        frame = seq[i]
        assert frame.left.shape == frame.right.shape == (480, 752)
        assert _median_row_offset(frame.left, frame.right) < 1.0
    # The raw pair is not row-aligned: the check above could fail.
    assert _median_row_offset(read_gray(seq.left_files[0]), read_gray(seq.right_files[0])) > 5.0


def _T_BS(path):
    text = "\n".join(ln for ln in path.read_text().splitlines() if not ln.startswith("%"))
    return np.array(yaml.safe_load(text)["T_BS"]["data"], dtype=float).reshape(4, 4)


def test_euroc_v1_01_camera_ground_truth_consistent_with_T_BS():
    root = shared_path("euroc", "V1_01_easy_micro")
    seq = open_sequence(root)
    gt_t, T_w_body = read_tum_trajectory(root / "groundtruth_body_tum.txt")
    assert abs(gt_t[0] - seq.timestamps[0]) < 1e-4
    T_w_cam0 = T_w_body[0] @ _T_BS(root / "mav0" / "cam0" / "sensor.yaml")
    T_w_cam1 = T_w_body[0] @ _T_BS(root / "mav0" / "cam1" / "sensor.yaml")
    T_w_c = seq.gt_poses[0]
    np.testing.assert_allclose(T_w_c[:3, 3], T_w_cam0[:3, 3], atol=1e-3)  # rectification only rotates
    R_rect = T_w_cam0[:3, :3].T @ T_w_c[:3, :3]
    angle = np.degrees(np.arccos(np.clip((np.trace(R_rect) - 1) / 2, -1, 1)))
    assert 0 < angle < 3
    # In the rectified left camera, the right camera's centre lies on +x at the baseline.
    c1 = np.linalg.inv(T_w_c) @ T_w_cam1[:, 3]
    np.testing.assert_allclose(c1[:3], [seq.calibration.baseline_m, 0, 0], atol=1e-3)
    assert np.isfinite(seq.gt_poses).all() and np.allclose(seq[10].T_w_c, seq.gt_poses[10])


def test_euroc_synthetic_layout_and_ground_truth(tmp_path):
    seq = open_sequence(make_euroc(tmp_path))
    assert len(seq) == 3 and seq.calibration.baseline_m == pytest.approx(0.1, rel=1e-6)
    assert seq[1].right.shape == (60, 80)
    # Body moves along x at 1 m/s with t; the camera is the body (T_BS = I, no rectifying rotation here).
    np.testing.assert_allclose(seq.gt_poses[:, 0, 3], seq.timestamps, atol=1e-6)
    mono = open_sequence(tmp_path, mono=True)
    assert mono.calibration.baseline_m is None and mono[0].right is None


@pytest.mark.parametrize("edit,message", [
    (lambda s: s.replace("intrinsics: [100.0, 100.0, 40.0, 30.0]\n", ""), "missing key 'intrinsics'"),
    (lambda s: s.replace("[100.0, 100.0, 40.0, 30.0]", "[100.0, 40.0, 30.0]"), "'intrinsics' holds 3 values"),
    (lambda s: s.replace("data: [1.0, 0.0,", "data: [2.0, 0.0,"), "'T_BS.data' is not a rigid"),
    (lambda s: s.replace("radial-tangential", "equidistant"), "'distortion_model' is 'equidistant'"),
    (lambda s: s.replace("cols: 4", "cols: [4"), "not valid YAML"),
])
def test_euroc_bad_sensor_yaml(tmp_path, edit, message):
    text = edit(SENSOR_YAML.format(x=0.0, w=80, h=60))
    with pytest.raises(CalibrationError, match=message) as info:
        open_sequence(make_euroc(tmp_path, sensor0=text))
    assert "cam0/sensor.yaml" in str(info.value)


def test_euroc_missing_sensor_yaml(tmp_path):
    root = make_euroc(tmp_path)
    (root / "mav0" / "cam1" / "sensor.yaml").unlink()
    with pytest.raises(CalibrationError, match="cam1/sensor.yaml: sensor.yaml not found"):
        open_sequence(root)


def test_euroc_bad_timestamps_and_images(tmp_path):
    with pytest.raises(DatasetError, match="cam0/data.csv: timestamp of frame 2 .* repeats"):
        open_sequence(make_euroc(tmp_path / "a", stamps=[1, 2, 2]))
    with pytest.raises(DatasetError, match="frame 1 .* goes backwards"):
        open_sequence(make_euroc(tmp_path / "b", stamps=[5, 3, 9]))
    root = make_euroc(tmp_path / "c")
    (root / "mav0" / "cam0" / "data.csv").write_text("#timestamp [ns],filename\n")
    with pytest.raises(DatasetError, match="lists no images"):
        open_sequence(root)
    root = make_euroc(tmp_path / "d", right_size=(70, 60))
    seq = open_sequence(root)
    with pytest.raises(DatasetError, match="stereo image is 70x60"):
        seq[0]
    root = make_euroc(tmp_path / "e")
    img = sorted((root / "mav0" / "cam0" / "data").glob("*.png"))[0]
    img.write_bytes(img.read_bytes()[:30])
    with pytest.raises(DatasetError, match=f"{img.name}: unreadable or truncated"):
        open_sequence(root)[0]


def test_euroc_ground_truth_that_misses_every_frame(tmp_path):
    root = make_euroc(tmp_path)
    (root / "groundtruth_body_tum.txt").write_text("100 0 0 0 0 0 0 1\n101 0 0 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match="groundtruth_body_tum.txt: ground truth .* covers none"):
        open_sequence(root)

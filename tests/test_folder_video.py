import cv2
import numpy as np
import pytest

from keyplaces.core.errors import CalibrationError, DatasetError
from keyplaces.datasets import detect_format, open_sequence

CALIB = "fx: 50\nfy: 52\ncx: 31.5\ncy: 23.5\nrate_hz: 10\n"


def frame_image(i, size=(64, 48)):
    """A frame whose mean intensity encodes its index, robust to lossy codecs."""
    image = np.full(size[::-1], 20 + 10 * i, np.uint8)
    image[::8] = 255 - 10 * i
    return image


def make_folder(root, n=12, calib=CALIB, ext="png"):
    root.mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(root / f"img{i}.{ext}"), frame_image(i))
    if calib is not None:
        (root / "calibration.yaml").write_text(calib)
    return root


def test_folder_natural_order_rate_and_calibration(tmp_path):
    root = make_folder(tmp_path / "frames")
    assert detect_format(root) == "images"
    seq = open_sequence(root)
    assert len(seq) == 12 and seq.rate_hz == pytest.approx(10)
    assert (seq.calibration.fx, seq.calibration.cy, seq.calibration.width) == (50, 23.5, 64)
    assert seq[10].extras["file"].endswith("img10.png")  # img10 after img9, not after img1
    np.testing.assert_array_equal(seq[10].left, frame_image(10))


def test_folder_timestamps_file_and_calib_option(tmp_path):
    root = make_folder(tmp_path / "frames", n=3, calib=None)
    other = tmp_path / "cam.yaml"
    (tmp_path / "t.txt").write_text("0.5\n0.75\n2.0\n")
    other.write_text("fx: 50\nfy: 50\ncx: 32\ncy: 24\ntimestamps: t.txt\n")
    seq = open_sequence(root, calibration=other)
    np.testing.assert_array_equal(seq.timestamps, [0.5, 0.75, 2.0])


def test_folder_undistortion_straightens_a_distorted_grid(tmp_path):
    """Points projected through a distorted camera come out where the new pinhole camera puts them."""
    K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    dist = np.array([-0.3, 0.1, 0.0, 0.0])
    pts = np.array([[x, y, 2.0] for x in np.linspace(-0.6, 0.6, 5) for y in np.linspace(-0.4, 0.4, 5)])
    image = np.zeros((240, 320), np.uint8)
    proj, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, dist)
    for u, v in proj.reshape(-1, 2):
        cv2.circle(image, (int(round(u)), int(round(v))), 3, 255, -1)
    root = tmp_path / "d"
    root.mkdir()
    cv2.imwrite(str(root / "0.png"), image)
    (root / "calibration.yaml").write_text("fx: 300\nfy: 300\ncx: 160\ncy: 120\ndistortion: [-0.3, 0.1, 0.0, 0.0]\n")
    seq = open_sequence(root)
    cal = seq.calibration
    assert cal.distortion == ()
    out = seq[0].left
    expected = pts[:, :2] / pts[:, 2:] * [cal.fx, cal.fy] + [cal.cx, cal.cy]
    n, labels, stats, centroids = cv2.connectedComponentsWithStats((out > 100).astype(np.uint8))
    found = centroids[1:]
    inside = (expected[:, 0] > 4) & (expected[:, 0] < 316) & (expected[:, 1] > 4) & (expected[:, 1] < 236)
    errors = [np.min(np.linalg.norm(found - e, axis=1)) for e in expected[inside]]
    assert inside.sum() >= 9 and max(errors) < 1.0


def test_folder_bad_input(tmp_path):
    with pytest.raises(CalibrationError, match="no calibration; expected .*calibration.yaml .* or --calib FILE"):
        open_sequence(make_folder(tmp_path / "a", calib=None))
    with pytest.raises(CalibrationError, match="calibration.yaml: missing key 'fy'"):
        open_sequence(make_folder(tmp_path / "b", calib="fx: 1\ncx: 0\ncy: 0\n"))
    root = make_folder(tmp_path / "c", n=3)
    (root / "img1.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(DatasetError, match="img1.png: unreadable or truncated"):
        open_sequence(root)[1]
    cv2.imwrite(str(root / "img2.png"), np.zeros((10, 10), np.uint8))
    with pytest.raises(DatasetError, match="img2.png: image is 10x10, expected 64x48"):
        open_sequence(root)[2]
    (tmp_path / "t.txt").write_text("0\n1\n1\n")
    root = make_folder(tmp_path / "d", n=3, calib="fx: 1\nfy: 1\ncx: 0\ncy: 0\ntimestamps: ../t.txt\n")
    with pytest.raises(DatasetError, match="t.txt: timestamp of frame 2 .* repeats"):
        open_sequence(root)


def make_video(path, n=30, fps=15.0, calib=CALIB):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (64, 48), isColor=False)
    assert writer.isOpened()
    for i in range(n):
        writer.write(frame_image(i % 24))
    writer.release()
    if calib is not None:
        path.with_suffix(".yaml").write_text(calib)
    return path


def test_video_random_and_sequential_access(tmp_path):
    path = make_video(tmp_path / "clip.avi", calib="fx: 50\nfy: 50\ncx: 32\ncy: 24\n")
    assert detect_format(path) == "video"
    seq = open_sequence(path)
    assert len(seq) == 30 and seq.rate_hz == pytest.approx(15)  # from the container
    means = [float(frame.left[1:8].mean()) for frame in seq]
    np.testing.assert_allclose(means, [20 + 10 * (i % 24) for i in range(30)], atol=3)
    for i in (17, 3, 29, 0, 4):
        assert seq[i].left[1:8].mean() == pytest.approx(20 + 10 * (i % 24), abs=3)


def test_video_bad_input(tmp_path):
    path = make_video(tmp_path / "clip.avi", calib=None)
    with pytest.raises(CalibrationError, match="clip.avi: no calibration"):
        open_sequence(path)
    (tmp_path / "clip.avi.yaml").write_text("fx: 50\nfy: 50\ncx: 32\ncy: 24\nwidht: 64\n")
    with pytest.raises(CalibrationError, match="clip.avi.yaml: unknown key 'widht'"):
        open_sequence(path)
    broken = tmp_path / "broken.avi"
    broken.write_bytes(b"RIFF" + bytes(200))
    broken.with_suffix(".yaml").write_text(CALIB)
    with pytest.raises(DatasetError, match="broken.avi: "):
        open_sequence(broken)
    truncated = make_video(tmp_path / "cut.avi", n=40)
    data = truncated.read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    seq = open_sequence(truncated)
    with pytest.raises(DatasetError, match=r"cut.avi: frame \d+ of 40 cannot be decoded"):
        for frame in seq:
            pass


def test_empty_folder_named_as_images(tmp_path):
    (tmp_path / "calibration.yaml").write_text(CALIB)
    with pytest.raises(DatasetError, match="no images .* the sequence has no frames"):
        open_sequence(tmp_path, format="images")


def test_a_still_mono_camera_runs_to_the_end_and_says_why_nothing_was_mapped(tmp_path, caplog):
    from keyplaces.mapping.config import load_config
    from keyplaces.app.pipeline import Pipeline

    root = tmp_path / "still"
    root.mkdir()
    texture = cv2.resize(np.random.default_rng(0).integers(0, 255, (60, 80), dtype=np.uint8), (320, 240),
                         interpolation=cv2.INTER_NEAREST)
    for i in range(15):  # one textured view, never moving: no parallax for a two-view start
        cv2.imwrite(str(root / f"{i:03d}.png"), texture)
    (root / "calibration.yaml").write_text("fx: 300\nfy: 300\ncx: 160\ncy: 120\nrate_hz: 10\n")
    with caplog.at_level("WARNING"):
        summary = Pipeline(str(root), tmp_path / "out", load_config(None), progress=False).run().summary
    assert summary["keyframes"] == 0 and summary["status_counts"]["initializing"] == 15
    assert "no keyframe in 15 frames: monocular initialisation never found 20 px of parallax" in caplog.text

"""The loaders' bad input through the CLI: one line naming the file, exit status 2."""

import json

import pytest

from test_cli import assert_user_error, keyplaces
from test_euroc import SENSOR_YAML, make_euroc
from test_folder_video import make_folder, make_video
from test_kitti import make_kitti
from test_tum import make_tum


def test_info_on_each_format(tmp_path):
    folder = make_folder(tmp_path / "frames", n=4)
    proc = keyplaces("info", folder)
    assert proc.returncode == 0 and "images" in proc.stdout and "64x48" in proc.stdout
    proc = keyplaces("info", make_euroc(tmp_path / "eu"))
    assert proc.returncode == 0 and "euroc" in proc.stdout and "baseline_m" in proc.stdout
    proc = keyplaces("info", make_tum(tmp_path / "rgbd_dataset_freiburg3_x", n=3))
    assert proc.returncode == 0 and "rgbd" in proc.stdout and "5000" in proc.stdout


@pytest.mark.slow
def test_calib_flag_for_folder_and_video(tmp_path):
    folder = make_folder(tmp_path / "frames", n=4, calib=None)
    calib = tmp_path / "cam.yaml"
    calib.write_text("fx: 77\nfy: 77\ncx: 32\ncy: 24\nrate_hz: 5\n")
    assert_user_error(keyplaces("info", folder), "frames", "no calibration", "--calib FILE")
    proc = keyplaces("info", folder, "--calib", calib)
    assert proc.returncode == 0 and "77" in proc.stdout and "5.00 Hz" in proc.stdout
    video = make_video(tmp_path / "v.avi", n=6, calib=None)
    out = tmp_path / "results"
    proc = keyplaces("run", video, "--calib", calib, "--out", out, "--no-progress")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 6 and summary["sequence"]["fx"] == 77
    assert "calibration:" in (out / "config.yaml").read_text()


def test_calib_flag_rejected_by_loaders_with_their_own(tmp_path):
    calib = tmp_path / "cam.yaml"
    calib.write_text("fx: 1\nfy: 1\ncx: 0\ncy: 0\n")
    assert_user_error(keyplaces("info", make_kitti(tmp_path / "k"), "--calib", calib),
                      "kitti loader reads its own calibration", "images")
    assert_user_error(keyplaces("info", make_euroc(tmp_path / "e"), "-O", "bogus=1"),
                      "euroc loader has no option 'bogus'", "mono")


@pytest.mark.slow
def test_bad_input_exit_status(tmp_path):
    bad_yaml = SENSOR_YAML.format(x=0.0, w=80, h=60).replace("intrinsics: [100.0, 100.0, 40.0, 30.0]\n", "")
    assert_user_error(keyplaces("info", make_euroc(tmp_path / "e", sensor0=bad_yaml)),
                      "cam0/sensor.yaml", "missing key 'intrinsics'")
    assert_user_error(keyplaces("info", make_euroc(tmp_path / "s", stamps=[3, 2, 4])),
                      "cam0/data.csv", "goes backwards")
    assert_user_error(keyplaces("info", make_folder(tmp_path / "f", calib="fx: 1\nfy: 1\ncx: 0\n")),
                      "calibration.yaml", "missing key 'cy'")
    assert_user_error(keyplaces("info", make_tum(tmp_path / "fr1_far", n=2, depth_offset=0.5, gt=False)),
                      "depth.txt", "no depth image within 0.02 s")
    empty = make_folder(tmp_path / "empty", n=1)
    assert_user_error(keyplaces("info", empty, "--format", "video"), "empty", "video file not found")
    truncated = make_video(tmp_path / "cut.avi", n=40)
    data = truncated.read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    assert_user_error(keyplaces("run", truncated, "--out", tmp_path / "r", "--no-progress"), "cut.avi: frame")

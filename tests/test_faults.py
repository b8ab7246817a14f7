"""Fault injection, inputs: bad data, calibration, frame selections and operating-system errors.

Each case runs the CLI in-process on small generated data and must end with exit status 2 and one
line on stderr naming the file or value, never a traceback. The permission cases raise the OS error
from a monkeypatched call (CI runs as root, where chmod does not stop a read).
"""

from __future__ import annotations

import errno
import json
import tempfile

import cv2
import numpy as np
import pytest
from test_kitti import make_kitti
from typer.testing import CliRunner

import keyplaces.core.atomic_io
from keyplaces.app.cli import app
from keyplaces.core.atomic_io import atomic_write_text, write_json
from keyplaces.core.trajectory_io import format_kitti_poses, format_tum_trajectory


def cli(*args) -> "CliRunner.Result":
    return CliRunner().invoke(app, ["-q", *map(str, args)])


def assert_user_error(result, *fragments) -> str:
    """Exit 2, one line on stderr holding every fragment, no traceback; returns the line."""
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    assert "Traceback" not in result.output
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, result.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


def run_args(data, out, *extra):
    return ["run", data, "--out", out, "--no-progress", *extra]


# ---- images -----------------------------------------------------------------------------------

def test_missing_truncated_and_corrupt_images(tmp_path):
    seq = make_kitti(tmp_path / "s", n=4)
    (seq / "image_1" / "000002.png").unlink()
    assert_user_error(cli(*run_args(seq, tmp_path / "r1")), "image_1", "do not pair by name")
    seq = make_kitti(tmp_path / "t", n=4)
    image = seq / "image_0" / "000002.png"
    image.write_bytes(image.read_bytes()[:40])
    assert_user_error(cli(*run_args(seq, tmp_path / "r2")), "000002.png", "unreadable or truncated")
    image.write_bytes(np.random.default_rng(0).integers(0, 255, 500, dtype=np.uint8).tobytes())
    assert_user_error(cli(*run_args(seq, tmp_path / "r3")), "000002.png", "unreadable or truncated")


def test_unreadable_image(tmp_path, monkeypatch):
    seq = make_kitti(tmp_path / "s", n=4)
    locked = seq / "image_0" / "000002.png"
    fromfile = np.fromfile

    def guarded(path, *args, **kwargs):
        if str(path) == str(locked):
            raise PermissionError(errno.EACCES, "Permission denied", str(path))
        return fromfile(path, *args, **kwargs)

    monkeypatch.setattr(np, "fromfile", guarded)
    assert_user_error(cli(*run_args(seq, tmp_path / "r")), str(locked), "permission denied",
                      "check its permissions")


def test_unreadable_times_file(tmp_path, monkeypatch):
    seq = make_kitti(tmp_path / "s", n=4)
    loadtxt = np.loadtxt

    def guarded(path, *args, **kwargs):
        if str(path).endswith("times.txt"):
            raise PermissionError(errno.EACCES, "Permission denied", str(path))
        return loadtxt(path, *args, **kwargs)

    monkeypatch.setattr(np, "loadtxt", guarded)
    assert_user_error(cli("info", seq), "times.txt", "permission denied")


# ---- calib.txt, times.txt -----------------------------------------------------------------------

P0 = "P0: 100 0 20 0 0 100 15 0 0 0 1 0"


@pytest.mark.parametrize("calib,fragments", [
    ("P0: 100 0 20 0 0 100 15 0 0 0 1\nP1: 100 0 20 -50 0 100 15 0 0 0 1 0\n", ["P0 has 11 numbers"]),
    ("P0: 100 0 20 0 0 100 15 0 0 0 nan 0\nP1: 100 0 20 -50 0 100 15 0 0 0 1 0\n",
     ["P0: number 11 (nan) is not finite"]),
    (f"{P0}\n", ["no P1 line"]),
    ("P0: a b\n", ["not a number"]),
    (f"{P0}\nP1: 100 0 20 50 0 100 15 0 0 0 1 0\n", ["baseline"]),
    (f"{P0}\nP1: 100 0 20 -5.4e11 0 100 15 0 0 0 1 0\n", ["stereo baseline 5.4e+09 m", "accept_calibration=baseline"]),
    ("P0: 0 0 20 0 0 100 15 0 0 0 1 0\nP1: 100 0 20 -50 0 100 15 0 0 0 1 0\n", ["fx=0 must be a positive"]),
    ("P0: 1e5 0 20 0 0 1e5 15 0 0 0 1 0\nP1: 1e5 0 20 -5e4 0 1e5 15 0 0 0 1 0\n",
     ["focal length fx 100000 px", "accept_calibration=focal"]),
])
def test_bad_calib_txt(tmp_path, calib, fragments):
    line = assert_user_error(cli("info", make_kitti(tmp_path / "s", calib=calib)), "calib.txt", *fragments)
    assert "np.float64" not in line


@pytest.mark.parametrize("clip", [("kitti", "sequences", "00"), ("kitti", "sequences", "06"),
                                  ("euroc", "V1_01_easy_micro")])
def test_the_real_clips_pass_the_calibration_checks(clip):
    from conftest import shared_path

    from keyplaces.datasets import open_sequence
    from keyplaces.datasets.plausibility import check_calibration

    seq = open_sequence(shared_path(*clip))  # open_sequence checks; checked again here by name
    check_calibration(seq, "clip")
    assert len(seq.recorded_cameras) == (2 if clip[0] == "euroc" else 0)


def test_implausible_value_accepted_on_purpose(tmp_path):
    seq = make_kitti(tmp_path / "s", calib=f"{P0}\nP1: 100 0 20 -5000 0 100 15 0 0 0 1 0\n")
    assert_user_error(cli("info", seq), "stereo baseline 50 m")
    result = cli("info", seq, "-O", "accept_calibration=baseline")
    assert result.exit_code == 0, result.output
    assert_user_error(cli("info", seq, "-O", "accept_calibration=colour"), "accept_calibration colour")


@pytest.mark.parametrize("times,fragments", [
    ("0\n1\nx\n0.3\n", ["times.txt", "one number per line"]),
    ("0\n1\n2\n", ["times.txt", "3 timestamps for 4 images"]),
    ("0\n1\n0.5\n2\n", ["times.txt", "frame 2 (0.5) goes backwards after frame 1 (1.0)"]),
    ("0\n1\n1\n2\n", ["times.txt", "frame 2 (1.0) repeats"]),
])
def test_bad_times_txt(tmp_path, times, fragments):
    assert_user_error(cli("info", make_kitti(tmp_path / "s", n=4, times=times)), *fragments)


# ---- calibration YAML (image folder) -----------------------------------------------------------

def image_folder(folder, calibration: str, n=3, size=(64, 48)):
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(n):
        cv2.imwrite(str(folder / f"{i:03d}.png"), rng.integers(0, 255, size[::-1], dtype=np.uint8))
    (folder / "calibration.yaml").write_text(calibration)
    return folder


GOOD = "fx: 50\nfy: 50\ncx: 31.5\ncy: 23.5\n"


@pytest.mark.parametrize("calibration,fragments", [
    ("fx: 50\nfy: [\n", ["calibration.yaml:", "not valid YAML"]),
    (GOOD + "fz: 3\n", ["unknown key 'fz'"]),
    ("fy: 50\ncx: 31.5\ncy: 23.5\n", ["missing key 'fx'"]),
    (GOOD + "distortion: [5, 50, 0, 0, 500]\n", ["distortion [5, 50, 0, 0, 500] maps the image's border",
                                                 "accept_calibration=distortion"]),
    (GOOD + "distortion: [-0.9, 0, 0, 0]\n", ["distortion [-0.9, 0, 0, 0] folds the image"]),
    ("fx: 5000\nfy: 5000\ncx: 31.5\ncy: 23.5\n", ["focal length fx 5000 px", "accept_calibration=focal"]),
    ("%YAML:1.0\ncamera_matrix: !!opencv-matrix\n  rows: 3\n  cols: 3\n  dt: d\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n",
     ["an OpenCV settings file (%YAML:1.0) without ORB-SLAM's Camera.fx", "keys fx, fy, cx, cy"]),
])
def test_bad_calibration_yaml(tmp_path, calibration, fragments):
    assert_user_error(cli("info", image_folder(tmp_path / "f", calibration)), "calibration.yaml", *fragments)


def test_orbslam_settings_file_is_read(tmp_path):
    settings = ("%YAML:1.0\nCamera.type: \"PinHole\"\nCamera.fx: 50.0\nCamera.fy: 51.0\nCamera.cx: 31.5\n"
                "Camera.cy: 23.5\nCamera.k1: -0.1\nCamera.k2: 0.01\nCamera.p1: 0.0\nCamera.p2: 0.0\n"
                "Camera.width: 64\nCamera.height: 48\nCamera.fps: 20.0\nCamera.bf: 4.0\nORBextractor.nFeatures: 1000\n")
    from keyplaces.datasets import open_sequence

    seq = open_sequence(image_folder(tmp_path / "f", settings))
    assert seq.rate_hz == pytest.approx(20.0)
    assert seq.recorded_cameras[0][2] == (-0.1, 0.01, 0.0, 0.0)
    assert_user_error(cli("info", image_folder(tmp_path / "g", settings.replace("64", "65"))),
                      "calibration is for 65x48 images")


# ---- frame selection ----------------------------------------------------------------------------

@pytest.mark.parametrize("option,fragments", [
    (["--stride", "0"], ["dataset.stride"]),
    (["--start", "10"], ["start=10", "select no frames"]),
    (["--limit", "-1"], ["dataset.limit"]),
    (["--start", "-2"], ["dataset.start"]),
])
def test_bad_selection(tmp_path, option, fragments):
    assert_user_error(cli(*run_args(make_kitti(tmp_path / "s", n=4), tmp_path / "r", *option)), *fragments)


def test_config_file_binary_or_a_folder(tmp_path):
    seq = make_kitti(tmp_path / "s", n=3)
    (tmp_path / "c.bin").write_bytes(bytes(range(200, 256)))
    assert_user_error(cli(*run_args(seq, tmp_path / "r", "--config", tmp_path / "c.bin")), "c.bin",
                      "not a text file")
    assert_user_error(cli(*run_args(seq, tmp_path / "r", "--config", tmp_path)), str(tmp_path), "is a directory",
                      "expected a file")


# ---- where results go ---------------------------------------------------------------------------

def test_out_is_a_file_or_under_one(tmp_path):
    seq = make_kitti(tmp_path / "s", n=3)
    (tmp_path / "afile").write_text("x")
    assert_user_error(cli(*run_args(seq, tmp_path / "afile")), str(tmp_path / "afile"), "file exists",
                      "a file stands where a folder is needed")
    assert_user_error(cli(*run_args(seq, tmp_path / "afile" / "sub")), "afile", "not a directory",
                      "part of the path is a file")


@pytest.fixture
def read_only_folder(monkeypatch):
    """Call it to make the atomic writer fail from then on as in a folder the user may not write to."""
    def refuse(*args, dir=None, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied", str(dir) + "/.tmp-file")

    return lambda: monkeypatch.setattr(keyplaces.core.atomic_io.tempfile, "mkstemp", refuse)


def test_out_read_only(tmp_path, read_only_folder):
    seq = make_kitti(tmp_path / "s", n=3)
    read_only_folder()
    assert_user_error(cli(*run_args(seq, tmp_path / "r")), str(tmp_path / "r" / "config.yaml"), "permission denied")


def results_folder(folder, n=51, cut_tum=None, cut_kitti=None, gt_lines=None):
    """A results folder of an n-frame run with its ground truth (gt_lines poses of a longer one)."""
    rng = np.random.default_rng(1)
    poses = np.tile(np.eye(4), (max(n, gt_lines or 0), 1, 1))
    poses[:, :3, 3] = np.cumsum(rng.normal([0, 0, 1], 0.05, (len(poses), 3)), axis=0)
    times = 0.1 * np.arange(len(poses))
    estimate = poses.copy()
    estimate[:, :3, 3] += rng.normal(0, 0.05, (len(poses), 3))
    folder.mkdir()
    tum = slice(0, cut_tum or n)
    atomic_write_text(folder / "trajectory.tum", format_tum_trajectory(times[tum], estimate[tum]))
    atomic_write_text(folder / "trajectory.kitti", format_kitti_poses(estimate[:cut_kitti or n]))
    write_json(folder / "summary.json", {"frames": n, "frames_without_estimate": [],
                                         "sequence": {"source": "", "format": "kitti", "sensor": "stereo"}})
    atomic_write_text(folder.parent / "gt.tum", format_tum_trajectory(times[:n], poses[:n]))
    atomic_write_text(folder.parent / "gt.kitti", format_kitti_poses(poses[:gt_lines or n]))
    return folder


def test_eval_on_a_read_only_folder_prints_the_figures(tmp_path, read_only_folder):
    run = results_folder(tmp_path / "run")
    read_only_folder()
    result = cli("eval", run, "--gt", tmp_path / "gt.tum")
    assert_user_error(result, "eval.json", "permission denied")
    assert "ATE rmse" in result.stdout  # computed, shown, then the write failed
    assert_user_error(cli("report", run, "--gt", tmp_path / "gt.tum"), "report.html", "permission denied")


def test_ground_truth_binary_or_folder(tmp_path):
    run = results_folder(tmp_path / "run")
    binary = tmp_path / "gt.bin"
    binary.write_bytes(bytes(range(256)))
    for command in ("eval", "report"):
        assert_user_error(cli(command, run, "--gt", binary), "gt.bin", "not a text file")
        assert_user_error(cli(command, run, "--gt", tmp_path), str(tmp_path), "is a folder")


def test_report_out_is_a_folder(tmp_path):
    run = results_folder(tmp_path / "run")
    (tmp_path / "page").mkdir()
    assert_user_error(cli("report", run, "--gt", tmp_path / "gt.tum", "--out", tmp_path / "page"),
                      str(tmp_path / "page"), "is a directory")


def test_an_internal_bug_still_raises(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise OSError("an internal fault with no file")

    monkeypatch.setattr("keyplaces.evaluation.results_folder.evaluate_trajectory", broken)
    result = cli("eval", results_folder(tmp_path / "run"), "--gt", tmp_path / "gt.tum")
    assert result.exit_code == 1 and isinstance(result.exception, OSError)


# ---- eval coverage -------------------------------------------------------------------------------

def test_eval_refuses_a_cut_tum_estimate(tmp_path):
    run = results_folder(tmp_path / "run", n=51, cut_tum=10)
    assert_user_error(cli("eval", run, "--gt", tmp_path / "gt.tum"), "trajectory.tum", "10 of its 10 poses",
                      "20 % of the 51", "--allow-partial")
    result = cli("eval", run, "--gt", tmp_path / "gt.tum", "--allow-partial")
    assert result.exit_code == 0, result.output
    association = json.loads((run / "eval.json").read_text())["trajectories"]["trajectory"]["association"]
    assert association["pairs"] == 10 and association["run_frames"] == 51
    assert association["coverage"] == pytest.approx(10 / 51)


def test_eval_refuses_a_cut_kitti_estimate_against_a_long_ground_truth(tmp_path):
    run = results_folder(tmp_path / "run", n=51, cut_kitti=30, gt_lines=1101)
    (run / "trajectory.tum").unlink()
    assert_user_error(cli("eval", run, "--gt", tmp_path / "gt.kitti"), "trajectory.kitti", "30 of its 30 poses",
                      "1101", "59 % of the 51")
    full = results_folder(tmp_path / "full", n=51, gt_lines=1101)
    (full / "trajectory.tum").unlink()
    result = cli("eval", full, "--gt", tmp_path / "gt.kitti")
    assert result.exit_code == 0, result.output
    association = json.loads((full / "eval.json").read_text())["trajectories"]["trajectory"]["association"]
    assert (association["pairs"], association["reference_poses"], association["coverage"]) == (51, 1101, 1.0)


# ---- a signal on the way out ---------------------------------------------------------------------

def test_sigterm_unwinds_so_temporary_folders_go(tmp_path):
    import os
    import signal

    from keyplaces.app.cli import _exit_on_sigterm

    previous = signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        with pytest.raises(SystemExit) as info:
            with tempfile.TemporaryDirectory(dir=tmp_path) as folder:
                os.kill(os.getpid(), signal.SIGTERM)  # the handler runs before this call returns
        assert info.value.code == 128 + signal.SIGTERM
        assert not any(tmp_path.iterdir()), folder
    finally:
        signal.signal(signal.SIGTERM, previous)

import json
import subprocess
import sys

import numpy as np
from test_kitti import make_kitti

from keyplaces.core.trajectory_io import read_tum_trajectory


def keyplaces(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "keyplaces", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd)


def assert_user_error(proc, *fragments):
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def test_version_and_help():
    out = keyplaces("--version")
    assert out.returncode == 0 and out.stdout.startswith("keyplaces ")
    for sub in ("info", "run"):
        proc = keyplaces(sub, "--help")
        assert proc.returncode == 0 and "Usage" in proc.stdout


def test_missing_path_and_unknown_layout(tmp_path):
    assert_user_error(keyplaces("info", tmp_path / "nope"), "nope", "no such file")
    (tmp_path / "empty").mkdir()
    assert_user_error(keyplaces("info", tmp_path / "empty"), "empty", "unknown dataset layout")


def test_bad_config_key(tmp_path):
    seq = make_kitti(tmp_path / "s")
    cfg = tmp_path / "c.yaml"
    cfg.write_text("dataset:\n  strid: 2\n")
    assert_user_error(keyplaces("run", seq, "--out", tmp_path / "r", "--config", cfg), "c.yaml",
                      "unknown config key 'dataset.strid'")


def test_bad_calibration_from_cli(tmp_path):
    seq = make_kitti(tmp_path / "s", calib="P0: 1 2 3\n")
    assert_user_error(keyplaces("info", seq), "calib.txt", "P0 has 3 numbers")


def test_run_writes_results_contract(tmp_path):
    seq = make_kitti(tmp_path / "s", n=4)
    out = tmp_path / "results"
    proc = keyplaces("run", seq, "--out", out, "--no-progress")
    assert proc.returncode == 0, proc.stderr
    for name in ("config.yaml", "summary.json", "trajectory.kitti", "trajectory.tum"):
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 4 and summary["sequence"]["format"] == "kitti"
    valid = np.setdiff1d(np.arange(4), summary["frames_without_estimate"])
    if valid.size:
        t, _ = read_tum_trajectory(out / "trajectory.tum")
        assert np.allclose(t, 0.1 * valid)

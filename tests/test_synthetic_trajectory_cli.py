"""`keyplaces synth --trajectory-file`: the town along a KITTI pose file, written in the KITTI layout."""

import numpy as np
from conftest import shared_path
from typer.testing import CliRunner

from keyplaces.app.cli import app
from keyplaces.datasets import open_sequence
from keyplaces.datasets.synthetic import SyntheticConfig, SyntheticSequence


def test_synth_trajectory_file_drives_the_town(tmp_path):
    poses = shared_path("trajectories", "kitti_06_gt_poses.txt")
    out = tmp_path / "town"
    result = CliRunner().invoke(app, ["synth", "--out", str(out), "--trajectory-file", str(poses), "--frames", "4",
                                      "--width", "64", "--height", "48", "--no-depth"])
    assert result.exit_code == 0, result.output
    reference = SyntheticSequence(SyntheticConfig(route="trajectory", trajectory_file=str(poses), frames=4,
                                                  width=64, height=48))
    back = open_sequence(out)
    np.testing.assert_allclose(back.gt_poses, reference.gt_poses, atol=1e-8)
    np.testing.assert_array_equal(back.gt_place_labels, reference.gt_place_labels)
    assert back[3].left.tobytes() == reference[3].left.tobytes()


def test_synth_missing_trajectory_file_is_one_line(tmp_path):
    missing = tmp_path / "nope.txt"
    result = CliRunner().invoke(app, ["synth", "--out", str(tmp_path / "o"), "--trajectory-file", str(missing)])
    assert result.exit_code == 2
    assert str(missing) in result.output and "not found" in result.output

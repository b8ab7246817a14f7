"""`keyplaces synth` writes the KITTI layout; `keyplaces run` without DATA runs the synthetic world."""

import numpy as np
from typer.testing import CliRunner

from keyplaces.app.cli import app
from keyplaces.datasets import open_sequence
from keyplaces.datasets.synthetic import SyntheticConfig, SyntheticSequence


def test_synth_command_writes_a_kitti_sequence_and_contact_sheet(tmp_path):
    out = tmp_path / "world"
    result = CliRunner().invoke(app, ["synth", "--out", str(out), "--frames", "8", "--width", "96", "--height",
                                      "72", "--seed", "2"])
    assert result.exit_code == 0, result.output
    assert (out / "contact_sheet.png").is_file()
    seq = open_sequence(out)
    reference = SyntheticSequence(SyntheticConfig(frames=8, width=96, height=72, seed=2))
    np.testing.assert_allclose(seq.gt_poses, reference.gt_poses, atol=1e-8)
    assert seq[7].left.tobytes() == reference[7].left.tobytes()
    assert len(list((out / "sequences/00/depth").glob("*.png"))) == 8


def test_synth_rejects_a_bad_option_with_one_line(tmp_path):
    result = CliRunner().invoke(app, ["synth", "--out", str(tmp_path), "--route", "moon"])
    assert result.exit_code == 2
    assert "moon" in result.output


def test_run_without_data_uses_the_synthetic_world_and_its_config(tmp_path):
    config = tmp_path / "c.yaml"
    config.write_text("synthetic:\n  width: 96\n  height: 72\n  frames: 6\n")
    result = CliRunner().invoke(app, ["run", "--out", str(tmp_path / "r"), "--config", str(config), "--no-progress"])
    assert result.exit_code == 0, result.output
    assert "synthetic" in (tmp_path / "r" / "summary.json").read_text()

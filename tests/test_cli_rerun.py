"""A run into a results folder that holds an earlier run: refused, replaced whole with --overwrite
(only once the new run has succeeded), continued by --resume of the folder's own map; and --resume
takes the frame selection given now."""

import json
import os

import pytest
from typer.testing import CliRunner

from keyplaces.app.cli import app
from keyplaces.app.pipeline import Pipeline
from keyplaces.core.errors import ConfigError, DatasetError
from keyplaces.evaluation.results_folder import evaluate_results_folder
from keyplaces.mapping.config import config_from_dict

TINY = {"frontend": {"features": {"n_features": 300}}, "topics": {"window": 40, "fold_in": 10}}
# HDBSCAN's smallest cluster larger than the window: every document is noise, no key-place
NO_PLACES = {**TINY, "places": {"min_cluster_size": 200}}


@pytest.fixture(scope="module")
def kitti_clip(tmp_path_factory):
    """100 stereo frames of the synthetic office at 160x120 (3 key-places under TINY), in the KITTI layout."""
    from keyplaces.datasets.synthetic import open_synthetic, write_kitti_layout
    from keyplaces.datasets.synthetic.config import SyntheticConfig

    root = tmp_path_factory.mktemp("clip")
    sequence = open_synthetic(config=SyntheticConfig(width=160, height=120, frames=100))
    return write_kitti_layout(sequence, root, with_depth=False)


def run(data, out, settings=TINY, **kwargs):
    return Pipeline(data, out, config_from_dict(settings), progress=False, **kwargs).run().summary


def cli(*args):
    result = CliRunner().invoke(app, [str(a) for a in args])
    return result.exit_code, result.output


def contents(folder):
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}


@pytest.mark.slow
def test_an_overwrite_leaves_no_file_of_the_earlier_run_and_a_failed_one_leaves_it_whole(kitti_clip, tmp_path):
    out = tmp_path / "R"
    first = run(kitti_clip, out, checkpoint_every=10)
    assert first["key_places"] > 0 and (out / "keyplaces.png").exists() and (out / "map.ply").exists()
    evaluate_results_folder(out)
    (out / "notes.txt").write_text("mine")  # not a run's file
    earlier = contents(out)
    assert {"eval.json", "map.kpmap", "summary.json"} <= set(earlier)

    with pytest.raises(ConfigError, match=r"--out .*R: holds an earlier run .*--overwrite"):
        run(kitti_clip, out, NO_PLACES)
    assert contents(out) == earlier

    # a run that fails at frame 12 changes nothing, and leaves no staging folder behind
    image = kitti_clip / "image_0" / "000012.png"
    saved = image.read_bytes()
    image.write_bytes(saved[:100])
    try:
        with pytest.raises(DatasetError, match="000012.png"):
            run(kitti_clip, out, NO_PLACES, overwrite=True)
    finally:
        image.write_bytes(saved)
    assert contents(out) == earlier
    assert [p.name for p in out.iterdir() if p.is_dir()] == []

    second = run(kitti_clip, out, NO_PLACES, overwrite=True)
    assert second["key_places"] == 0
    left = contents(out)
    for stale in ("eval.json", "keyplaces.png", "map.ply", "map.kpmap"):
        assert stale not in left, stale
    assert left["notes.txt"] == b"mine"
    assert json.loads(left["summary.json"])["key_places"] == 0
    assert left["config.yaml"] != earlier["config.yaml"]
    assert [p.name for p in out.iterdir() if p.is_dir()] == []


@pytest.mark.slow
def test_a_failed_run_with_checkpoints_keeps_its_checkpoint_beside_the_earlier_results(kitti_clip, tmp_path):
    out = tmp_path / "R"
    run(kitti_clip, out, NO_PLACES, checkpoint_every=5)
    earlier = contents(out)
    image = kitti_clip / "image_0" / "000012.png"
    saved = image.read_bytes()
    image.write_bytes(saved[:100])
    try:
        with pytest.raises(DatasetError):
            run(kitti_clip, out, TINY, overwrite=True, checkpoint_every=5)
    finally:
        image.write_bytes(saved)
    assert contents(out) == earlier
    (staging,) = [p for p in out.iterdir() if p.is_dir()]
    assert (staging / "map.kpmap").exists()  # frames 0-9 of the failed run, to resume once the image is fixed


@pytest.mark.slow
def test_resume_continues_its_own_folder_with_the_selection_given_now(kitti_clip, tmp_path):
    out = tmp_path / "R"
    code, text = cli("run", kitti_clip, "--out", out, "--limit", 20, "--checkpoint-every", 10, "--no-progress")
    assert code == 0, text
    checkpoint = out / "map.kpmap"

    code, text = cli("run", kitti_clip, "--out", out, "--resume", checkpoint, "--limit", 5, "--no-progress")
    assert code == 2 and "holds frames 0-19 but the sequence selected has 5" in text, text
    code, text = cli("run", kitti_clip, "--out", out, "--resume", checkpoint, "--start", 3, "--no-progress")
    assert code == 2 and "--start 3 selects other frames than the map's --start 0" in text, text
    assert json.loads((out / "summary.json").read_text())["frames"] == 20

    # no --limit: all 100 frames, not the 20 the map was saved with; its own folder needs no --overwrite
    code, text = cli("run", kitti_clip, "--out", out, "--resume", checkpoint, "--no-progress")
    assert code == 0, text
    assert json.loads((out / "summary.json").read_text())["frames"] == 100
    assert "limit: null" in (out / "config.yaml").read_text()


def test_the_folder_rule_on_its_own(tmp_path):
    from keyplaces.app.run_folder import prepare_results_folder, replace_run_files

    fresh = tmp_path / "new"
    assert prepare_results_folder(fresh, False, None) == fresh and fresh.is_dir()
    (fresh / "notes.txt").write_text("not a run")
    assert prepare_results_folder(fresh, False, None) == fresh  # no run's file in it: used as it is

    used = tmp_path / "used"
    used.mkdir()
    for name in ("summary.json", "map.kpmap", "eval.json", "report.html"):
        (used / name).write_text("old")
    with pytest.raises(ConfigError, match="holds an earlier run"):
        prepare_results_folder(used, False, None)
    with pytest.raises(ConfigError):
        prepare_results_folder(used, False, tmp_path / "elsewhere" / "map.kpmap")
    staging = prepare_results_folder(used, False, used / "map.kpmap")  # the run going on
    assert staging.parent == used and staging.name.startswith(".incoming-")
    (staging / "summary.json").write_text("new")
    replace_run_files(staging, used)
    assert sorted(os.listdir(used)) == ["summary.json"] and (used / "summary.json").read_text() == "new"

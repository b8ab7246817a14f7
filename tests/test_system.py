"""The whole system on a small synthetic world that loops: key-places, loop closures, less drift."""

import json

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score, homogeneity_completeness_v_measure

from keyplaces.app.pipeline import Pipeline
from keyplaces.datasets.synthetic.config import SyntheticConfig
from keyplaces.datasets.synthetic.sequence import SyntheticSequence
from keyplaces.mapping.config import load_config

pytestmark = pytest.mark.slow  # a whole system run in the module's fixture

SMALL_WORLD = {
    "synthetic": {"width": 320, "height": 240, "areas": 4, "laps": 2, "speed_m_s": 2.5},
    "topics": {"window": 100, "fold_in": 20},
    "places": {"eps": 0.1},
}


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    config = load_config(overrides={**SMALL_WORLD, "dataset": {"format": "synthetic"}})
    result = Pipeline("synthetic", out, config, progress=False).run()
    return out, result.summary


def test_key_places_are_few_and_spread_over_the_route(small_run):
    out, summary = small_run
    rows = json.loads((out / "keyplaces.json").read_text())["key_places"]
    assert len(rows) == summary["key_places"] >= 4
    assert summary["kept_percent"] < 10
    frames = [r["representative_frame"] for r in rows]
    assert frames == sorted(frames) and len(set(frames)) == len(frames)
    assert all(r["first_frame"] <= r["representative_frame"] <= r["last_frame"] for r in rows)


def test_loops_are_true_and_reduce_drift(small_run):
    out, summary = small_run
    gt = summary["ground_truth"]
    loops = json.loads((out / "loops.json").read_text())["candidates"]
    accepted = [c for c in loops if c["accepted"]]
    assert accepted, "the second lap revisits the first: some loop must close"
    assert gt["loop_precision"] == 1.0
    assert gt["loop_recall"]["revisiting_key_places"] > 0 and gt["loop_recall"]["closed"] > 0
    assert gt["ate_optimised_m"] < 0.8 * gt["ate_odometry_m"]
    n = summary["frames"]
    for name in ("trajectory.kitti", "trajectory_odometry.kitti", "groundtruth.kitti"):
        assert len((out / name).read_text().splitlines()) == n


def test_segmentation_is_scored_against_both_label_sets_and_their_bound(small_run):
    _, summary = small_run
    gt = summary["ground_truth"]
    for key in ("segmentation", "segmentation_in_view", "segmentation_view_bound"):
        assert gt[key]["frames"] == summary["frames"] and -1 <= gt[key]["ari"] <= 1, key
    # the camera sees each area before it enters it, so the view labels are not the position labels
    assert 0.3 < gt["segmentation_view_bound"]["ari"] < 1.0


def test_place_visits_count_the_laps_of_each_area_holding_a_representative_frame(small_run):
    out, summary = small_run
    labels = SyntheticSequence(SyntheticConfig(**SMALL_WORLD["synthetic"])).gt_place_labels
    representatives = {r["representative_frame"] for r in json.loads((out / "keyplaces.json").read_text())["key_places"]}
    runs = np.split(np.arange(len(labels)), np.flatnonzero(np.diff(labels)) + 1)
    visits = summary["ground_truth"]["place_visits"]
    assert visits["visits"] == len(runs)
    assert visits["with_selected"] == sum(bool(representatives & set(run.tolist())) for run in runs)
    assert visits["with_selected"] + len(visits["missed"]) == visits["visits"]


def test_frame_places_csv_holds_the_labels_the_segmentation_was_scored_on(small_run):
    out, summary = small_run
    table = np.loadtxt(out / "frame_places.csv", delimiter=",", skiprows=1)
    assert table.shape == (summary["frames"], 4)
    np.testing.assert_array_equal(table[:, 0], np.arange(summary["frames"]))
    rows = json.loads((out / "keyplaces.json").read_text())["key_places"]
    group_of = {r["id"]: r["place_group"] for r in rows}
    key_place, group = table[:, 2].astype(int), table[:, 3].astype(int)
    assert np.all((key_place == -1) == (group == -1))
    assert all(group_of[k] == g for k, g in zip(key_place, group) if k >= 0)
    for r in rows:  # a key-place's representative frame is one of its class's frames
        assert key_place[r["representative_frame"]] == r["id"]
    labels = SyntheticSequence(SyntheticConfig(**SMALL_WORLD["synthetic"])).gt_place_labels
    scored = summary["ground_truth"]["segmentation"]
    assert scored["ari"] == pytest.approx(adjusted_rand_score(labels, group))
    homogeneity, completeness, _ = homogeneity_completeness_v_measure(labels, group)
    assert (scored["homogeneity"], scored["completeness"]) == (pytest.approx(homogeneity), pytest.approx(completeness))
    assert scored["classes"] == len(set(group_of.values())) and scored["true_classes"] == len(set(labels.tolist()))


def test_results_folder_has_every_file(small_run):
    out, _ = small_run
    for name in ("config.yaml", "summary.json", "trajectory.tum", "graph.g2o", "map.ply", "keyplaces.png",
                 "topics.png", "places_gt.png"):
        assert (out / name).stat().st_size > 0, name
    vertices = [ln for ln in (out / "graph.g2o").read_text().splitlines() if ln.startswith("VERTEX_SE3")]
    assert len(vertices) == json.loads((out / "summary.json").read_text())["keyframes_in_graph"]
    assert np.isfinite(np.loadtxt(out / "trajectory.kitti")).all()

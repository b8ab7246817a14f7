"""Map persistence: save mid-run, load into a new system, continue = the run that never stopped.

A short synthetic stereo run (160x120, 2 m/s) with a small topic window so that key-places and a
loop candidate appear within 80 frames. The uninterrupted run saves its map at frames 20, 35 and
62 on the way (saving must not change the run); continuing from a saved map must give the same
key-places, the same loops.json rows and every pose within 1e-6 m (in practice bit-identical).
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from keyplaces.app.cli import app
from keyplaces.core.errors import StateFileError
from keyplaces.core.state import FORMAT_VERSION, read_state, write_state
from keyplaces.datasets import open_sequence
from keyplaces.loopclosure.persistence import pose_graph_state_arrays, restore_pose_graph
from keyplaces.loopclosure.posegraph import PoseGraph
from keyplaces.mapping.config import load_config
from keyplaces.mapping.map_state import load_mapping_system, save_mapping_system
from keyplaces.mapping.system import MappingSystem, build_mapping_system

N_FRAMES = 80
SAVE_AT = (20, 35, 62)  # frames processed when the map is saved
CONFIG = {
    "synthetic": {"width": 160, "height": 120, "frames": N_FRAMES, "speed_m_s": 2.0},
    "topics": {"window": 40, "fold_in": 10, "initial_size": 20},
    "loopclosure": {"excluded_recent_keyplaces": 0, "similarity_threshold": 0.0},
    "dataset": {"format": "synthetic"},
}


def _outcome(system: MappingSystem) -> dict:
    system.finish()
    indices, poses, _ = system.trajectory()
    return {"keyplaces": [(r.keyplace.id, r.keyplace.representative_id, r.node_id,
                           r.keyplace.member_ids.tolist()) for r in system.keyplaces_],
            "loops": [c.to_json() for c in system.loops], "indices": indices, "poses": poses,
            "figures": system.figures()}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The uninterrupted run, with maps saved on the way: {frames processed: path}."""
    folder = tmp_path_factory.mktemp("maps")
    cfg = load_config(None, CONFIG)
    seq = open_sequence("synthetic", "synthetic", config=cfg.synthetic)
    system = build_mapping_system(cfg, seq.calibration)
    maps = {}
    for i in range(len(seq)):
        system.process(seq[i])
        if i + 1 in SAVE_AT:
            maps[i + 1] = save_mapping_system(system, folder / f"at{i + 1}.kpmap")
    return {"seq": seq, "maps": maps, "outcome": _outcome(system), "folder": folder}


def _continue(path: Path, seq) -> dict:
    system = load_mapping_system(path)
    for i in range(system.last_frame + 1, len(seq)):
        system.process(seq[i])
    return _outcome(system)


def _assert_same(resumed: dict, reference: dict) -> None:
    assert resumed["keyplaces"] == reference["keyplaces"]
    assert resumed["loops"] == reference["loops"]
    np.testing.assert_array_equal(resumed["indices"], reference["indices"])
    translation_error = np.linalg.norm(resumed["poses"][:, :3, 3] - reference["poses"][:, :3, 3], axis=1)
    assert translation_error.max() <= 1e-6
    np.testing.assert_allclose(resumed["poses"][:, :3, :3], reference["poses"][:, :3, :3], atol=1e-9)
    figures = {k: v for k, v in resumed["figures"].items() if k != "topic_updates"}
    reference_figures = {k: v for k, v in reference["figures"].items() if k != "topic_updates"}
    assert figures == reference_figures


def test_the_reference_run_has_keyplaces_and_a_loop_candidate(run):
    outcome = run["outcome"]
    assert len(outcome["keyplaces"]) >= 2 and len(outcome["loops"]) >= 1
    assert all(r[2] is not None for r in outcome["keyplaces"])


def test_save_load_continue_equals_the_uninterrupted_run(run):
    # 35: between two fold-ins, one key-place selected, keyframes pending for the graph.
    _assert_same(_continue(run["maps"][35], run["seq"]), run["outcome"])


def test_cli_resume_gives_the_same_results_folder(run, tmp_path):
    out = tmp_path / "resumed"
    result = CliRunner().invoke(app, ["-q", "run", "--resume", str(run["maps"][62]), "--out", str(out),
                                      "--no-progress"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    reference = run["outcome"]
    assert summary["frames"] == N_FRAMES
    assert summary["key_places"] == len(reference["keyplaces"])
    assert summary["loops"] == reference["figures"]["loops"]
    assert summary["keyframes"] == reference["figures"]["keyframes"]
    rows = json.loads((out / "keyplaces.json").read_text())["key_places"]
    assert [(r["id"], r["representative_frame"], r["node_id"]) for r in rows] == \
        [k[:3] for k in reference["keyplaces"]]
    assert json.loads((out / "loops.json").read_text())["candidates"] == reference["loops"]
    kitti = np.loadtxt(out / "trajectory.kitti").reshape(-1, 3, 4)
    assert np.abs(kitti[:, :, 3] - reference["poses"][:, :3, 3]).max() <= 1e-6


def test_cli_checkpoint_is_the_map_of_the_frames_so_far(run, tmp_path):
    out = tmp_path / "first20"
    result = CliRunner().invoke(app, ["-q", "run", "--config", str(_config_file(tmp_path)), "--out", str(out),
                                      "--no-progress", "--limit", "20", "--checkpoint-every", "10"])
    assert result.exit_code == 0, result.output
    header, arrays = read_state(out / "map.kpmap")
    reference_header, reference = read_state(run["maps"][20])
    assert header["last_frame"] == reference_header["last_frame"] == 19
    assert arrays.arrays.keys() == reference.arrays.keys()
    for name, value in reference.arrays.items():
        if name != "vocabulary/npz":  # a zip of its own: compared by content below
            np.testing.assert_array_equal(arrays.arrays[name], value, err_msg=name)
    with np.load(io.BytesIO(arrays.arrays["vocabulary/npz"].tobytes())) as mine, \
            np.load(io.BytesIO(reference.arrays["vocabulary/npz"].tobytes())) as theirs:
        for name in theirs.files:
            np.testing.assert_array_equal(mine[name], theirs[name], err_msg=name)


def _config_file(folder: Path) -> Path:
    import yaml

    path = folder / "config.yaml"
    path.write_text(yaml.safe_dump({k: v for k, v in CONFIG.items() if k != "dataset"}))
    return path


# ---- bad files ------------------------------------------------------------------------------------

def test_truncated_file(run, tmp_path):
    data = run["maps"][20].read_bytes()
    path = tmp_path / "truncated.kpmap"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(StateFileError, match="truncated.kpmap"):
        load_mapping_system(path)


def test_foreign_files(run, tmp_path):
    path = tmp_path / "foreign.kpmap"
    with path.open("wb") as handle:
        np.savez(handle, header=np.frombuffer(json.dumps({"format": "something-else"}).encode(), np.uint8))
    with pytest.raises(StateFileError, match=r"foreign\.kpmap.*'something-else' is not 'keyplaces-map'"):
        load_mapping_system(path)
    with path.open("wb") as handle:
        np.savez(handle, x=np.zeros(3))
    with pytest.raises(StateFileError, match=r"foreign\.kpmap.*no header"):
        load_mapping_system(path)
    path.write_text("not a zip at all\n")
    with pytest.raises(StateFileError, match="foreign.kpmap"):
        load_mapping_system(path)


def _rewrite(source: Path, target: Path, header_change=None, array_change=None) -> Path:
    header, arrays = read_state(source)
    if header_change:
        header_change(header)
    values = dict(arrays.arrays)
    if array_change:
        array_change(values)
    version = header.pop("format_version")
    header.pop("format")
    write_state(target, header, values)
    if version != FORMAT_VERSION:  # write_state stamps the current version: patch the header entry
        with zipfile.ZipFile(target) as archive:
            members = {n: archive.read(n) for n in archive.namelist()}
        patched = dict(read_state(target)[0], format_version=version)
        buffer = io.BytesIO()
        np.save(buffer, np.frombuffer(json.dumps(patched).encode(), np.uint8))
        members["header.npy"] = buffer.getvalue()
        with zipfile.ZipFile(target, "w") as archive:
            for name, data in members.items():
                archive.writestr(name, data)
    return target


def test_newer_format_version(run, tmp_path):
    path = _rewrite(run["maps"][20], tmp_path / "newer.kpmap", header_change=lambda h: h.update(format_version=99))
    with pytest.raises(StateFileError, match=r"newer\.kpmap: format version 99 is newer"):
        load_mapping_system(path)


def test_wrong_dtype_and_shape(run, tmp_path):
    def to_float32(values):
        values["frontend/kf_T_w_c"] = values["frontend/kf_T_w_c"].astype(np.float32)

    path = _rewrite(run["maps"][20], tmp_path / "dtype.kpmap", array_change=to_float32)
    with pytest.raises(StateFileError, match=r"dtype\.kpmap: array 'frontend/kf_T_w_c' has dtype float32"):
        load_mapping_system(path)

    def drop_a_row(values):
        values["topics/p_z_d"] = values["topics/p_z_d"][1:]

    path = _rewrite(run["maps"][20], tmp_path / "shape.kpmap", array_change=drop_a_row)
    with pytest.raises(StateFileError, match=r"shape\.kpmap: array 'topics/p_z_d' has shape"):
        load_mapping_system(path)


def test_the_file_holds_no_pickle(run):
    """Every array, and every array of the vocabulary stored inside, reads with allow_pickle=False."""
    with np.load(run["maps"][35], allow_pickle=False) as archive:
        arrays = {name: archive[name] for name in archive.files}
    assert all(a.dtype != object for a in arrays.values())
    with np.load(io.BytesIO(arrays["vocabulary/npz"].tobytes()), allow_pickle=False) as vocabulary:
        assert all(vocabulary[name].dtype != object for name in vocabulary.files)


# ---- the pose graph alone: loops, a removed false loop, extra iterations ----------------------------

def _exp_pose(rng, sigma_rot, sigma_t):
    import gtsam

    xi = np.r_[rng.normal(0, sigma_rot, 3), rng.normal(0, sigma_t, 3)]
    return gtsam.Pose3.Expmap(xi).matrix()


def _grow(graph: PoseGraph, truth: list[np.ndarray], start: int, stop: int, rng) -> None:
    """Nodes start..stop-1 along a circle with noisy odometry, loops back to the first lap, one false."""
    cov_odo = np.diag([1e-4] * 3 + [1e-2] * 3)
    cov_loop = np.diag([1e-5] * 3 + [1e-3] * 3)
    for i in range(start, stop):
        T_rel = np.linalg.inv(truth[i - 1]) @ truth[i] @ _exp_pose(rng, 0.01, 0.1)
        graph.add_node(i, graph.pose(i - 1) @ T_rel)
        graph.add_odometry(i - 1, i, T_rel, cov_odo)
        graph.update()
        if i >= 24 and i % 3 == 0:
            j = i - 24
            graph.add_loop(j, i, np.linalg.inv(truth[j]) @ truth[i], cov_loop, robust="cauchy", k=1.0)
            if i == 33:  # a false loop: a far-off place claimed to be here
                graph.add_loop(5, i, np.linalg.inv(truth[12]) @ truth[i], cov_loop, robust="cauchy", k=1.0)
            graph.prune_inconsistent_loops(16.81, 20)


def test_pose_graph_replay_equals_the_graph_that_kept_running(tmp_path):
    angles = np.linspace(0, 4 * np.pi, 49)[:-1]
    truth = []
    for a in angles:
        T = np.eye(4)
        T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
        T[:3, 3] = [10 * np.cos(a), 10 * np.sin(a), 0]
        truth.append(T)
    graph = PoseGraph(relinearize_threshold=1e-3)
    graph.add_node(0, truth[0])
    rng = np.random.default_rng(3)
    _grow(graph, truth, 1, 36, rng)
    assert graph.removed_factors_, "the false loop should have been removed"
    arrays, meta = pose_graph_state_arrays(graph)
    path = write_state(tmp_path / "graph.kpmap", {"stages": {"posegraph": meta}}, arrays)
    header, saved = read_state(path)
    loaded = restore_pose_graph(PoseGraph(relinearize_threshold=1e-3), saved, header["stages"]["posegraph"])
    state = rng.bit_generator.state
    _grow(graph, truth, 36, 48, rng)
    rng.bit_generator.state = state
    _grow(loaded, truth, 36, 48, rng)
    kept, resumed = graph.poses(), loaded.poses()
    assert kept.keys() == resumed.keys()
    assert max(np.linalg.norm(kept[k][:3, 3] - resumed[k][:3, 3]) for k in kept) <= 1e-6
    assert [(r.a, r.b, r.chi2) for r in graph.loop_residuals()] == [(r.a, r.b, r.chi2) for r in loaded.loop_residuals()]
    assert graph.to_g2o() == loaded.to_g2o()

"""`keyplaces bench`: the baselines' selection figures, job planning, and the same figures from a
local process pool and from a local Ray instance on a tiny synthetic world."""

import json

import numpy as np
import pytest

from keyplaces.app.bench import (CONFIGURATIONS, availability, comparable, fixed_interval_frames, nearest_selected_labels,
                                 over_world_seeds, plan_jobs, resolve_configurations, run_bench, selection_coverage,
                                 selection_figures, sequence_label, with_world_seeds, world_seed)
from keyplaces.core.errors import ConfigError


def straight_line(n, step_m=1.0):
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = step_m * np.arange(n)  # driving along +z, looking along +z
    return poses


def test_fixed_interval_frames_split_the_stream_evenly():
    assert fixed_interval_frames(100, 4).tolist() == [12, 37, 62, 87]
    assert fixed_interval_frames(10, 1).tolist() == [5]
    assert fixed_interval_frames(10, 0).tolist() == []


def test_nearest_selected_labels_assign_each_frame_to_the_closest_selected_frame():
    labels = nearest_selected_labels(10, np.array([7, 2]))
    assert labels.tolist() == [0, 0, 0, 0, 0, 1, 1, 1, 1, 1]


def test_selection_coverage_counts_frames_near_a_selected_camera_looking_the_same_way():
    poses = straight_line(100)
    # cameras within 5 m of frames 10 and 50: frames 5..15 and 45..55
    assert selection_coverage(poses, np.array([10, 50]), 5.0, 45.0) == pytest.approx(22.0)
    turned = poses.copy()
    turned[45:56, :3, :3] = np.diag([-1.0, 1.0, -1.0])  # looking back: not seen from frame 50's camera
    turned[50, :3, :3] = np.eye(3)
    assert selection_coverage(turned, np.array([10, 50]), 5.0, 45.0) == pytest.approx(12.0)
    assert selection_coverage(poses, np.array([], dtype=int), 5.0, 45.0) == 0.0


def test_selection_figures_count_places_covered():
    labels = np.repeat([0, 1, 2, 3], 25)
    figures = selection_figures(np.array([5, 30, 35]), 100, straight_line(100), labels, 5.0, 45.0)
    assert figures["key_places"] == 3 and figures["kept_percent"] == 3.0
    assert figures["places"] == 4 and figures["places_covered"] == 2
    assert figures["visits"] == 4 and figures["visits_covered"] == 2


def test_unavailable_configurations_are_marked_and_derived_ones_share_their_run(tmp_path):
    assert availability(CONFIGURATIONS["ours"], {}) is None
    assert "not available" in availability(
        CONFIGURATIONS["lda-topics"].__class__("x", "a switch nobody has", {"topics": {"no_such_key": 1}}), {})
    jobs, unavailable = plan_jobs(["synthetic", "/data/06"], resolve_configurations(["ours", "fixed-interval"]),
                                  {}, tmp_path)
    assert [(j.sequence, j.run_configuration, j.answers) for j in jobs] == [
        ("synthetic", "ours", ["ours", "fixed-interval"]), ("/data/06", "ours", ["ours", "fixed-interval"])]
    assert unavailable == [] and jobs[1].out_dir.endswith("01-06/ours")
    with pytest.raises(ConfigError, match="expected some of"):
        resolve_configurations(["ours", "nope"])


def test_world_seeds_expand_the_synthetic_sequence_into_one_labelled_run_per_world(tmp_path):
    sequences = with_world_seeds(["synthetic", "/data/06"], [3, 4])
    assert sequences == ["synthetic@3", "synthetic@4", "/data/06"]
    assert with_world_seeds(["synthetic"], []) == ["synthetic"]
    assert [world_seed(s) for s in sequences] == [3, 4, None] and world_seed("synthetic") is None
    assert [sequence_label(s) for s in sequences] == ["synthetic-seed3", "synthetic-seed4", "06"]
    jobs, _ = plan_jobs(sequences, resolve_configurations(["ours"]), {}, tmp_path)
    assert [j.out_dir[len(str(tmp_path)) + 1:] for j in jobs] == ["00-synthetic-seed3/ours", "01-synthetic-seed4/ours",
                                                                  "02-06/ours"]
    with pytest.raises(ConfigError, match="integer world seed"):
        world_seed("synthetic@x")


def test_over_world_seeds_gives_mean_spread_and_range_of_the_seeded_runs():
    rows = [{"sequence": f"synthetic-seed{i}", "configuration": "ours", "available": True, "ari": ari,
             "kept_percent": 2.0, "loop_precision": None} for i, ari in enumerate((0.2, 0.4, 0.6))]
    rows.append({"sequence": "06", "configuration": "ours", "available": True, "ari": 0.9})
    rows.append({"sequence": "synthetic-seed0", "configuration": "lda-topics", "available": True, "ari": 0.1})
    (entry,) = over_world_seeds(rows)  # one seed of lda-topics: no spread
    assert entry["configuration"] == "ours" and entry["seeds"] == 3
    assert entry["ari"]["mean"] == pytest.approx(0.4) and entry["ari"]["sd"] == pytest.approx(np.std([0.2, 0.4, 0.6]))
    assert (entry["ari"]["min"], entry["ari"]["max"], entry["ari"]["runs"]) == (0.2, 0.6, 3)
    assert entry["kept_percent"]["sd"] == 0.0 and "loop_precision" not in entry


TINY = {"synthetic": {"width": 160, "height": 120, "frames": 40}, "frontend": {"features": {"n_features": 300}},
        "topics": {"window": 30, "fold_in": 10}}


@pytest.mark.slow
def test_bench_figures_are_the_same_from_local_processes_and_from_ray(tmp_path):
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'keyplaces[ray]')")
    configs = ["ours", "fixed-interval"]
    local = run_bench(["synthetic"], configs, tmp_path / "local", TINY, jobs=2)
    assert [r["configuration"] for r in local] == configs
    ours, fixed = local
    assert ours["frames"] == 40 and ours["key_places"] == fixed["key_places"]
    assert ours["ate_optimised_m"] < 0.5 and 0 <= ours["coverage_percent"] <= 100
    assert fixed["loops_accepted"] is None and ours["loops_accepted"] is not None
    assert (tmp_path / "local" / "00-synthetic" / "ours" / "summary.json").exists()
    written = json.loads((tmp_path / "local" / "bench.json").read_text())
    assert comparable(written["rows"]) == comparable(local)
    header = (tmp_path / "local" / "bench.csv").read_text().splitlines()[0]
    assert header.startswith("sequence,configuration,available,frames,key_places")
    remote = run_bench(["synthetic"], configs, tmp_path / "ray", TINY, jobs=1, ray_address="local")
    assert not ray.is_initialized()
    assert comparable(remote) == comparable(local)


@pytest.mark.slow
def test_bench_command_rejects_unknown_sequences_and_configurations(tmp_path):
    import subprocess
    import sys

    def bench(*args):
        return subprocess.run([sys.executable, "-m", "keyplaces", "bench", "--out", str(tmp_path / "b"), *args],
                              capture_output=True, text=True)

    proc = bench("--sequences", "synthetic," + str(tmp_path / "missing"))
    assert proc.returncode == 2 and "missing: no such file" in proc.stderr and "Traceback" not in proc.stderr
    proc = bench("--configs", "ours,nope")
    assert proc.returncode == 2 and "expected some of ours, fixed-interval" in proc.stderr
    proc = bench("--world-seeds", "0,x")
    assert proc.returncode == 2 and "--world-seeds 0,x: expected integers" in proc.stderr
    proc = bench("--world-seeds", "4-2")
    assert proc.returncode == 2 and "the range 4-2 is empty" in proc.stderr
    assert not (tmp_path / "b" / "bench.csv").exists()


@pytest.mark.slow
def test_bench_over_world_seeds_runs_each_world_and_summarises_them(tmp_path):
    import subprocess
    import sys

    import yaml

    config = tmp_path / "tiny.yaml"
    config.write_text(yaml.safe_dump(TINY))
    out = tmp_path / "b"
    proc = subprocess.run([sys.executable, "-m", "keyplaces", "bench", "--config", str(config), "--configs", "ours",
                           "--world-seeds", "1-2", "--jobs", "2", "--out", str(out)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "over world seeds" in proc.stdout
    written = json.loads((out / "bench.json").read_text())
    assert [r["sequence"] for r in written["rows"]] == ["synthetic-seed1", "synthetic-seed2"]
    for index, seed in enumerate((1, 2)):
        summary = json.loads((out / f"{index:02d}-synthetic-seed{seed}" / "ours" / "summary.json").read_text())
        assert summary["sequence"]["name"] == f"synthetic-office-seed{seed}"
    (spread,) = written["over_world_seeds"]
    kept = [r["kept_percent"] for r in written["rows"]]
    assert spread["seeds"] == 2 and spread["kept_percent"]["mean"] == pytest.approx(np.mean(kept))

"""`keyplaces compression` on a results folder: frame_words.npz, the ground truth it reads, what it writes."""

import json

import numpy as np
import pytest
import scipy.sparse as sp
from test_cli import assert_user_error, keyplaces
from test_map_compression import PLACE_LENGTHS, place_frame_words, place_route

from keyplaces.core.errors import StateFileError
from keyplaces.core.trajectory_io import format_kitti_poses, format_tum_trajectory
from keyplaces.evaluation import EvaluationError
from keyplaces.evaluation.compression_folder import evaluate_compression, read_loop_ground_truth
from keyplaces.evaluation.frame_words import read_frame_words, write_frame_words


def planted_folder(path, with_words=True, gt="kitti"):
    """A results folder of the planted two-lap route: frame_words.npz and its ground truth."""
    poses, place, counts = place_route()
    lap = sum(PLACE_LENGTHS)
    words = place_frame_words(place, counts, [np.flatnonzero(place[:lap] == p) for p in range(len(PLACE_LENGTHS))])
    path.mkdir(parents=True)
    if with_words:
        write_frame_words(path / "frame_words.npz", words)
    if gt == "kitti":
        (path / "groundtruth.kitti").write_text(format_kitti_poses(poses))
    elif gt == "tum":  # stamps a little off the frames' and a frame without ground truth
        keep = np.arange(len(poses)) != 77
        (path / "groundtruth.tum").write_text(format_tum_trajectory(words.timestamps[keep] + 0.003, poses[keep]))
    return words, poses, place


def test_frame_words_round_trip_and_a_damaged_file_is_named(tmp_path):
    words, _, _ = planted_folder(tmp_path / "run")
    back = read_frame_words(tmp_path / "run" / "frame_words.npz")
    assert (back.counts != words.counts).nnz == 0 and back.counts.dtype == np.float64
    assert np.array_equal(back.timestamps, words.timestamps)
    assert [m.tolist() for m in back.keyplace_members] == [m.tolist() for m in words.keyplace_members]
    assert np.array_equal(back.keyplace_entry_bytes, words.keyplace_entry_bytes)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(StateFileError, match="bad.npz"):
        read_frame_words(tmp_path / "bad.npz")
    words.keyplace_members[0] = np.array([10_000])
    write_frame_words(tmp_path / "inconsistent.npz", words)
    with pytest.raises(StateFileError, match="frame indices outside"):
        read_frame_words(tmp_path / "inconsistent.npz")


def test_compression_writes_json_and_figure_from_poses_with_or_without_timestamps(tmp_path):
    planted_folder(tmp_path / "kitti")
    by_line = evaluate_compression(tmp_path / "kitti", min_gap_frames=40)
    written = json.loads((tmp_path / "kitti" / "compression.json").read_text())
    assert written["maps"].keys() == by_line["maps"].keys()
    assert (tmp_path / "kitti" / "compression.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # by poses the first lap's last frames revisit its start too, where a key-place may claim a wrong place
    assert written["maps"]["key-places"]["average_precision"] > 0.95
    planted_folder(tmp_path / "tum", gt="tum")
    by_time = evaluate_compression(tmp_path / "tum", min_gap_frames=40)
    assert by_time["queries"] == by_line["queries"] - 1  # frame 77 has no ground-truth pose
    assert by_time["positives"] == by_line["positives"]
    tighter = evaluate_compression(tmp_path / "kitti", max_distance_m=1.0, min_gap_frames=40, write=False)
    assert tighter["truth"]["max_distance_m"] == 1.0 and tighter["positives"] <= by_line["positives"]


def test_loop_ground_truth_files_as_pairs_or_a_matrix(tmp_path):
    _, _, place = planted_folder(tmp_path / "run", gt=None)
    lap = sum(PLACE_LENGTHS)
    pairs = np.array([(i, j) for i in range(lap, 2 * lap) for j in range(lap) if place[i] == place[j]])
    text = tmp_path / "loops.txt"
    text.write_text("# query earlier\n" + "\n".join(f"{i} {j}" if k % 2 else f"{j},{i}" for k, (i, j) in enumerate(pairs)))
    matrix = np.zeros((2 * lap, 2 * lap), dtype=np.uint8)
    matrix[pairs[:, 0], pairs[:, 1]] = 1
    np.save(tmp_path / "loops.npy", matrix)
    np.save(tmp_path / "pairs.npy", pairs)
    reports = [evaluate_compression(tmp_path / "run", loops_gt_path=f, min_gap_frames=40, write=False)
               for f in (text, tmp_path / "loops.npy", tmp_path / "pairs.npy")]
    assert {r["positives"] for r in reports} == {lap}
    assert len({r["maps"]["segments"]["average_precision"] for r in reports}) == 1
    assert reports[0]["truth"] == {"kind": "pairs", "pairs": len(pairs)}
    (tmp_path / "bad.txt").write_text("1 2\n3 four\n")
    with pytest.raises(EvaluationError, match="bad.txt, line 2"):
        read_loop_ground_truth(tmp_path / "bad.txt", 2 * lap)
    (tmp_path / "far.txt").write_text(f"1 {2 * lap}\n")
    with pytest.raises(EvaluationError, match=f"outside the run's frames 0..{2 * lap - 1}"):
        read_loop_ground_truth(tmp_path / "far.txt", 2 * lap)
    np.save(tmp_path / "wrong.npy", np.zeros((5, 5)))
    with pytest.raises(EvaluationError, match=r"expected a \(240, 240\) matrix"):
        read_loop_ground_truth(tmp_path / "wrong.npy", 2 * lap)


@pytest.mark.slow
def test_compression_command_prints_the_table_and_names_what_a_run_without_frame_words_lacks(tmp_path):
    planted_folder(tmp_path / "run")
    proc = keyplaces("compression", tmp_path / "run", "--min-gap", 40)
    assert proc.returncode == 0, proc.stderr
    assert "segments@entry" in proc.stdout and "key-places minus segments" in proc.stdout
    planted_folder(tmp_path / "plain", with_words=False)
    assert_user_error(keyplaces("compression", tmp_path / "plain"), "no frame_words.npz", "--keep-descriptors")
    assert_user_error(keyplaces("compression", tmp_path / "run", "--loops-gt", tmp_path / "none.txt"),
                      "none.txt", "no such file")


def test_a_sequence_without_revisits_writes_the_note_and_no_figure(tmp_path):
    words, poses, _ = planted_folder(tmp_path / "run", gt=None)
    straight = np.tile(np.eye(4), (len(poses), 1, 1))
    straight[:, 2, 3] = np.arange(len(poses)) * 2.0
    (tmp_path / "run" / "groundtruth.kitti").write_text(format_kitti_poses(straight))
    (tmp_path / "run" / "compression.png").write_bytes(b"old")
    proc = keyplaces("compression", tmp_path / "run")
    assert proc.returncode == 0, proc.stderr
    assert "no revisits" in proc.stdout
    assert not (tmp_path / "run" / "compression.png").exists()
    report = json.loads((tmp_path / "run" / "compression.json").read_text())
    assert report["positives"] == 0 and "average_precision" not in report["maps"]["key-places"]


@pytest.mark.slow
def test_frame_words_of_a_run_hold_every_frame_in_the_final_vocabulary(tmp_path):
    """A short synthetic run with --keep-descriptors: one bag per frame in the final vocabulary, the
    key-places of the map with their members; without the option nothing is kept."""
    from keyplaces.mapping.config import load_config
    from keyplaces.app.pipeline import Pipeline

    config = load_config(overrides={"dataset": {"format": "synthetic", "limit": 80},
                                    "synthetic": {"width": 160, "height": 120}})
    kept = Pipeline("synthetic", tmp_path / "kept", config, progress=False, keep_descriptors=True)
    kept.run()
    words = read_frame_words(tmp_path / "kept" / "frame_words.npz")
    assert words.counts.shape == (80, kept.system.vocabulary.n_words)
    descriptors = kept.system._kept_descriptors
    for frame in (0, 41, 79):
        assert (words.counts[frame] != kept.system.vocabulary.bag_of_words(descriptors[frame])).nnz == 0
    assert np.array_equal(words.keyframe_frames, sorted(kept.system.state.keyframe_frame.values()))
    assert (words.entry_bytes > 0).sum() >= 70
    plain = Pipeline("synthetic", tmp_path / "plain", config, progress=False)
    plain.run()
    assert not (tmp_path / "plain" / "frame_words.npz").exists() and plain.system._kept_descriptors == {}
    with pytest.raises(Exception, match="--keep-descriptors with --resume"):
        Pipeline("synthetic", tmp_path / "r", config, resume=tmp_path / "x.kpmap", keep_descriptors=True)
    assert sp.issparse(words.counts)


def test_report_shows_the_compression_figure_and_table(tmp_path):
    from test_report import decoded_images, parse

    from keyplaces.app.report import build_report

    planted_folder(tmp_path / "run")
    (tmp_path / "run" / "summary.json").write_text('{"frames": 240}\n')
    assert "no compression.json" in build_report(tmp_path / "run").read_text()
    evaluate_compression(tmp_path / "run", min_gap_frames=40)
    page = parse(build_report(tmp_path / "run"))
    assert "map compression" in {alt for alt, _ in decoded_images(page)}
    table = next(t for t in page.tables if t and t[0][0] == "all frames")
    rows = {row[0]: row[1:] for row in table}
    assert list(rows) == ["all frames", "keyframes", "key-places", "key-places@rep", "fixed interval", "segments",
                          "segments@entry"]
    assert rows["key-places"][0] == str(len(PLACE_LENGTHS))


def test_bench_columns_are_the_key_place_and_segment_maps_figures(tmp_path):
    from keyplaces.app.bench import COLUMNS, compression_columns

    planted_folder(tmp_path / "run")
    columns = compression_columns(tmp_path / "run")
    assert set(columns) <= set(COLUMNS) and len(columns) == 4
    maps = json.loads((tmp_path / "run" / "compression.json").read_text())["maps"]
    assert columns["compression_ap_keyplaces"] == maps["key-places"]["average_precision"]
    assert columns["compression_r100p_segments"] == maps["segments"]["max_recall_at_100_precision"]
    planted_folder(tmp_path / "plain", with_words=False)
    assert set(compression_columns(tmp_path / "plain").values()) == {None}

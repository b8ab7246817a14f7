"""Place recognition against compressed maps (keyplaces.evaluation.compression) on a planted route."""

import numpy as np
import pytest
import scipy.sparse as sp

from keyplaces.evaluation import EvaluationError
from keyplaces.evaluation.compression import (PairTruth, PoseTruth, aggregated_map, compare_maps, evenly_spaced,
                                              fixed_length_segments, pose_match_matrix, recognise, recognition_pr,
                                              run_maps, single_frame_map)
from keyplaces.evaluation.frame_words import FrameWords

PLACES, FRAMES_PER_PLACE, LAPS = 20, 10, 2
LAP_FRAMES = PLACES * FRAMES_PER_PLACE  # one frame per metre on a 200 m circle
N_WORDS, SHARED_WORDS = 2 * LAP_FRAMES, 50


def circle_poses(n: int, lap: int) -> np.ndarray:
    """(n, 4, 4) poses a metre apart round a circle of `lap` metres; the camera looks along the
    direction of travel."""
    angle = 2 * np.pi * np.arange(n) / lap
    radius = lap / (2 * np.pi)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3], poses[:, 2, 3] = radius * np.cos(angle), radius * np.sin(angle)
    forward = np.stack([-np.sin(angle), np.zeros(n), np.cos(angle)], axis=1)
    down = np.tile([0.0, 1.0, 0.0], (n, 1))
    poses[:, :3, 2], poses[:, :3, 1], poses[:, :3, 0] = forward, down, np.cross(down, forward)
    return poses


def circle_route():
    """LAPS laps of a 200 m circle, a frame a metre."""
    return circle_poses(LAP_FRAMES * LAPS, LAP_FRAMES)


def planted_bags(n, rng):
    """Frame at lap position s: 30 words from the 17 around word 2s (frames 8 m apart share none)
    plus 10 from a pool every frame shares."""
    rows = []
    for i in range(n):
        own = (2 * (i % LAP_FRAMES) + rng.integers(-8, 9, 30)) % N_WORDS
        shared = N_WORDS + rng.integers(0, SHARED_WORDS, 10)
        rows.append(np.bincount(np.r_[own, shared], minlength=N_WORDS + SHARED_WORDS))
    return sp.csr_matrix(np.array(rows, dtype=np.float64))


@pytest.fixture(scope="module")
def world():
    poses = circle_route()
    n = len(poses)
    place_of_frame = (np.arange(n) // FRAMES_PER_PLACE) % PLACES
    counts = planted_bags(n, np.random.default_rng(0))
    query = np.arange(n // LAPS, n)
    return poses, counts, place_of_frame, query


def test_all_frames_map_recognises_the_second_lap(world):
    poses, counts, _, query = world
    recognition = recognise(single_frame_map("all", counts, np.arange(len(poses))), counts[query], query, PoseTruth(poses),
                            min_gap_frames=100)
    assert (recognition.entry >= 0).all() and recognition.reachable.all()
    assert recognition.correct.mean() > 0.95
    pr = recognition_pr(recognition, int(recognition.reachable.sum()))
    assert pr.average_precision > 0.95


def test_key_place_map_sums_members_and_is_judged_by_any_member(world):
    poses, counts, place_of_frame, query = world
    first_lap = np.arange(len(poses) // LAPS)
    members = [first_lap[place_of_frame[first_lap] == p] for p in range(PLACES)]
    # Represented at the first member: a query at the end of a 5 m-long place is near some member only.
    keyplaces = aggregated_map("key-places", counts, np.array([m[0] for m in members]), members)
    assert np.allclose(keyplaces.counts[3].toarray(), counts[members[3]].sum(axis=0))
    recognition = recognise(keyplaces, counts[query], query, PoseTruth(poses), min_gap_frames=100)
    assert recognition.correct.mean() > 0.95
    far_from_representative = ~pose_match_matrix(poses, query, keyplaces.frames[recognition.entry], 5.0, 45.0).diagonal()
    assert far_from_representative.any() and recognition.correct[far_from_representative].all()
    strict = recognise(aggregated_map("at rep", counts, keyplaces.frames, members, judge_members=False),
                       counts[query], query, PoseTruth(poses), min_gap_frames=100)
    assert np.array_equal(strict.entry, recognition.entry)
    assert np.array_equal(strict.correct, recognition.correct & ~far_from_representative)
    # 20 entries for 400 frames, but a summed bag holds the words of all its members.
    assert keyplaces.bag_bytes() < single_frame_map("all", counts, np.arange(len(poses))).bag_bytes() / 5


def test_entries_newer_than_the_gap_are_not_claimed(world):
    poses, counts, _, _ = world
    query = np.array([50, 150, 250])
    recognition = recognise(single_frame_map("all", counts, np.arange(len(poses))), counts[query], query, PoseTruth(poses),
                            min_gap_frames=100)
    assert recognition.entry[0] == -1 and np.isnan(recognition.score[0])
    assert recognition.entry[1] <= 50 and recognition.entry[2] <= 150
    assert not recognition.reachable[:2].any()  # the first lap has no earlier view of the same place


def test_wrong_words_give_wrong_claims_and_lower_precision(world):
    poses, counts, place_of_frame, query = world
    frames = np.arange(len(poses) // LAPS)
    shuffled = sp.csr_matrix(counts[np.roll(frames, 3 * FRAMES_PER_PLACE)])  # every bag from another place
    recognition = recognise(single_frame_map("shuffled", sp.vstack([shuffled, counts[len(frames):]]), frames),
                            counts[query], query, PoseTruth(poses), min_gap_frames=100)
    assert recognition.correct.mean() < 0.1
    assert recognition_pr(recognition, len(query)).average_precision < 0.2


def test_evenly_spaced_and_bad_input(world):
    poses, counts, _, query = world
    assert evenly_spaced(np.array([9, 1, 5, 3, 7]), 3).tolist() == [1, 5, 9]
    with pytest.raises(EvaluationError, match="cannot pick 6 of 5"):
        evenly_spaced(np.arange(5), 6)
    with pytest.raises(EvaluationError, match="query bags of shape"):
        recognise(single_frame_map("all", counts, np.arange(10)), counts[query][:, :5], query, PoseTruth(poses))
    with pytest.raises(EvaluationError, match="no member frames"):
        aggregated_map("bad", counts, np.array([0]), [np.array([], dtype=np.int64)])


def test_fixed_length_segments_are_centred_at_fixed_intervals():
    segments = fixed_length_segments(100, 4, 10)
    assert [(s[0], s[-1]) for s in segments] == [(8, 17), (32, 41), (58, 67), (82, 91)]  # centres 12.5, 37.5, ...
    assert all(len(s) == 10 and np.all(np.diff(s) == 1) for s in segments)
    assert fixed_length_segments(10, 1, 10)[0].tolist() == list(range(10))
    with pytest.raises(EvaluationError, match="cannot place 2 segments of 11 frames in 10"):
        fixed_length_segments(10, 2, 11)


# A route of places of unequal length, walked twice: frame f of place p (bag: 20 of p's own 10 words).
PLACE_LENGTHS = [6, 30, 12, 40, 8, 24]


def place_route():
    """(poses (N, 4, 4) a frame per metre along a square-ish loop, place of each frame (N,), counts (N, W))."""
    place = np.concatenate([np.full(n, p) for p, n in enumerate(PLACE_LENGTHS)] * 2)
    n = len(place)
    poses = circle_poses(n, sum(PLACE_LENGTHS))
    rng = np.random.default_rng(1)
    counts = np.zeros((n, 10 * len(PLACE_LENGTHS)))
    for f, p in enumerate(place):
        np.add.at(counts[f], 10 * p + rng.integers(0, 10, 20), 1)
    return poses, place, sp.csr_matrix(counts)


def place_frame_words(place, counts, keyplace_members):
    n = len(place)
    return FrameWords(timestamps=np.arange(n) * 0.1, counts=counts, entry_bytes=np.full(n, 1000, dtype=np.int64),
                      keyframe_frames=np.arange(0, n, 2), keyplace_ids=np.arange(len(keyplace_members)),
                      keyplace_frames=np.array([m[len(m) // 2] for m in keyplace_members]),
                      keyplace_members=keyplace_members,
                      keyplace_entry_bytes=np.full(len(keyplace_members), 700, dtype=np.int64))


def test_maps_of_a_run_have_the_same_count_and_aggregation_and_their_bytes_add_up():
    poses, place, counts = place_route()
    lap = sum(PLACE_LENGTHS)
    members = [np.flatnonzero(place[:lap] == p) for p in range(len(PLACE_LENGTHS))]
    maps, notes = run_maps(place_frame_words(place, counts, members))
    by_name = {m.name: m for m in maps}
    assert notes == [] and list(by_name) == ["all frames", "keyframes", "key-places", "key-places@rep",
                                             "fixed interval", "segments", "segments@entry"]
    assert len(by_name["all frames"]) == 2 * lap and len(by_name["keyframes"]) == lap
    assert all(len(by_name[name]) == len(PLACE_LENGTHS) for name in ("key-places", "fixed interval", "segments"))
    # segments as long as the key-places on average (120 / 6 = 20 frames), each bag the sum of its frames' bags
    segments = by_name["segments"]
    assert all(len(m) == 20 for m in segments.members)
    assert np.allclose(segments.counts[2].toarray(), counts[segments.members[2]].sum(axis=0))
    assert np.isin(segments.frames, np.arange(0, 2 * lap, 2)).all()  # each entry sits at a keyframe
    assert by_name["all frames"].loop_closure_bytes == 1000 * 2 * lap
    assert by_name["key-places"].loop_closure_bytes == 700 * len(PLACE_LENGTHS)
    assert by_name["fixed interval"].loop_closure_bytes == segments.loop_closure_bytes == 1000 * len(PLACE_LENGTHS)


def test_discovered_places_beat_segments_that_cut_across_places_when_judged_at_their_entry_frame():
    poses, place, counts = place_route()
    lap = sum(PLACE_LENGTHS)
    members = [np.flatnonzero(place[:lap] == p) for p in range(len(PLACE_LENGTHS))]
    words = place_frame_words(place, counts, members)
    maps, _ = run_maps(words)
    # a revisit: the same place (pairs of frames of one place, a lap apart)
    pairs = np.array([(i, j) for i in range(lap, 2 * lap) for j in range(lap) if place[i] == place[j]])
    report = compare_maps(maps, counts, PairTruth(2 * lap, pairs), min_gap_frames=40)
    rows = report["maps"]
    assert report["positives"] == lap and report["note"] is None
    # each place's own words: every map built of whole places recognises every query of the second lap
    for name in ("all frames", "keyframes", "key-places", "key-places@rep"):
        assert rows[name]["average_precision"] == pytest.approx(1.0) and rows[name]["max_recall_at_100_precision"] == 1.0
    # segments of 20 frames at fixed intervals miss whole places (the 6- and 8-frame ones) and mix others
    assert rows["segments"]["max_recall_at_100_precision"] < 0.9
    assert rows["segments@entry"]["average_precision"] < rows["key-places@rep"]["average_precision"] - 0.1
    assert report["key_places_vs_segments_at_entry"]["average_precision_difference"] > 0.1
    false_claims = rows["segments@entry"]["strongest_false_claims"]
    assert false_claims and all(place[c["query_frame"]] != place[c["entry_frame"]] for c in false_claims)
    assert [c["score"] for c in false_claims] == sorted((c["score"] for c in false_claims), reverse=True)
    # the key-places' only wrong claims are the first lap's queries, which share no word with any entry
    assert all(c["score"] == 0.0 and c["query_frame"] < lap for c in rows["key-places"]["strongest_false_claims"])


def test_pose_and_pair_ground_truth_agree_and_bytes_shrink_with_the_map():
    poses, place, counts = place_route()
    lap = sum(PLACE_LENGTHS)
    members = [np.flatnonzero(place[:lap] == p) for p in range(len(PLACE_LENGTHS))]
    maps, _ = run_maps(place_frame_words(place, counts, members))
    by_pose = compare_maps(maps, counts, PoseTruth(poses, 5.0, 45.0), min_gap_frames=40)
    match = pose_match_matrix(poses, np.arange(2 * lap), np.arange(2 * lap), 5.0, 45.0)
    by_pair = compare_maps(maps, counts, PairTruth(2 * lap, np.argwhere(match)), min_gap_frames=40)
    # the second lap revisits the first, and so does the first lap's end (within 5 m of its start)
    assert by_pose["positives"] == by_pair["positives"] == lap + 5
    for name, row in by_pose["maps"].items():
        assert row["average_precision"] == pytest.approx(by_pair["maps"][name]["average_precision"])
        assert row["bytes"]["total"] == row["bytes"]["bags"] + row["bytes"]["loop_closure"]
    assert by_pose["maps"]["all frames"]["bytes_vs_all_frames"] == 1.0
    assert by_pose["maps"]["key-places"]["bytes_vs_all_frames"] < 0.2


def test_a_route_without_revisits_says_so_and_draws_no_curves():
    n = 300
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = np.arange(n)  # straight ahead, a metre a frame
    counts = sp.csr_matrix(np.random.default_rng(0).poisson(1.0, (n, 40)).astype(float))
    members = [np.arange(50 * k, 50 * k + 20) for k in range(5)]
    maps, _ = run_maps(place_frame_words(np.zeros(n, int), counts, members))
    report = compare_maps(maps, counts, PoseTruth(poses), min_gap_frames=100)
    assert report["positives"] == 0 and report["note"].startswith("no revisits")
    assert all("average_precision" not in row and "precision" not in row for row in report["maps"].values())
    assert report["key_places_vs_segments"] is None
    # one return to the start: few revisits, and the output says so
    poses[-5:, 2, 3] = np.arange(5)
    few = compare_maps(maps, counts, PoseTruth(poses), min_gap_frames=100)
    assert 0 < few["positives"] < 20 and few["note"].startswith("few revisits")
    assert "average_precision" in few["maps"]["all frames"]


def test_frames_without_ground_truth_are_not_asked_and_never_match(world):
    poses, counts, _, _ = world
    poses = poses.copy()
    poses[250:260] = np.nan
    truth = PoseTruth(poses)
    n = len(poses)
    report = compare_maps([single_frame_map("all frames", counts, np.arange(n))], counts, truth, min_gap_frames=100)
    assert report["queries"] == n - 100 - 10
    assert not truth.matches(np.array([250]), np.arange(n)).any()
    assert not truth.matches(np.array([350]), np.array([250, 251])).any()

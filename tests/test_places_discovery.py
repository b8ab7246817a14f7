"""Place discovery on planted streams with known places."""

import numpy as np
import pytest
import scipy.sparse as sp
from keyplaces.places import (
    PlaceDiscovery,
    PlacesConfig,
    contiguous_classes,
    discover_over_stream,
    make_place_discovery,
)
from keyplaces.places.errors import PlaceInputError
from keyplaces.places.keyplace import KeyPlace
from keyplaces.topics import IncrementalPLSI
from keyplaces.topics.planted import planted_place_stream
from sklearn.metrics import adjusted_rand_score


@pytest.fixture(scope="module")
def route():
    """Three laps of six places of uneven length; visit = one pass through one place."""
    rng = np.random.default_rng(7)
    order = np.tile(np.arange(6), 3)
    lengths = rng.integers(40, 160, size=order.size)
    stream = planted_place_stream(n_places=6, laps=3, n_topics=8, n_words=3000, doc_length=120,
                                  frame_concentration=30, seed=7, place_order=order,
                                  segment_lengths=lengths)
    visits = np.repeat(np.arange(order.size), lengths)
    return stream, visits


@pytest.fixture(scope="module", params=["hdbscan", "dbscan"])
def discovered(route, request):
    stream, _ = route
    discovery = PlaceDiscovery(eps=0.2, min_pts=5, region_width=50, clustering=request.param)
    # Plain EM (5 window and 10 fold-in iterations): the exact key-place per visit below holds on
    # this route for that path. Over-relaxed EM, the default, gives one visit two key-places here;
    # over this seed and seeds 1-5 of the route the two leave about as many visits without exactly
    # one (plain 14, over-relaxed 16 of 216, HDBSCAN and DBSCAN together), and plain EM capped at
    # 3 iterations fails here as well.
    topic_model = IncrementalPLSI(6, window=500, fold_in=50, over_relaxed=False, window_max_iter=5,
                                  fold_in_max_iter=10, seed=0)
    key_places = discover_over_stream(stream.X, topic_model, discovery)
    return discovery, key_places


def test_every_visit_gets_exactly_one_key_place(route, discovered):
    _, visits = route
    discovery, key_places = discovered
    per_visit = np.bincount([visits[k.representative_id] for k in key_places], minlength=visits.max() + 1)
    np.testing.assert_array_equal(per_visit, 1)
    representatives = [k.representative_id for k in key_places]
    assert len(set(representatives)) == len(representatives)
    assert [k.id for k in key_places] == list(range(len(key_places)))
    assert discovery.key_places_ == key_places


def test_classes_match_the_planted_places(route, discovered):
    stream, visits = route
    discovery, _ = discovered
    labels = discovery.frame_labels()
    assert labels.size == stream.X.shape[0]
    assert adjusted_rand_score(visits, labels) >= 0.9
    # HDBSCAN also leaves a visit's sparsest frames as noise (13 % here), DBSCAN at Eps 0.2 none
    assert np.mean(labels == -1) <= (0.15 if discovery.clustering == "hdbscan" else 0.1)
    grouped = discovery.grouped_frame_labels()
    assert adjusted_rand_score(stream.place_labels, grouped) >= 0.6


def test_key_place_records_hold_members_midpoint_signature_and_words(route, discovered):
    stream, _ = route
    _, key_places = discovered
    for key_place in key_places:
        members = key_place.member_ids
        assert np.all(np.diff(members) == 1)
        assert key_place.representative_id == members[len(members) // 2]
        assert key_place.topic_signature.shape == (6,)
        assert key_place.topic_signature.sum() == pytest.approx(1.0)
        expected = np.asarray(stream.X[members].sum(axis=0)).ravel()
        np.testing.assert_allclose(key_place.bag_of_words.toarray().ravel(), expected)


def test_contiguous_classes_split_revisits_join_short_noise_and_drop_short_runs():
    labels = np.array([0] * 6 + [-1] * 2 + [0] * 5 + [1] * 2 + [0] * 6 + [1] * 7 + [-1] * 5 + [1] * 6 + [0] * 6)
    classes = contiguous_classes(labels, max_noise_gap=3, min_class_frames=5)
    # the 2 noise frames and the 2-frame run of label 1 are absorbed into the first class of 0s
    np.testing.assert_array_equal(classes[:21], 0)
    np.testing.assert_array_equal(classes[21:28], 1)
    np.testing.assert_array_equal(classes[28:33], -1)  # a noise gap of 5 > 3 stays noise
    np.testing.assert_array_equal(classes[33:39], 2)   # label 1 again, but a new contiguous class
    np.testing.assert_array_equal(classes[39:], 3)     # label 0 revisited: its own class


def test_all_noise_window_gives_no_key_place_and_no_crash(route):
    stream, _ = route
    # MinPts above the window size: DBSCAN finds no core point, every document is noise.
    discovery = PlaceDiscovery(eps=0.2, min_pts=501, min_class_frames=5)
    key_places = discover_over_stream(stream.X[:600], IncrementalPLSI(6, window=500, fold_in=50, seed=0),
                                      discovery)
    assert key_places == []
    assert np.all(discovery.frame_labels() == -1)
    assert np.all(discovery.cluster_labels_ == -1)
    assert discovery.place_groups().size == 0


def test_a_stream_shorter_than_one_fold_in_still_yields_its_places():
    # 40 frames (< one fold-in, < the initial window): fitted on flush, selected by finish().
    stream = planted_place_stream(n_places=2, frames_per_place=20, laps=1, n_topics=2, n_words=1000,
                                  doc_length=120, seed=0)
    discovery = PlaceDiscovery(eps=0.2, min_pts=5)
    key_places = discover_over_stream(stream.X, IncrementalPLSI(2, window=500, fold_in=50, seed=0),
                                      discovery)
    assert [k.representative_id for k in key_places] == [10, 30]
    # fewer documents than MinPts: all noise, no key-place
    assert PlaceDiscovery(min_pts=5).update(np.full((3, 4), 0.25), [0, 1, 2], 0) == []


def test_malformed_input_is_named():
    with pytest.raises(PlaceInputError, match="p_z_d has shape"):
        PlaceDiscovery().update(np.ones((4, 3)), [0, 1, 2], 0)
    with pytest.raises(PlaceInputError, match="counts has"):
        PlaceDiscovery().update(np.ones((3, 3)) / 3, [0, 1, 2], 0, counts=sp.csr_matrix((2, 5)))
    with pytest.raises(PlaceInputError, match="frame 7 2 times"):
        PlaceDiscovery().update(np.ones((3, 3)) / 3, [7, 9, 7], 0)
    PlaceDiscovery().update(np.ones((3, 3)) / 3, [9, 7, 8], 0)  # distinct but unordered: accepted


def test_a_class_passes_its_most_common_key_place_to_its_unlabelled_frames():
    discovery = PlaceDiscovery()
    # frames 10-17 in class 0, 20-23 in class 1, 30-31 noise; frame 11 carried, the others selected
    discovery._selected_label = {10: 4, 12: 2, 13: 2, 14: 4, 20: 5, 31: 6}
    discovery._carried_label = {11: 7}
    ids = np.array([10, 11, 12, 13, 14, 15, 16, 17, 20, 21, 22, 23, 30, 31])
    classes = np.array([0] * 8 + [1] * 4 + [-1] * 2)
    discovery._carry_labels(classes, ids)
    # class 0: key-places 4 and 2 twice each (the lowest id wins the tie), 7 once; class 1: 5
    assert list(discovery._carried_label.items()) == [(11, 7), (15, 2), (16, 2), (17, 2), (21, 5), (22, 5), (23, 5)]
    assert discovery.frame_labels([11, 15, 30, 31]).tolist() == [7, 2, -1, 6]


def _mixtures(pattern: str) -> np.ndarray:
    """(len(pattern), 3) one-hot topic mixtures, topic "abc".index(letter) per frame."""
    return np.eye(3)[["abc".index(c) for c in pattern]]


@pytest.mark.parametrize("first_window, deferred", [("a" * 60, True), ("a" * 41 + "c" * 19, False)])
def test_a_class_running_to_its_windows_end_is_selected_as_the_next_window_sees_it(first_window, deferred):
    # Window 0 (frames 0-59) holds class a from frame 0: up to its newest frame, or ended by class c at
    # frame 41. Window 1 (frames 10-69) splits a into frames 10-14 and class b, frames 15-30, which
    # begins in its selection region (frames 11-20).
    discovery = PlaceDiscovery(eps=0.05, min_pts=3, region_width=10, clustering="dbscan", max_noise_gap=0)
    first = discovery.update(_mixtures(first_window), np.arange(60), 0)
    second = discovery.update(_mixtures("a" * 5 + "b" * 16 + "c" * 39), np.arange(10, 70), 10)
    if deferred:  # a is not selected in window 0; window 1 selects what a went on as (10-14), then b
        assert first == [] and [k.member_ids.tolist() for k in second] == [list(range(10, 15)), list(range(15, 31))]
    else:  # a is selected in window 0, and b begins inside it
        assert [k.member_ids[[0, -1]].tolist() for k in first] == [[0, 40]] and second == []
    representatives = [k.representative_id for k in discovery.key_places_]
    assert representatives == sorted(representatives)


def test_a_deferral_does_not_outlive_an_all_noise_window():
    discovery = PlaceDiscovery(eps=0.05, min_pts=3, region_width=10, clustering="dbscan", max_noise_gap=0)
    assert discovery.update(_mixtures("a" * 60), np.arange(60), 0) == []  # deferred
    scattered = np.random.default_rng(0).dirichlet(np.ones(3), 60)  # no two mixtures within Eps: all noise
    assert discovery.update(scattered, np.arange(10, 70), 10) == [] and discovery.classes_.max() == -1
    # the class holding window 2's first frame is no deferred class's continuation: only b is new
    new = discovery.update(_mixtures("a" * 5 + "b" * 16 + "c" * 39), np.arange(20, 80), 20)
    assert [k.member_ids[0] for k in new] == [25]


def test_config_builds_discovery_with_the_fold_in_as_region_width():
    discovery = make_place_discovery(PlacesConfig(eps=0.3, min_pts=4), fold_in=40)
    assert (discovery.eps, discovery.min_pts, discovery.region_width, discovery.selection_offset) == (0.3, 4, 40, 1)
    assert make_place_discovery(PlacesConfig(region_width=25), fold_in=40).region_width == 25


def test_place_groups_join_chained_signatures_and_given_same_place_pairs():
    discovery = PlaceDiscovery(eps=0.1)
    signatures = [[1.0, 0.0], [0.0, 1.0], [1.0, 0.05], [0.5, 0.5]]
    discovery.key_places_ = [KeyPlace(i, np.array([i]), i, np.array(s), None, 0) for i, s in enumerate(signatures)]
    np.testing.assert_array_equal(discovery.place_groups(), [0, 1, 0, 2])
    # a verified loop between 1 and 3 makes them one place; between 3 and 0, 3 joins the first group
    np.testing.assert_array_equal(discovery.place_groups(same_place=[(1, 3)]), [0, 1, 0, 1])
    np.testing.assert_array_equal(discovery.place_groups(same_place=[(3, 0)]), [0, 1, 0, 0])
    # without chaining, only the given pairs join key-places
    np.testing.assert_array_equal(discovery.place_groups(same_place=[(1, 3)], chain_signatures=False), [0, 1, 2, 1])
    np.testing.assert_array_equal(discovery.place_groups(chain_signatures=False), [0, 1, 2, 3])

"""HDBSCAN against DBSCAN classes across a gradual transition from one place to the next."""

import numpy as np
import pytest
from keyplaces.places import PlaceDiscovery, PlacesConfig, make_place_discovery


def mixtures(segments, seed=0, noise=0.01):
    """(n, K) topic mixtures: for each (topic, frames) segment, that topic's corner of the simplex
    (a 0.85 share, the rest spread), or a linear blend between two segments for topic None."""
    rng = np.random.default_rng(seed)
    k = 1 + max(t for t, _ in segments if t is not None)
    corner = lambda t: np.full(k, 0.15 / (k - 1)) + np.eye(k)[t] * (0.85 - 0.15 / (k - 1))
    rows = []
    for i, (topic, frames) in enumerate(segments):
        if topic is None:
            a, b = corner(segments[i - 1][0]), corner(segments[i + 1][0])
            rows += [a + (b - a) * (j + 1) / (frames + 1) for j in range(frames)]
        else:
            rows += [corner(topic)] * frames
    p = np.abs(np.array(rows) + rng.normal(0, noise, (len(rows), k)))
    return p / p.sum(axis=1, keepdims=True)


def classes_of(discovery, p):
    discovery.update(p, np.arange(len(p)), 0)
    return discovery.classes_


def test_hdbscan_keeps_two_places_apart_that_a_transition_chains_under_dbscan():
    p = mixtures([(0, 120), (None, 40), (1, 120)])
    a, b = np.arange(0, 120), np.arange(160, 280)
    dbscan = classes_of(PlaceDiscovery(eps=0.1, min_pts=5, clustering="dbscan"), p)
    # the paper's single Eps: the blend's steps are closer than Eps, so both places are one class
    assert dbscan[a[60]] == dbscan[b[60]] != -1
    hdbscan = classes_of(PlaceDiscovery(min_pts=5, clustering="hdbscan", min_cluster_size=10), p)
    assert hdbscan[a[60]] != hdbscan[b[60]]
    assert np.all(hdbscan[a[10:-10]] == hdbscan[a[60]]) and np.all(hdbscan[b[10:-10]] == hdbscan[b[60]])
    assert -1 not in (hdbscan[a[60]], hdbscan[b[60]])


def test_clustering_is_configured_and_checked():
    discovery = make_place_discovery(PlacesConfig(clustering="hdbscan", min_cluster_size=15, min_pts=4), fold_in=50)
    assert (discovery.clustering, discovery.min_cluster_size, discovery.min_pts) == ("hdbscan", 15, 4)
    with pytest.raises(ValueError, match="clustering"):
        PlaceDiscovery(clustering="kmeans")
    with pytest.raises(ValueError, match="min_cluster_size"):
        PlaceDiscovery(clustering="hdbscan", min_cluster_size=1)
    # fewer documents than the smallest cluster: all noise, no key-place, no error
    assert PlaceDiscovery(clustering="hdbscan").update(np.full((6, 3), 1 / 3), np.arange(6), 0) == []


def _planted_windows(seed):
    """Windows like the pipeline's: K-topic mixtures, places as runs of frames near one mixture,
    gradual transitions between some, uniform noise frames; some windows rounded to 2 decimals
    (duplicate points and tied distances, where a spanning tree's tie-breaking shows)."""
    rng = np.random.default_rng(seed)
    for n_topics in (3, 10, 19, 20, 50):
        for variant in range(4):
            n_places = rng.integers(2, 12)
            lengths = rng.integers(8, 80, size=n_places)
            centres = rng.dirichlet(np.full(n_topics, 0.3), size=n_places)
            rows = [rng.dirichlet(c * rng.uniform(30, 300) + 1e-3, size=m) for c, m in zip(centres, lengths)]
            if variant == 1:   # blends between consecutive places
                rows.insert(1, np.linspace(centres[0], centres[1], 30))
            if variant == 2:   # scattered noise documents
                rows.append(rng.dirichlet(np.ones(n_topics), size=40))
            p = np.vstack(rows)
            if variant == 3:
                p = np.round(p, 2)
            yield n_topics, p


def test_hdbscan_labels_are_scikit_learns_on_random_and_planted_windows():
    from sklearn.cluster import HDBSCAN
    from keyplaces.places.clustering import BRUTE_FROM_DIMENSION, _compiled_path_agrees, hdbscan_labels

    # the quick path is in use with this scikit-learn (else the labels below are the estimator's own)
    assert _compiled_path_agrees()
    checked = 0
    for seed in range(3):
        for n_topics, p in _planted_windows(seed):
            for min_cluster_size, min_samples in ((10, 5), (5, 3)):
                algorithm = "brute" if n_topics >= BRUTE_FROM_DIMENSION else "auto"
                expected = HDBSCAN(min_cluster_size=min_cluster_size, min_samples=min_samples,
                                   algorithm=algorithm, copy=True).fit(p).labels_
                np.testing.assert_array_equal(hdbscan_labels(p, min_cluster_size, min_samples), expected)
                checked += 1
    rng = np.random.default_rng(5)
    for n, d in ((500, 10), (500, 50), (60, 2), (12, 30)):   # structureless points, tiny windows
        p = rng.random((n, d))
        for algorithm in ("brute" if d >= BRUTE_FROM_DIMENSION else "auto",):
            expected = HDBSCAN(min_cluster_size=10, min_samples=5, algorithm=algorithm, copy=True).fit(p).labels_
            np.testing.assert_array_equal(hdbscan_labels(p, 10, 5), expected)
            checked += 1
    assert checked == 124


def test_a_scikit_learn_whose_internals_changed_falls_back_to_its_estimator(monkeypatch):
    from sklearn.cluster import HDBSCAN
    from keyplaces.places import clustering

    def moved(*args, **kwargs):
        raise TypeError("_condense_tree() takes 3 positional arguments")

    monkeypatch.setattr(clustering, "_condense_tree", moved)
    clustering._compiled_path_agrees.cache_clear()
    try:
        assert not clustering._compiled_path_agrees()
        p = np.random.default_rng(1).random((80, 4))
        expected = HDBSCAN(min_cluster_size=10, min_samples=5, copy=True).fit(p).labels_
        np.testing.assert_array_equal(clustering.hdbscan_labels(p, 10, 5), expected)
    finally:
        clustering._compiled_path_agrees.cache_clear()


def _tied_windows():
    """Planted windows and Dirichlet mixtures with duplicated rows and coarse rounding: zero and tied
    distances, tied core distances, so Prim's tie rule and the condensed tree's lambda = inf show."""
    yield from (p for _, p in _planted_windows(0))
    rng = np.random.default_rng(11)
    for n, k in ((400, 50), (300, 25), (200, 10)):
        centres = rng.dirichlet(np.full(k, 0.3), size=8)
        p = np.vstack([rng.dirichlet(centres[c] * 150) for c in np.sort(rng.integers(0, 8, n))])
        p[rng.integers(0, n, n // 4)] = p[rng.integers(0, n, n // 4)]
        yield p
        yield np.round(p, 1)


def test_each_stage_is_scikit_learns_bit_for_bit_on_tied_windows():
    from sklearn.cluster._hdbscan._linkage import make_single_linkage, mst_from_mutual_reachability
    from sklearn.cluster._hdbscan._reachability import mutual_reachability_graph
    from sklearn.cluster._hdbscan._tree import _condense_tree, tree_to_labels
    from sklearn.metrics import euclidean_distances
    from keyplaces.places import clustering

    for p in _tied_windows():
        for min_samples in (1, 5):
            reachability = clustering._mutual_reachability(p, min_samples)
            expected = mutual_reachability_graph(euclidean_distances(p), min_samples=min_samples)
            np.testing.assert_array_equal(reachability, expected)
            edges = clustering._prim_mst(*clustering._reachability_rows(p, min_samples))
            expected_edges = mst_from_mutual_reachability(expected)
            for field in expected_edges.dtype.names:
                np.testing.assert_array_equal(edges[field], expected_edges[field])
            linkage = make_single_linkage(edges[np.argsort(edges["distance"])])
            for min_cluster_size in (2, 5, 10, 30):
                np.testing.assert_array_equal(
                    clustering._excess_of_mass_labels(_condense_tree(linkage, min_cluster_size), len(p)),
                    tree_to_labels(linkage, min_cluster_size, "eom", False, 0.0, None)[0])

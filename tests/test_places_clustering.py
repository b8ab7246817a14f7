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

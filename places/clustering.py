"""scikit-learn's HDBSCAN labels for one window, without the estimator's per-call overhead.

`HDBSCAN(min_cluster_size, min_samples, algorithm=...).fit(X).labels_` costs 5-7 ms on a 500-document
window, most of it outside the clustering proper: input and parameter validation, the joblib-wrapped
neighbour search, and a dense minimum spanning tree whose Prim loop compacts its arrays at every step.
`hdbscan_labels` runs the same algorithm on the same numbers - the same distances, the same minimum
spanning tree edges in the same order (ties included) - and hands the tree to scikit-learn's own
compiled single-linkage and cluster-extraction routines, so the labels are scikit-learn's, bit for bit
(tests/test_places_clustering.py compares them on random and planted inputs):

- below `BRUTE_FROM_DIMENSION` features, HDBSCAN's kd-tree path: core distances from a KDTree query,
  the spanning tree by scikit-learn's `mst_from_data_matrix`;
- from it on, the brute path: Euclidean distances as `sklearn.metrics.pairwise.euclidean_distances`
  computes them (one product with squared norms), mutual reachability, and the same Prim's algorithm
  as scikit-learn's `mst_from_mutual_reachability` (first unvisited index wins a tie; each edge is
  recorded from the node added last), written without the compaction.

The routines used live in scikit-learn's private `sklearn.cluster._hdbscan` modules. Before their first
use they are checked against the public estimator on a small fixed input (both paths); if they cannot
be imported, fail or disagree (a scikit-learn whose internals changed), or the input is not finite, the
public estimator is used instead.
"""

from __future__ import annotations

import functools
import logging

import numpy as np
from sklearn.cluster import HDBSCAN
from sklearn.neighbors import KDTree

try:
    from sklearn.cluster._hdbscan._linkage import MST_edge_dtype, make_single_linkage, mst_from_data_matrix
    from sklearn.cluster._hdbscan._tree import tree_to_labels
    from sklearn.metrics import DistanceMetric
    _COMPILED = True
except ImportError:  # a scikit-learn whose private layout moved: the public estimator still works
    _COMPILED = False

logger = logging.getLogger(__name__)

BRUTE_FROM_DIMENSION = 20  # the brute path pays from here (500 documents, one thread)
_KD_LEAF_SIZE = 40         # HDBSCAN's default leaf_size


def hdbscan_labels(X: np.ndarray, min_cluster_size: int, min_samples: int) -> np.ndarray:
    """(n,) int64 HDBSCAN label of each row of X ((n, d) float64; -1 noise), identical to
    `HDBSCAN(min_cluster_size=..., min_samples=..., algorithm="brute" if d >= BRUTE_FROM_DIMENSION
    else "auto").fit(X).labels_`. Needs min_samples <= n."""
    X = np.ascontiguousarray(X, dtype=np.float64)
    if not _compiled_path_agrees() or X.shape[0] < 2 or not np.isfinite(X).all():
        return _estimator_labels(X, min_cluster_size, min_samples)
    return _compiled_labels(X, min_cluster_size, min_samples)


def _estimator_labels(X: np.ndarray, min_cluster_size: int, min_samples: int) -> np.ndarray:
    algorithm = "brute" if X.shape[1] >= BRUTE_FROM_DIMENSION else "auto"
    return HDBSCAN(min_cluster_size=min_cluster_size, min_samples=min_samples, algorithm=algorithm,
                   copy=True).fit(X).labels_.astype(np.int64)


@functools.cache
def _compiled_path_agrees() -> bool:
    """Whether scikit-learn's private routines import, run and give the estimator's labels on three
    noisy blobs below and above BRUTE_FROM_DIMENSION dimensions (one check per process, a few milliseconds)."""
    if not _COMPILED:
        logger.info("scikit-learn's HDBSCAN internals are not importable: using the HDBSCAN estimator")
        return False
    rng = np.random.default_rng(0)
    for dim in (3, BRUTE_FROM_DIMENSION + 5):
        X = np.repeat(rng.random((3, dim)), 30, axis=0) + rng.normal(0, 0.05, (90, dim))
        try:
            agree = np.array_equal(_compiled_labels(X, 10, 5), _estimator_labels(X, 10, 5))
        except Exception as error:  # noqa: BLE001 - any failure of private code means: do not use it
            logger.warning("scikit-learn's HDBSCAN internals failed (%s): using the HDBSCAN estimator", error)
            return False
        if not agree:
            logger.warning("scikit-learn's HDBSCAN internals disagree with its estimator: using the estimator")
            return False
    return True


def _compiled_labels(X: np.ndarray, min_cluster_size: int, min_samples: int) -> np.ndarray:
    brute = X.shape[1] >= BRUTE_FROM_DIMENSION
    if brute:
        edges = _prim_mst(_mutual_reachability(_euclidean_distances(X), min_samples))
    else:
        core = KDTree(X, leaf_size=_KD_LEAF_SIZE).query(X, k=min_samples)[0][:, -1]
        edges = mst_from_data_matrix(X, np.ascontiguousarray(core), DistanceMetric.get_metric("euclidean"), 1.0)
    linkage = make_single_linkage(edges[np.argsort(edges["distance"])])
    labels, _ = tree_to_labels(linkage, min_cluster_size, "eom", False, 0.0, None)
    return labels.astype(np.int64)


def _euclidean_distances(X: np.ndarray) -> np.ndarray:
    """(n, n) float64 distances with euclidean_distances(X)'s arithmetic: -2 X X^T + |x|^2 + |y|^2,
    clipped at 0, zero diagonal, square root."""
    squared_norms = np.einsum("ij,ij->i", X, X)
    distances = X @ X.T
    distances *= -2
    distances += squared_norms[:, np.newaxis]
    distances += squared_norms[np.newaxis, :]
    np.maximum(distances, 0, out=distances)
    np.fill_diagonal(distances, 0)
    return np.sqrt(distances, out=distances)


def _mutual_reachability(distances: np.ndarray, min_samples: int) -> np.ndarray:
    """max(core_i, core_j, d_ij) in place; core = distance to the min_samples-th nearest (self included)."""
    core = np.partition(distances, min_samples - 1, axis=1)[:, min_samples - 1]
    np.maximum(distances, core[:, np.newaxis], out=distances)
    return np.maximum(distances, core[np.newaxis, :], out=distances)


def _prim_mst(reachability: np.ndarray) -> np.ndarray:
    """(n - 1,) MST_edge_dtype edges in the order and with the endpoints scikit-learn's
    mst_from_mutual_reachability gives them."""
    n = reachability.shape[0]
    sources, targets = np.empty(n - 1, dtype=np.int64), np.empty(n - 1, dtype=np.int64)
    weights = np.empty(n - 1, dtype=np.float64)
    best = np.full(n, np.inf)
    unvisited = np.ones(n, dtype=bool)
    unvisited[0] = False
    current = 0
    for i in range(n - 1):
        np.minimum(best, reachability[current], out=best, where=unvisited)
        new = int(best.argmin())
        sources[i], targets[i], weights[i] = current, new, best[new]
        best[new] = np.inf
        unvisited[new] = False
        current = new
    edges = np.empty(n - 1, dtype=MST_edge_dtype)
    edges["current_node"], edges["next_node"], edges["distance"] = sources, targets, weights
    return edges

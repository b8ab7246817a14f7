"""scikit-learn's HDBSCAN labels for one window, without the estimator's per-call overhead.

`HDBSCAN(min_cluster_size, min_samples, algorithm=...).fit(X).labels_` costs 5-7 ms on a 500-document
window, most of it outside the clustering proper: input and parameter validation, the joblib-wrapped
neighbour search, a dense minimum spanning tree whose Prim loop compacts its arrays at every step, and
membership probabilities nobody here reads. `hdbscan_labels` runs the same algorithm on the same
numbers - the same distances, the same minimum spanning tree edges in the same order (ties included),
the same condensed tree and cluster stabilities - so the labels are scikit-learn's, bit for bit
(tests/test_places_clustering.py compares them on random and planted inputs):

- below `BRUTE_FROM_DIMENSION` features, HDBSCAN's kd-tree path: core distances from a KDTree query,
  the spanning tree by scikit-learn's `mst_from_data_matrix`;
- from it on, the brute path: the mutual reachability of Euclidean distances as
  `sklearn.metrics.pairwise.euclidean_distances` computes them (one product with squared norms), and
  the same Prim's algorithm as scikit-learn's `mst_from_mutual_reachability` (first unvisited index
  wins a tie; each edge is recorded from the node added last), written without the compaction;
- then scikit-learn's single linkage and condensed tree, and the excess-of-mass cluster selection
  of its `tree_to_labels` (default options) on that tree, without the probabilities.

The routines used live in scikit-learn's private `sklearn.cluster._hdbscan` modules. Before their first
use they are checked against the public estimator on a small fixed input (both paths); if they cannot
be imported, fail or disagree (a scikit-learn whose internals changed), or the input is not finite, the
public estimator is used instead.
"""

from __future__ import annotations

import functools
import logging

import numba
import numpy as np
from sklearn.cluster import HDBSCAN
from sklearn.neighbors import KDTree

try:
    from sklearn.cluster._hdbscan._linkage import MST_edge_dtype, make_single_linkage, mst_from_data_matrix
    from sklearn.cluster._hdbscan._tree import _condense_tree
    from sklearn.metrics import DistanceMetric
    _COMPILED = True
except ImportError:  # a scikit-learn whose private layout moved: the public estimator still works
    _COMPILED = False

logger = logging.getLogger(__name__)

NOISE = -1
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
    if X.shape[1] >= BRUTE_FROM_DIMENSION:
        edges = _prim_mst(*_reachability_rows(X, min_samples))
    else:
        core = KDTree(X, leaf_size=_KD_LEAF_SIZE).query(X, k=min_samples)[0][:, -1]
        edges = mst_from_data_matrix(X, np.ascontiguousarray(core), DistanceMetric.get_metric("euclidean"), 1.0)
    linkage = make_single_linkage(edges[np.argsort(edges["distance"])])
    return _excess_of_mass_labels(_condense_tree(linkage, min_cluster_size), X.shape[0])


def _reachability_rows(X: np.ndarray, min_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, n) float64 max(core_i, d_ij) and (n,) float64 core_i, where d are the distances of
    euclidean_distances(X) (-2 X X^T + |x|^2 + |y|^2, clipped at 0, zero diagonal, square root) and
    core_i the min_samples-th smallest of row i of d (itself included): scikit-learn's mutual
    reachability max(core_i, core_j, d_ij) is the maximum of the first with core_j.

    Computed on squared distances with one square root at the end: the square root is monotone, so
    the k-th smallest of a row and the maximum commute with it, and the clip at 0 is the maximum with
    the (non-negative) squared core distance: the same numbers as the three steps. After the product,
    one compiled pass per row (`_reachability_from_products`)."""
    squared_norms = np.einsum("ij,ij->i", X, X)
    products = X @ X.T
    core = _reachability_from_products(products, squared_norms, min_samples - 1)
    return products, core


@numba.njit(cache=True)
def _reachability_from_products(rows, squared_norms, kth):
    """In place: rows (n, n) X X^T becomes sqrt(max(d2_ij, core2_i)) with d2_ij = -2 g_ij + |x_i|^2 +
    |x_j|^2 (0 on the diagonal; the same operations in the same order as euclidean_distances) and
    core2_i the kth smallest (0-based) of row i's d2, floored at 0. Returns (n,) sqrt(core2)."""
    n = rows.shape[0]
    core = np.empty(n)
    smallest = np.empty(kth + 1)
    for i in range(n):
        for j in range(n):
            rows[i, j] = rows[i, j] * -2.0 + squared_norms[i] + squared_norms[j]
        rows[i, i] = 0.0
        # the kth smallest: the (kth + 1) smallest kept sorted by insertion
        count = 0
        for j in range(n):
            value = rows[i, j]
            if count <= kth:
                count += 1
            elif value >= smallest[kth]:
                continue
            k = count - 1
            while k > 0 and smallest[k - 1] > value:
                smallest[k] = smallest[k - 1]
                k -= 1
            smallest[k] = value
        squared_core = max(smallest[kth], 0.0)
        core[i] = np.sqrt(squared_core)
        for j in range(n):
            rows[i, j] = np.sqrt(max(rows[i, j], squared_core))
    return core


def _mutual_reachability(X: np.ndarray, min_samples: int) -> np.ndarray:
    """(n, n) float64 scikit-learn's mutual reachability of X's Euclidean distances (for tests)."""
    rows, core = _reachability_rows(X, min_samples)
    return np.maximum(rows, core[np.newaxis, :], out=rows)


def _prim_mst(rows: np.ndarray, core: np.ndarray) -> np.ndarray:
    """(n - 1,) MST_edge_dtype edges of the mutual reachability max(rows[i, j], core[j]) in the order
    and with the endpoints scikit-learn's mst_from_mutual_reachability gives them: the nodes in the
    order Prim's algorithm adds them from node 0 (the first index wins a tie), each edge from the
    node added before it."""
    order, weights = _prim_order(rows, core)
    edges = np.empty(rows.shape[0] - 1, dtype=MST_edge_dtype)
    edges["current_node"], edges["next_node"] = order[:-1], order[1:]
    edges["distance"] = weights
    return edges


@numba.njit(cache=True)
def _prim_order(rows, core):
    """Prim's algorithm on max(rows[i, j], core[j]): (n,) the nodes in the order added, (n - 1,) the
    weight of each one's edge. `key` holds each node's least reachability from the tree, and
    `floor` core[j] (+inf once j is in the tree): max(min(key, row), floor) = min(key, max(row,
    core)) as key >= core already."""
    n = rows.shape[0]
    key = np.full(n, np.inf)
    floor = core.copy()
    floor[0] = np.inf
    order = np.zeros(n, np.int64)
    weights = np.empty(max(n - 1, 0))
    current = 0
    for step in range(n - 1):
        best, best_j = np.inf, 0
        for j in range(n):
            value = max(min(key[j], rows[current, j]), floor[j])
            key[j] = value
            if value < best:
                best, best_j = value, j
        current = best_j
        weights[step] = key[current]
        floor[current] = np.inf
        order[step + 1] = current
    return order, weights


def _excess_of_mass_labels(condensed: np.ndarray, n: int) -> np.ndarray:
    """(n,) int64 labels of scikit-learn's tree_to_labels(..., "eom", allow_single_cluster=False,
    cluster_selection_epsilon=0, max_cluster_size=None) from its condensed tree, without the
    membership probabilities it also computes.

    Cluster ids in the condensed tree grow from the root (id n) downwards, so a child's id is above
    its parent's. Stability of a cluster: the sum over its rows, in row order, of (lambda - its
    birth lambda) x size. From the highest id down, a cluster whose children's summed stability
    beats its own passes that sum up and is not kept; otherwise it is kept and every cluster
    below it is not. The kept clusters are numbered in id order; a point takes the number of the
    kept cluster it fell out of or below, else -1."""
    parents, children = condensed["parent"], condensed["child"]
    root = int(parents.min())
    n_clusters = int(parents.max()) - root + 1
    births = np.full(max(int(children.max()), root) + 1, np.nan)
    births[children] = condensed["value"]
    births[root] = 0.0
    with np.errstate(invalid="ignore"):  # inf - inf: points that fall out where their cluster was born
        excess = (condensed["value"] - births[parents]) * condensed["cluster_size"]
    stability = np.bincount(parents - root, weights=excess, minlength=n_clusters).tolist()
    is_cluster = condensed["cluster_size"] > 1
    cluster_parents = (parents[is_cluster] - root).tolist()
    cluster_children = (children[is_cluster] - root).tolist()
    sub_clusters = [[] for _ in range(n_clusters)]
    for parent, child in zip(cluster_parents, cluster_children):
        sub_clusters[parent].append(child)
    kept = [False] * n_clusters
    for node in range(n_clusters - 1, 0, -1):
        below = 0.0
        for child in sub_clusters[node]:
            below += stability[child]
        if below > stability[node]:
            stability[node] = below
        else:
            kept[node] = True
    # ids grow downwards, so a parent's number is known before its children's: a kept cluster under
    # a selected one is not selected, and the selected are numbered in id order
    parent_of = [0] * n_clusters
    for parent, child in zip(cluster_parents, cluster_children):
        parent_of[child] = parent
    label_of = [NOISE] * n_clusters
    next_label = 0
    for node in range(1, n_clusters):
        inherited = label_of[parent_of[node]]
        if inherited != NOISE:
            label_of[node] = inherited
        elif kept[node]:
            label_of[node] = next_label
            next_label += 1
    points = children < root
    labels = np.full(n, NOISE, dtype=np.int64)
    labels[children[points]] = np.asarray(label_of, dtype=np.int64)[parents[points] - root]
    return labels

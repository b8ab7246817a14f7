"""Agglomerative merging of words under a local Fisher criterion (as Nicosevici & Garcia's OVV).

Why local: over the whole vocabulary, Fisher's criterion prefers the coarsest partition that splits
the data's largest-scale structure. ORB descriptors of real scenes have no such structure (they
spread almost uniformly over Hamming space), so the global criterion merges everything into a
handful of words. OVV evaluates the criterion where the merge happens instead.

The neighbourhood of a candidate pair (a, b) is {a, b} together with the `n_neighbours` nearest
words of a and of b (a KD-tree over the projected word means), with the neighbourhood's own
centroid C_l. Its local criterion (`fisher.fisher_q` on the neighbourhood's scatter sums)

    Q_l = [B_l / (K_l - 1)] / [W_l / (N_l - K_l)],  B_l = sum_k n_k ||C_k - C_l||^2,  W_l = sum_k tr(m2_k)

over its K_l words and N_l descriptors. Merging a and b moves their Ward cost
d = n_a n_b / (n_a + n_b) ||C_a - C_b||^2 from B_l to W_l and removes one word; C_l does not move.
The merge is accepted when Q_l grows. To first order that is

    d < 1 / (1 / b_l + 1 / (w_l n_l)),    b_l = B_l / (K_l - 1),  w_l = W_l / (N_l - K_l),  n_l = N_l / K_l,

i.e. the pair is closer than both the neighbourhood's between-word scale b_l and the within-word
scatter of a typical word of the neighbourhood (see `fisher.py` for the degrees of freedom).

That test alone is scale-free: a neighbourhood of big words looks like one of small words, so on
structureless data (real ORB) it keeps merging round after round until a few words are left (the
KITTI 06 clip: 4,845 tracks -> 2 words). What anchors the scale is the descriptor noise, which the
leaves measure: the pair's own Fisher ratio against the pooled scatter of its leaves (the
variation of one landmark's descriptors along its tracks),

    F_ab = d / (V_ab / (n_a + n_b - t_a - t_b)),   V_ab: within-leaf scatter of a and b, t: leaves,

must not exceed match_sigma^2 (9: the paper's three standard deviations, the same bound a feature
must meet to match a word). Under the hypothesis that a and b observe the same appearance, F_ab is
about 1; landmarks that are told apart by more than three noise standard deviations stay apart.
So a word never grows beyond what its leaves' noise explains, whatever the neighbourhood, and the
number of words follows from the data: no parameter counts them.

Order independence: candidates are taken in increasing Ward cost, ties by word index (words are
indexed canonically, see `online.py`), in rounds: within a round a word merges at most once and
every gain is evaluated on the state at the start of the round (only for the pairs the walk
reaches with both words free, `lazy_greedy_matching`); a new round recomputes neighbourhoods and
gains. It stops when a round accepts nothing. The global `FisherCriterion` is kept exact for every
accepted merge (its traces are the vocabulary's bookkeeping); the decisions are the local ones.

Locality: a merge decision depends only on the pair's neighbourhood. After an update has added
leaves, only the pairs of the new words (and of the words merged in the previous round, with
their nearest words) are re-examined; the rest of the vocabulary had converged and nothing
there changed, so an update costs in proportion to the new leaves, not to the vocabulary.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from keyplaces.vocab.clusters import ClusterStats
from keyplaces.vocab.fisher import FisherCriterion, fisher_q_array, ward_cost

logger = logging.getLogger(__name__)


@dataclass
class LocalScatter:
    """Scatter sums of each candidate pair's neighbourhood: all (P,) float64 (K: words, N: descriptors)."""

    n_total: np.ndarray
    n_clusters: np.ndarray
    between: np.ndarray
    within: np.ndarray

    def q(self) -> np.ndarray:
        return fisher_q_array(self.between, self.within, self.n_total, self.n_clusters)

    def q_after_merge(self, cost: np.ndarray) -> np.ndarray:
        return fisher_q_array(self.between - cost, self.within + cost, self.n_total, self.n_clusters - 1)

    def gain(self, cost: np.ndarray) -> np.ndarray:
        """(P,) change of the local Q if each pair merged (> 0: accepted)."""
        return self.q_after_merge(cost) - self.q()


def nearest_among(points: np.ndarray, rows: np.ndarray, n_neighbours: int, alive: np.ndarray | None = None) -> np.ndarray:
    """(R, 1 + k) int64: each row's own index, then its k = min(n_neighbours, alive - 1) nearest other points.

    points: (K, d) float; rows: (R,) int64 indices of alive points; alive: (K,) bool, the points that
    may be neighbours (all when None). Exact, by blocks of float32 matrix products: projected
    descriptors have no low-dimensional structure, so a KD-tree is slower here (see `index.py`).
    Ties are broken by index, so the result does not depend on anything but the points.
    """
    rows = np.asarray(rows, dtype=np.int64)
    candidates = np.arange(len(points)) if alive is None else np.flatnonzero(alive)
    k = min(n_neighbours, len(candidates) - 1)
    if k < 1 or len(rows) == 0:
        return rows[:, None].copy()
    cand_points = np.asarray(points[candidates], dtype=np.float32)
    cand_sq = np.einsum("ij,ij->i", cand_points, cand_points)
    minus_twice_cand = np.ascontiguousarray(-2.0 * cand_points.T)  # exact: a power of two
    position = np.full(len(points), -1, np.int64)
    position[candidates] = np.arange(len(candidates))
    out = np.empty((len(rows), k + 1), np.int64)
    block_rows = max(1, min(len(rows), (1 << 20) // max(len(candidates), 1)))
    scratch = np.empty((block_rows, len(candidates)), np.float32)
    for start in range(0, len(rows), block_rows):
        chunk = rows[start : start + block_rows]
        query = np.asarray(points[chunk], dtype=np.float32)
        sq = np.matmul(query, minus_twice_cand, out=scratch[: len(chunk)])
        sq += cand_sq
        sq[np.arange(len(chunk)), position[chunk]] = np.inf  # rows are alive: never their own neighbour
        out[start : start + len(chunk), 0] = chunk
        out[start : start + len(chunk), 1:] = candidates[smallest_per_row(sq, k)]
    return out


_SAMPLED_COLUMNS = 1024
_GROUPS_PER_NEIGHBOUR = 4
_MIN_GROUP_WIDTH = 16


def smallest_per_row(values: np.ndarray, k: int) -> np.ndarray:
    """(R, k) int64 columns of the k smallest values of each row of values (R, C), by value then column.

    Rows must have at least k finite values. For wide rows (C >= 2,048), the columns are cut into
    up to 4 k groups: the k-th smallest of a row's group minima (k values of the row) bounds its
    k-th smallest from above, so only the values under that bound (about 1.3 k per row) are
    sorted, instead of partitioning all C of them. One pass of minima over contiguous groups
    costs less than partitioning a sample of 1,024 columns for the bound (the bound used before).
    Narrow rows are partitioned whole; there a tie at the k-th smallest value may go to either column.
    """
    n_rows, n_cols = values.shape
    stride = n_cols // _SAMPLED_COLUMNS
    if stride < 2 or n_cols // stride <= 2 * k or values.dtype != np.float32:
        part = np.argpartition(values, k - 1, axis=1)[:, :k]
        order = np.lexsort((part, np.take_along_axis(values, part, axis=1)), axis=1)
        return np.take_along_axis(part, order, axis=1)
    n_groups = min(_GROUPS_PER_NEIGHBOUR * k, max(k, n_cols // _MIN_GROUP_WIDTH))
    minima = np.minimum.reduceat(values, np.arange(n_groups) * (n_cols // n_groups), axis=1)  # the last takes the rest
    bound = np.partition(minima, k - 1, axis=1)[:, k - 1]
    flat = np.flatnonzero(values <= bound[:, None])  # by row, then column
    row_of, col_of = np.divmod(flat, n_cols)
    # By row, then value, then column: one stable sort of (row, value) keys, as np.lexsort((col, value, row)).
    order = np.argsort((row_of << 32) | ordered_bits(values.ravel()[flat]), kind="stable")
    col_of = col_of[order]
    count = np.bincount(row_of, minlength=n_rows)  # at least k in every row: its k smallest group minima
    return col_of[(np.cumsum(count) - count)[:, None] + np.arange(k)]


def ordered_bits(values: np.ndarray) -> np.ndarray:
    """(N,) int64 in [0, 2^32) ordered as the float32 values (N,) are (no NaN; -0.0 equals 0.0)."""
    bits = (np.asarray(values, dtype=np.float32) + np.float32(0.0)).view(np.int32).astype(np.int64)
    return np.where(bits < 0, bits ^ 0x7FFFFFFF, bits) + (1 << 31)


def nearest_words(points: np.ndarray, n_neighbours: int) -> np.ndarray:
    """(K, 1 + k) int64: each point's own index, then its k = min(n_neighbours, K - 1) nearest others. points: (K, d)."""
    return nearest_among(points, np.arange(len(points)), n_neighbours)


def candidate_pairs(nearest: np.ndarray) -> np.ndarray:
    """(P, 2) int64 unique pairs i < j with j among the nearest words of i. nearest: (K, k), own index first."""
    n = len(nearest)
    if nearest.shape[1] < 2:
        return np.zeros((0, 2), dtype=np.int64)
    rows = np.repeat(np.arange(n), nearest.shape[1] - 1)
    cols = nearest[:, 1:].ravel()
    valid = cols >= 0
    a = np.minimum(rows[valid], cols[valid])
    b = np.maximum(rows[valid], cols[valid])
    keep = a != b
    codes = np.unique(a[keep] * n + b[keep])
    return np.stack([codes // n, codes % n], axis=1)


def local_scatter(
    pairs: np.ndarray, nearest: np.ndarray, n: np.ndarray, mean: np.ndarray, m2_trace: np.ndarray
) -> LocalScatter:
    """Scatter sums of the neighbourhoods nearest[a] | nearest[b] of pairs (P, 2) over words n (K,), mean (K, D)."""
    n_pairs = len(pairs)
    members = np.concatenate([nearest[pairs[:, 0]], nearest[pairs[:, 1]]], axis=1)
    rows = np.repeat(np.arange(n_pairs), members.shape[1])
    cols = members.ravel()
    valid = cols >= 0
    # Over the words listed only (an increasing renumbering keeps each row's sum in word order).
    listed, column = np.unique(cols[valid], return_inverse=True)
    membership = sp.csr_matrix((np.ones(len(column)), (rows[valid], column)), shape=(n_pairs, len(listed)))
    membership.data[:] = 1.0  # a word listed by both a and b counts once
    n, mean, m2_trace = n[listed].astype(np.float64), mean[listed], m2_trace[listed]
    n_total = membership @ n
    weighted_sum = membership @ (n[:, None] * mean)
    sq_norm = np.einsum("kd,kd->k", mean, mean)
    between = membership @ (n * sq_norm) - np.einsum("pd,pd->p", weighted_sum, weighted_sum) / n_total
    return LocalScatter(
        n_total=n_total,
        n_clusters=np.asarray(membership.sum(axis=1)).ravel(),
        between=np.maximum(between, 0.0),
        within=membership @ m2_trace,
    )


class LazyLocalQ:
    """The local Q of candidate pairs (P, 2) with Ward costs (P,), before and after their merge, when asked.

    before, after: (P,) float64, filled at the positions `accepts` was asked about.
    """

    def __init__(self, pairs: np.ndarray, costs: np.ndarray, nearest: np.ndarray, n: np.ndarray,
                 mean: np.ndarray, m2_trace: np.ndarray):
        self.pairs, self.costs = pairs, costs
        self.nearest, self.n, self.mean, self.m2_trace = nearest, n, mean, m2_trace
        self.before, self.after = np.zeros(len(pairs)), np.zeros(len(pairs))

    def accepts(self, picked: np.ndarray) -> np.ndarray:
        """(Q,) bool: the local Q grows if each pair at positions picked (Q,) merged."""
        local = local_scatter(self.pairs[picked], self.nearest, self.n, self.mean, self.m2_trace)
        self.before[picked], self.after[picked] = local.q(), local.q_after_merge(self.costs[picked])
        return self.after[picked] - self.before[picked] > 0.0


# Pairs per block of (P, D) float64 temporaries: 0.5 MB for ORB's 256 dims, in a core's L2 cache (a
# quarter of the time of 4,096-pair blocks of 8 MB; each pair's cost is the same whatever its block).
_PAIR_BLOCK = 256


def ward_cost_of_pairs(n: np.ndarray, mean: np.ndarray, first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """(P,) float64 Ward costs of the cluster pairs (first[i], second[i]); n (K,), mean (K, D). By blocks of pairs."""
    out = np.empty(len(first))
    for start in range(0, len(first), _PAIR_BLOCK):
        a, b = first[start : start + _PAIR_BLOCK], second[start : start + _PAIR_BLOCK]
        out[start : start + len(a)] = ward_cost(n[a], mean[a], n[b], mean[b])
    return out


def projected_cost_bound(n: np.ndarray, points: np.ndarray, first: np.ndarray, second: np.ndarray,
                         margin: float) -> np.ndarray:
    """(P,) float64 lower bounds of the pairs' Ward costs from their projected points (K, d).

    A projection onto orthonormal axes shortens every distance, so n_a n_b / (n_a + n_b) times
    the projected squared distance is at most the Ward cost; `margin` (a distance) absorbs the
    rounding of float32 projected points.
    """
    diff = points[first] - points[second]
    gap = np.maximum(np.sqrt(np.einsum("pd,pd->p", diff, diff)) - margin, 0.0)
    n_a, n_b = n[first], n[second]
    return n_a * n_b / (n_a + n_b) * gap**2


def projection_rounding(mean: np.ndarray, points: np.ndarray) -> float:
    """A distance that exceeds twice the rounding of float32 projected points of means (K, D) in d dims.

    A float32 product of D terms errs by at most about D 2^-24 |x| |axis| per axis (|axis| = 1), for
    the point and for the projection's centre alike (the mean of vectors like these, so within the
    largest norm); times sqrt(d) axes, twice, with a factor 4 to spare.
    """
    if len(mean) == 0:
        return 0.0
    largest = float(np.sqrt(np.max(np.einsum("kd,kd->k", mean, mean))))
    return 16.0 * (mean.shape[1] + 2) * 2.0**-24 * np.sqrt(points.shape[1]) * largest


def agglomerate(
    words: ClusterStats,
    criterion: FisherCriterion,
    project: Callable[[np.ndarray], np.ndarray],
    n_neighbours: int,
    max_noise_ratio: float = 9.0,
    noise: np.ndarray | None = None,
    leaves: np.ndarray | None = None,
    active: np.ndarray | None = None,
    max_rounds: int = 64,
    on_merge: Callable[[int, int, float, float], None] | None = None,
) -> tuple[ClusterStats, np.ndarray]:
    """Merge words while their local Q grows. Returns (merged words, parent (K,) int64: the word each went into).

    noise: (K,) float64 within-leaf scatter of each word (sum of its leaves' tr(m2)); leaves: (K,)
    its number of leaves. Both default to the words being leaves themselves. max_noise_ratio is
    the bound on the pair's Fisher ratio against that noise (match_sigma^2).

    active: (K,) bool, the words whose neighbourhood changed (an update's new leaves); None = all.
    Only pairs with an active word and one of its nearest words are candidates; after a round,
    the words that merged and their nearest words are the active ones. Elsewhere nothing changed
    since the last time the vocabulary converged, so the decisions there would be the same.

    `words` are the current clusters (the global criterion must already describe exactly them; it
    is kept exact through every merge); the returned stats keep the row of every input word, rows of
    words merged away are stale and must be dropped through `parent` (a word that survives has
    parent[i] == i). `project` maps (K, D) means to (K, d) points for the neighbour search: an
    affine map (merged points are the count-weighted means of the pair's points) onto orthonormal
    axes (a PCA projection, or the identity), so that projected distances bound the Ward costs from
    below and the pairs beyond the noise bound are dropped before their full-dimensional cost is
    computed (`projected_cost_bound`). Only the pairs within the noise bound need their
    neighbourhood's local Q, so only their words' nearest words are searched.
    on_merge(a, b, q_before, q_after), when given, sees each accepted merge with its local Q values.
    """
    n = words.n.astype(np.int64).copy()
    mean = words.mean.copy()
    m2 = words.m2.copy()
    m2_trace = m2.sum(axis=1)
    points = np.array(project(mean), dtype=np.float64)  # a copy: project may return its input
    bound_margin = projection_rounding(mean, points)
    noise = m2_trace.copy() if noise is None else np.asarray(noise, dtype=np.float64).copy()
    leaves = np.ones(len(n)) if leaves is None else np.asarray(leaves, dtype=np.float64).copy()
    parent = np.arange(len(n))
    alive = np.ones(len(n), dtype=bool)
    active = alive.copy() if active is None else np.asarray(active, dtype=bool).copy()
    total_merges = 0
    for round_index in range(max_rounds):
        act = np.flatnonzero(active & alive)
        if alive.sum() < 3 or len(act) == 0:
            break
        nearest = np.full((len(n), n_neighbours + 1), -1, np.int64)
        rows = nearest_among(points, act, n_neighbours, alive)
        nearest[act, : rows.shape[1]] = rows
        pairs = _pairs_of(rows, len(n))
        if len(pairs) == 0:
            break
        # The noise bound first: it needs no neighbourhood, and few pairs pass it.
        first, second = pairs[:, 0], pairs[:, 1]
        noise_dof = np.maximum(n[first] + n[second] - leaves[first] - leaves[second], 1)
        cost_limit = max_noise_ratio * ((noise[first] + noise[second]) / noise_dof)
        near = np.flatnonzero(projected_cost_bound(n, points, first, second, bound_margin) <= cost_limit)
        costs = ward_cost_of_pairs(n, mean, first[near], second[near])
        candidates = near[costs <= cost_limit[near]]
        costs = costs[costs <= cost_limit[near]]
        if len(candidates) == 0:
            break
        first, second = first[candidates], second[candidates]
        # Neighbourhoods of the candidates' words that were not active (the neighbours' own nearest words).
        ends = np.unique(np.r_[first, second])
        missing = ends[nearest[ends, 0] < 0]
        if len(missing):
            more = nearest_among(points, missing, n_neighbours, alive)
            nearest[missing, : more.shape[1]] = more
        order = np.lexsort((second, first, costs))
        first, second, costs = first[order], second[order], costs[order]
        local_q = LazyLocalQ(pairs[candidates[order]], costs, nearest, n, mean, m2_trace)
        chosen = lazy_greedy_matching(first, second, len(n), local_q.accepts)
        if not len(chosen):
            break
        for p in chosen:
            if on_merge is not None:
                on_merge(int(first[p]), int(second[p]), float(local_q.before[p]), float(local_q.after[p]))
            criterion.merge(float(costs[p]))
        a, b = first[chosen], second[chosen]
        n_ab = n[a] + n[b]
        delta = mean[b] - mean[a]
        m2[a] += m2[b] + delta**2 * (n[a] * n[b] / n_ab)[:, None]
        mean[a] += delta * (n[b] / n_ab)[:, None]
        points[a] = (n[a, None] * points[a] + n[b, None] * points[b]) / n_ab[:, None]
        n[a] = n_ab
        m2_trace[a] = m2[a].sum(axis=1)
        noise[a] += noise[b]
        leaves[a] += leaves[b]
        alive[b] = False
        parent[b] = a
        total_merges += len(chosen)
        # The merged words moved: their pairs and their neighbours' neighbourhoods are new.
        active[:] = False
        active[a] = True
        neighbours = nearest[np.r_[a, b]].ravel()
        active[neighbours[neighbours >= 0]] = True
        logger.debug("merge round %d: %d merges, %d words", round_index, len(chosen), alive.sum())
    # Resolve chains (b went into a, which later went into c).
    while True:
        grand = parent[parent]
        if np.array_equal(grand, parent):
            break
        parent = grand
    logger.debug("agglomerate: %d merges, %d -> %d words", total_merges, len(n), alive.sum())
    return ClusterStats(n, mean, m2), parent


def greedy_matching(first: np.ndarray, second: np.ndarray, n_vertices: int) -> np.ndarray:
    """(M,) int64 ascending positions of the pairs the sequential greedy takes: in the order given,
    a pair (first[i], second[i]) is taken when neither of its ends was taken by an earlier pair.

    first, second: (P,) int64 in [0, n_vertices). Vectorised by rounds of locally dominant pairs: a
    pair that comes first at both its ends among the pairs still open is taken by the sequential
    greedy too (every earlier pair at its ends was closed by an earlier taken pair); taking them
    closes the pairs at their ends, and the first open pair is always dominant.
    """
    open_at = np.arange(len(first))
    taken = []
    first_open = np.full(n_vertices, len(first), np.int64)
    ends_taken = np.zeros(n_vertices, bool)
    while len(open_at):
        a, b = first[open_at], second[open_at]
        np.minimum.at(first_open, a, open_at)
        np.minimum.at(first_open, b, open_at)
        dominant = (first_open[a] == open_at) & (first_open[b] == open_at)
        first_open[a] = first_open[b] = len(first)
        won = open_at[dominant]
        taken.append(won)
        ends_taken[first[won]] = ends_taken[second[won]] = True
        open_at = open_at[~(ends_taken[a] | ends_taken[b])]
    return np.sort(np.concatenate(taken)) if taken else np.zeros(0, np.int64)


def lazy_greedy_matching(first: np.ndarray, second: np.ndarray, n_vertices: int,
                         accepts: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """(M,) int64 ascending positions of the pairs the sequential greedy takes among the accepted ones.

    The same as `greedy_matching` over the pairs where accepts(positions (Q,)) -> (Q,) bool is
    True, asking accepts only about the pairs the greedy reaches with both ends free (about one in
    ten in a merge round: most pairs lose an end to an earlier merge first). Pairs not asked yet
    count as accepted; the pairs of that matching not asked yet are asked, all at once, and it is
    redone until it holds none: then every pair it reached with free ends had been asked.
    """
    status = np.zeros(len(first), np.int8)  # 0: not asked, 1: accepted, -1: refused
    while True:
        open_pairs = np.flatnonzero(status >= 0)
        taken = open_pairs[greedy_matching(first[open_pairs], second[open_pairs], n_vertices)]
        unasked = taken[status[taken] == 0]
        if not len(unasked):
            return taken
        status[unasked] = np.where(accepts(unasked), 1, -1)


def _pairs_of(nearest_rows: np.ndarray, n_words: int) -> np.ndarray:
    """(P, 2) unique pairs (i < j) of each row's own index with its listed neighbours."""
    if nearest_rows.shape[1] < 2:
        return np.zeros((0, 2), dtype=np.int64)
    rows = np.repeat(nearest_rows[:, 0], nearest_rows.shape[1] - 1)
    cols = nearest_rows[:, 1:].ravel()
    valid = cols >= 0
    a = np.minimum(rows[valid], cols[valid])
    b = np.maximum(rows[valid], cols[valid])
    codes = np.unique(a * n_words + b)
    return np.stack([codes // n_words, codes % n_words], axis=1)

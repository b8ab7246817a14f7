"""Sufficient statistics of clusters: count, mean and per-dimension scatter.

What is kept, and why it is enough: for a cluster of n descriptors f_i with mean C, we keep n, C
and m2 = sum_i (f_i - C)**2 per dimension, the diagonal of n * R_k's scatter. The criterion only
needs traces, tr(S_W) = sum_k tr(m2_k) and tr(S_B) = sum_k n_k ||C_k - C||^2, and when two clusters
merge the diagonal of the merged scatter is m2_a + m2_b + n_a n_b / (n_a + n_b) (C_a - C_b)**2, which
needs nothing off the diagonal. The 3-sigma match rule is per dimension too. So the D x D
covariance R_k (65,536 numbers per cluster for ORB bits) is never needed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class ClusterStats:
    """n: (K,) int64 counts; mean: (K, D) float64; m2: (K, D) float64 per-dimension scatter."""

    n: np.ndarray
    mean: np.ndarray
    m2: np.ndarray

    @classmethod
    def empty(cls, dim: int) -> ClusterStats:
        return cls(np.zeros(0, np.int64), np.zeros((0, dim)), np.zeros((0, dim)))

    @classmethod
    def from_groups(cls, vectors: list[np.ndarray]) -> ClusterStats:
        """One cluster per (n_k, D) array of vectors (e.g. the descriptors of one feature track)."""
        if not vectors:
            raise ValueError("from_groups needs at least one group")
        n = np.array([len(v) for v in vectors], dtype=np.int64)
        if not n.all():
            raise ValueError(f"from_groups: group {int(np.argmin(n))} has no vectors")
        mean = np.empty((len(n), vectors[0].shape[1]))
        m2 = np.empty_like(mean)
        # The groups of one length at once, summed row after row: the same float64 sums as
        # v.mean(axis=0, dtype=np.float64) and ((v - mean) ** 2).sum(axis=0) of each group.
        for length in np.unique(n):
            members = np.flatnonzero(n == length)
            block = np.stack([vectors[i] for i in members])  # (G, length, D)
            total = block[:, 0].astype(np.float64)
            for row in range(1, length):
                total += block[:, row]
            mean[members] = group_mean = total / length
            scatter, deviation = np.zeros_like(total), np.empty_like(total)
            for row in range(length):
                np.subtract(block[:, row], group_mean, out=deviation)
                scatter += np.square(deviation, out=deviation)
            m2[members] = scatter
        return cls(n, mean, m2)

    def __len__(self) -> int:
        return len(self.n)

    @property
    def dim(self) -> int:
        return self.mean.shape[1]

    def variance(self) -> np.ndarray:
        """(K, D) float64 per-dimension variance (the diagonal of R_k, with n - 1; 0 for n = 1)."""
        return self.m2 / np.maximum(self.n - 1, 1)[:, None]

    def take(self, index: np.ndarray) -> ClusterStats:
        return ClusterStats(self.n[index], self.mean[index], self.m2[index])

    def take_concat(self, keep: np.ndarray, other: ClusterStats) -> ClusterStats:
        """The rows where keep (K,) bool is True, then other's rows, in one copy of each array."""
        n_kept = int(np.count_nonzero(keep))

        def joined(mine: np.ndarray, theirs: np.ndarray) -> np.ndarray:
            out = np.empty((n_kept + len(theirs),) + mine.shape[1:], np.result_type(mine, theirs))
            np.compress(keep, mine, axis=0, out=out[:n_kept])
            out[n_kept:] = theirs
            return out

        return ClusterStats(joined(self.n, other.n), joined(self.mean, other.mean), joined(self.m2, other.m2))

    def nbytes(self) -> int:
        return self.n.nbytes + self.mean.nbytes + self.m2.nbytes


class GrowingStats:
    """ClusterStats that grow in place: rows are appended into spare capacity instead of copying all of them.

    An update adds a batch of leaves to many thousands: a fresh concatenation would copy (and
    page in) every leaf's two (D,) float64 rows each time. The first growth reserves room for
    `RESERVED_ROWS` rows; later ones grow capacity by half. A reservation is address space, not
    memory: the operating system maps its pages in as rows are first written, so an update pays
    for the rows it appends, not for a copy of all of them into fresh pages (on the synthetic
    world, growing 13,708 leaves of 256 dimensions to 22,141 took 135-145 ms of a 0.64 s update).
    `view()` shares memory with the store: `keep_and_append` rewrites the rows after the first
    removed one, so a view taken before it describes the old rows only until then.
    """

    GROWTH = 1.5
    RESERVED_ROWS = 1 << 16
    MOVE_ROWS = 256  # rows per step of a move: 0.5 MB of 256 float64, in a core's L2 cache

    def __init__(self, stats: ClusterStats):
        self._arrays = [stats.n, stats.mean, stats.m2]
        self.size = len(stats)
        self._reserved = False

    def view(self) -> ClusterStats:
        return ClusterStats(*(a[: self.size] for a in self._arrays))

    def keep_and_append(self, keep: np.ndarray, other: ClusterStats) -> ClusterStats:
        """Drop the rows where keep (size,) bool is False (order kept), append other's rows; the new view."""
        n_kept = int(np.count_nonzero(keep))
        if n_kept < self.size:
            # Each run of kept rows moves down by the rows dropped before it, through a small buffer: a
            # boolean gather (or an overlapping slice assignment) copies every row after the first dropped
            # one through fresh pages (the synthetic world's update at frame 194 drops row 9 of 13,709: the
            # rows of 256 float64 moved in 17-140 ms that way on a loaded machine, 10 ms this way).
            dropped = np.flatnonzero(~np.asarray(keep, dtype=bool))
            run_ends = np.r_[dropped[1:], self.size]
            for a in self._arrays:
                buffer = np.empty((self.MOVE_ROWS,) + a.shape[1:], a.dtype)
                for shift, (start, stop) in enumerate(zip(dropped + 1, run_ends), start=1):
                    move_rows_down(a, int(start), int(stop), shift, buffer)
        needed = n_kept + len(other)
        if needed > len(self._arrays[0]):
            capacity = max(needed, int(self.GROWTH * len(self._arrays[0])))
            if not self._reserved:
                capacity, self._reserved = max(capacity, self.RESERVED_ROWS), True
            grown = []
            for a, b in zip(self._arrays, (other.n, other.mean, other.m2)):
                out = np.empty((capacity,) + a.shape[1:], np.result_type(a, b))
                out[:n_kept] = a[:n_kept]
                grown.append(out)
            self._arrays = grown
        for a, b in zip(self._arrays, (other.n, other.mean, other.m2)):
            a[n_kept:needed] = b
        self.size = needed
        return self.view()

    def nbytes(self) -> int:
        """Bytes of the rows in use (the capacity beyond them is reserved address space)."""
        return sum(a[: self.size].nbytes for a in self._arrays)


def move_rows_down(a: np.ndarray, start: int, stop: int, shift: int, buffer: np.ndarray) -> None:
    """a[start - shift : stop - shift] = a[start:stop] in place (shift >= 1), in ascending steps of len(buffer) rows.

    Each step is read into buffer before it is written: a step's destination ends before the
    next step's source begins, so no row is overwritten before it is read.
    """
    for begin in range(start, stop, len(buffer)):
        end = min(stop, begin + len(buffer))
        chunk = buffer[: end - begin]
        chunk[...] = a[begin:end]
        a[begin - shift : end - shift] = chunk


def merge_pair(n_a, mean_a, m2_a, n_b, mean_b, m2_b):
    """Statistics of the union of two clusters: (n, (D,) mean, (D,) m2), exact."""
    n = n_a + n_b
    delta = mean_b - mean_a
    mean = mean_a + delta * (n_b / n)
    m2 = m2_a + m2_b + delta**2 * (n_a * n_b / n)
    return n, mean, m2


def group_stats(stats: ClusterStats, labels: np.ndarray, n_groups: int) -> ClusterStats:
    """Batch statistics of the unions of clusters sharing a label: labels (K,) int64 in [0, n_groups)."""
    n = np.bincount(labels, weights=stats.n, minlength=n_groups)
    total = np.zeros((n_groups, stats.dim))
    np.add.at(total, labels, stats.mean * stats.n[:, None])
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = total / n[:, None]
    mean[n == 0] = 0.0
    m2 = np.zeros((n_groups, stats.dim))
    np.add.at(m2, labels, stats.m2 + stats.n[:, None] * (stats.mean - mean[labels]) ** 2)
    return ClusterStats(n.astype(np.int64), mean, m2)

"""Top-down indexing in the forest of words: nearest roots first, then the nearest leaf among them.

A word's root is the mean of all its descriptors; its leaves are its elementary clusters. Both live
in the frozen PCA space (`projection.py`). A feature visits the words whose root lies within
`root_visit_ratio` of the nearest root's distance (at most `max_visited_words`, the nearest
first), and takes the word of the nearest leaf of those words.

The roots are searched by brute force (one float32 matrix product against all of them), not a
KD-tree: projected ORB descriptors spread their variance over all PCA axes, so a tree visits most of
its cells (docs/decisions.md). The leaves are then compared only within the visited words (a few
dozen per feature), so the cost grows with the number of words, not of leaves.

The three-sigma match rule is evaluated in the projected space too (see `match_limits`).
"""

from __future__ import annotations

import numpy as np

from keyplaces.vocab.projection import Projection

_BLOCK_BYTES = 2 << 20  # a block of features' distances to all roots stays in a core's L2 cache


def match_limits(
    word_projected_var: np.ndarray, noise_var: np.ndarray, min_std: float, match_sigma: float, match_dims: int
) -> np.ndarray:
    """(W, m) float32: how far a feature may lie from its word's projected mean along the first m PCA axes.

    The paper's rule: a feature fails to match when it does not fall within three standard
    deviations of its cluster in some dimension. Per raw ORB bit that test is meaningless (a bit
    is 0/1, its deviation is either p or 1-p, and 256 nearly independent tests almost always
    fail one: 2-3 % matched on KITTI). In the PCA axes the dimensions are decorrelated and each
    coordinate sums many bits, so a per-axis standard deviation describes a word's spread:

    - the variance along an axis is the predictive one, the word's spread (exact, from its
      leaves' projected scatter and means) plus the noise of one observation (`noise_var`, the
      pooled within-track variance per axis): a single-leaf word would otherwise claim its
      track's few observations as the whole of its appearance;
    - only the leading `match_dims` axes are tested: they carry the appearance structure, the
      trailing ones mostly per-descriptor noise. With m decorrelated 3-sigma tests a feature
      drawn from its word passes with probability about 0.9973**m (0.957 for m = 16), so a rate
      below 0.9 means many features are not explained by any word. On KITTI 06, with words
      learned from the first 30 frames: 0.92-0.95 on those frames, 0.87-0.89 on frames 35-50.
    - the floor `min_std` is the same as per raw dimension: the axes are orthonormal, so an
      isotropic noise floor keeps its variance under the projection.
    """
    m = min(match_dims, word_projected_var.shape[1])
    var = np.maximum(word_projected_var[:, :m], 0.0) + np.asarray(noise_var)[:m]
    return (match_sigma * np.maximum(np.sqrt(var), min_std)).astype(np.float32)


def leaf_match_limits(
    leaf_n: np.ndarray, noise_var: np.ndarray, min_std: float, match_sigma: float, match_dims: int
) -> np.ndarray:
    """(L, m) float32: how far a feature may lie from its nearest LEAF's projected mean along the first m axes.

    The paper's "three standard deviations of the closest cluster", with the closest cluster the
    nearest elementary cluster: a leaf is one landmark's track, so a new observation of that
    landmark scatters about the leaf's mean by the observation noise (`noise_var` (d,), pooled over
    all tracks: a track's own 2-5 observations estimate it far worse) plus the uncertainty of the
    mean itself, noise / n (leaf_n (L,) observations). Unlike a word's spread this does not grow
    when words merge, so the match rate keeps telling appearance the leaves explain from appearance
    they do not (`match_limits`' word rule saturates once words are broad).
    """
    m = min(match_dims, len(noise_var))
    n = np.maximum(np.asarray(leaf_n, dtype=np.float64), 1.0)
    var = np.asarray(noise_var, dtype=np.float64)[None, :m] * (1.0 + 1.0 / n[:, None])
    return (match_sigma * np.maximum(np.sqrt(var), min_std)).astype(np.float32)


class ForestIndex:
    """Read-only search structure over one version of the vocabulary.

    leaf_mean: (L, D) means of the leaves; leaf_word: (L,) int64 word of each leaf;
    word_mean: (W, D) root means; word_limit: (W, m) float32 match limits along the first m
    projected axes (`match_limits`); leaf_limit: None, or (L, m) float32 limits about each leaf
    (`leaf_match_limits`): a feature then matches when within the limits of its nearest leaf, and
    word_limit is unused; leaf_points: projection(leaf_mean) (L, d) float32 when already computed.
    """

    def __init__(
        self,
        projection: Projection,
        leaf_mean: np.ndarray,
        leaf_word: np.ndarray,
        word_mean: np.ndarray,
        word_limit: np.ndarray,
        root_visit_ratio: float,
        max_visited_words: int,
        leaf_limit: np.ndarray | None = None,
        leaf_points: np.ndarray | None = None,
    ):
        self.projection = projection
        n_words = len(word_mean)
        self.visit_sq_ratio = float(root_visit_ratio) ** 2
        self.max_visited = min(max_visited_words, n_words)
        order = np.argsort(leaf_word, kind="stable")
        self.leaf_ids = order.astype(np.int64)
        self.leaf_word = leaf_word[order].astype(np.int64)
        # Projected in the leaves' own order (a row's float32 product does not depend on the rows' order).
        self.leaf_points = (projection(leaf_mean) if leaf_points is None else np.asarray(leaf_points))[order]
        self.leaf_sqnorm = np.einsum("ij,ij->i", self.leaf_points, self.leaf_points)
        counts = np.bincount(self.leaf_word, minlength=n_words)
        self.word_leaf_count = counts.astype(np.int64)
        self.word_leaf_start = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        self.root_points = projection(word_mean)
        # [z, 1] @ root_affine = ||r||^2 - 2 z.r: the squared distance to each root, less ||z||^2.
        root_sqnorm = np.einsum("ij,ij->i", self.root_points, self.root_points)
        self.root_affine = np.ascontiguousarray(np.vstack([-2.0 * self.root_points.T, root_sqnorm[None, :]]))
        self.word_limit = np.asarray(word_limit, dtype=np.float32)
        self.match_dims = self.word_limit.shape[1]
        if len(self.word_limit) != n_words or self.match_dims > self.root_points.shape[1]:
            raise ValueError(f"word_limit of shape {self.word_limit.shape} does not fit {self.root_points.shape} roots")
        self.leaf_limit = None
        if leaf_limit is not None:
            self.leaf_limit = np.asarray(leaf_limit, dtype=np.float32)[order]
            self.match_dims = self.leaf_limit.shape[1]
            if len(self.leaf_limit) != len(order) or self.match_dims > self.root_points.shape[1]:
                raise ValueError(f"leaf_limit of shape {self.leaf_limit.shape} does not fit {len(order)} leaves")

    @property
    def n_words(self) -> int:
        return len(self.root_points)

    def _block_rows(self) -> int:
        """Features per block: the block's (rows, W) float32 distances fit `_BLOCK_BYTES`, in multiples of 64.

        Multiples of 64 also keep every row's float32 product the same as in one product over all
        rows: OpenBLAS's kernels handle a leftover of fewer rows than their unroll differently.
        """
        rows = _BLOCK_BYTES // (4 * max(self.n_words, 1))
        return max(64, rows // 64 * 64)

    def _visits(self, z: np.ndarray, every_feature: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The words each feature visits, for features z (N, d) float32.

        Returns (nearest root's word (N,) int64, and for the features that visit several words,
        or for all features with every_feature, (V,) int64 feature and word of every visit, grouped
        by feature, nearest root first).

        The squared distances (less ||z||^2) of a block of features to all roots are one float32
        product, the block small enough to stay in cache; the nearest root is the row's argmin, the
        next ones argmins again with the roots already taken set to infinity, as long as they are
        within the visit limit (ties go to the lower word id, as argmin does). For the few visits
        allowed this reads the block a few times instead of comparing every (feature, root) pair
        with the limit and gathering the hits (synthetic world, 3,093 roots, 1,500 features: 5.3
        against 7.2 ms, one thread).

        Exact alternatives measured and dropped (same vocabulary): a lower bound from the leading
        16 PCA axes plus the residual norms (Cauchy-Schwarz, one extra column of the product) leaves
        ~80 candidate roots per feature, and finding them is itself a pass over every pair; the
        product's cost is mostly writing the (N, W) block (0.75 ms of its 2.8 ms at 4 dims), so
        fewer dims buy little. A k-means grouping of the roots with triangle-inequality or
        Voronoi-hyperplane bounds searched 93-95 % of the roots (projected ORB has no structure
        at this scale: the nearest root is at 4.1, the median root at 7.5); probing the 8 nearest
        of 32 groups (25 % of the roots) still missed the nearest root for 3.4 % of features.
        Earlier: OpenCV's FLANN, BFMatcher and sklearn's ArgKmin were 8-25 ms.
        """
        n = len(z)
        nearest = np.empty(n, np.int64)
        visits = np.full((n, self.max_visited), -1, np.int64)
        augmented = np.empty((n, z.shape[1] + 1), np.float32)
        augmented[:, :-1] = z
        augmented[:, -1] = 1.0
        feature_sq = np.einsum("ij,ij->i", z, z)
        block_rows = self._block_rows()
        buffer = np.empty((min(n, block_rows), self.n_words), np.float32)
        for start in range(0, n, block_rows):
            stop = min(n, start + block_rows)
            sq = np.matmul(augmented[start:stop], self.root_affine, out=buffer[: stop - start])
            rows = np.arange(stop - start)
            best = sq.argmin(axis=1)
            nearest[start:stop] = best
            visits[start:stop, 0] = best
            if self.max_visited == 1:
                continue
            block_sq = feature_sq[start:stop]
            limit = self.visit_sq_ratio * (sq[rows, best] + block_sq) - block_sq + 1e-6
            open_rows, taken = rows, best
            for rank in range(1, self.max_visited):
                sq[open_rows, taken] = np.inf
                if 2 * len(open_rows) < len(rows):
                    following = sq[open_rows].argmin(axis=1)
                else:
                    following = sq.argmin(axis=1)[open_rows]
                within = sq[open_rows, following] <= limit[open_rows]
                open_rows, taken = open_rows[within], following[within]
                if not len(open_rows):
                    break
                visits[start + open_rows, rank] = taken
        if not every_feature:
            several = np.flatnonzero(visits[:, 1] >= 0) if self.max_visited > 1 else np.zeros(0, np.int64)
            visits = visits[several]
            feature_ids = several
        else:
            feature_ids = np.arange(n)
        visited = visits >= 0
        return nearest, np.repeat(feature_ids, visited.sum(axis=1)), visits[visited]

    def query(self, vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """vectors (N, D) float32 -> (leaf ids (N,) int64, word ids (N,) int64, matched (N,) bool).

        The word is the word of the nearest leaf among the visited words' leaves (a tie between
        leaves of two words goes to the word whose root is nearer). A feature that visits a single
        word takes it without comparing leaves (its nearest leaf is one of that word's); its leaf id
        is then the word's first leaf (leaf ids serve the "last seen" record of pruning, which is
        per word). With leaf limits, every feature's nearest leaf is found (the match is judged
        against it); the words are the same either way.
        """
        n = len(vectors)
        if n == 0:
            empty = np.zeros(0, np.int64)
            return empty, empty, np.zeros(0, bool)
        z = self.projection(vectors)
        words, feature_of_visit, word_of_visit = self._visits(z, every_feature=self.leaf_limit is not None)
        leaves = self.word_leaf_start[words]
        if len(feature_of_visit):  # grouped by feature (`_visits`)
            counts = self.word_leaf_count[word_of_visit]
            n_pairs = int(counts.sum())
            first_pair = np.cumsum(counts) - counts
            pair_leaf = np.repeat(self.word_leaf_start[word_of_visit] - first_pair, counts) + np.arange(n_pairs)
            pair_z = np.take(z, np.repeat(feature_of_visit, counts), axis=0)
            dist = self.leaf_sqnorm[pair_leaf] - 2.0 * np.einsum(
                "ij,ij->i", pair_z, np.take(self.leaf_points, pair_leaf, axis=0)
            )
            # Pairs are grouped by feature: a segmented argmin.
            first_visit = np.flatnonzero(np.r_[True, feature_of_visit[1:] != feature_of_visit[:-1]])
            features = feature_of_visit[first_visit]
            seg_len = np.add.reduceat(counts, first_visit)
            starts = np.cumsum(seg_len) - seg_len
            at_min = np.flatnonzero(dist <= np.repeat(np.minimum.reduceat(dist, starts), seg_len))
            best = pair_leaf[at_min[np.searchsorted(at_min, starts)]]  # each segment's first pair at its minimum
            leaves[features] = best
            words[features] = self.leaf_word[best]
        m = self.match_dims
        if self.leaf_limit is None:
            matched = np.all(np.abs(z[:, :m] - self.root_points[words, :m]) <= self.word_limit[words], axis=1)
        else:
            matched = np.all(np.abs(z[:, :m] - self.leaf_points[leaves, :m]) <= self.leaf_limit[leaves], axis=1)
        return self.leaf_ids[leaves], words, matched

    def nbytes(self) -> int:
        arrays = (
            self.leaf_ids, self.leaf_word, self.leaf_points, self.leaf_sqnorm, self.word_leaf_count,
            self.word_leaf_start, self.root_points, self.root_affine, self.word_limit,
        )
        leaf_limit_bytes = 0 if self.leaf_limit is None else self.leaf_limit.nbytes
        return sum(a.nbytes for a in arrays) + leaf_limit_bytes + self.projection.nbytes()

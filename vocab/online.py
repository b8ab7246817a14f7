"""The Online Visual Vocabulary: words learned from the robot's own feature tracks, as it goes.

Each feature track becomes an elementary cluster (a leaf). An update adds the tracks gathered since
the last one, prunes idle tiny words, and merges words while the local Fisher criterion of their
neighbourhood grows and their separation stays within match_sigma noise standard deviations
(`merging.py`); leaves stay under the word they joined, so words only ever merge and old bags of
words map exactly onto new ones through Γ (`keyplaces.core.types.VocabularyUpdate`). Frames are indexed
top down (`index.py`); when the share of matched features over recent frames falls below
`match_rate_threshold`, the vocabulary updates itself.

Word ids are 0..n_words-1 within a version, ordered by their first leaf; leaves are kept in arrival
order, each batch sorted by content, so the words do not depend on the order of tracks in a batch.
"""

from __future__ import annotations

import logging
from collections import deque

import numpy as np
import scipy.sparse as sp

from keyplaces.core.types import FeatureTrack, VocabularyUpdate
from keyplaces.vocab.bow import counts_vector
from keyplaces.vocab.clusters import ClusterStats, GrowingStats, group_stats
from keyplaces.vocab.descriptors import VECTOR_DIMS, check_kind, descriptor_vectors
from keyplaces.vocab.fisher import FisherCriterion
from keyplaces.vocab.index import ForestIndex, leaf_match_limits, match_limits
from keyplaces.vocab.merging import agglomerate
from keyplaces.vocab.projection import Projection

logger = logging.getLogger(__name__)

PENDING_DTYPE = {"orb": np.uint8, "sift": np.float32}
_SHARE_STEPS = 256.0
MATCH_REFERENCES = ("word", "leaf")


def projected_scatter(projection: Projection, observations: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """(T, d) float64: per-axis scatter sum((z_i - mean z)**2) of each track's projected descriptors.

    observations: (M, D) float32, the T tracks' descriptor vectors one track after the other;
    lengths: (T,) int64 their numbers of descriptors (all >= 1, summing to M).
    """
    if not len(lengths):
        return np.zeros((0, projection.dims))
    z = projection(observations).astype(np.float64)
    starts = np.cumsum(lengths) - lengths
    mean = np.add.reduceat(z, starts, axis=0) / lengths[:, None]
    return np.add.reduceat((z - np.repeat(mean, lengths, axis=0)) ** 2, starts, axis=0)


def canonical_order(mean: np.ndarray, n: np.ndarray, leading: int = 8) -> np.ndarray:
    """(K,) int64: the order of rows of mean (K, D) by their values, column 0 first, ties by n (K,).

    The same as np.lexsort over all D columns and n, in less time: the leading columns order
    almost every row; only runs of rows equal in those are sorted on the rest.
    """
    dim = mean.shape[1]
    if dim <= leading:
        return np.lexsort([n] + [mean[:, d] for d in range(dim - 1, -1, -1)])
    order = np.lexsort([mean[:, d] for d in range(leading - 1, -1, -1)])
    head = mean[order, :leading]
    tied_next = np.all(head[1:] == head[:-1], axis=1)
    if not tied_next.any():
        return order
    run_id = np.cumsum(np.r_[True, ~tied_next]) - 1
    tied = np.flatnonzero(np.bincount(run_id)[run_id] > 1)  # positions in runs of more than one row
    rows = order[tied]
    rest = [n[rows]] + [mean[rows, d] for d in range(dim - 1, leading - 1, -1)] + [run_id[tied]]
    order[tied] = rows[np.lexsort(rest)]
    return order


class OnlineVocabulary:
    """A self-updating forest of visual words over ORB (bits) or SIFT descriptor vectors.

    Build it with `keyplaces.vocab.build_vocabulary(config, kind, seed)`; the constructor takes the
    resolved options explicitly (see `VocabularyConfig` for their meaning; `min_std` is the floor for
    this descriptor kind).
    """

    def __init__(
        self,
        descriptor_kind: str,
        *,
        seed: int,
        projection_dims: int,
        merge_neighbours: int,
        root_visit_ratio: float,
        max_visited_words: int,
        match_sigma: float,
        match_dims: int,
        min_std: float,
        match_rate_threshold: float,
        match_window_frames: int,
        min_frames_between_updates: int,
        min_tracks_per_update: int,
        max_pending_tracks: int,
        min_track_length: int,
        prune_idle_updates: int,
        prune_max_observations: int,
        auto_update: bool,
        max_pca_samples: int,
        gamma_transitions: bool = False,
        match_reference: str = "word",
    ):
        self.descriptor_kind = check_kind(descriptor_kind)
        self.seed = seed
        self.projection_dims = projection_dims
        self.merge_neighbours = merge_neighbours
        self.root_visit_ratio = root_visit_ratio
        self.max_visited_words = max_visited_words
        self.match_sigma = match_sigma
        self.match_dims = match_dims
        self.min_std = min_std
        self.match_rate_threshold = match_rate_threshold
        self.match_window_frames = match_window_frames
        self.min_frames_between_updates = min_frames_between_updates
        self.min_tracks_per_update = min_tracks_per_update
        self.max_pending_tracks = max_pending_tracks
        self.min_track_length = min_track_length
        self.prune_idle_updates = prune_idle_updates
        self.prune_max_observations = prune_max_observations
        self.auto_update = auto_update
        self.max_pca_samples = max_pca_samples
        self.gamma_transitions = gamma_transitions
        if match_reference not in MATCH_REFERENCES:
            raise ValueError(f"match_reference {match_reference!r} is unknown: expected one of {MATCH_REFERENCES}")
        self.match_reference = match_reference

        dim = VECTOR_DIMS[descriptor_kind]
        self.dim = dim
        self.version_ = 0
        self.leaves_ = ClusterStats.empty(dim)
        self.leaf_word_ = np.zeros(0, np.int64)
        self.leaf_born_ = np.zeros(0, np.int64)
        self.leaf_last_hit_ = np.zeros(0, np.int64)
        self.leaf_projected_m2_ = np.zeros((0, 0))
        self.words_ = ClusterStats.empty(dim)
        self.criterion_ = FisherCriterion(dim)
        self.projection_: Projection | None = None
        self.index_: ForestIndex | None = None
        self.pending_: list[np.ndarray] = []
        self.word_hits_ = np.zeros(0, np.int64)
        self.last_update_: VocabularyUpdate | None = None
        self.update_pending_ = False
        self.frames_since_update_ = 0
        self.match_rate_history_: list[float] = []
        self._window: deque[tuple[int, int]] = deque(maxlen=match_window_frames)

    # ----------------------------------------------------------------- properties
    @property
    def leaves_(self) -> ClusterStats:
        """The elementary clusters (L leaves), in arrival order."""
        return self._leaf_store.view()

    @leaves_.setter
    def leaves_(self, stats: ClusterStats) -> None:
        self._leaf_store = GrowingStats(stats)

    def params(self) -> dict:
        names = (
            "seed projection_dims merge_neighbours root_visit_ratio max_visited_words match_sigma match_dims "
            "min_std match_rate_threshold match_window_frames min_frames_between_updates min_tracks_per_update "
            "max_pending_tracks "
            "min_track_length prune_idle_updates prune_max_observations auto_update max_pca_samples gamma_transitions "
            "match_reference"
        ).split()
        return {"descriptor_kind": self.descriptor_kind, **{name: getattr(self, name) for name in names}}

    @property
    def n_words(self) -> int:
        return len(self.words_)

    @property
    def n_leaves(self) -> int:
        return len(self.leaves_)

    @property
    def version(self) -> int:
        """0 before the first batch of tracks; +1 at every update."""
        return self.version_

    @property
    def match_rate_history(self) -> np.ndarray:
        """(frames,) float64: the match success rate over the recent window, after each indexed frame."""
        return np.asarray(self.match_rate_history_, dtype=np.float64)

    @property
    def n_pending_tracks(self) -> int:
        return len(self.pending_)

    def memory_bytes(self) -> int:
        """Bytes of every array the vocabulary holds (leaves, words, search index, gathered tracks)."""
        total = self._leaf_store.nbytes() + self.words_.nbytes()
        total += self.leaf_word_.nbytes + self.leaf_born_.nbytes + self.leaf_last_hit_.nbytes
        total += self.leaf_projected_m2_.nbytes + self.word_hits_.nbytes
        total += self.criterion_.centroid_.nbytes + sum(p.nbytes for p in self.pending_)
        if self.index_ is not None:
            total += self.index_.nbytes()
        return int(total)

    # ----------------------------------------------------------------- learning
    def add_tracks(self, tracks: list[FeatureTrack]) -> OnlineVocabulary:
        """Gather ended feature tracks (descriptors (n, D) each); the first batch builds the vocabulary."""
        for track in tracks:
            if len(track.descriptors) < self.min_track_length:
                continue
            what = f"track {track.landmark_id} descriptors"
            descriptor_vectors(track.descriptors, self.descriptor_kind, what)  # checks kind, shape and dtype
            # Kept as given (32 bytes per ORB descriptor, not 256 unpacked floats) until the update.
            self.pending_.append(np.array(track.descriptors, dtype=PENDING_DTYPE[self.descriptor_kind]))
        if len(self.pending_) > self.max_pending_tracks:
            del self.pending_[: len(self.pending_) - self.max_pending_tracks]
        if self.version_ == 0 and len(self.pending_) >= 2:
            self.update()
        return self

    def update(self) -> VocabularyUpdate | None:
        """Add the gathered tracks, prune, merge; returns the update (Γ), or None if nothing changed."""
        pruned = self._words_to_prune()
        if not self.pending_ and not pruned.any():
            return None
        if self.version_ == 0 and len(self.pending_) < 2:
            return None
        # One conversion of all gathered descriptors (checked as they were gathered), split into tracks.
        lengths = np.array([len(p) for p in self.pending_], dtype=np.int64)
        observations = np.zeros((0, self.dim), np.float32)
        if self.pending_:
            observations = descriptor_vectors(np.concatenate(self.pending_), self.descriptor_kind)
        gathered = np.split(observations, np.cumsum(lengths)[:-1]) if self.pending_ else []
        old_index, old_hits = self.index_, self.word_hits_
        new = ClusterStats.from_groups(gathered) if gathered else ClusterStats.empty(self.dim)
        if self.projection_ is None:
            self.projection_ = Projection.fit(new.mean, self.projection_dims, self.max_pca_samples, self.seed)
        new_projected_m2 = projected_scatter(self.projection_, observations, lengths)
        self.pending_ = []
        canonical = canonical_order(new.mean, new.n)
        new, new_projected_m2 = new.take(canonical), new_projected_m2[canonical]

        n_old = self.n_words
        for w in np.flatnonzero(pruned):
            self.criterion_.remove(self.words_.n[w], self.words_.mean[w], self.words_.m2[w].sum())
        kept = np.flatnonzero(~pruned)
        working = self.words_.take_concat(~pruned, new)
        self.criterion_.add(new.n, new.mean, new.m2.sum(axis=1))
        old_noise = np.bincount(self.leaf_word_, weights=self.leaves_.m2.sum(axis=1), minlength=n_old)
        old_leaves = np.bincount(self.leaf_word_, minlength=n_old).astype(np.float64)
        merged, parent = agglomerate(
            working, self.criterion_, self.projection_, self.merge_neighbours,
            max_noise_ratio=self.match_sigma**2,
            noise=np.concatenate([old_noise[kept], new.m2.sum(axis=1)]),
            leaves=np.concatenate([old_leaves[kept], np.ones(len(new))]),
            active=np.r_[np.zeros(len(kept), bool), np.ones(len(new), bool)],
        )
        roots = np.flatnonzero(parent == np.arange(len(parent)))
        new_id = np.searchsorted(roots, parent)

        old_to_working = np.full(n_old, -1, np.int64)
        old_to_working[kept] = np.arange(len(kept))
        keep_leaf = ~pruned[self.leaf_word_] if n_old else np.zeros(0, bool)
        self.version_ += 1
        self._leaf_store.keep_and_append(keep_leaf, new)
        self.leaf_word_ = np.concatenate(
            [new_id[old_to_working[self.leaf_word_[keep_leaf]]], new_id[len(kept) + np.arange(len(new))]]
        )
        self.leaf_born_ = np.concatenate([self.leaf_born_[keep_leaf], np.full(len(new), self.version_)])
        self.leaf_last_hit_ = np.concatenate([self.leaf_last_hit_[keep_leaf], np.full(len(new), self.version_)])
        old_projected_m2 = self.leaf_projected_m2_[keep_leaf] if n_old else np.zeros((0, self.projection_.dims))
        self.leaf_projected_m2_ = np.concatenate([old_projected_m2, new_projected_m2])
        self.words_ = merged.take(roots)
        merged_into = np.full(n_old, -1, np.int64)
        merged_into[kept] = new_id[np.arange(len(kept))]
        self._build_index()
        gamma = self._gamma(merged_into, old_index, old_hits, observations)
        self.word_hits_ = np.zeros(self.n_words, np.int64)
        self.last_update_ = VocabularyUpdate(self.version_, gamma, n_old, self.n_words)
        self.frames_since_update_ = 0
        self.update_pending_ = False
        self._window.clear()
        logger.info(
            "vocabulary v%d: +%d leaves, -%d words pruned, %d -> %d words (Q=%.3f)",
            self.version_, len(new), int(pruned.sum()), n_old, self.n_words, self.criterion_.q,
        )
        return self.last_update_

    def _gamma(self, merged_into: np.ndarray, old_index: ForestIndex | None, old_hits: np.ndarray,
               observations: np.ndarray) -> sp.csr_matrix:
        """^pΓ_{p-1} (n_words, n_old) CSR: old word i goes to merged_into[i] (-1: pruned, an empty column),
        less the share of its mass that moves to the words of the new leaves.

        Why a share moves: the frames indexed since the last update saw the landmarks whose tracks
        this update learns, before those landmarks had leaves, so their features went to the nearest
        old words; re-quantised now, they would go to the new words. The gathered observations
        (`observations` (M, D) float32, the very descriptors of those features) are quantised with
        the old index and with the new one: of old word i's mass, the share
        count(i -> j) / max(hits_i, count(i -> *)) goes to new word j, where hits_i counts the
        features index_frame put into i since the last update (the mass the frames since then hold
        in i; at most min(hits_i, count(i -> *)) of it were observations of this update; nothing
        moves from a word no frame used). Merges alone keep a bag's mass where it was; this moves,
        in expectation over the frames since the last update, what re-quantising them would move.
        Older bags are moved by the same share (Γ is one matrix for all bags).
        With gamma_transitions off, Γ is the merge map alone.
        """
        n_old = len(merged_into)
        kept = np.flatnonzero(merged_into >= 0)
        rows, cols, values = merged_into[kept], kept, np.ones(len(kept))
        if self.gamma_transitions and old_index is not None and len(observations) and len(kept):
            _, old_words, _ = old_index.query(observations)
            _, new_words, _ = self.index_.query(observations)
            seen = np.bincount(old_words, minlength=n_old).astype(np.float64)
            hits = old_hits.astype(np.float64) if len(old_hits) == n_old else np.zeros(n_old)
            # Of word i's hits, at most min(hits_i, seen_i) were observations of this update.
            held = np.divide(np.minimum(hits, seen), hits * seen, out=np.zeros(n_old), where=hits * seen > 0)
            moves = (merged_into[old_words] >= 0) & (new_words != merged_into[old_words])
            pairs, counts = np.unique(np.stack([new_words[moves], old_words[moves]]), axis=1, return_counts=True)
            # Shares are rounded down to multiples of 1/256: sums of such values are exact in float64 in any
            # order, so bags mapped and added up in a different grouping (a resumed run) stay bit-identical.
            share = np.floor(counts * held[pairs[1]] * _SHARE_STEPS) / _SHARE_STEPS  # floor: columns stay <= 1
            pairs, share = pairs[:, share > 0], share[share > 0]
            moved = np.bincount(pairs[1], weights=share, minlength=n_old)
            values = 1.0 - moved[kept]
            rows, cols, values = np.r_[rows, pairs[0]], np.r_[cols, pairs[1]], np.r_[values, share]
        return sp.csr_matrix((values, (rows, cols)), shape=(self.n_words, n_old))

    def _words_to_prune(self) -> np.ndarray:
        """(n_words,) bool: words of few descriptors none of whose leaves was hit for prune_idle_updates."""
        if self.n_words == 0:
            return np.zeros(0, bool)
        horizon = self.version_ - self.prune_idle_updates
        last_hit = np.full(self.n_words, -1, np.int64)
        np.maximum.at(last_hit, self.leaf_word_, self.leaf_last_hit_)
        small = self.words_.n <= self.prune_max_observations
        pruned = small & (last_hit <= horizon)
        if pruned.all():
            pruned[:] = False
        return pruned

    def word_projected_variance(self, leaf_points: np.ndarray | None = None) -> np.ndarray:
        """(n_words, d) float64: each word's variance along the PCA axes (exact, from its leaves).

        leaf_points: the leaves' projected means (L, d) float32, when the caller has them already.
        """
        if leaf_points is None:
            leaf_points = self.projection_(self.leaves_.mean)
        projected = ClusterStats(self.leaves_.n, leaf_points.astype(np.float64), self.leaf_projected_m2_)
        return group_stats(projected, self.leaf_word_, self.n_words).variance()

    def observation_noise_variance(self) -> np.ndarray:
        """(d,) float64: the variance of one observation about its track's mean, per PCA axis (pooled)."""
        dof = max(float((self.leaves_.n - 1).sum()), 1.0)
        return self.leaf_projected_m2_.sum(axis=0) / dof

    def _build_index(self) -> None:
        noise = self.observation_noise_variance()
        leaf_points = self.projection_(self.leaves_.mean)  # once: the index and the limits both need them
        limits = match_limits(self.word_projected_variance(leaf_points), noise, self.min_std, self.match_sigma,
                              self.match_dims)
        leaf_limits = None
        if self.match_reference == "leaf":
            leaf_limits = leaf_match_limits(self.leaves_.n, noise, self.min_std, self.match_sigma, self.match_dims)
        self.index_ = ForestIndex(
            self.projection_, self.leaves_.mean, self.leaf_word_, self.words_.mean, limits,
            self.root_visit_ratio, self.max_visited_words, leaf_limits, leaf_points=leaf_points,
        )

    # ----------------------------------------------------------------- indexing
    def quantize(self, descriptors: np.ndarray, return_matched: bool = False):
        """Word of the nearest leaf of each feature: (N,) int64 (all -1 while the vocabulary is empty).

        With return_matched, also (N,) bool: the feature is within match_sigma std of its word.
        """
        vectors = descriptor_vectors(descriptors, self.descriptor_kind)
        if self.index_ is None:
            words, matched = np.full(len(vectors), -1, np.int64), np.zeros(len(vectors), bool)
        else:
            _, words, matched = self.index_.query(vectors)
        return (words, matched) if return_matched else words

    def bag_of_words(self, descriptors: np.ndarray) -> sp.csr_matrix:
        """(1, n_words) float64 CSR word counts of one frame (no weighting)."""
        return counts_vector(self.quantize(descriptors), self.n_words)

    def index_frame(self, descriptors: np.ndarray) -> tuple[sp.csr_matrix, VocabularyUpdate | None]:
        """Index one frame: (its bag of words, the update it triggered or None).

        The bag is (1, n_words) float64 CSR counts in the vocabulary version current after the call
        (when the frame triggered an update, its bag was mapped through that update's Γ).
        """
        vectors = descriptor_vectors(descriptors, self.descriptor_kind)
        if self.index_ is None:
            self.match_rate_history_.append(float("nan"))
            return sp.csr_matrix((1, 0)), None
        leaves, words, matched = self.index_.query(vectors)
        self.leaf_last_hit_[leaves] = self.version_
        self.word_hits_ += np.bincount(words, minlength=self.n_words)
        bow = counts_vector(words, self.n_words)
        self._window.append((int(matched.sum()), len(matched)))
        n_seen = sum(t for _, t in self._window)
        rate = sum(m for m, _ in self._window) / n_seen if n_seen else float("nan")
        self.match_rate_history_.append(rate)
        self.frames_since_update_ += 1
        triggered = (
            n_seen > 0
            and rate < self.match_rate_threshold
            and self.frames_since_update_ >= self.min_frames_between_updates
            and len(self.pending_) >= self.min_tracks_per_update
        )
        if not triggered:
            return bow, None
        if not self.auto_update:
            self.update_pending_ = True
            return bow, None
        update = self.update()
        if update is not None:
            bow = sp.csr_matrix(update.gamma @ bow.T).T.tocsr()
        return bow, update

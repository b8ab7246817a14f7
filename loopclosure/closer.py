"""Loop closure between key-places: the key-place map, candidate retrieval, verification, factors.

When places/ selects a key-place, `LoopCloser.close` retrieves earlier key-places by the cosine
similarity of their tf-idf weighted bags of words (the most recent ones excluded), verifies the
best candidates geometrically between their representative keyframes, gates each verified loop
by its innovation against the current graph, adds it as a robust factor, re-optimises, and
removes loops whose residual shows they fight the rest of the graph. A check whose pose is too
loosely fixed for a factor but agrees with the graph still makes the two key-places one place
(`LoopCandidate.same_place`, which joins their place groups). Every candidate, accepted or not,
is recorded for `loops.json`.

A key-place without 3D points (its representative frame had no pose, or mono before its
initialisation) is checked by two-view geometry instead (`TwoViewVerifier`): a pair it accepts is
a same-place link, never a loop factor, as it measures no pose.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import scipy.sparse as sp

from keyplaces.core.types import Calibration
from keyplaces.loopclosure.config import LoopClosureConfig, get_two_view_verifier, get_verifier
from keyplaces.loopclosure.posegraph import PoseGraph, SparsePoseGraph
from keyplaces.loopclosure.verification import (INCONSISTENT_WITH_GRAPH, NOT_A_GRAPH_NODE, REMOVED_AFTER_OPTIMISATION,
                                                TOO_FEW_FEATURES, WEAK_GEOMETRY, KeyframeData, LoopVerifier,
                                                TwoViewVerifier)

log = logging.getLogger(__name__)


@dataclass
class KeyPlaceEntry:
    """What the map keeps of one key-place.

    node_id: its pose-graph node (the representative keyframe's id; a negative id, in no graph, for a
    representative frame without a pose, keyplaces.mapping.system.appearance_keyframe_id). frame_id: the representative
    frame. keyframe: the representative keyframe's features and 3D points. bag: (1, n_words)
    float64 CSR word counts of the representative keyframe's descriptors in the vocabulary's
    current version (`KeyPlaceMap.requantise` re-indexes them at every vocabulary update).
    """

    keyplace_id: int
    node_id: int
    frame_id: int
    keyframe: KeyframeData
    bag: sp.csr_matrix

    @property
    def keyframe_frame(self) -> int:
        """The frame of the representative keyframe (the representative frame when unknown)."""
        return self.keyframe.frame_id if self.keyframe.frame_id >= 0 else self.frame_id

    @property
    def nbytes(self) -> int:
        return self.keyframe.nbytes + self.bag.data.nbytes + self.bag.indices.nbytes + self.bag.indptr.nbytes


@dataclass
class LoopCandidate:
    """One retrieved candidate and what became of it (a row of loops.json).

    query_frame, candidate_frame: the frames of the two key-places' representative keyframes, the
    views that were matched. T_candidate_query: (4, 4) the verified pose of the query keyframe in
    the candidate keyframe's frame, None when the geometric check found none. translation_sigma_m:
    how well the check's inliers fix that pose's translation (`Verification.translation_sigma_m`),
    None when it got no pose that far. chi2: the pose's innovation against the graph's estimate;
    residual_chi2: the loop factor's residual when optimisation removed it. reason: "accepted" or a
    fixed category (keyplaces.loopclosure.verification), the figures behind it in their own fields.
    same_place: the two key-places are verified views of one place, which joins their place
    groups: an accepted loop, or a check whose pose its inliers fix too loosely for a loop factor
    (WEAK_GEOMETRY) but which agrees with the graph within the innovation gate, or a two-view check
    of a key-place without 3D points (reason SAME_PLACE_TWO_VIEW, never accepted). On the 5-area world
    every such pose was within 0.9 m of the ground truth (48 of 48 over five worlds); as factors
    they would have bent the graph, as place links they close the revisits the bound turns away.
    """

    query_keyplace: int
    candidate_keyplace: int
    query_frame: int
    candidate_frame: int
    similarity: float
    n_matches: int = 0
    n_inliers: int = 0
    accepted: bool = False
    reason: str = ""
    chi2: float | None = None
    residual_chi2: float | None = None
    translation_sigma_m: float | None = None
    T_candidate_query: np.ndarray | None = None
    same_place: bool = False

    def to_json(self) -> dict:
        out = asdict(self)
        if self.T_candidate_query is not None:
            out["T_candidate_query"] = self.T_candidate_query.tolist()
        return out


class KeyPlaceMap:
    """The sparse map: key-place entries, and bag-of-words similarity over them."""

    def __init__(self) -> None:
        self.entries: list[KeyPlaceEntry] = []

    def __len__(self) -> int:
        return len(self.entries)

    def add(self, entry: KeyPlaceEntry) -> None:
        self.entries.append(entry)

    def requantise(self, bag_of_words: Callable[[np.ndarray], sp.csr_matrix]) -> None:
        """Re-index every entry's representative descriptors with the current vocabulary.

        Exact where carrying the old bags through Γ is not: a bag indexed by an early, coarse
        vocabulary keeps only the coarse words' successors, so it would never resemble a bag of
        the same place indexed by the grown vocabulary.
        """
        for entry in self.entries:
            entry.bag = sp.csr_matrix(bag_of_words(entry.keyframe.descriptors), dtype=np.float64)

    def similarities(self, bag: sp.csr_matrix, upto: int | None = None) -> np.ndarray:
        """(n,) cosine similarity of tf-idf vectors of `bag` against the first `upto` entries.

        The idf is the map's own, smoothed: log((1 + n) / (1 + df)) + 1 over the n stored
        key-places and the query, so words common to every place weigh least but a map of one
        place still compares.
        """
        entries = self.entries[:upto]
        if not entries:
            return np.zeros(0)
        n_words = max(bag.shape[1], max(e.bag.shape[1] for e in entries))
        stacked = sp.vstack([_with_width(e.bag, n_words) for e in entries] + [_with_width(bag, n_words)],
                            format="csr")
        df = np.bincount(stacked.indices, minlength=n_words)
        idf = np.log((1.0 + stacked.shape[0]) / (1.0 + df)) + 1.0
        weighted = sp.csr_matrix(stacked.multiply(idf[None, :]))
        norms = np.sqrt(np.asarray(weighted.multiply(weighted).sum(axis=1)).ravel())
        norms[norms == 0] = 1.0
        weighted = sp.csr_matrix(weighted.multiply(1.0 / norms[:, None]))
        return np.asarray((weighted[:-1] @ weighted[-1].T).todense()).ravel()

    def memory_bytes(self) -> int:
        return sum(e.nbytes for e in self.entries)


def _with_width(bag: sp.spmatrix, n_words: int) -> sp.csr_matrix:
    bag = sp.csr_matrix(bag)
    if bag.shape[1] == n_words:
        return bag
    if bag.shape[1] > n_words:
        raise ValueError(f"bag has {bag.shape[1]} words, more than the {n_words} expected")
    return sp.csr_matrix((bag.data, bag.indices, bag.indptr), shape=(bag.shape[0], n_words))


class LoopCloser:
    """Retrieval, verification and the consistency checks that keep a false loop out of the graph.

    top_k: candidates verified per query; similarity_threshold: minimum cosine similarity;
    excluded_recent: the most recent key-places never taken as candidates; robust_kernel,
    robust_k: the loop factor's noise model; innovation_chi2: a verified loop whose innovation
    against the current estimate exceeds this is rejected before it is added; residual_chi2: a
    loop whose residual exceeds this after optimisation is removed again. two_view: the check of a
    pair where either key-place has no pose-graph node, or the candidate too few 3D points for
    `verifier` (None: such pairs are not checked).
    """

    def __init__(self, verifier: LoopVerifier, calibration: Calibration, top_k: int = 3,
                 similarity_threshold: float = 0.1, excluded_recent: int = 3, robust_kernel: str = "huber",
                 robust_k: float = 1.345, innovation_chi2: float = 400.0, residual_chi2: float = 16.81,
                 max_extra_iterations: int = 50, two_view: TwoViewVerifier | None = None):
        self.verifier = verifier
        self.two_view = two_view
        self.calibration = calibration
        self.top_k = top_k
        self.similarity_threshold = similarity_threshold
        self.excluded_recent = excluded_recent
        self.robust_kernel = robust_kernel
        self.robust_k = robust_k
        self.innovation_chi2 = innovation_chi2
        self.residual_chi2 = residual_chi2
        self.max_extra_iterations = max_extra_iterations
        self.map = KeyPlaceMap()
        self.candidates_: list[LoopCandidate] = []
        self._loop_factors: dict[int, LoopCandidate] = {}

    def close(self, entry: KeyPlaceEntry, graph: PoseGraph | SparsePoseGraph) -> list[LoopCandidate]:
        """Look for loops from `entry` to earlier key-places, add the verified ones, then store it."""
        pose_graph = graph.graph if isinstance(graph, SparsePoseGraph) else graph
        upto = max(len(self.map) - self.excluded_recent, 0)
        scores = self.map.similarities(entry.bag, upto)
        order = np.argsort(-scores, kind="stable")[: self.top_k]
        results = []
        added = False
        for i in order:
            if scores[i] < self.similarity_threshold:
                break
            other = self.map.entries[int(i)]
            candidate = LoopCandidate(entry.keyplace_id, other.keyplace_id, entry.keyframe_frame,
                                      other.keyframe_frame, float(scores[i]))
            results.append(candidate)
            metric = other.node_id in pose_graph and entry.node_id in pose_graph
            if not (metric and self._has_points(other.keyframe)):
                if self.two_view is not None:
                    self._link_by_two_view(candidate, entry, other)
                else:
                    candidate.reason = NOT_A_GRAPH_NODE if not metric else TOO_FEW_FEATURES
                continue
            check = self.verifier.verify(entry.keyframe, other.keyframe, self.calibration)
            candidate.n_matches, candidate.n_inliers = check.n_matches, check.n_inliers
            if np.isfinite(check.translation_sigma_m):
                candidate.translation_sigma_m = float(check.translation_sigma_m)
            candidate.T_candidate_query = check.T_candidate_query
            if check.T_candidate_query is not None:
                pose_graph.update()
                candidate.chi2 = pose_graph.loop_innovation_chi2(other.node_id, entry.node_id,
                                                                 check.T_candidate_query, check.covariance)
            if not check.accepted:
                candidate.reason = check.reason
                candidate.same_place = (check.reason == WEAK_GEOMETRY and candidate.chi2 is not None
                                        and candidate.chi2 <= self.innovation_chi2)
                continue
            if candidate.chi2 > self.innovation_chi2:
                candidate.reason = INCONSISTENT_WITH_GRAPH
                continue
            factor = pose_graph.add_loop(other.node_id, entry.node_id, check.T_candidate_query, check.covariance,
                                         robust=self.robust_kernel, k=self.robust_k)
            self._loop_factors[factor] = candidate
            candidate.accepted, candidate.same_place, candidate.reason = True, True, "accepted"
            added = True
        if added:
            for removed in pose_graph.prune_inconsistent_loops(self.residual_chi2, self.max_extra_iterations):
                rejected = self._loop_factors.pop(removed.factor_id)
                rejected.accepted = rejected.same_place = False
                rejected.reason, rejected.residual_chi2 = REMOVED_AFTER_OPTIMISATION, float(removed.chi2)
        self.map.add(entry)
        self.candidates_.extend(results)
        for c in results:
            log.info("loop %d->%d sim %.2f inliers %d: %s", c.query_keyplace, c.candidate_keyplace,
                     c.similarity, c.n_inliers, c.reason)
        return results


    def _has_points(self, keyframe: KeyframeData) -> bool:
        """Enough 3D points for the metric check (`LoopVerifier.min_inliers`)."""
        points = keyframe.points_c
        usable = np.isfinite(points).all(axis=1) & (points[:, 2] > 0)
        return int(np.count_nonzero(usable)) >= self.verifier.min_inliers

    def _link_by_two_view(self, candidate: LoopCandidate, entry: KeyPlaceEntry, other: KeyPlaceEntry) -> None:
        check = self.two_view.verify(entry.keyframe, other.keyframe, self.calibration)
        candidate.n_matches, candidate.n_inliers = check.n_matches, check.n_inliers
        candidate.reason = check.reason
        candidate.same_place = check.accepted


def get_loop_closer(config: LoopClosureConfig, calibration: Calibration) -> LoopCloser:
    return LoopCloser(
        get_verifier(config), calibration, top_k=config.top_k_candidates,
        similarity_threshold=config.similarity_threshold, excluded_recent=config.excluded_recent_keyplaces,
        robust_kernel=config.robust_kernel, robust_k=config.robust_k,
        innovation_chi2=config.innovation_chi2_threshold, residual_chi2=config.residual_chi2_threshold,
        max_extra_iterations=config.max_extra_iterations, two_view=get_two_view_verifier(config),
    )

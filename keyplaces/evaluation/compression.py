"""Map compression (the paper's Fig. 3): place recognition against a map of key-places and against
maps of other frames, on the same queries, and what each map costs in memory.

A map is a list of entries; each entry has a bag of words (word counts), the frame where it sits
(its loop-closure data: keypoints, descriptors, 3D points) and the frames it stands for (a
key-place or a segment: its member frames; a single frame: itself). A query frame claims its most
similar entry (tf-idf cosine, idf over the map's entries) among the entries whose frames all lie
at least `min_gap_frames` before it. The claim is correct when one of the entry's frames (or, for
a map judged at its entry frames, the entry frame) shows the query's place: by ground-truth poses
(`PoseTruth`: within a distance and an angle between the optical axes) or by labelled pairs
(`PairTruth`). Every map answers the same queries, and the recall of every map has the same
denominator: the queries with a correct frame among all frames.

The maps of a run (`run_maps`): all frames; the front end's keyframes (what ORB-SLAM's keyframe
database holds); the key-places with their members' summed bags, judged by any member and at the
representative frame; as many keyframes at fixed intervals; and as many fixed-length segments at
fixed intervals, each as long as the key-places are on average, with the same summed bags, judged
by any member and at the entry frame (the baseline that shows what discovering the places buys).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from keyplaces.evaluation.errors import EvaluationError
from keyplaces.evaluation.frame_words import FrameWords
from keyplaces.evaluation.precision_recall import PrecisionRecall, precision_recall
from keyplaces.vocab.bow import document_frequencies, idf_weights, tfidf

QUERY_CHUNK = 512  # queries scored at once: bounds the (chunk, entries) similarity and match matrices
FEW_REVISITS = 20  # fewer revisiting queries than this: the curves rest on few points, and the output says so


@dataclass
class PlaceMap:
    """counts: (K, W) float64 CSR word counts per entry. frames: (K,) int64 the frame each entry
    sits at. members: K arrays (n_k,) int64, the frames each entry stands for (includes frames[k]);
    an entry exists from its newest member on. judge_members: a claim of the entry is correct when
    any member frame is near the query (True) or only when frames[k] is (False).
    loop_closure_bytes: what the map keeps besides the bags for its entries (keypoints,
    descriptors, 3D points of each entry's keyframe)."""

    name: str
    counts: sp.csr_matrix
    frames: np.ndarray
    members: list[np.ndarray]
    judge_members: bool = True
    loop_closure_bytes: int = 0

    def __post_init__(self) -> None:
        self.counts = sp.csr_matrix(self.counts, dtype=np.float64)
        self.frames = np.asarray(self.frames, dtype=np.int64).reshape(-1)
        self.members = [np.asarray(m, dtype=np.int64).reshape(-1) for m in self.members]
        if not self.counts.shape[0] == len(self.frames) == len(self.members):
            raise EvaluationError(f"map {self.name!r}: {self.counts.shape[0]} bags, {len(self.frames)} frames, "
                                  f"{len(self.members)} member lists; expected one of each per entry")
        if any(len(m) == 0 for m in self.members):
            raise EvaluationError(f"map {self.name!r}: an entry has no member frames")

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def last_frames(self) -> np.ndarray:
        """(K,) int64: the newest frame of each entry (the entry exists from then on)."""
        return np.array([m.max() for m in self.members], dtype=np.int64)

    def bag_bytes(self) -> int:
        """Bytes of the stored bags (CSR data + indices + indptr)."""
        return int(self.counts.data.nbytes + self.counts.indices.nbytes + self.counts.indptr.nbytes)

    def judged_frames(self) -> list[np.ndarray]:
        """The frames a claim of each entry is judged at."""
        return self.members if self.judge_members else [np.array([f]) for f in self.frames]


def single_frame_map(name: str, frame_counts: sp.csr_matrix, frames: np.ndarray,
                     loop_closure_bytes: int = 0) -> PlaceMap:
    """A map whose entries are the given frames (rows of frame_counts (N, W)), each standing for itself."""
    frames = np.asarray(frames, dtype=np.int64).reshape(-1)
    return PlaceMap(name, sp.csr_matrix(frame_counts)[frames], frames, [np.array([f]) for f in frames],
                    loop_closure_bytes=loop_closure_bytes)


def aggregated_map(name: str, frame_counts: sp.csr_matrix, frames: np.ndarray, members: list[np.ndarray],
                   judge_members: bool = True, loop_closure_bytes: int = 0) -> PlaceMap:
    """A map of groups of frames (key-places, segments): each entry's bag is its members' summed counts."""
    frame_counts = sp.csr_matrix(frame_counts)
    rows = [sp.csr_matrix(frame_counts[np.asarray(m, dtype=np.int64)].sum(axis=0)) for m in members]
    counts = sp.vstack(rows, format="csr") if rows else sp.csr_matrix((0, frame_counts.shape[1]))
    return PlaceMap(name, counts, frames, members, judge_members, loop_closure_bytes)


def evenly_spaced(candidates: np.ndarray, n: int) -> np.ndarray:
    """n of the sorted `candidates` (M,) at fixed intervals (first and last included), (n,) int64."""
    candidates = np.sort(np.asarray(candidates, dtype=np.int64).reshape(-1))
    if not 0 < n <= len(candidates):
        raise EvaluationError(f"cannot pick {n} of {len(candidates)} frames at fixed intervals")
    return candidates[np.round(np.linspace(0, len(candidates) - 1, n)).astype(np.int64)]


def fixed_length_segments(n_frames: int, count: int, length: int) -> list[np.ndarray]:
    """`count` runs of `length` consecutive frames of 0..n_frames-1, centred at fixed intervals (the
    middle of each of `count` equal spans); they do not overlap while count * length <= n_frames."""
    if not 0 < count or not 0 < length <= n_frames:
        raise EvaluationError(f"cannot place {count} segments of {length} frames in {n_frames} frames")
    centres = (np.arange(count) + 0.5) * n_frames / count
    starts = np.clip(np.round(centres - length / 2).astype(np.int64), 0, n_frames - length)
    return [np.arange(s, s + length, dtype=np.int64) for s in starts]


# ---------------------------------------------------------------------------- ground truth


def pose_match_matrix(gt_poses: np.ndarray, query: np.ndarray, frames: np.ndarray,
                      max_distance_m: float, max_angle_deg: float) -> np.ndarray:
    """(Q, F) bool: frame frames[j] is within max_distance_m and max_angle_deg (between the
    optical axes, +z of T_w_c (N, 4, 4)) of frame query[i]; never true for a pose with NaN."""
    positions, axes = gt_poses[:, :3, 3], gt_poses[:, :3, 2]
    distance = np.linalg.norm(positions[query][:, None, :] - positions[frames][None, :, :], axis=2)
    cosine = np.clip(axes[query] @ axes[frames].T, -1.0, 1.0)
    return (distance <= max_distance_m) & (cosine >= np.cos(np.radians(max_angle_deg)) - 1e-12)


class PoseTruth:
    """Two frames show the same place when their ground-truth cameras are within max_distance_m and
    their optical axes within max_angle_deg. gt_poses: (N, 4, 4) float64 T_w_c, NaN where unknown
    (such a frame is not asked and never matches)."""

    def __init__(self, gt_poses: np.ndarray, max_distance_m: float = 5.0, max_angle_deg: float = 45.0):
        gt_poses = np.asarray(gt_poses, dtype=np.float64)
        if gt_poses.ndim != 3 or gt_poses.shape[1:] != (4, 4):
            raise EvaluationError(f"ground-truth poses: expected (N, 4, 4), got shape {gt_poses.shape}")
        if not max_distance_m >= 0 or not 0 <= max_angle_deg <= 180:
            raise EvaluationError(f"revisit distance {max_distance_m} m, angle {max_angle_deg} deg: expected "
                                  ">= 0 and 0..180")
        self.gt_poses = gt_poses
        self.max_distance_m = float(max_distance_m)
        self.max_angle_deg = float(max_angle_deg)
        self.known = np.isfinite(gt_poses).all(axis=(1, 2))

    @property
    def n_frames(self) -> int:
        return len(self.gt_poses)

    def matches(self, query: np.ndarray, frames: np.ndarray) -> np.ndarray:
        return pose_match_matrix(self.gt_poses, query, frames, self.max_distance_m, self.max_angle_deg)

    def to_dict(self) -> dict:
        return {"kind": "poses", "max_distance_m": self.max_distance_m, "max_angle_deg": self.max_angle_deg,
                "frames_with_pose": int(self.known.sum())}


class PairTruth:
    """Two frames show the same place when (i, j) or (j, i) is among `pairs` (M, 2) int frame indices
    of 0..n_frames-1 (a frame is the same place as itself)."""

    def __init__(self, n_frames: int, pairs: np.ndarray):
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        if len(pairs) and (pairs.min() < 0 or pairs.max() >= n_frames):
            raise EvaluationError(f"loop ground truth: frame {int(pairs.max() if pairs.max() >= n_frames else pairs.min())} "
                                  f"is outside the run's frames 0..{n_frames - 1}")
        rows = np.r_[pairs[:, 0], pairs[:, 1], np.arange(n_frames)]
        cols = np.r_[pairs[:, 1], pairs[:, 0], np.arange(n_frames)]
        self.matrix = sp.csr_matrix((np.ones(len(rows), dtype=bool), (rows, cols)), shape=(n_frames, n_frames))
        self.pairs = pairs
        self.known = np.ones(n_frames, dtype=bool)

    @property
    def n_frames(self) -> int:
        return self.matrix.shape[0]

    def matches(self, query: np.ndarray, frames: np.ndarray) -> np.ndarray:
        return self.matrix[query][:, frames].toarray()

    def to_dict(self) -> dict:
        return {"kind": "pairs", "pairs": int(len(self.pairs))}


# ---------------------------------------------------------------------------- recognition


@dataclass
class Recognition:
    """Each query's best claim: query (Q,) int64, entry (Q,) int64 (-1: no entry was old enough),
    score (Q,) float64 (NaN without a claim), correct (Q,) bool, reachable (Q,) bool (some entry the
    query could claim is a correct match). scoring_s: time spent scoring the queries against the
    map (tf-idf similarity and the best entry; not the judging)."""

    query: np.ndarray
    entry: np.ndarray
    score: np.ndarray
    correct: np.ndarray
    reachable: np.ndarray
    scoring_s: float = 0.0


def recognise(place_map: PlaceMap, query_counts: sp.csr_matrix, query: np.ndarray, truth: PoseTruth | PairTruth,
              min_gap_frames: int = 100) -> Recognition:
    """Best claim of each query frame `query` (Q,) with bags query_counts (Q, W) against the map."""
    query = np.asarray(query, dtype=np.int64).reshape(-1)
    query_counts = sp.csr_matrix(query_counts)
    if query_counts.shape != (len(query), place_map.counts.shape[1]):
        raise EvaluationError(f"query bags of shape {query_counts.shape}; expected ({len(query)}, "
                              f"{place_map.counts.shape[1]}) for map {place_map.name!r}")
    started = time.perf_counter()
    idf = idf_weights(document_frequencies(place_map.counts), max(len(place_map), 1))
    entries_tfidf = tfidf(place_map.counts, idf).T.tocsr()
    scoring_s = time.perf_counter() - started
    last_frames = place_map.last_frames
    judged = place_map.judged_frames()
    all_judged = np.concatenate(judged) if len(place_map) else np.array([], np.int64)
    offsets = np.r_[0, np.cumsum([len(m) for m in judged])[:-1]].astype(np.int64)

    entry = np.full(len(query), -1, dtype=np.int64)
    score = np.full(len(query), np.nan)
    correct = np.zeros(len(query), dtype=bool)
    reachable = np.zeros(len(query), dtype=bool)
    for start in range(0, len(query), QUERY_CHUNK):
        rows = slice(start, start + QUERY_CHUNK)
        chunk = query[rows]
        started = time.perf_counter()
        similarity = (tfidf(query_counts[rows], idf) @ entries_tfidf).toarray()
        allowed = last_frames[None, :] <= chunk[:, None] - min_gap_frames
        masked = np.where(allowed, similarity, -np.inf)
        has_claim = allowed.any(axis=1)
        best = np.argmax(masked, axis=1) if len(place_map) else np.zeros(len(chunk), np.int64)
        scoring_s += time.perf_counter() - started
        if not len(place_map):
            continue
        member_match = truth.matches(chunk, all_judged)
        entry_match = np.logical_or.reduceat(member_match, offsets, axis=1)
        at = np.arange(len(chunk))
        entry[rows] = np.where(has_claim, best, -1)
        score[rows] = np.where(has_claim, masked[at, best], np.nan)
        correct[rows] = has_claim & entry_match[at, best]
        reachable[rows] = (entry_match & allowed).any(axis=1)
    return Recognition(query, entry, score, correct, reachable, scoring_s)


def recognition_pr(recognition: Recognition, n_positives: int) -> PrecisionRecall:
    """PR over the threshold on each query's best score; n_positives: the recall's denominator
    (use the same one for every map so that the curves compare)."""
    claimed = recognition.entry >= 0
    return precision_recall(recognition.score[claimed], recognition.correct[claimed], n_positives)


def revisiting_queries(truth: PoseTruth | PairTruth, query: np.ndarray, min_gap_frames: int) -> np.ndarray:
    """(Q,) bool: the queries with a frame of their place at least min_gap_frames before them."""
    query = np.asarray(query, dtype=np.int64).reshape(-1)
    out = np.zeros(len(query), dtype=bool)
    for start in range(0, len(query), QUERY_CHUNK):
        chunk = query[start:start + QUERY_CHUNK]
        if not len(chunk):
            continue
        earlier = np.arange(max(int(chunk.max()) - min_gap_frames + 1, 0))
        if len(earlier):
            allowed = earlier[None, :] <= chunk[:, None] - min_gap_frames
            out[start:start + len(chunk)] = (truth.matches(chunk, earlier) & allowed).any(axis=1)
    return out


# ---------------------------------------------------------------------------- the maps of a run


def run_maps(words: FrameWords) -> tuple[list[PlaceMap], list[str]]:
    """(the maps to compare, notes on maps that could not be built) from what a run kept."""
    counts, n = words.counts, words.n_frames
    entry_bytes = np.asarray(words.entry_bytes, dtype=np.int64)
    keyframes = np.asarray(words.keyframe_frames, dtype=np.int64)
    maps = [single_frame_map("all frames", counts, np.arange(n), int(entry_bytes.sum()))]
    notes = []
    if len(keyframes):
        maps.append(single_frame_map("keyframes", counts, keyframes, int(entry_bytes[keyframes].sum())))
    else:
        notes.append("the front end made no keyframes: no keyframe map")
    k = len(words.keyplace_ids)
    if k == 0:
        notes.append("the run has no key-places in its map: no key-place, fixed-interval or segment maps")
        return maps, notes
    rep, members = words.keyplace_frames, words.keyplace_members
    kp_bytes = int(np.sum(words.keyplace_entry_bytes))
    maps.append(aggregated_map("key-places", counts, rep, members, True, kp_bytes))
    maps.append(aggregated_map("key-places@rep", counts, rep, members, False, kp_bytes))
    interval = evenly_spaced(keyframes if len(keyframes) >= k else np.arange(n), k)
    maps.append(single_frame_map("fixed interval", counts, interval, int(entry_bytes[interval].sum())))
    length = int(np.clip(round(np.mean([len(m) for m in members])), 1, max(n // k, 1)))
    segments = fixed_length_segments(n, k, length)
    segment_frames = np.array([segment_entry_frame(s, keyframes) for s in segments], dtype=np.int64)
    seg_bytes = int(entry_bytes[segment_frames].sum())
    maps.append(aggregated_map("segments", counts, segment_frames, segments, True, seg_bytes))
    maps.append(aggregated_map("segments@entry", counts, segment_frames, segments, False, seg_bytes))
    return maps, notes


def segment_entry_frame(segment: np.ndarray, keyframes: np.ndarray) -> int:
    """The frame a segment's entry sits at: its keyframe nearest its middle, else its middle frame."""
    middle = int(segment[len(segment) // 2])
    inside = keyframes[(keyframes >= segment[0]) & (keyframes <= segment[-1])]
    return int(inside[np.argmin(np.abs(inside - middle))]) if len(inside) else middle


def compare_maps(maps: list[PlaceMap], frame_counts: sp.csr_matrix, truth: PoseTruth | PairTruth,
                 min_gap_frames: int = 100) -> dict:
    """Place recognition of every map on the same queries: every frame with ground truth that has
    a frame at least min_gap_frames before it. A JSON-able dict: queries, positives, a note when
    the sequence has few or no revisits, and per map its entries, bytes, AP, recall at 100 %
    precision, time per query and curve (no curves without revisits)."""
    n = frame_counts.shape[0]
    if truth.n_frames != n:
        raise EvaluationError(f"ground truth for {truth.n_frames} frames; the run has {n}")
    query = np.flatnonzero(truth.known & (np.arange(n) >= min_gap_frames))
    positives = int(revisiting_queries(truth, query, min_gap_frames).sum())
    out: dict = {"frames": int(n), "queries": int(len(query)), "positives": positives,
                 "min_gap_frames": int(min_gap_frames), "truth": truth.to_dict(), "note": None, "maps": {}}
    if len(query) == 0:
        out["note"] = (f"no revisits: no frame with ground truth comes {min_gap_frames} frames (--min-gap) after "
                       f"the first of the run's {n}, so there is no query and no precision-recall to draw")
    elif positives == 0:
        out["note"] = (f"no revisits: none of the {len(query)} query frames has a frame of its place at least "
                       f"{min_gap_frames} frames earlier, so there is no precision-recall to draw")
    elif positives < FEW_REVISITS:
        out["note"] = (f"few revisits: {positives} of {len(query)} query frames revisit a place; the curves rest "
                       "on few points")
    query_counts = sp.csr_matrix(frame_counts)[query]
    totals = {m.name: m.bag_bytes() + int(m.loop_closure_bytes) for m in maps}
    total_all = totals.get("all frames")
    for place_map in maps:
        bags, total = place_map.bag_bytes(), totals[place_map.name]
        row = {"entries": len(place_map), "member_frames": int(sum(len(m) for m in place_map.members)),
               "judged_at": "members" if place_map.judge_members else "entry frame",
               "bytes": {"bags": bags, "loop_closure": int(place_map.loop_closure_bytes), "total": total},
               "bytes_vs_all_frames": total / total_all if total_all else None,
               "entry_frames": place_map.frames.tolist()}
        if positives:
            recognition = recognise(place_map, query_counts, query, truth, min_gap_frames)
            pr = recognition_pr(recognition, positives)
            row.update(reachable_queries=int(recognition.reachable.sum()),
                       query_ms=1e3 * recognition.scoring_s / max(len(query), 1),
                       strongest_false_claims=strongest_false_claims(recognition, place_map), **pr.to_dict())
        out["maps"][place_map.name] = row
    out["key_places_vs_segments"] = _versus(out["maps"], "key-places", "segments")
    out["key_places_vs_segments_at_entry"] = _versus(out["maps"], "key-places@rep", "segments@entry")
    return out


def strongest_false_claims(recognition: Recognition, place_map: PlaceMap, count: int = 5) -> list[dict]:
    """The `count` wrong claims with the highest scores (what ends the recall at 100 % precision):
    query frame, the claimed entry's frame and first and last member, score."""
    wrong = np.flatnonzero((recognition.entry >= 0) & ~recognition.correct)
    wrong = wrong[np.argsort(-recognition.score[wrong], kind="stable")[:count]]
    return [{"query_frame": int(recognition.query[i]), "entry_frame": int(place_map.frames[recognition.entry[i]]),
             "entry_members": [int(place_map.members[recognition.entry[i]].min()),
                               int(place_map.members[recognition.entry[i]].max())],
             "score": float(recognition.score[i])} for i in wrong]


def _versus(rows: dict, ours: str, baseline: str) -> dict | None:
    """AP and recall at 100 % precision of map `ours` minus those of `baseline` (None when either is missing)."""
    a, b = rows.get(ours), rows.get(baseline)
    if not a or not b or "average_precision" not in a or "average_precision" not in b:
        return None
    return {"maps": [ours, baseline],
            "average_precision_difference": a["average_precision"] - b["average_precision"],
            "recall_at_100_precision_difference": a["max_recall_at_100_precision"] - b["max_recall_at_100_precision"]}

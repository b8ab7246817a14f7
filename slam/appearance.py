"""Appearance tracks: feature tracks that need no pose.

The vocabulary and the topic model need feature tracks, not poses. Where the metric front end has
no pose for a frame (mono before its initialisation, a tracking loss, frames too far apart for the
motion model), `AppearanceTracker` links the frame's keypoints to the previous frame's by their
descriptors (nearest neighbour, Lowe's ratio test, mutual check) and keeps the matches a
fundamental matrix explains (RANSAC, Sampson distance in pixels). A keypoint matched into the next
frame extends its track; a track that is not extended ends, and becomes a `FeatureTrack` when it is
at least `min_track_length` frames long. A frame the metric front end tracks ends every open
appearance track (its landmarks' tracks take over), so where metric tracking holds throughout,
this tracker hands on nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from keyplaces.core.state import StateArrays, pack_ragged
from keyplaces.core.types import FeatureTrack
from keyplaces.slam.config import AppearanceConfig


def mutual_ratio_matches(a: np.ndarray, b: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Matches of descriptors a (Na, D) to b (Nb, D), both uint8 (Hamming) or float32 (L2): each a's
    nearest neighbour in b passing the ratio test whose own nearest neighbour in a is that row.
    -> (ia, ib), (M,) int64 each."""
    empty = np.zeros(0, np.int64), np.zeros(0, np.int64)
    if len(a) < 2 or len(b) < 2:
        return empty
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING if a.dtype == np.uint8 else cv2.NORM_L2)
    pairs = [(m[0].queryIdx, m[0].trainIdx) for m in matcher.knnMatch(a, b, k=2)
             if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    if not pairs:
        return empty
    ia, ib = np.array(pairs, dtype=np.int64).T
    claimed = np.unique(ib)
    backward = np.full(len(b), -1, np.int64)
    for m in matcher.match(b[claimed], a):
        backward[claimed[m.queryIdx]] = m.trainIdx
    keep = backward[ib] == ia
    return ia[keep], ib[keep]


def fundamental_inliers(pa: np.ndarray, pb: np.ndarray, threshold_px: float, confidence: float,
                        max_iterations: int) -> np.ndarray:
    """(M,) bool: the matches pa -> pb ((M, 2) pixels) a fundamental matrix found by RANSAC
    (OpenCV's USAC with MAGSAC++ scoring, deterministic) explains within threshold_px; all False
    when there are fewer than 8 matches or no model is found."""
    out = np.zeros(len(pa), dtype=bool)
    if len(pa) < 8:
        return out
    F, mask = cv2.findFundamentalMat(pa.astype(np.float64), pb.astype(np.float64), cv2.USAC_MAGSAC, threshold_px,
                                     confidence, max_iterations)
    if F is None or mask is None or F.shape != (3, 3):
        return out
    return mask.ravel().astype(bool)


@dataclass
class _Track:
    """An open appearance track: its observations so far."""

    id: int
    frames: list[int] = field(default_factory=list)
    keypoints: list[np.ndarray] = field(default_factory=list)
    descriptors: list[np.ndarray] = field(default_factory=list)

    def add(self, frame: int, keypoint: np.ndarray, descriptor: np.ndarray) -> None:
        self.frames.append(frame)
        self.keypoints.append(np.asarray(keypoint, np.float32))
        self.descriptors.append(descriptor)

    def to_track(self) -> FeatureTrack:
        return FeatureTrack(landmark_id=self.id, frames=np.asarray(self.frames, np.int64),
                            keypoints=np.asarray(self.keypoints, np.float32).reshape(-1, 2),
                            descriptors=np.asarray(self.descriptors))


class AppearanceTracker:
    """Frame-to-frame descriptor tracks with an epipolar check, for the frames without a pose.

    Track ids are negative (-1, -2, ...), apart from the landmark ids of metric tracks.
    `n_frames_tracked_` counts the frames this tracker linked to their predecessor.
    """

    def __init__(self, config: AppearanceConfig, min_track_length: int):
        self.config = config
        self.min_track_length = min_track_length
        self.n_frames_tracked_ = 0
        self._previous: tuple[int, np.ndarray, np.ndarray] | None = None  # frame, keypoints, descriptors
        self._open: dict[int, _Track] = {}  # keypoint row of the previous frame -> its open track
        self._next_id = -1

    def process(self, frame_index: int, keypoints: np.ndarray, descriptors: np.ndarray,
                pose_measured: bool) -> list[FeatureTrack]:
        """Take one frame's keypoints (N, 2) float32 and descriptors (N, D); return the tracks it ends.

        A frame without a measured pose extends the tracks of the previous frame's keypoints it
        matches (and starts tracks there for new matches); a frame with one ends them all."""
        extended: dict[int, _Track] = {}
        if self.config.enabled and not pose_measured and self._previous is not None:
            _, prev_keypoints, prev_descriptors = self._previous
            ia, ib = self._matches(prev_keypoints, prev_descriptors, keypoints, descriptors)
            if len(ia):
                self.n_frames_tracked_ += 1
            previous_frame = self._previous[0]
            for a, b in zip(ia.tolist(), ib.tolist()):
                track = self._open.pop(a, None)
                if track is None:
                    track = _Track(self._next_id)
                    self._next_id -= 1
                    track.add(previous_frame, prev_keypoints[a], prev_descriptors[a])
                track.add(frame_index, keypoints[b], descriptors[b])
                extended[b] = track
        ended = self._ended(self._open.values())
        self._open = extended
        self._previous = (frame_index, keypoints, descriptors)
        return ended

    def finish(self) -> list[FeatureTrack]:
        """End every open track (the end of the stream)."""
        ended = self._ended(self._open.values())
        self._open = {}
        return ended

    def state_arrays(self, descriptor_dtype, descriptor_size: int) -> tuple[dict[str, np.ndarray], dict]:
        """(arrays, metadata) of the learned state: the previous frame's features and the open tracks."""
        dim = (descriptor_size,)
        rows, tracks = list(self._open), list(self._open.values())
        arrays = {"open_rows": np.array(rows, np.int64), "open_ids": np.array([t.id for t in tracks], np.int64)}
        arrays.update(pack_ragged("open_frames", [t.frames for t in tracks], np.int64))
        arrays.update(pack_ragged("open_keypoints", [np.reshape(t.keypoints, (-1, 2)) for t in tracks], np.float32,
                                  (2,)))
        arrays.update(pack_ragged("open_descriptors", [np.reshape(t.descriptors, (-1, *dim)) for t in tracks],
                                  descriptor_dtype, dim))
        previous = self._previous
        if previous is not None:
            arrays["previous_keypoints"] = np.asarray(previous[1], np.float32).reshape(-1, 2)
            arrays["previous_descriptors"] = np.asarray(previous[2], descriptor_dtype).reshape(-1, *dim)
        meta = {"previous_frame": None if previous is None else previous[0], "next_id": self._next_id,
                "n_frames_tracked": self.n_frames_tracked_}
        return arrays, meta

    def restore(self, arrays: StateArrays, meta: dict, descriptor_dtype, descriptor_size: int) -> None:
        """Put the state of `state_arrays` back."""
        dim = (descriptor_size,)
        rows = arrays.get("open_rows", np.int64, (None,))
        ids = arrays.get("open_ids", np.int64, (len(rows),))
        frames = arrays.ragged("open_frames", np.int64)
        keypoints = arrays.ragged("open_keypoints", np.float32, (2,))
        descriptors = arrays.ragged("open_descriptors", descriptor_dtype, dim)
        if not len(frames) == len(keypoints) == len(descriptors) == len(rows):
            raise arrays.error("appearance track arrays disagree on the number of open tracks")
        self._open = {}
        for row, track_id, f, k, d in zip(rows.tolist(), ids.tolist(), frames, keypoints, descriptors):
            if not len(f) == len(k) == len(d):
                raise arrays.error(f"appearance track {track_id}: its observations differ in length")
            self._open[row] = _Track(track_id, [int(i) for i in f], list(k.copy()), list(d.copy()))
        self._previous = None
        if meta["previous_frame"] is not None:
            keypoints = arrays.get("previous_keypoints", np.float32, (None, 2)).copy()
            descriptors = arrays.get("previous_descriptors", descriptor_dtype, (len(keypoints), *dim)).copy()
            self._previous = (int(meta["previous_frame"]), keypoints, descriptors)
        self._next_id = int(meta["next_id"])
        self.n_frames_tracked_ = int(meta["n_frames_tracked"])

    def _matches(self, pa_all, da, pb_all, db) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.config
        ia, ib = mutual_ratio_matches(da, db, cfg.ratio)
        if len(ia) < cfg.min_inliers:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        inliers = fundamental_inliers(pa_all[ia], pb_all[ib], cfg.epipolar_threshold_px, cfg.ransac_confidence,
                                      cfg.ransac_iterations)
        if inliers.sum() < cfg.min_inliers:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        return ia[inliers], ib[inliers]

    def _ended(self, tracks) -> list[FeatureTrack]:
        return [t.to_track() for t in sorted(tracks, key=lambda t: -t.id) if len(t.frames) >= self.min_track_length]

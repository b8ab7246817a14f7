"""Landmarks and their feature tracks: every observation (frame, keypoint, descriptor) is kept until
the track ends, when it becomes a `FeatureTrack` for the vocabulary."""

from __future__ import annotations

import numpy as np

from keyplaces.core.types import FeatureTrack


class Landmark:
    """position_w: (3,) float64. descriptor: (D,) the latest match's, used for matching; last_keypoint
    (2,) float32 and last_seen: the latest match's keypoint and frame, where tracking carries it on
    from. frames / keypoints / descriptors: the recorded observations, the feature track handed on;
    a match can be followed without being recorded (`follow`). keyframe_features: {kf_id: feature
    index} of the keyframes that observe it."""

    __slots__ = ("id", "position_w", "descriptor", "frames", "keypoints", "descriptors", "last_seen",
                 "last_keypoint", "keyframe_features")

    def __init__(self, landmark_id: int, position_w: np.ndarray, descriptor: np.ndarray):
        self.id = landmark_id
        self.position_w = np.asarray(position_w, dtype=np.float64)
        self.descriptor = descriptor
        self.frames: list[int] = []
        self.keypoints: list[np.ndarray] = []
        self.descriptors: list[np.ndarray] = []
        self.last_seen = -1
        self.last_keypoint = np.zeros(2, np.float32)
        self.keyframe_features: dict[int, int] = {}

    def observe(self, frame_index: int, keypoint: np.ndarray, descriptor: np.ndarray) -> None:
        if self.frames and frame_index <= self.frames[-1]:
            return
        self.frames.append(frame_index)
        self.keypoints.append(np.asarray(keypoint, dtype=np.float32))
        self.descriptors.append(descriptor)
        self.follow(frame_index, keypoint, descriptor)

    def follow(self, frame_index: int, keypoint: np.ndarray, descriptor: np.ndarray) -> None:
        """The landmark was matched here (tracking carries on from this keypoint and descriptor), but
        the observation is not recorded in its track."""
        self.descriptor = descriptor
        self.last_keypoint = np.asarray(keypoint, dtype=np.float32)
        self.last_seen = frame_index

    def to_track(self) -> FeatureTrack:
        return FeatureTrack(
            landmark_id=self.id,
            frames=np.asarray(self.frames, dtype=np.int64),
            keypoints=np.asarray(self.keypoints, dtype=np.float32).reshape(-1, 2),
            descriptors=np.asarray(self.descriptors),
            point_w=self.position_w.copy(),
        )


class LandmarkStore:
    """All landmarks by id, and the active ones (whose track is still open) the tracker searches.

    `active_arrays` is built once and kept while the active set and the positions stay as they are
    (tracked frames): `record_matches` keeps its descriptors current and `end_tracks` removes the
    ended rows; `create`, `set_position` and a new active set drop it."""

    def __init__(self) -> None:
        self.landmarks: dict[int, Landmark] = {}
        self._active: set[int] = set()
        self._next_id = 0
        self._arrays: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None

    @property
    def active(self) -> set[int]:
        return self._active

    @active.setter
    def active(self, ids) -> None:
        self._active = set(ids)
        self._arrays = None

    def create(self, position_w: np.ndarray, descriptor: np.ndarray) -> Landmark:
        lm = Landmark(self._next_id, position_w, descriptor)
        self._next_id += 1
        self.landmarks[lm.id] = lm
        self._active.add(lm.id)
        self._arrays = None
        return lm

    def set_position(self, landmark_id: int, position_w: np.ndarray) -> None:
        self.landmarks[landmark_id].position_w = np.asarray(position_w, dtype=np.float64)
        self._arrays = None

    def active_arrays(self):
        """ids (L,) int64 ascending, positions (L, 3) float64, descriptors (L, D) (None when L = 0) of
        the active landmarks. Read-only: the same arrays are returned until the map changes."""
        if self._arrays is None:
            ids = np.fromiter(sorted(self._active), dtype=np.int64, count=len(self._active))
            if len(ids) == 0:
                self._arrays = ids, np.zeros((0, 3)), None
            else:
                lms = [self.landmarks[i] for i in ids.tolist()]
                self._arrays = ids, np.array([lm.position_w for lm in lms]), np.array([lm.descriptor for lm in lms])
        return self._arrays

    def record_matches(self, landmark_ids: np.ndarray, frame_index: int, keypoints: np.ndarray,
                       descriptors: np.ndarray, follow_only: np.ndarray) -> None:
        """Landmarks landmark_ids (M,) were matched in frame_index to keypoints (M, 2) with descriptors
        (M, D): each observation joins its track (`Landmark.observe`), or where follow_only (M,) bool
        is set, is only followed (`Landmark.follow`)."""
        matched = [self.landmarks[i] for i in landmark_ids.tolist()]
        for lm, skip, keypoint, descriptor in zip(matched, follow_only.tolist(), keypoints, descriptors):
            if skip:
                lm.follow(frame_index, keypoint, descriptor)
            else:
                lm.observe(frame_index, keypoint, descriptor)
        if self._arrays is not None and self._arrays[2] is not None and matched:
            ids, _, cached = self._arrays
            rows = np.searchsorted(ids, landmark_ids)
            inside = rows < len(ids)
            inside[inside] = ids[rows[inside]] == landmark_ids[inside]
            if inside.any():
                cached[rows[inside]] = [lm.descriptor for lm, ok in zip(matched, inside.tolist()) if ok]

    def end_tracks(self, landmark_ids, min_length: int) -> list[FeatureTrack]:
        """Close the tracks of these active landmarks; returns those at least min_length long, in id
        order (callers pass sets, whose iteration order is no state a saved map could restore)."""
        out, ended = [], []
        for i in sorted(int(i) for i in landmark_ids):
            if i not in self._active:
                continue
            self._active.discard(i)
            ended.append(i)
            lm = self.landmarks[i]
            if len(lm.frames) >= min_length:
                out.append(lm.to_track())
        if ended and self._arrays is not None:
            ids, positions, descriptors = self._arrays
            still = ~np.isin(ids, ended)
            self._arrays = (ids[still], positions[still],
                            None if descriptors is None or not still.any() else descriptors[still])
        return out

    def forget(self, keep_keyframes: set[int]) -> list[int]:
        """Drop inactive landmarks no keyframe in keep_keyframes observes (they can no longer change).
        -> the ids dropped."""
        dead = [i for i, lm in self.landmarks.items()
                if i not in self._active and not (lm.keyframe_features.keys() & keep_keyframes)]
        for i in dead:
            del self.landmarks[i]
        return dead

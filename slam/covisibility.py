"""The covisibility graph: keyframes as nodes, edges weighted by the landmarks both observe."""

from __future__ import annotations

from collections import defaultdict


class CovisibilityGraph:
    """Kept incrementally: adding an observation (keyframe, landmark) adds 1 to the edge between that
    keyframe and every other keyframe already observing the landmark; removing it takes it away."""

    def __init__(self) -> None:
        self._observers: dict[int, set[int]] = defaultdict(set)     # landmark -> keyframes
        self._weights: dict[int, dict[int, int]] = defaultdict(dict)
        self._keyframes: set[int] = set()

    def add_keyframe(self, kf_id: int, landmark_ids) -> None:
        self._keyframes.add(kf_id)
        for lm in landmark_ids:
            self.add_observation(kf_id, int(lm))

    def add_observation(self, kf_id: int, landmark_id: int) -> None:
        observers = self._observers[landmark_id]
        if kf_id in observers:
            return
        self._keyframes.add(kf_id)
        for other in observers:
            self._bump(kf_id, other, 1)
        observers.add(kf_id)

    def remove_observation(self, kf_id: int, landmark_id: int) -> None:
        observers = self._observers.get(landmark_id)
        if not observers or kf_id not in observers:
            return
        observers.discard(kf_id)
        for other in observers:
            self._bump(kf_id, other, -1)

    def _bump(self, a: int, b: int, delta: int) -> None:
        w = self._weights[a].get(b, 0) + delta
        if w > 0:
            self._weights[a][b] = w
            self._weights[b][a] = w
        else:
            self._weights[a].pop(b, None)
            self._weights[b].pop(a, None)

    def weight(self, a: int, b: int) -> int:
        """Number of landmarks observed by both keyframes a and b (0 if none or unknown)."""
        return self._weights.get(a, {}).get(b, 0)

    def neighbours(self, kf_id: int) -> dict[int, int]:
        """{keyframe: weight} of every keyframe sharing at least one landmark with kf_id."""
        return dict(self._weights.get(kf_id, {}))

    def best_neighbours(self, kf_id: int, k: int) -> list[tuple[int, int]]:
        """The k keyframes sharing most landmarks with kf_id, as (keyframe, weight), heaviest first
        (ties by keyframe id)."""
        items = sorted(self._weights.get(kf_id, {}).items(), key=lambda kv: (-kv[1], kv[0]))
        return items[:k]

    def forget_landmarks(self, landmark_ids) -> None:
        """Drop the observer sets of landmarks no keyframe can observe again (the front end has
        forgotten them). Their edges keep the weights they already added; without this the sets
        of every landmark ever seen made memory grow by ~50 kB per frame."""
        for landmark_id in landmark_ids:
            self._observers.pop(int(landmark_id), None)

    def observers(self, landmark_id: int) -> set[int]:
        return set(self._observers.get(landmark_id, ()))

    @property
    def keyframes(self) -> list[int]:
        return sorted(self._keyframes)

    def __len__(self) -> int:
        return len(self._keyframes)

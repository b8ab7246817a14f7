"""Feature tracks scored against ground-truth correspondences from a rendered world's depth and poses.

The criterion (issue 4: "feature tracks agree with the ground-truth correspondences for at least
95 % of track observations"):

- A track is anchored at its first observation (frame f0, keypoint (u, v)): the ground-truth
  z-depth of frame f0 at (u, v) back-projects it, and f0's ground-truth pose puts it in the world.
  The depth at (u, v) interpolates the inverse depth of the four pixels around it bilinearly (exact
  on a plane, whose inverse depth is affine in the pixel), or is the nearest pixel's where those
  four straddle a depth edge (differ by more than `occlusion_fraction`). A track without depth
  there (nothing rendered, depth <= 0) is not scored and counted in `unanchored_tracks`.
- Every later observation (frame f, keypoint k) of an anchored track is one scored observation. It
  agrees when the anchored point, projected with f's ground-truth pose, lies in front of the camera
  and inside the image, is visible in f (f's z-depth at the projection's nearest pixel is not
  closer than the point by more than `occlusion_fraction` of its depth), and lands within
  `tolerance_px` of k (a flat pixel distance, whatever the keypoint's octave or the
  magnification since f0).
- The agreement is agreeing observations / scored observations.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from keyplaces.core.types import FeatureTrack


@dataclass
class TrackAgreement:
    """Per scored observation: errors_px (M,) float64 pixel distance to the ground-truth projection
    (inf when behind the camera), magnification (M,) float64 anchor depth / depth in that frame
    (above 1: the camera came closer), visible (M,) bool in the image and not occluded. agrees (M,)
    bool, the criterion of the module docstring."""

    tolerance_px: float
    errors_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    magnification: np.ndarray = field(default_factory=lambda: np.zeros(0))
    visible: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    scored_tracks: int = 0
    unanchored_tracks: int = 0

    @property
    def agrees(self) -> np.ndarray:
        return self.visible & (self.errors_px <= self.tolerance_px)

    @property
    def n_observations(self) -> int:
        return len(self.errors_px)

    @property
    def fraction(self) -> float:
        """Share of the scored observations that agree (NaN when none were scored)."""
        return float(self.agrees.mean()) if self.n_observations else float("nan")

    def __add__(self, other: TrackAgreement) -> TrackAgreement:
        return TrackAgreement.combine([self, other])

    @staticmethod
    def combine(parts: list[TrackAgreement]) -> TrackAgreement:
        """One agreement of all the parts' observations (one copy, however many parts)."""
        tolerances = {p.tolerance_px for p in parts}
        if len(tolerances) != 1:
            raise ValueError(f"cannot combine agreements at {sorted(tolerances)} px")
        return TrackAgreement(parts[0].tolerance_px, np.concatenate([p.errors_px for p in parts]),
                              np.concatenate([p.magnification for p in parts]),
                              np.concatenate([p.visible for p in parts]),
                              sum(p.scored_tracks for p in parts), sum(p.unanchored_tracks for p in parts))

    def summary(self) -> str:
        magnified = self.magnification > 1.25
        share_magnified = float(np.mean(~self.agrees[magnified])) if magnified.any() else float("nan")
        return (f"{100 * self.fraction:.2f}% of {self.n_observations} observations of {self.scored_tracks} tracks "
                f"within {self.tolerance_px:g} px and visible ({int((~self.visible).sum())} not visible, "
                f"{self.unanchored_tracks} tracks without anchor depth; misses among observations magnified "
                f">1.25x: {100 * share_magnified:.1f}%)")


def score_tracks(tracks: Iterable[FeatureTrack], depth_m: Mapping[int, np.ndarray], gt_poses: np.ndarray,
                 K: np.ndarray, tolerance_px: float = 2.0, occlusion_fraction: float = 0.05) -> TrackAgreement:
    """Score feature tracks against the ground truth (criterion in the module docstring).

    depth_m: {frame index: (H, W) float32 ground-truth z-depth of the left camera, metres, <= 0 where
    nothing was rendered}, for every frame the tracks observe. gt_poses: (N, 4, 4) float64 T_w_c
    indexed by frame index. K: (3, 3) float64.
    """
    errors, magnification, visible = [], [], []
    scored = unanchored = 0
    for track in tracks:
        frames = np.asarray(track.frames, dtype=np.int64)
        if len(frames) < 2:
            continue
        f0 = int(frames[0])
        depth0 = depth_m[f0]
        h, w = depth0.shape
        u, v = (float(x) for x in track.keypoints[0])
        z0 = depth_at(depth0, u, v, occlusion_fraction)
        if not np.isfinite(z0) or z0 <= 0:
            unanchored += 1
            continue
        scored += 1
        p_c0 = np.array([(u - K[0, 2]) / K[0, 0] * z0, (v - K[1, 2]) / K[1, 1] * z0, z0])
        p_w = gt_poses[f0][:3, :3] @ p_c0 + gt_poses[f0][:3, 3]
        for f, keypoint in zip(frames[1:].tolist(), track.keypoints[1:]):
            T_w_c = gt_poses[f]
            p = T_w_c[:3, :3].T @ (p_w - T_w_c[:3, 3])
            if p[2] <= 1e-6:
                errors.append(np.inf), magnification.append(np.inf), visible.append(False)
                continue
            uv = (K @ p)[:2] / p[2]
            errors.append(float(np.linalg.norm(uv - keypoint)))
            magnification.append(z0 / p[2])
            row, col = int(round(uv[1])), int(round(uv[0]))
            seen = 0 <= row < h and 0 <= col < w
            if seen:
                surface = float(depth_m[f][row, col])
                seen = not (0 < surface < p[2] * (1.0 - occlusion_fraction))
            visible.append(seen)
    return TrackAgreement(tolerance_px, np.asarray(errors, dtype=np.float64), np.asarray(magnification, np.float64),
                          np.asarray(visible, dtype=bool), scored, unanchored)


def depth_at(depth_m: np.ndarray, u: float, v: float, edge_fraction: float) -> float:
    """z-depth of the (H, W) float32 map at the sub-pixel point (u, v) (pixel centres at integers):
    bilinear in inverse depth over the four pixels around it, the nearest pixel's where one of them
    has no depth or they differ by more than edge_fraction; 0.0 outside the image."""
    h, w = depth_m.shape
    row, col = int(round(v)), int(round(u))
    if not (0 <= row < h and 0 <= col < w):
        return 0.0
    nearest = float(depth_m[row, col])
    r0, c0 = int(np.floor(v)), int(np.floor(u))
    if r0 < 0 or c0 < 0 or r0 + 1 >= h or c0 + 1 >= w:
        return nearest
    quad = depth_m[r0:r0 + 2, c0:c0 + 2].astype(np.float64)
    if not (np.all(np.isfinite(quad)) and quad.min() > 0 and quad.max() <= quad.min() * (1.0 + edge_fraction)):
        return nearest
    a, b = v - r0, u - c0
    weights = np.array([[(1 - a) * (1 - b), (1 - a) * b], [a * (1 - b), a * b]])
    return float(1.0 / (weights * (1.0 / quad)).sum())

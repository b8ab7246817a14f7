"""Keypoints and descriptors spread over the image by grid bucketing (ORB by default, SIFT option).

ORB descriptors are 32 bytes (256 bits), compared by Hamming distance; for the vocabulary's
per-dimension statistics they are meant to be read as a vector of 256 bits (np.unpackbits), which
is what `descriptor_bits` returns. SIFT descriptors are float32 (128,) compared by L2 distance.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from keyplaces.slam.config import FeatureConfig

_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint8)


@dataclass
class Features:
    """Keypoints of one image.

    keypoints: (N, 2) float32 pixels (u, v). octaves: (N,) int16 pyramid level. scales: (N,) float32
    scale of the level (1 at full resolution). responses: (N,) float32 detector response.
    descriptors: (N, 32) uint8 (ORB) or (N, 128) float32 (SIFT).
    """

    keypoints: np.ndarray
    octaves: np.ndarray
    scales: np.ndarray
    responses: np.ndarray
    descriptors: np.ndarray

    def __len__(self) -> int:
        return len(self.keypoints)

    @classmethod
    def empty(cls, descriptor_size: int, descriptor_dtype) -> Features:
        return cls(np.zeros((0, 2), np.float32), np.zeros(0, np.int16), np.zeros(0, np.float32),
                   np.zeros(0, np.float32), np.zeros((0, descriptor_size), descriptor_dtype))


def descriptor_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise distances of two (P, D) descriptor arrays: Hamming bits for uint8, L2 for float32."""
    if a.dtype == np.uint8:
        words_a = np.ascontiguousarray(a).view(np.uint64) if a.shape[1] % 8 == 0 else None
        if words_a is not None:
            xor = np.bitwise_xor(words_a, np.ascontiguousarray(b).view(np.uint64))
            return np.bitwise_count(xor).sum(axis=1, dtype=np.int32).astype(np.float32)
        return _POPCOUNT[np.bitwise_xor(a, b)].sum(axis=1, dtype=np.int32).astype(np.float32)
    return np.linalg.norm(a.astype(np.float32) - b.astype(np.float32), axis=1)


def descriptor_bits(descriptors: np.ndarray) -> np.ndarray:
    """(N, 32) uint8 ORB descriptors as (N, 256) uint8 bit vectors (0/1); float descriptors unchanged."""
    if descriptors.dtype == np.uint8:
        return np.unpackbits(descriptors, axis=1)
    return descriptors


class FeatureExtractor:
    """Detects keypoints, keeps the strongest in each grid cell, then describes the kept ones."""

    def __init__(self, kind: str, n_features: int, grid_cols: int, grid_rows: int, fast_threshold: int = 12,
                 n_levels: int = 6, scale_factor: float = 1.2, refine_corners: bool = False):
        self.kind = kind
        self.refine_corners = refine_corners
        self.n_features = n_features
        self.grid_cols = grid_cols
        self.grid_rows = grid_rows
        self.scale_factor = scale_factor
        if kind == "orb":
            # Detect more than we keep, so that bucketing has weak corners to choose in sparse cells.
            self._detector = cv2.ORB_create(nfeatures=int(n_features * 2), scaleFactor=scale_factor,
                                            nlevels=n_levels, edgeThreshold=19, patchSize=31,
                                            fastThreshold=fast_threshold)
            self.descriptor_size, self.descriptor_dtype = 32, np.uint8
        elif kind == "sift":
            self._detector = cv2.SIFT_create(nfeatures=int(n_features * 2))
            self.descriptor_size, self.descriptor_dtype = 128, np.float32
        else:
            raise ValueError(f"feature kind {kind!r}: expected 'orb' or 'sift'")

    def extract(self, image: np.ndarray, n_features: int | None = None) -> Features:
        """image: (H, W) uint8 grayscale. Returns at most n_features (default: the configured count)."""
        n_keep = self.n_features if n_features is None else n_features
        kps = self._detector.detect(image, None)
        if not kps:
            return Features.empty(self.descriptor_size, self.descriptor_dtype)
        xy = cv2.KeyPoint_convert(kps).reshape(-1, 2)
        response = np.fromiter((kp.response for kp in kps), dtype=np.float32, count=len(kps))
        keep = self._bucket(xy, response, image.shape, n_keep)
        kps = [kps[i] for i in keep]
        kps, desc = self._detector.compute(image, kps)
        if desc is None or not kps:
            return Features.empty(self.descriptor_size, self.descriptor_dtype)
        xy = cv2.KeyPoint_convert(kps).reshape(-1, 2).astype(np.float32)
        if self.kind == "orb":
            octaves = np.fromiter((kp.octave for kp in kps), dtype=np.int16, count=len(kps))
        else:
            # SIFT packs octave and layer into kp.octave; its size is what says the scale.
            octaves = np.clip(np.round(np.log(np.maximum([kp.size / 3.0 for kp in kps], 1.0))
                                       / np.log(self.scale_factor)), 0, 15).astype(np.int16)
        scales = (self.scale_factor ** octaves.astype(np.float32)).astype(np.float32)
        if self.kind == "orb":
            xy = self._level_to_full_resolution(xy, octaves, image.shape)
            if self.refine_corners:
                xy = self._refine(image, xy, octaves)
        return Features(
            keypoints=xy,
            octaves=octaves,
            scales=scales,
            responses=np.fromiter((kp.response for kp in kps), dtype=np.float32, count=len(kps)),
            descriptors=np.ascontiguousarray(desc.astype(self.descriptor_dtype)),
        )

    def _level_to_full_resolution(self, xy: np.ndarray, octaves: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """Exact full-resolution positions of ORB keypoints (N, 2) float32.

        OpenCV reports a corner found at pixel p of pyramid level l as p * scale_factor**l, but level
        l is the image resized to round(W / scale_factor**l) x round(H / ...) with pixel centres
        aligned, so the corner is at (p + 0.5) * W / W_l - 0.5 (and likewise in y). The difference
        is up to about a pixel, grows with the column, and biased the yaw of the odometry."""
        out = xy.astype(np.float64)
        h, w = shape
        for level in np.unique(octaves):
            if level == 0:
                continue
            rows = octaves == level
            scale = float(self.scale_factor) ** int(level)
            level_w, level_h = round(w / scale), round(h / scale)
            p = out[rows] / scale
            out[rows, 0] = (p[:, 0] + 0.5) * (w / level_w) - 0.5
            out[rows, 1] = (p[:, 1] + 0.5) * (h / level_h) - 0.5
        return out.astype(np.float32)

    def _refine(self, image: np.ndarray, xy: np.ndarray, octaves: np.ndarray) -> np.ndarray:
        """Sub-pixel corner positions (cv2.cornerSubPix) of the full-resolution keypoints; a refinement
        that moves more than a pixel is undone."""
        out = xy.copy()
        level0 = np.flatnonzero(octaves == 0)
        if len(level0):
            pts = np.ascontiguousarray(xy[level0].reshape(-1, 1, 2), dtype=np.float32)
            refined = cv2.cornerSubPix(image, pts.copy(), (2, 2), (-1, -1),
                                       (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.01)).reshape(-1, 2)
            small = np.linalg.norm(refined - xy[level0], axis=1) <= 1.0
            out[level0[small]] = refined[small]
        return out

    def _bucket(self, xy: np.ndarray, response: np.ndarray, shape: tuple[int, int], n_keep: int) -> np.ndarray:
        """Indices of the kept keypoints: the strongest per grid cell, topped up by the strongest overall."""
        h, w = shape
        col = np.minimum((xy[:, 0] * self.grid_cols / w).astype(np.int64), self.grid_cols - 1)
        row = np.minimum((xy[:, 1] * self.grid_rows / h).astype(np.int64), self.grid_rows - 1)
        cell = row * self.grid_cols + col
        order = np.lexsort((-response, cell))
        sorted_cell = cell[order]
        first_of_cell = np.searchsorted(sorted_cell, sorted_cell, side="left")
        rank = np.arange(len(order)) - first_of_cell
        quota = max(1, n_keep // (self.grid_cols * self.grid_rows))
        chosen = order[rank < quota]
        if len(chosen) < n_keep:
            unchosen = np.ones(len(xy), dtype=bool)
            unchosen[chosen] = False
            rest = np.flatnonzero(unchosen)
            rest = rest[np.argsort(-response[rest], kind="stable")][: n_keep - len(chosen)]
            chosen = np.concatenate([chosen, rest])
        elif len(chosen) > n_keep:
            chosen = chosen[np.argsort(-response[chosen], kind="stable")][:n_keep]
        return np.sort(chosen)


def build_feature_extractor(config: FeatureConfig) -> FeatureExtractor:
    return FeatureExtractor(config.kind, config.n_features, config.grid_cols, config.grid_rows,
                            config.fast_threshold, config.n_levels, config.scale_factor, config.refine_corners)

"""Depth for keypoints: stereo matching along rectified rows, RGB-D back-projection.

Both give, per left keypoint, a depth and a right-image column `u_right` (for RGB-D that of a
virtual right camera at `rgbd_virtual_baseline_m`), so that bundle adjustment uses stereo factors
for either sensor.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from keyplaces.slam.config import StereoConfig
from keyplaces.slam.features import Features, descriptor_distance


@dataclass
class DepthMeasurements:
    """depth_m: (N,) float32, NaN where unknown. u_right: (N,) float32 right column, NaN where unknown."""

    depth_m: np.ndarray
    u_right: np.ndarray


def _candidate_pairs(left_v: np.ndarray, right_v: np.ndarray, tolerance: np.ndarray):
    """All (left, right) index pairs whose rows differ by at most tolerance[left]: two (P,) int64 arrays."""
    order = np.argsort(right_v, kind="stable")
    sorted_v = right_v[order]
    lo = np.searchsorted(sorted_v, left_v - tolerance, side="left")
    hi = np.searchsorted(sorted_v, left_v + tolerance, side="right")
    counts = hi - lo
    left_idx = np.repeat(np.arange(len(left_v)), counts)
    offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    right_idx = order[np.repeat(lo, counts) + offsets]
    return left_idx, right_idx


def _best_per_group(groups: np.ndarray, cost: np.ndarray, n_groups: int):
    """For each group id, the position (into groups) of its lowest cost and the second-lowest cost."""
    order = np.lexsort((cost, groups))
    g = groups[order]
    first = np.ones(len(g), dtype=bool)
    first[1:] = g[1:] != g[:-1]
    best_pos = np.full(n_groups, -1, dtype=np.int64)
    best_pos[g[first]] = order[first]
    second = np.full(n_groups, np.inf, dtype=np.float32)
    is_second = np.zeros(len(g), dtype=bool)
    is_second[1:] = first[:-1] & ~first[1:]
    second[g[is_second]] = cost[order][is_second]
    return best_pos, second


class StereoMatcher:
    """Matches each left keypoint to a right keypoint on the same rectified row.

    Candidates lie within `row_tolerance_px` (scaled by the keypoint's octave) and the disparity
    range; the best descriptor match must also be the right keypoint's best (left-right check);
    the disparity is refined to sub-pixel by a SAD patch search along the row and a parabola fit.
    `disparity_offset_px` is subtracted from every measured disparity (the pair's calibration
    error, estimated online by `DisparityOffsetEstimator`); u_right is corrected with it.
    """

    def __init__(self, fx: float, baseline_m: float, config: StereoConfig):
        self.fx = fx
        self.baseline_m = baseline_m
        self.config = config
        self.disparity_offset_px = 0.0

    def match(self, left: Features, right: Features, left_image: np.ndarray,
              right_image: np.ndarray) -> DepthMeasurements:
        n = len(left)
        depth = np.full(n, np.nan, dtype=np.float32)
        u_right = np.full(n, np.nan, dtype=np.float32)
        if n == 0 or len(right) == 0:
            return DepthMeasurements(depth, u_right)
        cfg = self.config
        li, ri = _candidate_pairs(left.keypoints[:, 1], right.keypoints[:, 1],
                                  cfg.row_tolerance_px * left.scales)
        disparity = left.keypoints[li, 0] - right.keypoints[ri, 0]
        ok = (disparity >= cfg.min_disparity_px) & (disparity <= cfg.max_disparity_px)
        ok &= np.abs(left.octaves[li] - right.octaves[ri]) <= 1
        li, ri = li[ok], ri[ok]
        if len(li) == 0:
            return DepthMeasurements(depth, u_right)
        cost = descriptor_distance(left.descriptors[li], right.descriptors[ri])
        best_left, _ = _best_per_group(li, cost, n)
        best_right, _ = _best_per_group(ri, cost, len(right))
        has = np.flatnonzero(best_left >= 0)
        pos = best_left[has]
        mutual = best_right[ri[pos]] == pos
        good = mutual & (cost[pos] <= cfg.max_descriptor_distance)
        left_ids, right_ids = li[pos[good]], ri[pos[good]]
        if len(left_ids) == 0:
            return DepthMeasurements(depth, u_right)
        d, ok = self._subpixel(left.keypoints[left_ids], right.keypoints[right_ids, 0], left_image, right_image)
        left_ids, d = left_ids[ok], d[ok] - np.float32(self.disparity_offset_px)
        u_r = left.keypoints[left_ids, 0] - d
        z = self.fx * self.baseline_m / np.maximum(d, 1e-6)
        ok = (d >= max(cfg.min_disparity_px, 1e-3)) & (z <= cfg.max_depth_m)
        depth[left_ids[ok]] = z[ok]
        u_right[left_ids[ok]] = u_r[ok]
        return DepthMeasurements(depth, u_right)

    def guided(self, left_xy: np.ndarray, predicted_u_right: np.ndarray, left_image: np.ndarray,
               right_image: np.ndarray, search_px: int) -> DepthMeasurements:
        """Depth of keypoints whose right column is predicted (from a tracked landmark), measured by
        Lucas-Kanade alignment of the left patch in the right image started at the prediction (a
        sub-pixel left position gives a sub-pixel disparity): no right-image features are needed.

        left_xy: (M, 2) float32, predicted_u_right: (M,) float32. Returns (M,) depth and u_right, NaN
        where the alignment failed, left the row (rectified images: more than row_tolerance_px),
        moved more than search_px from the prediction, or the disparity is out of range."""
        cfg = self.config
        m = len(left_xy)
        depth = np.full(m, np.nan, dtype=np.float32)
        u_right = np.full(m, np.nan, dtype=np.float32)
        valid = np.flatnonzero(np.isfinite(predicted_u_right))
        if len(valid) == 0:
            return DepthMeasurements(depth, u_right)
        start = np.ascontiguousarray(left_xy[valid], dtype=np.float32).reshape(-1, 1, 2)
        guess = start.copy()
        predicted = (predicted_u_right[valid] - self.disparity_offset_px).astype(np.float32)
        guess[:, 0, 0] = predicted
        w = 2 * cfg.subpixel_window_px + 1
        found, status, _ = cv2.calcOpticalFlowPyrLK(
            left_image, right_image, start, guess, winSize=(w, w), maxLevel=0,
            criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.01), flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        found = found.reshape(-1, 2)
        d = (left_xy[valid, 0] - found[:, 0] - self.disparity_offset_px).astype(np.float32)
        ok = ((status.ravel() == 1) & (np.abs(found[:, 1] - left_xy[valid, 1]) <= cfg.row_tolerance_px)
              & (np.abs(found[:, 0] - predicted) <= search_px))
        z = self.fx * self.baseline_m / np.maximum(d, 1e-6)
        ok &= (d >= max(cfg.min_disparity_px, 1e-3)) & (d <= cfg.max_disparity_px) & (z <= cfg.max_depth_m)
        depth[valid[ok]] = z[ok]
        u_right[valid[ok]] = left_xy[valid[ok], 0] - d[ok]
        return DepthMeasurements(depth, u_right)

    def _subpixel(self, left_xy: np.ndarray, right_u: np.ndarray, left_image: np.ndarray,
                  right_image: np.ndarray, search_px: int | None = None):
        """Refined disparities (M,) float32 and a (M,) bool mask of the refinements that converged,
        searching search_px (default: the window half-size) either side of right_u.

        The left patch is centred on the keypoint's rounded pixel, so the disparity is measured from there."""
        w = self.config.subpixel_window_px
        search = w if search_px is None else int(search_px)
        h, width = left_image.shape
        ul = np.round(left_xy[:, 0]).astype(np.int64)
        vl = np.round(left_xy[:, 1]).astype(np.int64)
        ur = np.round(right_u).astype(np.int64)
        margin = w + search + 1
        inside = (vl >= w) & (vl < h - w) & (ul >= w) & (ul < width - w) & (ur >= margin) & (ur < width - margin)
        out = (left_xy[:, 0] - right_u).astype(np.float32)
        ok = np.zeros(len(ul), dtype=bool)
        idx = np.flatnonzero(inside)
        if len(idx) == 0:
            return out, ok
        dy = np.arange(-w, w + 1)
        offsets = np.arange(-search, search + 1)
        rows = vl[idx, None] + dy[None, :]                                   # (M, P)
        left_patch = left_image[rows[:, :, None], (ul[idx, None] + dy[None, :])[:, None, :]].astype(np.float32)
        right_cols = ur[idx, None, None] + offsets[None, :, None] + dy[None, None, :]   # (M, S, P)
        right_patch = right_image[rows[:, None, :, None], right_cols[:, :, None, :]].astype(np.float32)
        left_patch -= left_patch.mean(axis=(1, 2), keepdims=True)
        right_patch -= right_patch.mean(axis=(2, 3), keepdims=True)
        sad = np.abs(right_patch - left_patch[:, None]).sum(axis=(2, 3))    # (M, S)
        best = sad.argmin(axis=1)
        interior = (best > 0) & (best < len(offsets) - 1)
        m = np.arange(len(idx))
        b = np.clip(best, 1, len(offsets) - 2)
        c_minus, c0, c_plus = sad[m, b - 1], sad[m, b], sad[m, b + 1]
        denom = c_minus - 2 * c0 + c_plus
        delta = np.where(denom > 1e-6, 0.5 * (c_minus - c_plus) / np.maximum(denom, 1e-6), 0.0)
        converged = interior & (np.abs(delta) <= 1.0)
        out[idx] = (ul[idx] - (ur[idx] + offsets[b] + delta)).astype(np.float32)
        ok[idx] = converged
        return out, ok


def depth_from_rgbd(keypoints: np.ndarray, depth_image_m: np.ndarray, fx: float, virtual_baseline_m: float,
                    max_depth_m: float) -> DepthMeasurements:
    """Depth at each keypoint from a registered depth image (0 or NaN = none); keypoints (N, 2) float32."""
    h, w = depth_image_m.shape
    u = np.clip(np.round(keypoints[:, 0]).astype(np.int64), 0, w - 1)
    v = np.clip(np.round(keypoints[:, 1]).astype(np.int64), 0, h - 1)
    z = depth_image_m[v, u].astype(np.float32)
    z = np.where(np.isfinite(z) & (z > 0) & (z <= max_depth_m), z, np.nan).astype(np.float32)
    return DepthMeasurements(z, (keypoints[:, 0] - fx * virtual_baseline_m / z).astype(np.float32))

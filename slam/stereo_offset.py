"""Online estimate of a rectified stereo pair's disparity offset.

A rectified pair whose calibration is slightly off measures every disparity shifted by the same
amount (a difference of the two principal points' columns): d_measured = fx * baseline / z + offset.
A fraction of a pixel is a depth error that grows with the depth (at 30 m on KITTI, 0.2 px is 1.7 %),
and the odometry's scale takes it on. The offset can be told apart from the scale: a landmark
triangulated by the motion between two keyframes far apart has the depth z_motion = s * z, s the
odometry's scale error, so its stereo disparity is d = (fx * baseline / z_motion) * s + offset, a
line in 1 / z_motion whose intercept is the offset and whose slope is the scale. The estimator
collects such pairs from the keyframes and fits the line robustly (Huber IRLS) over the most recent
ones; `offset_px` is what the stereo matcher adds back (with the sign that makes the disparities
right: corrected = measured - offset)."""

from __future__ import annotations

import numpy as np


class DisparityOffsetEstimator:
    """samples_: (N, 3) float64 rows (batch, fx * baseline / z_motion, measured disparity before any
    correction), the latest max_samples of them; a batch is one keyframe's pairs, triangulated
    under the poses of that moment, so each batch has its own scale (the odometry's scale changes as
    the offset is corrected) while the offset is common to all. offset_px: the current estimate (0
    until min_samples pairs have been seen and the offset's standard error is below
    max_standard_error_px). An estimate smaller than min_offset_px is taken as no offset: a depth
    bias of the motion triangulation that is not constant in inverse depth moves the intercept by
    about a tenth of a pixel where the true offset is zero."""

    def __init__(self, min_offset_px: float = 0.15, min_samples: int = 100, max_samples: int = 3000,
                 max_offset_px: float = 1.0, huber_px: float = 0.5, max_standard_error_px: float = 0.05):
        self.min_offset_px = min_offset_px
        self.min_samples = min_samples
        self.max_samples = max_samples
        self.max_offset_px = max_offset_px
        self.huber_px = huber_px
        self.max_standard_error_px = max_standard_error_px
        self.samples_ = np.zeros((0, 3))
        self.offset_px = 0.0
        self.batches_ = 0

    def add(self, motion_disparity_px: np.ndarray, measured_disparity_px: np.ndarray) -> float:
        """Add one batch of pairs ((M,) and (M,) float) and refit; returns the change of offset_px."""
        new = np.column_stack([np.full(len(motion_disparity_px), float(self.batches_)), motion_disparity_px,
                               measured_disparity_px]).astype(np.float64)
        new = new[np.isfinite(new).all(axis=1)]
        self.batches_ += 1
        self.samples_ = np.vstack([self.samples_, new])[-self.max_samples:]
        before = self.offset_px
        fit = self.fit()
        if fit is not None:
            self.offset_px = fit
        return self.offset_px - before

    def fit(self) -> float | None:
        """The common intercept of measured = slope_batch * motion + intercept (Huber IRLS,
        alternating the batch slopes and the intercept), or None while the samples are too few or
        leave the intercept too uncertain."""
        if len(self.samples_) < self.min_samples:
            return None
        _, batch = np.unique(self.samples_[:, 0], return_inverse=True)
        x, y = self.samples_[:, 1], self.samples_[:, 2]
        nbatches_ = int(batch.max()) + 1
        w = np.ones_like(x)
        offset = 0.0
        for _ in range(30):
            for _ in range(3):
                slope = (np.bincount(batch, w * x * (y - offset), nbatches_)
                         / np.maximum(np.bincount(batch, w * x * x, nbatches_), 1e-12))
                offset = float((w * (y - slope[batch] * x)).sum() / w.sum())
            r = y - slope[batch] * x - offset
            w_new = np.where(np.abs(r) <= self.huber_px, 1.0, self.huber_px / np.maximum(np.abs(r), 1e-12))
            if np.allclose(w_new, w, atol=1e-4):
                break
            w = w_new
        sigma2 = float((w * r ** 2).sum() / max(w.sum() - nbatches_ - 1, 1.0))
        sw, swx, swxx = (np.bincount(batch, v, nbatches_) for v in (w, w * x, w * x * x))
        information = float((sw - swx ** 2 / np.maximum(swxx, 1e-12)).sum())
        if information <= 0 or np.sqrt(sigma2 / information) > self.max_standard_error_px:
            return None
        if abs(offset) < self.min_offset_px:
            return 0.0
        return float(np.clip(offset, -self.max_offset_px, self.max_offset_px))

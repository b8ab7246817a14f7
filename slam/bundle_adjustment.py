"""Local bundle adjustment over a sliding window of keyframes with GTSAM.

Keypoints with a right-image column give `GenericStereoFactor3D` (stereo, and RGB-D through a
virtual right camera); the others give projection factors. Every factor has a Huber kernel. The
oldest keyframes of the window are held by tight priors (the gauge; two for mono, whose scale is
free too), so that the optimised relative poses and their marginal covariances are well defined.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import gtsam
import numpy as np

from keyplaces.slam.config import BundleAdjustmentConfig
from keyplaces.slam.geometry import project, relative_covariance, transform
from keyplaces.slam.types import KeyframeRecord

log = logging.getLogger(__name__)

_FIXED_SIGMA = 1e-6


def pose_key(kf_id: int) -> int:
    return gtsam.symbol("x", kf_id)


def landmark_key(landmark_id: int) -> int:
    return gtsam.symbol("l", landmark_id)


@dataclass
class BundleAdjustmentResult:
    """poses: {kf_id: (4, 4) T_w_c}; points: {landmark_id: (3,) float64}; outliers: [(kf_id, feature)];
    covariance_last: (6, 6) covariance of the newest keyframe relative to the one before, or None."""

    poses: dict[int, np.ndarray]
    points: dict[int, np.ndarray]
    outliers: list[tuple[int, int]]
    covariance_last: np.ndarray | None
    initial_error: float
    final_error: float


class LocalBundleAdjuster:
    def __init__(self, fx: float, fy: float, cx: float, cy: float, baseline_m: float | None,
                 config: BundleAdjustmentConfig):
        self.config = config
        self.K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        self.baseline_m = baseline_m
        self._mono_cal = gtsam.Cal3_S2(fx, fy, 0.0, cx, cy)
        self._stereo_cal = gtsam.Cal3_S2Stereo(fx, fy, 0.0, cx, cy, baseline_m) if baseline_m else None
        self._huber = gtsam.noiseModel.mEstimator.Huber.Create(config.huber_k)
        self._noise_cache: dict[tuple[int, float], object] = {}
        self._factor_cache: dict[int, dict[int, tuple]] = {}

    def _noise(self, dim: int, scale: float):
        key = (dim, round(float(scale), 3))
        model = self._noise_cache.get(key)
        if model is None:
            base = gtsam.noiseModel.Isotropic.Sigma(dim, self.config.pixel_sigma * key[1])
            model = gtsam.noiseModel.Robust.Create(self._huber, base)
            self._noise_cache[key] = model
        return model

    def optimise(self, keyframes: list[KeyframeRecord], points_w: dict[int, np.ndarray], n_fixed: int,
                 want_covariance: bool = True, baseline_sigma_m: float | None = None) -> BundleAdjustmentResult | None:
        """keyframes: the window, oldest first; points_w: current landmark positions by id.

        baseline_sigma_m: mono two-view start (n_fixed=1): the distance between the first two
        keyframes is held at its current value with this sigma (the scale gauge), so that the second
        keyframe's pose, and the covariance of the link, are defined up to that scale."""
        if len(keyframes) <= n_fixed:
            return None
        self.forget_factors({kf.id for kf in keyframes})
        obs_count: dict[int, int] = {}
        stereo_count: dict[int, int] = {}
        for kf in keyframes:
            observed = kf.landmark_ids >= 0
            for lm, has_right in zip(kf.landmark_ids[observed], np.isfinite(kf.u_right[observed])):
                obs_count[int(lm)] = obs_count.get(int(lm), 0) + 1
                stereo_count[int(lm)] = stereo_count.get(int(lm), 0) + int(has_right)
        # With a stereo sensor a landmark seen only by projections over a short baseline is
        # indeterminate in depth; it needs one stereo observation in the window.
        need_stereo = self._stereo_cal is not None and n_fixed < 2
        chosen = [lm for lm, c in obs_count.items()
                  if c >= 2 and lm in points_w and (not need_stereo or stereo_count[lm] > 0)]
        if len(chosen) > self.config.max_landmarks:
            chosen.sort(key=lambda lm: (-obs_count[lm], lm))
            chosen = chosen[: self.config.max_landmarks]
        chosen_set = set(chosen)
        if len(chosen) < 10:
            return None
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        fixed_noise = gtsam.noiseModel.Isotropic.Sigma(6, _FIXED_SIGMA)
        observations = []
        for i, kf in enumerate(keyframes):
            key = pose_key(kf.id)
            values.insert(key, gtsam.Pose3(kf.T_w_c))
            if i < n_fixed:
                graph.add(gtsam.PriorFactorPose3(key, gtsam.Pose3(kf.T_w_c), fixed_noise))
            for f, lm, factor in self._factors(kf):
                if lm in chosen_set:
                    graph.add(factor)
                    observations.append((kf.id, f, lm))
        for lm in chosen:
            values.insert(landmark_key(lm), np.asarray(points_w[lm], dtype=np.float64))
        if baseline_sigma_m is not None:
            a, b = keyframes[0], keyframes[1]
            distance = float(np.linalg.norm(a.T_w_c[:3, 3] - b.T_w_c[:3, 3]))
            graph.add(gtsam.RangeFactorPose3(pose_key(a.id), pose_key(b.id), distance,
                                             gtsam.noiseModel.Isotropic.Sigma(1, baseline_sigma_m)))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.config.max_iterations)
        params.setRelativeErrorTol(1e-4)
        optimiser = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        initial_error = graph.error(values)
        try:
            result = optimiser.optimize()
        except RuntimeError as exc:  # an indeterminate system; keep the current estimate
            log.warning("local bundle adjustment failed (%s); estimate kept", " ".join(str(exc).split()[:12]))
            return None
        final_error = graph.error(result)
        poses = {kf.id: result.atPose3(pose_key(kf.id)).matrix() for kf in keyframes[n_fixed:]}
        points = {lm: result.atPoint3(landmark_key(lm)) for lm in chosen}
        outliers = self._outliers(keyframes, poses, points, observations)
        covariance = None
        if want_covariance and len(keyframes) >= 2:
            covariance = self._last_relative_covariance(graph, result, keyframes)
        return BundleAdjustmentResult(poses, points, outliers, covariance, initial_error, final_error)

    def _factors(self, kf: KeyframeRecord) -> list:
        """(feature, landmark id, factor) of every observation of keyframe kf. A factor is made once
        per observation and kept while the keyframe is in the window: its measurement does not
        change (a shifted right column calls forget_factors); an observation whose feature now
        belongs to another landmark, or a new one, gets a new factor."""
        cache = self._factor_cache.setdefault(kf.id, {})
        key = pose_key(kf.id)
        features = np.flatnonzero(kf.landmark_ids >= 0)
        out = []
        for f, lm in zip(features.tolist(), kf.landmark_ids[features].tolist()):
            entry = cache.get(f)
            if entry is None or entry[0] != lm:
                (u, v), ur, scale = kf.keypoints[f].tolist(), float(kf.u_right[f]), float(kf.scales[f])
                if self._stereo_cal is not None and not math.isnan(ur):
                    factor = gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(u, ur, v), self._noise(3, scale), key,
                                                         landmark_key(lm), self._stereo_cal)
                else:
                    factor = gtsam.GenericProjectionFactorCal3_S2(np.array([u, v]), self._noise(2, scale), key,
                                                                  landmark_key(lm), self._mono_cal)
                entry = cache[f] = (lm, factor)
            out.append((f, lm, entry[1]))
        return out

    def forget_factors(self, keep_ids=None) -> None:
        """Drop the kept factors: all of them (keyframes' measurements changed), or those of keyframes
        not in keep_ids."""
        if keep_ids is None:
            self._factor_cache.clear()
        else:
            for kf_id in [k for k in self._factor_cache if k not in keep_ids]:
                del self._factor_cache[kf_id]

    def _outliers(self, keyframes, poses, points, observations) -> list[tuple[int, int]]:
        if not observations:
            return []
        by_id = {kf.id: kf for kf in keyframes}
        obs = np.array(observations, dtype=np.int64)
        out = []
        chi2 = self.config.outlier_chi2
        for kf_id in np.unique(obs[:, 0]):
            kf = by_id[int(kf_id)]
            T_w_c = poses.get(int(kf_id), kf.T_w_c)
            rows = obs[obs[:, 0] == kf_id]
            pts = np.array([points[int(lm)] for lm in rows[:, 2]])
            T_c_w = np.linalg.inv(T_w_c)
            uv, z = project(pts, T_c_w, self.K)
            meas = kf.keypoints[rows[:, 1]].astype(np.float64)
            err2 = ((uv - meas) ** 2).sum(axis=1)
            ur = kf.u_right[rows[:, 1]]
            has_r = np.isfinite(ur) & (self.baseline_m is not None)
            if self.baseline_m:
                pc = transform(T_c_w, pts)
                ur_pred = uv[:, 0] - self.K[0, 0] * self.baseline_m / np.where(np.abs(pc[:, 2]) > 1e-9, pc[:, 2], 1e-9)
                err2 = err2 + np.where(has_r, (ur_pred - np.nan_to_num(ur)) ** 2, 0.0)
            sigma2 = (self.config.pixel_sigma * kf.scales[rows[:, 1]]) ** 2
            # chi2 is the 3-dof threshold (stereo); a 2-dof projection uses the 95 % value 5.991 scaled alike.
            bad = (err2 / sigma2 > np.where(has_r, chi2, chi2 * 5.991 / 7.815)) | (z <= 0)
            out.extend((int(kf_id), int(f)) for f in rows[bad, 1])
        return out

    def _last_relative_covariance(self, graph, result, keyframes) -> np.ndarray | None:
        prev, cur = keyframes[-2], keyframes[-1]
        try:
            marginals = gtsam.Marginals(graph, result)
            joint = marginals.jointMarginalCovariance([pose_key(prev.id), pose_key(cur.id)]).fullMatrix()
        except RuntimeError as exc:
            # Rare (an ill-conditioned landmark in the window); the pose graph then uses its documented
            # fallback covariance and summary.json lists the keyframe.
            log.info("keyframe %d: no marginal covariance (%s)", cur.id, " ".join(str(exc).split()[:12]))
            return None
        T_w_prev = result.atPose3(pose_key(prev.id)).matrix()
        T_w_cur = result.atPose3(pose_key(cur.id)).matrix()
        return relative_covariance(T_w_prev, T_w_cur, joint)

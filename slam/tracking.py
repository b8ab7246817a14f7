"""Frame-to-map tracking: projection search of the local map's landmarks around a predicted pose,
then PnP + RANSAC and a Levenberg-Marquardt refinement of the reprojection error."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from keyplaces.slam.features import Features, descriptor_distance
from keyplaces.slam.geometry import pose_from_rvec_tvec, project, rvec_tvec_from_pose, transform


@dataclass
class Matches:
    """landmark_rows: (M,) int64 rows into the searched landmark arrays; keypoint_ids: (M,) int64."""

    landmark_rows: np.ndarray
    keypoint_ids: np.ndarray

    def __len__(self) -> int:
        return len(self.keypoint_ids)


def projection_search(points_w: np.ndarray, descriptors: np.ndarray, T_c_w: np.ndarray, K: np.ndarray,
                      image_size: tuple[int, int], features: Features, tree: cKDTree | None, radius_px: float,
                      max_distance: float, ratio: float) -> Matches:
    """Match landmarks (points_w (L, 3) float64, descriptors (L, D)) to the frame's keypoints near
    their projections under T_c_w: best descriptor within radius_px, a ratio test against the
    second best, and each keypoint given to one landmark at most (the closest in descriptor)."""
    empty = Matches(np.zeros(0, np.int64), np.zeros(0, np.int64))
    if len(points_w) == 0 or len(features) == 0 or tree is None:
        return empty
    uv, z = project(points_w, T_c_w, K)
    w, h = image_size
    visible = np.flatnonzero((z > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h))
    if len(visible) == 0:
        return empty
    # The nearest keypoints within the radius, at most max_candidates of them (fixed-shape arrays).
    max_candidates = 8 if radius_px <= 20 else 16
    dist, nearest = tree.query(uv[visible], k=min(max_candidates, len(features)), distance_upper_bound=radius_px)
    dist, nearest = dist.reshape(len(visible), -1), nearest.reshape(len(visible), -1)
    inside = np.isfinite(dist)
    if not inside.any():
        return empty
    kp_ids = nearest[inside].astype(np.int64)
    rows = np.broadcast_to(visible[:, None], inside.shape)[inside]
    cost = descriptor_distance(descriptors[rows], features.descriptors[kp_ids])
    hamming = descriptors.dtype == np.uint8
    order = _order_by(rows, cost, hamming)
    rows_s, cost_s, kp_s = rows[order], cost[order], kp_ids[order]
    first = np.ones(len(rows_s), dtype=bool)
    first[1:] = rows_s[1:] != rows_s[:-1]
    starts = np.flatnonzero(first)
    second = np.full(len(starts), np.inf, dtype=np.float32)
    has_second = np.append(starts[1:], len(rows_s)) - starts > 1
    second[has_second] = cost_s[starts[has_second] + 1]
    best_cost = cost_s[starts]
    keep = (best_cost <= max_distance) & (best_cost <= ratio * second)
    cand_rows, cand_kps, cand_cost = rows_s[starts][keep], kp_s[starts][keep], best_cost[keep]
    order = _order_by(cand_kps, cand_cost, hamming)
    cand_kps_s = cand_kps[order]
    unique = np.ones(len(order), dtype=bool)
    unique[1:] = cand_kps_s[1:] != cand_kps_s[:-1]
    chosen = order[unique]
    return Matches(cand_rows[chosen], cand_kps[chosen])


def _order_by(keys: np.ndarray, cost: np.ndarray, hamming: bool) -> np.ndarray:
    """np.lexsort((cost, keys)): by non-negative int keys, then by cost, ties in input order. Hamming
    costs (whole numbers of bits, below 2**16) are packed with the key into one int64 for a single
    stable argsort, several times quicker than lexsort's two passes."""
    if hamming:
        return np.argsort(keys.astype(np.int64) << 16 | cost.astype(np.int64), kind="stable")
    return np.lexsort((cost, keys))


def match_by_descriptor(descriptors_a: np.ndarray, descriptors_b: np.ndarray, ratio: float,
                        max_distance: float) -> Matches:
    """Appearance-only matches of descriptors_a (L, D) to descriptors_b (N, D): nearest neighbour by
    Hamming (uint8) or L2 (float32) through cv2.BFMatcher, a ratio test, and a keypoint of b claimed
    by two rows of a dropped for both. landmark_rows index a, keypoint_ids index b."""
    empty = Matches(np.zeros(0, np.int64), np.zeros(0, np.int64))
    if descriptors_a is None or len(descriptors_a) < 2 or len(descriptors_b) < 2:
        return empty
    norm = cv2.NORM_HAMMING if descriptors_a.dtype == np.uint8 else cv2.NORM_L2
    knn = cv2.BFMatcher(norm).knnMatch(descriptors_a, descriptors_b, k=2)
    pairs = [(m[0].queryIdx, m[0].trainIdx) for m in knn
             if len(m) == 2 and m[0].distance <= max_distance and m[0].distance < ratio * m[1].distance]
    if not pairs:
        return empty
    ia, ib = np.array(pairs, dtype=np.int64).T
    unique_b, counts = np.unique(ib, return_counts=True)
    keep = np.isin(ib, unique_b[counts == 1])
    return Matches(ia[keep], ib[keep])


@dataclass
class PoseEstimate:
    """T_c_w: (4, 4) float64; inliers: (M,) bool over the matches given."""

    T_c_w: np.ndarray
    inliers: np.ndarray


def estimate_pose(points_w: np.ndarray, keypoints: np.ndarray, K: np.ndarray, T_c_w_guess: np.ndarray,
                  reprojection_px: float, iterations: int, seed: int,
                  guess_inlier_ratio: float | None = None) -> PoseEstimate | None:
    """PnP + RANSAC from a guess, then LM refinement on the inliers and a re-selection of inliers.

    guess_inlier_ratio: first refine from the guess alone (the matches within twice reprojection_px
    of it as the first inliers); when at least this share of the matches end up inliers, the guess
    was good and RANSAC is skipped. points_w: (M, 3) float64; keypoints: (M, 2) float32. None when
    no consistent pose is found.
    """
    if len(points_w) < 6:
        return None
    if guess_inlier_ratio is not None:
        from_guess = refine_pose(points_w, keypoints, K, T_c_w_guess, reprojection_px)
        if from_guess is not None and from_guess.inliers.sum() >= guess_inlier_ratio * len(points_w):
            return from_guess
    obj = np.ascontiguousarray(points_w, dtype=np.float64)
    img = np.ascontiguousarray(keypoints, dtype=np.float64)
    rvec, tvec = rvec_tvec_from_pose(T_c_w_guess)
    cv2.setRNGSeed(seed)
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, None, rvec.copy(), tvec.copy(), useExtrinsicGuess=True,
                                                 iterationsCount=iterations, reprojectionError=reprojection_px,
                                                 confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE)
    except cv2.error:
        return None
    if not ok or inl is None or len(inl) < 6:
        return None
    inliers = np.zeros(len(obj), dtype=bool)
    inliers[inl.ravel()] = True
    return refine_pose(obj, img, K, pose_from_rvec_tvec(rvec, tvec), reprojection_px, inliers)


def refine_pose(points_w: np.ndarray, keypoints: np.ndarray, K: np.ndarray, T_c_w: np.ndarray,
                reprojection_px: float, inliers: np.ndarray | None = None) -> PoseEstimate | None:
    """Levenberg-Marquardt on the reprojection error of the inliers (all when None), re-selecting the
    inliers by reprojection_px after each pass. points_w (M, 3), keypoints (M, 2)."""
    obj = np.ascontiguousarray(points_w, dtype=np.float64)
    img = np.ascontiguousarray(keypoints, dtype=np.float64)
    if inliers is None:
        uv, z = project(obj, T_c_w, K)
        inliers = (z > 0) & (np.linalg.norm(uv - img, axis=1) <= 2 * reprojection_px)
    if inliers.sum() < 6:
        return None
    rvec, tvec = rvec_tvec_from_pose(T_c_w)
    for _ in range(3):
        rvec, tvec = cv2.solvePnPRefineLM(obj[inliers], img[inliers], K, None, rvec, tvec)
        T_c_w = pose_from_rvec_tvec(rvec, tvec)
        uv, z = project(obj, T_c_w, K)
        err = np.linalg.norm(uv - img, axis=1)
        new_inliers = (z > 0) & (err <= reprojection_px)
        if new_inliers.sum() < 6:
            return None
        if np.array_equal(new_inliers, inliers):
            break
        inliers = new_inliers
    return PoseEstimate(pose_from_rvec_tvec(rvec, tvec), inliers)


def refine_pose_stereo(points_w: np.ndarray, keypoints: np.ndarray, u_right: np.ndarray, scales: np.ndarray,
                       K: np.ndarray, baseline_m: float | None, T_c_w: np.ndarray, iterations: int = 10,
                       chi2_stereo: float = 7.815, chi2_mono: float = 5.991) -> PoseEstimate | None:
    """Motion-only bundle adjustment: Gauss-Newton with a Huber kernel on the left reprojection error
    and, where the frame measured it (u_right finite), the right-image column too.

    points_w (M, 3) float64, keypoints (M, 2), u_right (M,) NaN where none, scales (M,) octave scales
    (sigma = scale pixels). Inliers: whitened squared error below the chi2 value of 3 or 2 dof.
    """
    pts = np.asarray(points_w, dtype=np.float64)
    uv_meas = np.asarray(keypoints, dtype=np.float64)
    has_r = np.isfinite(u_right) if baseline_m else np.zeros(len(pts), dtype=bool)
    ur_meas = np.where(has_r, u_right, 0.0).astype(np.float64)
    inv_sigma = 1.0 / np.asarray(scales, dtype=np.float64)
    fx, fy = K[0, 0], K[1, 1]
    b = float(baseline_m or 0.0)
    T = T_c_w.copy()
    inliers = np.ones(len(pts), dtype=bool)
    converged = False
    for it in range(iterations):
        pc = transform(T, pts)
        z = pc[:, 2]
        front = z > 1e-3
        zs = np.where(front, z, 1.0)
        u = fx * pc[:, 0] / zs + K[0, 2]
        v = fy * pc[:, 1] / zs + K[1, 2]
        ur = u - fx * b / zs
        r = np.empty((len(pts), 3))
        r[:, 0], r[:, 1], r[:, 2] = u - uv_meas[:, 0], v - uv_meas[:, 1], np.where(has_r, ur - ur_meas, 0.0)
        r *= inv_sigma[:, None]
        err2 = (r ** 2).sum(axis=1)
        inliers = front & (err2 <= np.where(has_r, chi2_stereo, chi2_mono))
        if inliers.sum() < 6:
            return None
        if it == iterations - 1 or converged:
            break
        # d(u, v, ur)/d(point in camera), then d(point)/d(xi) = [-[p]x | I] for T <- Exp(xi) T
        x, y = pc[:, 0], pc[:, 1]
        J_p = np.zeros((len(pts), 3, 3))                                              # (M, 3, 3)
        J_p[:, 0, 0], J_p[:, 0, 2] = fx / zs, -fx * x / zs ** 2
        J_p[:, 1, 1], J_p[:, 1, 2] = fy / zs, -fy * y / zs ** 2
        J_p[:, 2, 0], J_p[:, 2, 2] = fx / zs, -fx * (x - b) / zs ** 2
        J_p *= inv_sigma[:, None, None]
        J_p[~has_r, 2] = 0.0
        p_hat = np.zeros((len(pts), 3, 3))
        p_hat[:, 0, 1], p_hat[:, 0, 2], p_hat[:, 1, 2] = -pc[:, 2], pc[:, 1], -pc[:, 0]
        p_hat[:, 1, 0], p_hat[:, 2, 0], p_hat[:, 2, 1] = pc[:, 2], -pc[:, 1], pc[:, 0]
        J = np.concatenate([-J_p @ p_hat, J_p], axis=2)                              # (M, 3, 6)
        norm = np.sqrt(err2)
        k = np.sqrt(chi2_stereo)
        w = np.where(norm <= k, 1.0, k / np.maximum(norm, 1e-12)) * front
        wJ = w[:, None, None] * J
        H = np.einsum("mri,mrj->ij", wJ, J)
        g = np.einsum("mri,mr->i", wJ, r)
        try:
            delta = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
        except np.linalg.LinAlgError:
            return None
        step = np.eye(4)
        step[:3, :3], _ = cv2.Rodrigues(delta[:3].reshape(3, 1))
        step[:3, 3] = delta[3:]
        T = step @ T
        # converged: one more pass selects the inliers at this pose
        converged = bool(np.linalg.norm(delta) < 1e-6)
    return PoseEstimate(T, inliers)

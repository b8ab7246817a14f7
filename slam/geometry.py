"""Small SE(3) helpers on (4, 4) float64 matrices."""

from __future__ import annotations

import cv2
import numpy as np


def invert(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """points: (N, 3) -> (N, 3) float64, T @ p."""
    return points @ T[:3, :3].T + T[:3, 3]


def project(points_w: np.ndarray, T_c_w: np.ndarray, K: np.ndarray):
    """Pixels (N, 2) float64 and depths (N,) float64 of world points seen from T_c_w."""
    pc = transform(T_c_w, np.asarray(points_w, dtype=np.float64))
    z = pc[:, 2]
    safe = np.where(np.abs(z) > 1e-9, z, 1e-9)
    uv = np.stack([K[0, 0] * pc[:, 0] / safe + K[0, 2], K[1, 1] * pc[:, 1] / safe + K[1, 2]], axis=1)
    return uv, z


def back_project(keypoints: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """keypoints (N, 2), depth (N,) -> (N, 3) float32 camera-frame points (NaN where depth is NaN)."""
    x = (keypoints[:, 0] - K[0, 2]) / K[0, 0] * depth
    y = (keypoints[:, 1] - K[1, 2]) / K[1, 1] * depth
    return np.stack([x, y, depth], axis=1).astype(np.float32)


def rvec_tvec_from_pose(T: np.ndarray):
    rvec, _ = cv2.Rodrigues(np.ascontiguousarray(T[:3, :3]))
    return rvec.reshape(3, 1), T[:3, 3].reshape(3, 1).astype(np.float64)


def pose_from_rvec_tvec(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    T[:3, 3] = np.asarray(tvec, dtype=np.float64).ravel()
    return T


def rotation_angle_deg(T: np.ndarray) -> float:
    cos = np.clip((np.trace(T[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))


def adjoint(T: np.ndarray) -> np.ndarray:
    """(6, 6) adjoint of T in GTSAM's tangent order (rotation, translation)."""
    R, t = T[:3, :3], T[:3, 3]
    t_hat = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    out = np.zeros((6, 6))
    out[:3, :3] = R
    out[3:, :3] = t_hat @ R
    out[3:, 3:] = R
    return out


def relative_covariance(T_w_a: np.ndarray, T_w_b: np.ndarray, joint_cov: np.ndarray) -> np.ndarray:
    """(6, 6) covariance of T_a_b = T_w_a^-1 T_w_b from the (12, 12) joint covariance of a and b,
    both in GTSAM's right-perturbation tangent (T = T_hat Exp(xi), xi = (rotation, translation))."""
    T_a_b = invert(T_w_a) @ T_w_b
    J = np.hstack([-adjoint(invert(T_a_b)), np.eye(6)])
    cov = J @ joint_cov @ J.T
    return 0.5 * (cov + cov.T)


def triangulate(pa: np.ndarray, pb: np.ndarray, T_a_w: np.ndarray, T_b_w: np.ndarray, K: np.ndarray,
                max_error_px: float = 2.0, min_angle_deg: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Points (M, 3) in world (the frame of T_*_w) seen at pixels pa (M, 2) from a and pb from b, and a
    (M,) bool mask of those in front of both cameras, reprojecting within max_error_px in both and
    seen under at least min_angle_deg."""
    Xh = cv2.triangulatePoints(K @ T_a_w[:3], K @ T_b_w[:3], pa.T.astype(np.float64), pb.T.astype(np.float64))
    w = Xh[3]
    X = (Xh[:3] / np.where(np.abs(w) > 1e-12, w, 1e-12)).T
    ok = np.abs(w) > 1e-12
    for T, p in ((T_a_w, pa), (T_b_w, pb)):
        uv, z = project(X, T, K)
        ok &= (z > 0) & (np.linalg.norm(uv - p, axis=1) < max_error_px)
    ca, cb = invert(T_a_w)[:3, 3], invert(T_b_w)[:3, 3]
    ra, rb = X - ca, X - cb
    cos = (ra * rb).sum(1) / np.maximum(np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1), 1e-12)
    ok &= cos < np.cos(np.radians(min_angle_deg))
    return X, ok

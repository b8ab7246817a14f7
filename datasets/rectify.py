"""Undistortion and stereo rectification with OpenCV: maps computed once, one remap per image."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


class Rectifier:
    """Remaps images of a distorted camera (K, D; kept as K_in, D_in) to an ideal pinhole camera P, rotated by R.

    K: (3, 3) float64; D: OpenCV distortion coefficients (4, 5 or 8); R: (3, 3) rotation from the
    original camera frame to the rectified one; P: (3, 3) or (3, 4) projection of the rectified
    camera; size: (width, height) of input and output images.
    """

    def __init__(self, K: np.ndarray, D, R: np.ndarray, P: np.ndarray, size: tuple[int, int]):
        self.size = (int(size[0]), int(size[1]))
        self.K_in = np.asarray(K, dtype=np.float64)
        self.D_in = tuple(np.asarray(D, dtype=np.float64).reshape(-1).tolist())
        self.P = np.asarray(P, dtype=np.float64)
        self.map1, self.map2 = cv2.initUndistortRectifyMap(
            np.asarray(K, np.float64), np.asarray(D, np.float64), np.asarray(R, np.float64), self.P,
            self.size, cv2.CV_16SC2)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsics of the output images."""
        return self.P[:3, :3].copy()

    def apply(self, image: np.ndarray, nearest: bool = False) -> np.ndarray:
        """Remap one image of `size` (any dtype OpenCV remaps; `nearest` for depth maps)."""
        interpolation = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
        return cv2.remap(image, self.map1, self.map2, interpolation, borderMode=cv2.BORDER_CONSTANT)


def undistorter(K: np.ndarray, D, size: tuple[int, int], alpha: float = 0.0) -> Rectifier:
    """A mono undistortion whose new intrinsics keep only valid pixels (alpha=0: no black borders)."""
    K = np.asarray(K, np.float64)
    D = np.asarray(D, np.float64)
    new_K, _ = cv2.getOptimalNewCameraMatrix(K, D, size, alpha, size)
    return Rectifier(K, D, np.eye(3), new_K, size)


@dataclass(frozen=True)
class StereoRectification:
    """The result of `stereo_rectification`.

    R_left: (3, 3) rotation from the original left camera frame to the rectified one
    (x_rect = R_left @ x_cam), so `T_cam_rect` has rotation R_left.T. baseline_m: metres.
    """

    left: Rectifier
    right: Rectifier
    R_left: np.ndarray
    R_right: np.ndarray
    P_left: np.ndarray
    P_right: np.ndarray
    baseline_m: float


def stereo_rectification(K_left, D_left, K_right, D_right, size: tuple[int, int], T_right_left: np.ndarray,
                         alpha: float = 0.0) -> StereoRectification:
    """Rectify a calibrated pair with cv2.stereoRectify (zero disparity at infinity).

    T_right_left: (4, 4) float64 taking points in the left camera frame to the right one.
    alpha=0 crops to valid pixels so the rectified images have no black borders.
    """
    K_left, K_right = np.asarray(K_left, np.float64), np.asarray(K_right, np.float64)
    D_left, D_right = np.asarray(D_left, np.float64), np.asarray(D_right, np.float64)
    R = np.asarray(T_right_left, np.float64)[:3, :3]
    T = np.asarray(T_right_left, np.float64)[:3, 3].reshape(3, 1)
    R1, R2, P1, P2, _Q, _roi1, _roi2 = cv2.stereoRectify(
        K_left, D_left, K_right, D_right, size, R, T, flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha)
    baseline = float(-P2[0, 3] / P2[0, 0])
    return StereoRectification(
        left=Rectifier(K_left, D_left, R1, P1, size),
        right=Rectifier(K_right, D_right, R2, P2, size),
        R_left=R1, R_right=R2, P_left=P1, P_right=P2, baseline_m=baseline)

"""Shared value types: camera calibration and frames.

Conventions (DESIGN.md): `T_a_b` takes points in frame b to frame a; cameras are x right, y down,
z forward; images are numpy arrays, grayscale uint8 (H, W) unless said otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from keyplaces.core.errors import CalibrationError


class SensorKind(str, Enum):
    STEREO = "stereo"
    RGBD = "rgbd"
    MONO = "mono"


@dataclass(frozen=True)
class Calibration:
    """Pinhole intrinsics of the (rectified) left camera and what the sensor adds to them.

    fx, fy, cx, cy: pixels. distortion: OpenCV coefficients of the images as delivered (all zero
    when the loader already rectified them). baseline_m: rectified stereo baseline, None for mono
    and RGB-D. depth_scale: raw depth units per metre (TUM: 5000), None without depth.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = ()
    baseline_m: float | None = None
    depth_scale: float | None = None

    def __post_init__(self) -> None:
        # plain Python numbers (not numpy scalars), so messages, reprs and JSON show them as people write them
        for name in ("fx", "fy", "cx", "cy", "baseline_m", "depth_scale"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, float(getattr(self, name)))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "distortion", tuple(float(c) for c in self.distortion))
        for name in ("fx", "fy"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise CalibrationError(f"focal length {name}={value:g} must be a positive number")
        for name in ("cx", "cy"):
            if not np.isfinite(getattr(self, name)):
                raise CalibrationError(f"principal point {name}={getattr(self, name):g} is not finite")
        if self.width <= 0 or self.height <= 0:
            raise CalibrationError(f"image size {self.width}x{self.height} must be positive")
        if self.baseline_m is not None and (not np.isfinite(self.baseline_m) or self.baseline_m <= 0):
            raise CalibrationError(f"stereo baseline {self.baseline_m:g} m must be a positive number")
        if self.depth_scale is not None and (not np.isfinite(self.depth_scale) or self.depth_scale <= 0):
            raise CalibrationError(f"depth scale {self.depth_scale:g} must be a positive number")

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def sensor(self) -> SensorKind:
        if self.baseline_m is not None:
            return SensorKind.STEREO
        if self.depth_scale is not None:
            return SensorKind.RGBD
        return SensorKind.MONO

    def scaled(self, factor: float) -> Calibration:
        """The calibration of the images resized by `factor` (for downsampled runs)."""
        return Calibration(
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
            width=int(round(self.width * factor)),
            height=int(round(self.height * factor)),
            distortion=self.distortion,
            baseline_m=self.baseline_m,
            depth_scale=self.depth_scale,
        )

    def summary(self) -> dict:
        out = {
            "sensor": self.sensor.value,
            "resolution": f"{self.width}x{self.height}",
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
        }
        if self.baseline_m is not None:
            out["baseline_m"] = self.baseline_m
        if self.depth_scale is not None:
            out["depth_scale"] = self.depth_scale
        return out


@dataclass
class Frame:
    """One input frame.

    left: (H, W) uint8 grayscale image of the left (or only) camera.
    right: (H, W) uint8 rectified right image, stereo only.
    depth_m: (H, W) float32 depth in metres registered to `left`, RGB-D only; 0 or NaN = no depth.
    T_w_c: (4, 4) float64 ground-truth camera-to-world pose where the data has it.
    place_label: ground-truth place id where the data has it.
    """

    index: int
    timestamp: float
    left: np.ndarray
    right: np.ndarray | None = None
    depth_m: np.ndarray | None = None
    T_w_c: np.ndarray | None = None
    place_label: int | None = None
    extras: dict = field(default_factory=dict)


@dataclass
class FeatureTrack:
    """One landmark's observations over the frames that saw it: an elementary cluster for OVV.

    frames: (n,) int64 frame indices, increasing. keypoints: (n, 2) float32 pixels in the left image.
    descriptors: (n, D) uint8 for binary descriptors (ORB: D = 32 bytes) or float32 (SIFT: D = 128).
    point_w: (3,) float64 landmark position in the world frame, where the front end knows it.
    """

    landmark_id: int
    frames: np.ndarray
    keypoints: np.ndarray
    descriptors: np.ndarray
    point_w: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.frames)


@dataclass(frozen=True)
class VocabularyUpdate:
    """How word ids changed at a vocabulary update p (from version p-1): the matrix ^pΓ_{p-1}.

    gamma: scipy.sparse CSR (n_words_new, n_words_old); gamma[j, i] is the share of old word i's
    mass that goes to new word j. Columns sum to 1 (0 for a pruned word). A bag of words maps as
    `v_new = gamma @ v_old`; a documents x words count matrix as `X_new = X_old @ gamma.T`.
    """

    version: int
    gamma: object
    n_words_old: int
    n_words_new: int

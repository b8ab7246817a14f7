"""Plausibility checks on a sequence's calibration: values no real camera has are refused by name.

A calibration can parse and still be wrong by orders of magnitude (a baseline in millimetres, a
distortion vector in the wrong order); the system would then run and blame the images. Three
checks, each a CalibrationError naming the value and how to accept it on purpose (loader option
`accept_calibration`, e.g. `-O accept_calibration=baseline` or a list `[baseline, focal]`):

- `distortion`: the distortion of each recorded camera must map the image's border roughly onto
  itself (the border's distance from the principal point changed by at most `MAX_DISTORTION_RATIO`
  either way) and must not fold it (that distance grows along every ray from the centre);
- `baseline`: a stereo baseline within `BASELINE_RANGE_M`;
- `focal`: fx and fy within `FOCAL_RANGE` times the image's larger side (fields of view from
  about 6 to 160 degrees).
"""

from __future__ import annotations

import cv2
import numpy as np

from keyplaces.core.errors import CalibrationError

CHECKS = ("distortion", "baseline", "focal")
BASELINE_RANGE_M = (0.01, 10.0)
FOCAL_RANGE = (0.1, 10.0)
MAX_DISTORTION_RATIO = 3.0
_RAY_SAMPLES = 64


def fmt(value: float) -> str:
    """A number as a person writes it: 707.0912, 0.54, 5.4e+09."""
    return f"{float(value):.6g}"


def accepted_checks(value, where: str) -> frozenset[str]:
    """The `accept_calibration` option (a name, comma-separated names or a list) -> check names."""
    if value is None:
        return frozenset()
    names = value.split(",") if isinstance(value, str) else value
    if not isinstance(names, (list, tuple)):
        raise CalibrationError(f"{where}: accept_calibration {value!r}: expected some of {', '.join(CHECKS)}")
    out = frozenset(str(n).strip() for n in names if str(n).strip())
    unknown = sorted(out - set(CHECKS))
    if unknown:
        raise CalibrationError(f"{where}: accept_calibration {', '.join(unknown)}: expected some of "
                               f"{', '.join(CHECKS)}")
    return out


def _refuse(where: str, check: str, what: str) -> CalibrationError:
    return CalibrationError(f"{where}: {what}; if it is right, accept it with -O accept_calibration={check}")


def check_calibration(sequence, where: str, accept: frozenset[str] = frozenset()) -> None:
    """Raise CalibrationError for the first implausible value of `sequence`'s calibration (and of
    the cameras it records in `recorded_cameras`) whose check is not in `accept`."""
    calibration = sequence.calibration
    size = max(calibration.width, calibration.height)
    if "distortion" not in accept:
        for camera_where, K, distortion in sequence.recorded_cameras:
            check_distortion(K, distortion, calibration.width, calibration.height, camera_where)
        if any(calibration.distortion):
            check_distortion(calibration.K, calibration.distortion, calibration.width, calibration.height, where)
    baseline = calibration.baseline_m
    low, high = BASELINE_RANGE_M
    if "baseline" not in accept and baseline is not None and not low <= baseline <= high:
        raise _refuse(where, "baseline", f"stereo baseline {fmt(baseline)} m is outside {fmt(low)}-{fmt(high)} m "
                      "(a unit mistake?)")
    low, high = FOCAL_RANGE
    if "focal" not in accept:
        for key in ("fx", "fy"):
            value = getattr(calibration, key)
            if not low * size <= value <= high * size:
                raise _refuse(where, "focal", f"focal length {key} {fmt(value)} px is {fmt(value / size)} times the "
                              f"image's {size} px side; expected {fmt(low)}-{fmt(high)} times (a field of view "
                              "between about 6 and 160 degrees)")


def check_distortion(K: np.ndarray, distortion, width: int, height: int, where: str) -> None:
    """CalibrationError when OpenCV distortion `distortion` of camera matrix K (3, 3) on images of
    width x height maps the image's border far outside or inside itself, or folds the image."""
    coefficients = np.asarray(distortion, dtype=np.float64).reshape(-1)
    if not coefficients.size or not np.any(coefficients):
        return
    K = np.asarray(K, dtype=np.float64)
    cx, cy = K[0, 2], K[1, 2]
    # rays from the principal point to the corners and the middles of the sides
    ends = np.array([[0, 0], [width - 1, 0], [0, height - 1], [width - 1, height - 1],
                     [(width - 1) / 2, 0], [(width - 1) / 2, height - 1], [0, (height - 1) / 2],
                     [width - 1, (height - 1) / 2]], dtype=np.float64)
    t = np.linspace(1.0 / _RAY_SAMPLES, 1.0, _RAY_SAMPLES)
    ideal = np.array([cx, cy]) + t[None, :, None] * (ends[:, None, :] - np.array([cx, cy]))  # (rays, samples, 2)
    rays = np.column_stack([(ideal[..., 0].ravel() - cx) / K[0, 0], (ideal[..., 1].ravel() - cy) / K[1, 1],
                            np.ones(ideal[..., 0].size)])
    distorted, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, coefficients)
    distorted = distorted.reshape(ideal.shape)
    shown = "[" + ", ".join(fmt(c) for c in coefficients) + "]"
    radius = np.linalg.norm(ideal - [cx, cy], axis=2)
    radius_d = np.linalg.norm(distorted - [cx, cy], axis=2)
    long_enough = radius[:, -1] >= 1.0  # a principal point on the border leaves a ray of no length
    ends, radius, radius_d = ends[long_enough], radius[long_enough], radius_d[long_enough]
    distorted = distorted[long_enough]
    folds = ~(np.diff(radius_d, axis=1) > 0)
    if folds.any():
        ray, sample = np.argwhere(folds)[0]
        raise _refuse(where, "distortion", f"distortion {shown} folds the image over itself {fmt(radius[ray, sample])} "
                      "px from the principal point (the distorted radius stops growing there); expected a distortion "
                      "that keeps the image in order (OpenCV order k1 k2 p1 p2 [k3])")
    ratio = radius_d[:, -1] / np.maximum(radius[:, -1], 1e-9)
    worst = int(np.argmax(np.maximum(ratio, 1 / np.maximum(ratio, 1e-12))))
    if not np.isfinite(ratio).all() or ratio[worst] > MAX_DISTORTION_RATIO or ratio[worst] < 1 / MAX_DISTORTION_RATIO:
        u, v = ends[worst]
        ud, vd = distorted[worst, -1]
        raise _refuse(where, "distortion", f"distortion {shown} maps the image's border point ({fmt(u)}, {fmt(v)}) "
                      f"to ({fmt(ud)}, {fmt(vd)}) px, {fmt(ratio[worst])} times as far from the principal point; "
                      f"expected within a factor of {fmt(MAX_DISTORTION_RATIO)} either way (OpenCV order k1 k2 p1 p2 "
                      "[k3])")

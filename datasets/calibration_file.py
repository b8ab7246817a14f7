"""The small calibration YAML that mono loaders (image folder, video, rosbag without CameraInfo)
and TUM RGB-D read. Schema, every key but fx fy cx cy optional:

```yaml
fx: 458.654            # focal lengths and principal point, pixels
fy: 457.296
cx: 367.215
cy: 248.375
width: 752             # image size; checked against the images when given
height: 480
distortion: [-0.28, 0.07, 0.0002, 0.00002]   # OpenCV order k1 k2 p1 p2 [k3 [k4 k5 k6]]
rate_hz: 20            # frame rate, or
timestamps: times.txt  # one time in seconds per frame, relative to this file
depth_scale: 5000      # raw depth units per metre (RGB-D only)
```

Unknown keys are errors (a typo must not silently drop a value). ORB-SLAM's OpenCV settings files
(`%YAML:1.0`, `Camera.fx: ...`) are read as well: their left camera's intrinsics, distortion, size
and frame rate.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from keyplaces.core.errors import CalibrationError, DatasetError
from keyplaces.core.sequence import check_timestamps

DISTORTION_LENGTHS = (4, 5, 8)


class CalibrationFile(BaseModel):
    """The parsed calibration YAML. `timestamps` is resolved relative to the YAML's folder."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    fx: float = Field(gt=0, allow_inf_nan=False)
    fy: float = Field(gt=0, allow_inf_nan=False)
    cx: float = Field(allow_inf_nan=False)
    cy: float = Field(allow_inf_nan=False)
    width: int | None = Field(None, gt=0)
    height: int | None = Field(None, gt=0)
    distortion: tuple[float, ...] = ()
    rate_hz: float | None = Field(None, gt=0, allow_inf_nan=False)
    timestamps: Path | None = None
    depth_scale: float | None = Field(None, gt=0, allow_inf_nan=False)

    @field_validator("distortion")
    @classmethod
    def _distortion_length(cls, value: tuple[float, ...]) -> tuple[float, ...]:
        if value and len(value) not in DISTORTION_LENGTHS:
            raise ValueError(f"expected 4, 5 or 8 OpenCV coefficients, got {len(value)}")
        if not np.all(np.isfinite(value)):
            raise ValueError("coefficients must be finite numbers")
        return value

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def distorted(self) -> bool:
        return any(c != 0 for c in self.distortion)

    def check_size(self, width: int, height: int, where: str, source: Path) -> None:
        """Raise CalibrationError when the YAML's width/height disagree with the images'."""
        if (self.width is not None and self.width != width) or (self.height is not None and self.height != height):
            raise CalibrationError(
                f"{source}: calibration is for {self.width}x{self.height} images but {where} is {width}x{height}"
            )

    def frame_times(self, n: int, source: Path, fallback_rate_hz: float | None = None) -> np.ndarray:
        """(n,) float64 seconds: the timestamps file, else i / rate_hz (this file's, else the fallback),
        else i (one frame per second)."""
        if self.timestamps is not None:
            return read_timestamps_file(self.timestamps, n)
        rate = self.rate_hz or fallback_rate_hz
        return np.arange(n, dtype=np.float64) / (rate if rate else 1.0)


class _OpenCVLoader(yaml.SafeLoader):
    """YAML as OpenCV's FileStorage writes it: `!!opencv-matrix` nodes become plain mappings."""


_OpenCVLoader.add_constructor("tag:yaml.org,2002:opencv-matrix", lambda loader, node: loader.construct_mapping(node))


def _from_orbslam_settings(data: dict, source: Path) -> dict:
    """The keys of this module's schema from an ORB-SLAM2/3 settings file (`Camera.fx` or `Camera1.fx`, ...)."""
    prefix = next((p for p in ("Camera.", "Camera1.") if f"{p}fx" in data), None)
    if prefix is None:
        raise CalibrationError(f"{source}: an OpenCV settings file (%YAML:1.0) without ORB-SLAM's Camera.fx or "
                               "Camera1.fx keys; keyplaces reads a plain YAML with keys fx, fy, cx, cy (optional "
                               "distortion, rate_hz, width, height; see README)")
    kind = data.get("Camera.type", "PinHole")
    if kind not in ("PinHole", "Rectified"):
        raise CalibrationError(f"{source}: Camera.type {kind!r}; keyplaces reads pinhole cameras (PinHole) only")
    out = {key: data[prefix + key] for key in ("fx", "fy", "cx", "cy") if prefix + key in data}
    distortion = [data.get(prefix + key, 0.0) for key in ("k1", "k2", "p1", "p2")]
    if prefix + "k3" in data:
        distortion.append(data[prefix + "k3"])
    if any(distortion):
        out["distortion"] = distortion
    for key, ours in (("Camera.width", "width"), ("Camera.height", "height"), ("Camera.fps", "rate_hz")):
        if key in data:
            out[ours] = data[key]
    return out


def parse_calibration_yaml(text: str, source: str | Path) -> CalibrationFile:
    """Parse the calibration YAML `text` read from `source` (used in messages and to resolve paths).

    An OpenCV FileStorage file (first line `%YAML:1.0`, as ORB-SLAM's settings files are) is read too:
    the left (or only) camera's `Camera.fx` / `Camera1.fx` ... `k1 k2 p1 p2 [k3]`, width, height, fps."""
    source = Path(source)
    opencv = text.lstrip().startswith("%YAML:")
    if opencv:  # OpenCV writes a directive PyYAML does not take ("%YAML:1.0", not "%YAML 1.0")
        text = text.lstrip().split("\n", 1)[1] if "\n" in text.lstrip() else ""
    try:
        data = yaml.load(text, Loader=_OpenCVLoader) if opencv else yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f":{mark.line + 1 + opencv}" if mark is not None else ""
        raise CalibrationError(f"{source}{where}: not valid YAML ({getattr(exc, 'problem', exc)})") from None
    if opencv and isinstance(data, dict):
        data = _from_orbslam_settings(data, source)
    if not isinstance(data, dict):
        raise CalibrationError(f"{source}: expected a mapping with keys fx, fy, cx, cy, got {type(data).__name__}")
    try:
        calib = CalibrationFile.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        key = ".".join(str(p) for p in err["loc"]) or "<root>"
        if err["type"] == "extra_forbidden":
            known = ", ".join(CalibrationFile.model_fields)
            raise CalibrationError(f"{source}: unknown key {key!r}; expected some of {known}") from None
        if err["type"] == "missing":
            raise CalibrationError(f"{source}: missing key {key!r} (fx, fy, cx, cy are required)") from None
        raise CalibrationError(f"{source}: key {key!r}: {err['msg']} (got {err.get('input')!r})") from None
    if calib.timestamps is not None and not calib.timestamps.is_absolute():
        calib = calib.model_copy(update={"timestamps": source.parent / calib.timestamps})
    return calib


def read_calibration_yaml(path: str | Path) -> CalibrationFile:
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise CalibrationError(f"{path}: calibration file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot read calibration file ({exc})") from None
    return parse_calibration_yaml(text, path)


def read_timestamps_file(path: Path, n: int) -> np.ndarray:
    """One time in seconds per line (`#` comments allowed) -> (n,) float64, strictly increasing."""
    if not path.is_file():
        raise DatasetError(f"{path}: timestamps file not found")
    try:
        ts = np.loadtxt(path, dtype=np.float64, ndmin=1, comments="#")
    except ValueError:
        raise DatasetError(f"{path}: expected one number (seconds) per line") from None
    if ts.ndim != 1 or len(ts) != n:
        raise DatasetError(f"{path}: {ts.shape[0]} timestamps for {n} frames; expected one per frame")
    return check_timestamps(ts, str(path))


def mono_calibration(calib: CalibrationFile, width: int, height: int, source: Path, first_image: str,
                     undistort: bool = True):
    """The Calibration of images of `width` x `height` (as `first_image` is) described by `calib`
    read from `source`, and the Rectifier that undistorts them (None when they are not distorted
    or `undistort` is False); the undistorted images keep only valid pixels (alpha=0)."""
    from keyplaces.datasets.rectify import undistorter
    from keyplaces.core.types import Calibration

    calib.check_size(width, height, first_image, source)
    K, distortion, rectifier = calib.K, tuple(calib.distortion), None
    if undistort and calib.distorted:
        rectifier = undistorter(K, distortion, (width, height))
        K, distortion = rectifier.K, ()
    try:
        return Calibration(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], width=width, height=height,
                           distortion=distortion, depth_scale=calib.depth_scale), rectifier
    except CalibrationError as exc:
        raise CalibrationError(f"{source}: {exc}") from None


def recorded_camera(calib: CalibrationFile, source: Path) -> tuple:
    """A sequence's `recorded_cameras` when `calib`, read from `source`, describes its one camera."""
    return ((str(source), calib.K, tuple(calib.distortion)),) if calib.distorted else ()


def find_calibration(data_path: Path, calibration: str | Path | None, beside: list[Path]) -> Path:
    """The calibration YAML: the option if given, else the first of `beside` that exists."""
    if calibration is not None:
        return Path(calibration)
    for candidate in beside:
        if candidate.is_file():
            return candidate
    raise CalibrationError(
        f"{data_path}: no calibration; expected {' or '.join(str(c) for c in beside)} "
        "(keys fx, fy, cx, cy; see README) or --calib FILE"
    )

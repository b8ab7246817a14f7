"""EuRoC MAV (ASL layout): `mav0/cam0|cam1/data.csv`, `data/<ns>.png`, `sensor.yaml`.

The images are distorted (radial-tangential) and not rectified. The pair is stereo-rectified
once with cv2.stereoRectify from the two `sensor.yaml` files (intrinsics, distortion, `T_BS`
= camera in body frame), alpha=0 so the rectified images have no black borders, and every frame
is remapped. The calibration is the rectified left camera (P1) with the baseline from P2.
`mono=True` reads cam0 alone, undistorted.

Ground truth: `mav0/state_groundtruth_estimate0/data.csv`, or a TUM-format file beside `mav0`
(`groundtruth*.txt`, e.g. `groundtruth_body_tum.txt`), or the `groundtruth=` option. It is the
body (IMU) pose in the world; it is interpolated at the image times and turned into the
rectified left camera: `T_w_c = T_w_body @ T_BS_cam0 @ T_cam0_rect`, `T_cam0_rect` the inverse
of the rectification rotation. Poses stay in EuRoC's world (Vicon) frame, not the first camera's.
Frames the ground truth does not cover get NaN poses.

`path` may be the `mav0` folder or its parent.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from keyplaces.core.errors import CalibrationError, DatasetError
from keyplaces.core.sequence import Sequence, check_timestamps
from keyplaces.core.trajectory_io import read_euroc_groundtruth, read_tum_trajectory
from keyplaces.core.types import Calibration, Frame
from keyplaces.datasets.association import ground_truth_at_frames
from keyplaces.datasets.images import check_same_size, read_gray
from keyplaces.datasets.rectify import Rectifier, stereo_rectification, undistorter
from keyplaces.datasets.registry import register

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EurocCamera:
    """One `sensor.yaml`. T_B_S: (4, 4) camera-to-body; K: (3, 3); distortion: (4,) k1 k2 p1 p2."""

    T_B_S: np.ndarray
    K: np.ndarray
    distortion: np.ndarray
    width: int
    height: int
    rate_hz: float | None


def _numbers(value, count: int, path: Path, key: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise CalibrationError(f"{path}: key {key!r} must hold {count} numbers, got {value!r}") from None
    if arr.size != count or not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{path}: key {key!r} holds {arr.size} values, expected {count} finite numbers")
    return arr


def parse_sensor_yaml(text: str, path: Path) -> EurocCamera:
    """An EuRoC camera `sensor.yaml` (OpenCV `%YAML:1.0` header allowed) -> EurocCamera."""
    body = "\n".join(line for line in text.splitlines() if not line.startswith("%"))
    try:
        data = yaml.safe_load(body)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f":{mark.line + 2}" if mark is not None else ""  # +1 for 1-based, +1 for the stripped header
        raise CalibrationError(f"{path}{where}: not valid YAML ({getattr(exc, 'problem', exc)})") from None
    if not isinstance(data, dict):
        raise CalibrationError(f"{path}: expected a YAML mapping with T_BS, intrinsics, distortion_coefficients")
    for key in ("T_BS", "intrinsics", "distortion_coefficients", "resolution"):
        if key not in data:
            raise CalibrationError(f"{path}: missing key {key!r}")
    model = data.get("camera_model", "pinhole")
    if model != "pinhole":
        raise CalibrationError(f"{path}: key 'camera_model' is {model!r}; expected 'pinhole'")
    dist_model = data.get("distortion_model", "radial-tangential")
    if dist_model not in ("radial-tangential", "radtan"):
        raise CalibrationError(f"{path}: key 'distortion_model' is {dist_model!r}; expected 'radial-tangential'")
    t_bs = data["T_BS"]
    if not isinstance(t_bs, dict) or "data" not in t_bs:
        raise CalibrationError(f"{path}: key 'T_BS' must be a mapping with rows, cols and data (16 numbers)")
    T_B_S = _numbers(t_bs["data"], 16, path, "T_BS.data").reshape(4, 4)
    R = T_B_S[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or not np.allclose(T_B_S[3], [0, 0, 0, 1]):
        raise CalibrationError(f"{path}: key 'T_BS.data' is not a rigid transform (rotation not orthonormal)")
    fu, fv, cu, cv = _numbers(data["intrinsics"], 4, path, "intrinsics")
    if fu <= 0 or fv <= 0:
        raise CalibrationError(f"{path}: key 'intrinsics' has focal lengths {fu}, {fv}; expected > 0")
    distortion = _numbers(data["distortion_coefficients"], 4, path, "distortion_coefficients")
    width, height = (int(v) for v in _numbers(data["resolution"], 2, path, "resolution"))
    if width <= 0 or height <= 0:
        raise CalibrationError(f"{path}: key 'resolution' is {width}x{height}; expected positive")
    rate = data.get("rate_hz")
    K = np.array([[fu, 0, cu], [0, fv, cv], [0, 0, 1]], dtype=np.float64)
    return EurocCamera(T_B_S, K, distortion, width, height, float(rate) if rate else None)


def read_sensor_yaml(path: Path) -> EurocCamera:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise CalibrationError(f"{path}: sensor.yaml not found (camera intrinsics and T_BS)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot read sensor.yaml ({exc})") from None
    return parse_sensor_yaml(text, path)


def read_image_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """`data.csv` (`#timestamp [ns],filename`) -> (N,) int64 nanoseconds, N file names."""
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise DatasetError(f"{path}: image list not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read image list ({exc})") from None
    stamps, names = [], []
    for lineno, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.split(",")]
        if len(parts) < 2 or not parts[0].isdigit():
            raise DatasetError(f"{path}:{lineno}: expected 'timestamp_ns,filename', got {line[:60]!r}")
        stamps.append(int(parts[0]))
        names.append(parts[1])
    if not stamps:
        raise DatasetError(f"{path}: lists no images; the sequence has no frames")
    ns = np.array(stamps, dtype=np.int64)
    steps = np.diff(ns)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        kind = "repeats" if steps[bad[0]] == 0 else "goes backwards"
        raise DatasetError(f"{path}: timestamp of frame {i} ({ns[i]} ns) {kind} after frame {i - 1} "
                           f"({ns[i - 1]} ns); expected strictly increasing times")
    return ns, names


def _mav0(path: Path) -> Path | None:
    for candidate in (path, path / "mav0"):
        if (candidate / "cam0" / "data.csv").is_file():
            return candidate
    return None


def detect(path: Path) -> bool:
    return path.is_dir() and _mav0(path) is not None


class EurocSequence(Sequence):
    format_name = "euroc"

    def __init__(self, path: Path, mono: bool = False, groundtruth: str | Path | None = None,
                 gt_max_gap: float = 0.1, gt_tolerance: float = 0.01):
        path = Path(path)
        mav0 = _mav0(path)
        if mav0 is None:
            raise DatasetError(f"{path}: not an EuRoC sequence (expected mav0/cam0/data.csv)")
        self.source = str(mav0)
        self.name = f"euroc-{(mav0.parent if mav0.name == 'mav0' else mav0).resolve().name}"
        left = read_sensor_yaml(mav0 / "cam0" / "sensor.yaml")
        left_ns, left_names = read_image_list(mav0 / "cam0" / "data.csv")
        stereo = not mono and (mav0 / "cam1" / "data.csv").is_file()
        self.left_files = [mav0 / "cam0" / "data" / n for n in left_names]
        self.right_files = None
        if stereo:
            right = read_sensor_yaml(mav0 / "cam1" / "sensor.yaml")
            if (right.width, right.height) != (left.width, left.height):
                raise CalibrationError(
                    f"{mav0 / 'cam1' / 'sensor.yaml'}: resolution {right.width}x{right.height} differs from "
                    f"cam0's {left.width}x{left.height}; expected a stereo pair of one size")
            right_ns, right_names = read_image_list(mav0 / "cam1" / "data.csv")
            common, il, ir = np.intersect1d(left_ns, right_ns, assume_unique=True, return_indices=True)
            if len(common) == 0:
                raise DatasetError(f"{mav0 / 'cam1' / 'data.csv'}: no timestamp in common with "
                                   f"{mav0 / 'cam0' / 'data.csv'}; expected synchronised stereo images")
            if len(common) < max(len(left_ns), len(right_ns)):
                log.warning("%s: %d cam0 and %d cam1 images have no partner and are skipped", mav0,
                            len(left_ns) - len(common), len(right_ns) - len(common))
            self.left_files = [self.left_files[i] for i in il]
            self.right_files = [mav0 / "cam1" / "data" / right_names[i] for i in ir]
            left_ns = common
            T_right_left = np.linalg.inv(right.T_B_S) @ left.T_B_S
            rect = stereo_rectification(left.K, left.distortion, right.K, right.distortion,
                                        (left.width, left.height), T_right_left)
            self.left_rectifier: Rectifier = rect.left
            self.right_rectifier: Rectifier | None = rect.right
            R_rect_cam0 = rect.R_left
            baseline = rect.baseline_m
        else:
            self.left_rectifier = undistorter(left.K, left.distortion, (left.width, left.height))
            self.right_rectifier = None
            R_rect_cam0 = np.eye(3)
            baseline = None
        self.timestamps = check_timestamps(left_ns.astype(np.float64) * 1e-9, str(mav0 / "cam0" / "data.csv"))
        self.timestamps_ns = left_ns
        self.calibration_source = str(mav0 / "cam0" / "sensor.yaml")
        self.recorded_cameras = tuple((str(mav0 / cam / "sensor.yaml"), r.K_in, r.D_in) for cam, r in
                                      (("cam0", self.left_rectifier), ("cam1", self.right_rectifier)) if r is not None)
        K = self.left_rectifier.K
        try:
            self.calibration = Calibration(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], width=left.width,
                                           height=left.height, baseline_m=baseline)
        except CalibrationError as exc:
            raise CalibrationError(f"{mav0 / 'cam1' / 'sensor.yaml'}: rectification failed: {exc}") from None
        # T_body_rect: the rectified left camera in the body frame.
        T_cam0_rect = np.eye(4)
        T_cam0_rect[:3, :3] = R_rect_cam0.T
        self.T_body_cam = left.T_B_S @ T_cam0_rect
        self.gt_poses = self._ground_truth(mav0, groundtruth, gt_max_gap, gt_tolerance)

    def _ground_truth(self, mav0: Path, groundtruth, max_gap: float, tolerance: float) -> np.ndarray | None:
        gt_path = self._find_ground_truth(mav0, groundtruth)
        if gt_path is None:
            return None
        if gt_path.suffix == ".csv":
            gt_times, T_w_body = read_euroc_groundtruth(gt_path)
        else:
            gt_times, T_w_body = read_tum_trajectory(gt_path)
        T_w_body_at_frames = ground_truth_at_frames(gt_path, gt_times, T_w_body, self.timestamps, max_gap,
                                                    tolerance)
        return T_w_body_at_frames @ self.T_body_cam

    @staticmethod
    def _find_ground_truth(mav0: Path, groundtruth) -> Path | None:
        if groundtruth is not None:
            if not Path(groundtruth).is_file():
                raise DatasetError(f"{groundtruth}: ground-truth file not found")
            return Path(groundtruth)
        csv = mav0 / "state_groundtruth_estimate0" / "data.csv"
        if csv.is_file():
            return csv
        beside = sorted(mav0.parent.glob("groundtruth*.txt")) if mav0.name == "mav0" else []
        if len(beside) > 1:
            raise DatasetError(f"{mav0.parent}: several ground-truth files ({', '.join(p.name for p in beside)}); "
                               "choose one with the groundtruth option")
        return beside[0] if beside else None

    def _load(self, i: int) -> Frame:
        left_path = self.left_files[i]
        left = read_gray(left_path)
        cal = self.calibration
        if left.shape != (cal.height, cal.width):
            raise DatasetError(f"{left_path}: image is {left.shape[1]}x{left.shape[0]}, expected "
                               f"{cal.width}x{cal.height} (resolution in cam0/sensor.yaml)")
        right = None
        if self.right_files is not None:
            right_path = self.right_files[i]
            right = read_gray(right_path)
            check_same_size(left, right, left_path, right_path)
            right = self.right_rectifier.apply(right)
        left = self.left_rectifier.apply(left)
        return Frame(index=i, timestamp=float(self.timestamps[i]), left=left, right=right,
                     extras={"timestamp_ns": int(self.timestamps_ns[i])})


@register("euroc", "EuRoC MAV ASL folder (mav0/cam0|cam1 with data.csv and sensor.yaml), rectified", detect)
def open_euroc(path: Path, mono: bool = False, groundtruth: str | Path | None = None, gt_max_gap: float = 0.1,
               gt_tolerance: float = 0.01) -> Sequence:
    """mono: cam0 only (undistorted); groundtruth: a TUM file or EuRoC CSV of the body pose;
    gt_max_gap: longest gap interpolated, s; gt_tolerance: nearest-sample reach outside it, s."""
    return EurocSequence(path, mono, groundtruth, gt_max_gap, gt_tolerance)

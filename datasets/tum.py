"""TUM RGB-D: `rgb.txt`, `depth.txt` (lines `timestamp filename`), `groundtruth.txt` (TUM format).

Each rgb image is paired with the depth image nearest in time, within `tolerance` s (0.02 s, like
TUM's `associate.py`); rgb images without a depth partner are dropped (logged). Depth PNGs are
16-bit, `depth_scale` (5000) units per metre, 0 = no depth; frames carry `depth_m` in metres.

Intrinsics: a `calibration.yaml` beside `rgb.txt` (schema in `calibration_file.py`) or the
`calibration=` option; otherwise TUM's published calibration of the sensor named in the folder
name (`freiburg1`/`fr1`, `freiburg2`/`fr2`, `freiburg3`/`fr3`, as in
`rgbd_dataset_freiburg1_xyz`), or the `camera=` option with one of those names. fr1 and fr2
images are distorted; with `undistort=True` (default) rgb and the pre-registered depth are
remapped with the same map (depth by nearest neighbour), so the 1:1 pixel registration holds.

Ground truth (the colour camera's optical centre in the motion-capture world, so `T_w_c`
directly) is interpolated at the rgb times (slerp across gaps of at most `gt_max_gap` s); frames
outside it get NaN poses. Poses stay in the motion-capture world frame, not the first camera's.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import cv2
import numpy as np

from keyplaces.core.errors import CalibrationError, DatasetError
from keyplaces.core.sequence import Sequence, check_timestamps
from keyplaces.core.trajectory_io import read_tum_trajectory
from keyplaces.core.types import Calibration, Frame
from keyplaces.datasets.association import associate_nearest, ground_truth_at_frames
from keyplaces.datasets.calibration_file import CalibrationFile, read_calibration_yaml
from keyplaces.datasets.images import read_gray, read_image
from keyplaces.datasets.rectify import undistorter
from keyplaces.datasets.registry import register

log = logging.getLogger(__name__)

TUM_DEPTH_SCALE = 5000.0
# TUM's published Kinect calibrations ("File Formats" page of the RGB-D benchmark); fr3 images
# were undistorted by the authors already.
TUM_INTRINSICS = {
    "fr1": CalibrationFile(fx=517.3, fy=516.5, cx=318.6, cy=255.3, width=640, height=480,
                           distortion=(0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": CalibrationFile(fx=520.9, fy=521.0, cx=325.1, cy=249.7, width=640, height=480,
                           distortion=(0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "fr3": CalibrationFile(fx=535.4, fy=539.2, cx=320.1, cy=247.6, width=640, height=480),
}
_CAMERA_IN_NAME = re.compile(r"(?:freiburg|(?:^|[^a-z])fr)([123])(?![0-9])", re.IGNORECASE)


def read_file_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """`timestamp filename` lines (`#` comments) -> (N,) float64 seconds, N file names."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DatasetError(f"{path}: file list not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read file list ({exc})") from None
    times, names = [], []
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            t = float(parts[0])
        except ValueError:
            raise DatasetError(f"{path}:{lineno}: expected 'timestamp filename', got {line[:60]!r}") from None
        if len(parts) < 2:
            raise DatasetError(f"{path}:{lineno}: expected 'timestamp filename', got {line[:60]!r}")
        times.append(t)
        names.append(parts[1])
    if not times:
        raise DatasetError(f"{path}: lists no images; the sequence has no frames")
    return check_timestamps(np.array(times), str(path)), names


def tum_camera_from_name(folder: Path) -> str | None:
    """'fr1', 'fr2' or 'fr3' when the folder's (or its parent's) name says which sensor, else None."""
    for name in (folder.resolve().name, folder.resolve().parent.name):
        match = _CAMERA_IN_NAME.search(name)
        if match:
            return f"fr{match.group(1)}"
    return None


def detect(path: Path) -> bool:
    return path.is_dir() and (path / "rgb.txt").is_file()


class TumSequence(Sequence):
    format_name = "tum"

    def __init__(self, path: Path, tolerance: float = 0.02, calibration: str | Path | None = None,
                 camera: str | None = None, undistort: bool = True, gt_max_gap: float = 0.1):
        path = Path(path)
        if not detect(path):
            raise DatasetError(f"{path}: not a TUM RGB-D sequence (expected rgb.txt and depth.txt)")
        if not tolerance > 0:
            raise DatasetError(f"tolerance={tolerance!r}: expected a positive number of seconds")
        self.source = str(path)
        self.name = f"tum-{path.resolve().name}"
        rgb_times, rgb_names = read_file_list(path / "rgb.txt")
        depth_list = path / "depth.txt"
        if not depth_list.is_file():
            raise DatasetError(f"{depth_list}: not found; a TUM RGB-D sequence needs depth.txt beside rgb.txt")
        depth_times, depth_names = read_file_list(depth_list)
        i_rgb, i_depth = associate_nearest(rgb_times, depth_times, tolerance)
        if len(i_rgb) == 0:
            raise DatasetError(
                f"{depth_list}: no depth image within {tolerance} s of any of the {len(rgb_times)} images in "
                f"{path / 'rgb.txt'} (rgb {rgb_times[0]:.3f}..{rgb_times[-1]:.3f} s, depth "
                f"{depth_times[0]:.3f}..{depth_times[-1]:.3f} s); expected overlapping times or a larger tolerance"
            )
        if len(i_rgb) < len(rgb_times):
            log.info("%s: %d of %d rgb images have no depth within %.3f s and are skipped",
                     path, len(rgb_times) - len(i_rgb), len(rgb_times), tolerance)
        self.rgb_files = [path / rgb_names[i] for i in i_rgb]
        self.depth_files = [path / depth_names[j] for j in i_depth]
        self.timestamps = rgb_times[i_rgb]

        calib_file, calib_source = self._calibration_file(path, calibration, camera)
        height, width = read_gray(self.rgb_files[0]).shape
        calib_file.check_size(width, height, str(self.rgb_files[0]), calib_source)
        depth_scale = calib_file.depth_scale or TUM_DEPTH_SCALE
        self.undistorter = None
        K, distortion = calib_file.K, tuple(calib_file.distortion)
        if undistort and calib_file.distorted:
            self.undistorter = undistorter(K, distortion, (width, height))
            K, distortion = self.undistorter.K, ()
            self.recorded_cameras = ((str(calib_source), calib_file.K, tuple(calib_file.distortion)),)
        self.calibration_source = str(calib_source)
        try:
            self.calibration = Calibration(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], width=width,
                                           height=height, distortion=distortion, depth_scale=depth_scale)
        except CalibrationError as exc:
            raise CalibrationError(f"{calib_source}: {exc}") from None
        self.gt_poses = self._ground_truth(path / "groundtruth.txt", gt_max_gap, tolerance)

    @staticmethod
    def _calibration_file(path: Path, calibration, camera) -> tuple[CalibrationFile, Path | str]:
        if calibration is not None:
            return read_calibration_yaml(calibration), Path(calibration)
        if (path / "calibration.yaml").is_file():
            return read_calibration_yaml(path / "calibration.yaml"), path / "calibration.yaml"
        camera = camera or tum_camera_from_name(path)
        if camera is None:
            raise CalibrationError(
                f"{path}: cannot tell the TUM sensor (fr1, fr2, fr3) from the folder name; add "
                "calibration.yaml beside rgb.txt, pass --calib FILE, or the camera option (fr1, fr2, fr3)"
            )
        if camera not in TUM_INTRINSICS:
            raise CalibrationError(f"camera={camera!r}: expected one of {', '.join(TUM_INTRINSICS)}")
        return TUM_INTRINSICS[camera], f"TUM {camera} intrinsics"

    def _ground_truth(self, gt_path: Path, max_gap: float, tolerance: float) -> np.ndarray | None:
        if not gt_path.is_file():
            return None
        gt_times, gt_poses = read_tum_trajectory(gt_path)
        return ground_truth_at_frames(gt_path, gt_times, gt_poses, self.timestamps, max_gap, tolerance)

    def _load(self, i: int) -> Frame:
        rgb_path, depth_path = self.rgb_files[i], self.depth_files[i]
        left = read_gray(rgb_path)
        raw_depth = read_image(depth_path, cv2.IMREAD_UNCHANGED)
        if raw_depth.ndim != 2 or raw_depth.dtype != np.uint16:
            raise DatasetError(
                f"{depth_path}: depth image is {raw_depth.dtype} with shape {raw_depth.shape}; "
                "expected a single-channel 16-bit PNG"
            )
        if raw_depth.shape != left.shape:
            raise DatasetError(f"{depth_path}: depth image is {raw_depth.shape[1]}x{raw_depth.shape[0]} but {rgb_path} "
                               f"is {left.shape[1]}x{left.shape[0]}; expected registered images of one size")
        cal = self.calibration
        if left.shape != (cal.height, cal.width):
            raise DatasetError(f"{rgb_path}: image is {left.shape[1]}x{left.shape[0]}, expected "
                               f"{cal.width}x{cal.height} like the first image")
        if self.undistorter is not None:
            left = self.undistorter.apply(left)
            raw_depth = self.undistorter.apply(raw_depth, nearest=True)
        depth_m = raw_depth.astype(np.float32) / np.float32(cal.depth_scale)
        return Frame(index=i, timestamp=float(self.timestamps[i]), left=left, depth_m=depth_m,
                     extras={"rgb_file": str(rgb_path), "depth_file": str(depth_path)})


@register("tum", "TUM RGB-D sequence (rgb.txt, depth.txt, groundtruth.txt)", detect)
def open_tum(path: Path, tolerance: float = 0.02, calibration: str | Path | None = None, camera: str | None = None,
             undistort: bool = True, gt_max_gap: float = 0.1) -> Sequence:
    """tolerance: rgb/depth pairing, seconds; calibration: YAML path; camera: fr1, fr2 or fr3;
    undistort: remap fr1/fr2 images to a pinhole camera; gt_max_gap: longest gap interpolated, s."""
    return TumSequence(path, tolerance, calibration, camera, undistort, gt_max_gap)

"""KITTI odometry: `sequences/NN/image_0|image_1` (or colour `image_2|image_3`), `calib.txt`,
`times.txt`; ground truth from `poses/NN.txt` two levels up, or `poses.txt` beside the images.
An optional `place_labels.txt` (one integer per frame) gives ground-truth place labels."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from keyplaces.core.errors import CalibrationError, DatasetError
from keyplaces.core.sequence import Sequence, check_timestamps
from keyplaces.core.trajectory_io import read_kitti_poses
from keyplaces.core.types import Calibration, Frame
from keyplaces.datasets.images import check_same_size, read_gray
from keyplaces.datasets.registry import register

CAMERA_PAIRS = (("image_0", "image_1", "P0", "P1"), ("image_2", "image_3", "P2", "P3"))


def parse_kitti_calib(path: Path) -> dict[str, np.ndarray]:
    """`calib.txt` -> {"P0": (3, 4) float64, ...}; lines other than projection matrices are kept too."""
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise CalibrationError(f"{path}: calibration file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot read calibration ({exc})") from None
    mats = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise CalibrationError(f"{path}:{lineno}: expected 'NAME: numbers', got {line[:40]!r}")
        try:
            values = np.array([float(v) for v in rest.split()])
        except ValueError:
            raise CalibrationError(f"{path}:{lineno}: {key.strip()} holds a value that is not a number") from None
        key = key.strip()
        if key.startswith("P") and key[1:].isdigit():
            if values.size != 12:
                raise CalibrationError(f"{path}:{lineno}: {key} has {values.size} numbers, expected 12 (3x4)")
            if not np.all(np.isfinite(values)):
                bad = ", ".join(f"number {i + 1} ({values[i]:g})" for i in np.flatnonzero(~np.isfinite(values)))
                raise CalibrationError(f"{path}:{lineno}: {key}: {bad} is not finite; expected 12 finite numbers (3x4)")
            mats[key] = values.reshape(3, 4)
    return mats


def calibration_from_projections(P_left: np.ndarray, P_right: np.ndarray | None, width: int, height: int,
                                 where: str) -> Calibration:
    fx, fy, cx, cy = P_left[0, 0], P_left[1, 1], P_left[0, 2], P_left[1, 2]
    baseline = None
    if P_right is not None:
        if P_right[0, 0] <= 0:
            raise CalibrationError(f"{where}: right projection has focal length {P_right[0, 0]}, expected > 0")
        # Rectified pair: P_right[0, 3] = -fx * baseline, relative to the left camera's own offset.
        baseline = (P_left[0, 3] - P_right[0, 3]) / P_right[0, 0]
        if not baseline > 0:
            raise CalibrationError(
                f"{where}: stereo baseline from the projection matrices is {baseline:.4f} m; expected > 0 "
                "(the right camera's P[0,3] must be negative)"
            )
    try:
        return Calibration(fx=fx, fy=fy, cx=cx, cy=cy, width=width, height=height, baseline_m=baseline)
    except CalibrationError as exc:
        raise CalibrationError(f"{where}: {exc}") from None


def _is_kitti_sequence(path: Path) -> bool:
    return path.is_dir() and (path / "calib.txt").is_file() and (
        (path / "image_0").is_dir() or (path / "image_2").is_dir()
    )


def _sequence_dir(path: Path) -> Path | None:
    if _is_kitti_sequence(path):
        return path
    seqs = path / "sequences"
    if seqs.is_dir():
        found = sorted(p for p in seqs.iterdir() if _is_kitti_sequence(p))
        if len(found) == 1:
            return found[0]
    return None


def detect(path: Path) -> bool:
    return _sequence_dir(path) is not None


class KittiSequence(Sequence):
    format_name = "kitti"

    def __init__(self, path: Path, camera: str = "auto", mono: bool = False):
        seq_dir = _sequence_dir(Path(path))
        if seq_dir is None:
            seqs = Path(path) / "sequences"
            if seqs.is_dir():
                raise DatasetError(f"{path}: holds several or no KITTI sequences; give one folder, e.g. {seqs}/00")
            raise DatasetError(f"{path}: not a KITTI sequence (expected calib.txt and image_0/ or image_2/)")
        self.source = str(seq_dir)
        self.name = f"kitti-{seq_dir.name}"
        calib_path = seq_dir / "calib.txt"
        mats = parse_kitti_calib(calib_path)
        left_dir = right_dir = None
        for left, right, p_left, p_right in CAMERA_PAIRS:
            if camera not in ("auto", left) or not (seq_dir / left).is_dir():
                continue
            if p_left not in mats:
                raise CalibrationError(f"{calib_path}: no {p_left} line for {left}/")
            left_dir = seq_dir / left
            P_left, P_right = mats[p_left], None
            if (seq_dir / right).is_dir() and not mono:
                if p_right not in mats:
                    raise CalibrationError(f"{calib_path}: no {p_right} line for {right}/")
                right_dir, P_right = seq_dir / right, mats[p_right]
            break
        if left_dir is None:
            raise DatasetError(f"{seq_dir}: no image folder for camera {camera!r}")
        self.left_files = sorted(left_dir.glob("*.png"))
        if not self.left_files:
            raise DatasetError(f"{left_dir}: no PNG images")
        self.right_files = None
        if right_dir is not None:
            self.right_files = sorted(right_dir.glob("*.png"))
            if [f.name for f in self.right_files] != [f.name for f in self.left_files]:
                raise DatasetError(
                    f"{right_dir}: holds {len(self.right_files)} images that do not pair by name with the "
                    f"{len(self.left_files)} in {left_dir}"
                )
        first = read_gray(self.left_files[0])
        height, width = first.shape
        self.calibration = calibration_from_projections(P_left, P_right, width, height, str(calib_path))
        self.calibration_source = str(calib_path)
        self.timestamps = self._read_times(seq_dir / "times.txt", len(self.left_files))
        self.gt_poses = self._read_poses(seq_dir)
        self.gt_place_labels = self._read_labels(seq_dir / "place_labels.txt")

    @staticmethod
    def _read_times(path: Path, n: int) -> np.ndarray:
        if not path.is_file():
            raise DatasetError(f"{path}: times.txt not found (one timestamp in seconds per image)")
        try:
            ts = np.loadtxt(path, dtype=np.float64, ndmin=1)
        except ValueError:
            raise DatasetError(f"{path}: expected one number per line") from None
        if ts.ndim != 1 or len(ts) != n:
            raise DatasetError(f"{path}: {ts.shape[0]} timestamps for {n} images; expected one per image")
        return check_timestamps(ts, str(path))

    def _read_poses(self, seq_dir: Path) -> np.ndarray | None:
        for candidate in (seq_dir.parent.parent / "poses" / f"{seq_dir.name}.txt", seq_dir / "poses.txt"):
            if candidate.is_file():
                poses = read_kitti_poses(candidate)
                if len(poses) < len(self.left_files):
                    raise DatasetError(
                        f"{candidate}: {len(poses)} poses for {len(self.left_files)} images; expected one per image"
                    )
                return poses[: len(self.left_files)]
        return None

    def _read_labels(self, path: Path) -> np.ndarray | None:
        if not path.is_file():
            return None
        try:
            labels = np.loadtxt(path, dtype=np.int64, ndmin=1)
        except ValueError:
            raise DatasetError(f"{path}: expected one integer place label per line") from None
        if len(labels) != len(self.left_files):
            raise DatasetError(f"{path}: {len(labels)} labels for {len(self.left_files)} images")
        return labels

    def _load(self, i: int) -> Frame:
        left = read_gray(self.left_files[i])
        self._check_size(left, self.left_files[i])
        right = None
        if self.right_files is not None:
            right = read_gray(self.right_files[i])
            check_same_size(left, right, self.left_files[i], self.right_files[i])
        return Frame(index=i, timestamp=float(self.timestamps[i]), left=left, right=right)

    def _check_size(self, image: np.ndarray, path: Path) -> None:
        h, w = image.shape
        if (w, h) != (self.calibration.width, self.calibration.height):
            raise DatasetError(
                f"{path}: image is {w}x{h}, expected {self.calibration.width}x{self.calibration.height} "
                "like the first image"
            )


@register("kitti", "KITTI odometry sequence (image_0/1 or image_2/3, calib.txt, times.txt)", detect)
def open_kitti(path: Path, camera: str = "auto", mono: bool = False) -> Sequence:
    """camera: "auto" (grayscale pair first), "image_0" or "image_2"; mono: ignore the right camera."""
    return KittiSequence(path, camera, mono)

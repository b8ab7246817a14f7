"""Readers and writers of trajectory files, one per format.

KITTI: one line per pose, 12 numbers, the row-major 3x4 upper part of T_w_c.
TUM: `timestamp tx ty tz qx qy qz qw` per line, `#` comments.
EuRoC ground truth CSV: `timestamp_ns, px, py, pz, qw, qx, qy, qz, ...` with a header.
Poses are (N, 4, 4) float64 arrays; timestamps (N,) float64 seconds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from keyplaces.core.errors import DatasetError


def _text(path: Path) -> str:
    """The file's text; DatasetError when it is missing or not text (other OS errors are the CLI's to report)."""
    try:
        return path.read_text()
    except FileNotFoundError:
        raise DatasetError(f"{path}: trajectory file not found") from None
    except IsADirectoryError:
        raise DatasetError(f"{path}: is a folder; expected a trajectory file (KITTI, TUM or EuRoC CSV)") from None
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{path}: not a text file (byte {exc.start} is not UTF-8); expected a trajectory "
                           "file (KITTI, TUM or EuRoC CSV)") from None


def _rows(path: Path, min_cols: int, comment: str = "#", delimiter: str | None = None) -> list[list[float]]:
    path = Path(path)
    text = _text(path)
    rows = []
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith(comment):
            continue
        parts = line.replace(",", " ").split() if delimiter is None else line.split(delimiter)
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise DatasetError(f"{path}:{lineno}: expected numbers, got {line[:60]!r}") from None
        if len(values) < min_cols:
            raise DatasetError(f"{path}:{lineno}: expected at least {min_cols} numbers, got {len(values)}")
        if not np.all(np.isfinite(values)):
            bad = ", ".join(f"{i + 1} ({parts[i]})" for i in np.flatnonzero(~np.isfinite(values)))
            raise DatasetError(f"{path}:{lineno}: number {bad} is not finite")
        rows.append(values)
    return rows


def poses_from_kitti_rows(rows: np.ndarray) -> np.ndarray:
    """(N, 12) row-major 3x4 matrices -> (N, 4, 4) poses."""
    rows = np.asarray(rows, dtype=np.float64).reshape(-1, 12)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :4] = rows.reshape(-1, 3, 4)
    return poses


def read_kitti_poses(path: str | Path) -> np.ndarray:
    rows = _rows(Path(path), 12)
    for i, r in enumerate(rows):
        if len(r) != 12:
            raise DatasetError(f"{path}: pose {i} has {len(r)} numbers, expected 12 (a 3x4 matrix)")
    if not rows:
        raise DatasetError(f"{path}: no poses in the file")
    return poses_from_kitti_rows(np.array(rows))


def format_kitti_poses(poses: np.ndarray) -> str:
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    return "".join(" ".join(f"{v:.9e}" for v in p[:3, :4].reshape(-1)) + "\n" for p in poses)


def poses_from_tum_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 8) `t tx ty tz qx qy qz qw` -> timestamps (N,), poses (N, 4, 4)."""
    rows = np.asarray(rows, dtype=np.float64).reshape(-1, 8)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, 3] = rows[:, 1:4]
    poses[:, :3, :3] = Rotation.from_quat(rows[:, 4:8]).as_matrix()  # scipy order is x, y, z, w
    return rows[:, 0].copy(), poses


def read_tum_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    rows = _rows(Path(path), 8)
    if not rows:
        raise DatasetError(f"{path}: no poses in the file")
    arr = np.array([r[:8] for r in rows])
    if np.any(np.linalg.norm(arr[:, 4:8], axis=1) < 1e-9):
        raise DatasetError(f"{path}: a quaternion has zero length")
    return poses_from_tum_rows(arr)


def format_tum_trajectory(timestamps: np.ndarray, poses: np.ndarray) -> str:
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    quat_xyzw = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    lines = []
    for t, p, q in zip(np.asarray(timestamps, dtype=np.float64), poses, quat_xyzw):
        values = [*p[:3, 3], *q]
        lines.append(f"{t:.9f} " + " ".join(f"{v:.9f}" for v in values) + "\n")
    return "".join(lines)


def read_euroc_groundtruth(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """EuRoC `state_groundtruth_estimate0/data.csv` -> timestamps (s), T_w_body (N, 4, 4)."""
    rows = _rows(Path(path), 8)
    if not rows:
        raise DatasetError(f"{path}: no poses in the file")
    arr = np.array([r[:8] for r in rows])
    poses = np.tile(np.eye(4), (len(arr), 1, 1))
    poses[:, :3, 3] = arr[:, 1:4]
    quat_wxyz = arr[:, 4:8]
    poses[:, :3, :3] = Rotation.from_quat(quat_wxyz[:, [1, 2, 3, 0]]).as_matrix()
    return arr[:, 0] * 1e-9, poses


def read_trajectory(path: str | Path, timestamps: np.ndarray | None = None) -> tuple[np.ndarray | None, np.ndarray]:
    """Read a trajectory in any of the three formats, told apart by their columns.

    Returns (timestamps or None for KITTI files, poses). 12 columns: KITTI; 8: TUM; a header of
    `#timestamp` with 8+ comma separated columns and nanosecond times: EuRoC.
    """
    path = Path(path)
    first = next((ln for ln in _text(path).splitlines() if ln.strip() and not ln.startswith("#")), "")
    ncols = len(first.replace(",", " ").split())
    if ncols == 12:
        return timestamps, read_kitti_poses(path)
    if "," in first and ncols >= 8:
        return read_euroc_groundtruth(path)
    if ncols == 8:
        return read_tum_trajectory(path)
    raise DatasetError(f"{path}: {ncols} columns; expected 12 (KITTI), 8 (TUM) or an EuRoC CSV")

"""Atomic writes: a write goes to a temporary file in the same folder and is renamed into place, so
an interrupted run never leaves half a file. Files get the mode an ordinary `open()` would give
them (0666 less the process umask), not mkstemp's owner-only 0600.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from keyplaces.core.trajectory_io import format_kitti_poses, format_tum_trajectory


def file_mode() -> int:
    """0666 less the process umask: the mode `open()` gives a new file."""
    umask = os.umask(0o022)  # os has no umask getter: set, then put back at once
    os.umask(umask)
    return 0o666 & ~umask


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:  # name the file being written, not the temporary one
        raise type(exc)(exc.errno, exc.strerror, str(path)) from None
    try:
        os.fchmod(fd, file_mode())
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def _json_default(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def write_json(path: str | Path, obj) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=2, default=_json_default) + "\n")


def write_trajectories(out_dir: Path, stem: str, timestamps: np.ndarray, poses: np.ndarray,
                       valid: np.ndarray) -> None:
    """Write `<stem>.kitti` and `<stem>.tum` for the frames with an estimate.

    KITTI files have no timestamps, so a missing line would shift every later pose: the KITTI file
    therefore holds one line per input frame only when every frame has an estimate; otherwise it
    holds the frames up to the first one without, and `summary.json` lists the missing frames.
    The TUM file, timestamped, holds every frame with an estimate.
    """
    valid = np.asarray(valid, dtype=bool)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    missing = np.flatnonzero(~valid)
    prefix = len(valid) if missing.size == 0 else int(missing[0])
    atomic_write_text(out_dir / f"{stem}.kitti", format_kitti_poses(poses[:prefix]))
    atomic_write_text(out_dir / f"{stem}.tum", format_tum_trajectory(timestamps[valid], poses[valid]))

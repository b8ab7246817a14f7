"""The results folder: atomic writes and the files of the results-folder contract.

Every run writes `config.yaml` (resolved), `summary.json`, `trajectory.kitti` and
`trajectory.tum`; later stages add their files beside these. A write goes to a temporary file
in the same folder and is renamed into place, so an interrupted run never leaves half a file.
Files get the mode an ordinary `open()` would give them (0666 less the process umask), not
mkstemp's owner-only 0600.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from keyplaces.trajectory_io import format_kitti_poses, format_tum_trajectory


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


# The files a run owns: `keyplaces run` writes them (map.kpmap with --checkpoint-every), `keyplaces eval`
# and `keyplaces report` add eval.json and report.html. A rerun replaces all of them, and no other file.
RUN_FILES = ("config.yaml", "summary.json", "trajectory.kitti", "trajectory.tum", "trajectory_odometry.kitti",
             "trajectory_odometry.tum", "groundtruth.kitti", "groundtruth.tum", "keyplaces.json",
             "frame_places.csv", "loops.json", "graph.g2o", "map.ply", "keyplaces.png", "places_gt.png",
             "topics.png", "map.kpmap", "eval.json", "report.html", "frame_words.npz", "compression.json",
             "compression.png")
STAGING_PREFIX = ".incoming-"
CHECKPOINT_NAME = "map.kpmap"  # the checkpoint a run writes with `keyplaces run --checkpoint-every N`


def run_files_in(folder: Path) -> list[str]:
    """The names of RUN_FILES present in `folder`."""
    return [name for name in RUN_FILES if (folder / name).exists()]


def prepare_results_folder(out_dir: Path, overwrite: bool, resume: Path | None) -> Path:
    """The folder a run writes into: `out_dir` when it holds no earlier run, else (with `overwrite`, or
    when `resume` is out_dir's own map.kpmap) a new staging folder inside it that
    `replace_run_files` moves into place once the run has succeeded."""
    from keyplaces.errors import ConfigError

    out_dir = Path(out_dir)
    earlier = run_files_in(out_dir) if out_dir.is_dir() else []
    if not earlier:
        out_dir.mkdir(parents=True, exist_ok=True)
        return out_dir
    own_map = resume is not None and resume.resolve() == (out_dir / CHECKPOINT_NAME).resolve()
    if not (overwrite or own_map):
        shown = ", ".join(earlier[:4]) + (", ..." if len(earlier) > 4 else "")
        raise ConfigError(f"--out {out_dir}: holds an earlier run ({shown}); give another --out, or --overwrite "
                          "to replace that run's files (they stay until the new run has succeeded)")
    return Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=out_dir))


def replace_run_files(staging: Path, out_dir: Path) -> None:
    """Move a finished run's files from `staging` into `out_dir`, remove the earlier run's files the
    new run did not write (its eval.json, a map.ply or keyplaces.png of key-places it no longer
    has, ...), then the staging folder. Files that are not a run's stay."""
    written = {p.name for p in staging.iterdir()}
    for name in RUN_FILES:
        if name not in written:
            (out_dir / name).unlink(missing_ok=True)
    for name in sorted(written):
        os.replace(staging / name, out_dir / name)
    staging.rmdir()


def abandon_staging(staging: Path, out_dir: Path) -> None:
    """After a failed run: remove its staging folder, unless it holds a checkpoint worth resuming."""
    import logging
    import shutil

    if (staging / CHECKPOINT_NAME).exists():
        logging.getLogger(__name__).warning(
            "the run stopped; %s is unchanged. Its checkpoint is %s (continue it with --resume %s --out %s "
            "--overwrite)", out_dir, staging / CHECKPOINT_NAME, staging / CHECKPOINT_NAME, out_dir)
        return
    shutil.rmtree(staging, ignore_errors=True)

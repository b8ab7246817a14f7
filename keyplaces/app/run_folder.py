"""The results folder of a run: the files a run owns, and how a rerun replaces them.

Every run writes `config.yaml` (resolved), `summary.json`, `trajectory.kitti` and
`trajectory.tum`; later stages add their files beside these.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from keyplaces.core.errors import ConfigError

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

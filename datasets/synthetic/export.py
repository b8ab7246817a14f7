"""Writing the synthetic world to disk: the KITTI odometry layout, and a contact sheet of its areas.

Layout under DIR: `sequences/00/{image_0,image_1}/NNNNNN.png` (8-bit grey, left/right),
`sequences/00/calib.txt` (P0..P3; P1 and P3 carry -fx * baseline), `times.txt` (seconds),
`place_labels.txt` (one integer per frame), `depth/NNNNNN.png` (16-bit left z-depth in
millimetres, 0 = no depth or beyond 65.535 m) and `poses/00.txt` (KITTI 3x4 T_w_c rows).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from keyplaces.core.atomic_io import atomic_write_bytes, atomic_write_text
from keyplaces.core.errors import DatasetError
from keyplaces.core.sequence import Sequence
from keyplaces.core.trajectory_io import format_kitti_poses

log = logging.getLogger(__name__)


def _png(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


def depth_to_mm16(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) float32 metres -> (H, W) uint16 millimetres, 0 for no depth or beyond 65.535 m."""
    mm = np.round(np.nan_to_num(depth_m, nan=0.0) * 1000.0)
    return np.where((mm > 0) & (mm < 65536), mm, 0).astype(np.uint16)


def write_kitti_layout(sequence: Sequence, out_dir: str | Path, with_depth: bool = True,
                       progress: Callable[[int, int], None] | None = None) -> Path:
    """Render every frame of `sequence` (stereo, with ground truth) into `out_dir`; returns the sequence folder."""
    out_dir = Path(out_dir)
    if sequence.gt_poses is None or sequence.calibration.baseline_m is None:
        raise DatasetError(f"{sequence.name}: the KITTI layout needs a stereo sequence with ground-truth poses")
    seq_dir = out_dir / "sequences" / "00"
    folders = [seq_dir / "image_0", seq_dir / "image_1"] + ([seq_dir / "depth"] if with_depth else [])
    for folder in folders:
        folder.mkdir(parents=True, exist_ok=True)
    cal = sequence.calibration
    P0 = np.array([[cal.fx, 0, cal.cx, 0], [0, cal.fy, cal.cy, 0], [0, 0, 1, 0]], dtype=np.float64)
    P1 = P0.copy()
    P1[0, 3] = -cal.fx * cal.baseline_m
    calib = "".join(f"P{k}: " + " ".join(f"{v:.12e}" for v in P.ravel()) + "\n"
                    for k, P in enumerate((P0, P1, P0, P1)))
    atomic_write_text(seq_dir / "calib.txt", calib)
    atomic_write_text(seq_dir / "times.txt", "".join(f"{t:.6f}\n" for t in sequence.timestamps))
    if sequence.gt_place_labels is not None:
        atomic_write_text(seq_dir / "place_labels.txt", "".join(f"{int(v)}\n" for v in sequence.gt_place_labels))
    atomic_write_text(out_dir / "poses" / "00.txt", format_kitti_poses(sequence.gt_poses))
    n = len(sequence)
    for i in range(n):
        frame = sequence[i]
        name = f"{i:06d}.png"
        atomic_write_bytes(seq_dir / "image_0" / name, _png(frame.left))
        atomic_write_bytes(seq_dir / "image_1" / name, _png(frame.right))
        if with_depth and frame.depth_m is not None:
            atomic_write_bytes(seq_dir / "depth" / name, _png(depth_to_mm16(frame.depth_m)))
        if progress is not None:
            progress(i + 1, n)
    log.info("wrote %d synthetic frames to %s", n, seq_dir)
    return seq_dir


TITLE_FONT = cv2.FONT_HERSHEY_SIMPLEX
TITLE_BAR_PX = 18


def titled_tile(image: np.ndarray, title: str, width: int) -> np.ndarray:
    """(h + TITLE_BAR_PX, width, 3) uint8 BGR: grey `image` ((H, W) uint8) shrunk to `width`, under a
    black bar holding `title` in one line, its font scaled down until it fits."""
    height = int(round(width * image.shape[0] / image.shape[1]))
    thumb = cv2.cvtColor(cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA), cv2.COLOR_GRAY2BGR)
    bar = np.zeros((TITLE_BAR_PX, width, 3), np.uint8)
    scale = 0.45
    while scale > 0.2 and cv2.getTextSize(title, TITLE_FONT, scale, 1)[0][0] > width - 6:
        scale -= 0.025
    cv2.putText(bar, title, (3, TITLE_BAR_PX - 5), TITLE_FONT, scale, (0, 255, 255), 1, cv2.LINE_AA)
    tile = np.vstack([bar, thumb])
    tile[:, -1] = 0  # a dark line between neighbouring tiles
    return tile


def contact_sheet(sequence: Sequence, path: str | Path, per_area: int = 4, thumb_width: int = 240) -> Path:
    """A PNG with one row per place label: `per_area` frames spread over that label's visits, each under
    a title bar (label, area name, frame number)."""
    labels = sequence.gt_place_labels
    if labels is None:
        raise DatasetError(f"{sequence.name}: no place labels to arrange a contact sheet by")
    names = getattr(getattr(sequence, "world", None), "area_names", None)
    rows = []
    for label in np.unique(labels):
        members = np.flatnonzero(labels == label)
        picks = members[np.linspace(0, len(members) - 1, per_area + 2).round().astype(int)[1:-1]]
        tiles = []
        for i in picks:
            title = f"{label}" + (f" {names[label]}" if names is not None and label < len(names) else "") + f" #{i}"
            tiles.append(titled_tile(sequence[int(i)].left, title, thumb_width))
        while len(tiles) < per_area:
            tiles.append(np.zeros_like(tiles[0]))
        rows.append(np.hstack(tiles))
    sheet = np.vstack(rows)
    return atomic_write_bytes(Path(path), _png(sheet))

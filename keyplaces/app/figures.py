"""Image figures written with OpenCV: contact sheets of frames, PNG files."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from keyplaces.core.atomic_io import atomic_write_bytes


def caption(tile: np.ndarray, text: str) -> np.ndarray:
    """A BGR copy of a grey or BGR tile with `text` in its top-left corner, legible on any background."""
    tile = cv2.cvtColor(tile, cv2.COLOR_GRAY2BGR) if tile.ndim == 2 else tile.copy()
    cv2.putText(tile, text, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(tile, text, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 255, 255), 1, cv2.LINE_AA)
    return tile


def contact_sheet(images: list[np.ndarray], captions: list[str], columns: int = 6,
                  thumb_width: int = 240) -> np.ndarray:
    """(H, W, 3) uint8 grid of the images, resized to `thumb_width`, each captioned, row by row."""
    if not images:
        raise ValueError("a contact sheet needs at least one image")
    h, w = images[0].shape[:2]
    thumb_h = max(1, int(round(thumb_width * h / w)))
    tiles = [caption(cv2.resize(im, (thumb_width, thumb_h), interpolation=cv2.INTER_AREA), text)
             for im, text in zip(images, captions)]
    columns = max(1, min(columns, len(tiles)))
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i:i + columns]) for i in range(0, len(tiles), columns)]
    return np.vstack(rows)


def write_png(path: str | Path, image: np.ndarray) -> Path:
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError(f"PNG encoding failed for {path}")
    return atomic_write_bytes(path, data.tobytes())

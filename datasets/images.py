"""Reading images from disk with errors that name the file."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from keyplaces.core.errors import DatasetError


def read_gray(path: str | Path) -> np.ndarray:
    """(H, W) uint8 grayscale image; colour images are converted, 16-bit ones rejected."""
    image = read_image(path, cv2.IMREAD_UNCHANGED)
    if image.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        image = cv2.cvtColor(image, code)
    if image.dtype != np.uint8:
        raise DatasetError(f"{path}: {image.dtype} image; expected 8-bit intensity")
    return image


def read_image(path: str | Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: image file not found")
    data = np.fromfile(path, dtype=np.uint8)
    image = cv2.imdecode(data, flags) if data.size else None
    if image is None:
        raise DatasetError(f"{path}: unreadable or truncated image")
    return image


def check_same_size(left: np.ndarray, right: np.ndarray, left_path, right_path) -> None:
    if left.shape[:2] != right.shape[:2]:
        raise DatasetError(
            f"{right_path}: stereo image is {right.shape[1]}x{right.shape[0]} but {left_path} is "
            f"{left.shape[1]}x{left.shape[0]}; expected the same size"
        )

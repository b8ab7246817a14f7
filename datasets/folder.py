"""A folder of images, sorted by name (natural order: `img2` before `img10`), mono.

Calibration: `calibration.yaml` in the folder or the `calibration=` option (`--calib FILE`),
schema in `calibration_file.py`. Distorted images are undistorted with OpenCV (alpha=0, no black
borders) unless `undistort=False`. Timestamps: the YAML's `timestamps` file, else i / `rate_hz`,
else one frame per second.
"""

from __future__ import annotations

import re
from pathlib import Path

from keyplaces.core.errors import DatasetError
from keyplaces.core.sequence import Sequence, check_timestamps
from keyplaces.core.types import Frame
from keyplaces.datasets.calibration_file import (find_calibration, mono_calibration, read_calibration_yaml,
                                                 recorded_camera)
from keyplaces.datasets.images import read_gray
from keyplaces.datasets.registry import register

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp"}
CALIBRATION_NAME = "calibration.yaml"


def natural_key(name: str) -> list:
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def image_files(folder: Path) -> list[Path]:
    files = [p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()]
    return sorted(files, key=lambda p: natural_key(p.name))


def detect(path: Path) -> bool:
    return path.is_dir() and any(p.suffix.lower() in IMAGE_SUFFIXES for p in path.iterdir())


class ImageFolderSequence(Sequence):
    format_name = "images"

    def __init__(self, path: Path, calibration: str | Path | None = None, undistort: bool = True):
        path = Path(path)
        if not path.is_dir():
            raise DatasetError(f"{path}: not a folder of images")
        self.source = str(path)
        self.name = f"images-{path.resolve().name}"
        self.files = image_files(path)
        if not self.files:
            raise DatasetError(f"{path}: no images ({', '.join(sorted(IMAGE_SUFFIXES))}); the sequence has no frames")
        calib_path = find_calibration(path, calibration, [path / CALIBRATION_NAME])
        calib_file = read_calibration_yaml(calib_path)
        height, width = read_gray(self.files[0]).shape
        self.calibration, self.rectifier = mono_calibration(calib_file, width, height, calib_path,
                                                            str(self.files[0]), undistort)
        self.calibration_source = str(calib_path)
        self.recorded_cameras = recorded_camera(calib_file, calib_path)
        self.timestamps = check_timestamps(calib_file.frame_times(len(self.files), calib_path), str(calib_path))

    def _load(self, i: int) -> Frame:
        image = read_gray(self.files[i])
        cal = self.calibration
        if image.shape != (cal.height, cal.width):
            raise DatasetError(f"{self.files[i]}: image is {image.shape[1]}x{image.shape[0]}, expected "
                               f"{cal.width}x{cal.height} like the first image")
        if self.rectifier is not None:
            image = self.rectifier.apply(image)
        return Frame(index=i, timestamp=float(self.timestamps[i]), left=image, extras={"file": str(self.files[i])})


@register("images", "a folder of images sorted by name, with calibration.yaml or --calib", detect)
def open_image_folder(path: Path, calibration: str | Path | None = None, undistort: bool = True) -> Sequence:
    """calibration: YAML path (default `calibration.yaml` in the folder); undistort: remap distorted images."""
    return ImageFolderSequence(path, calibration, undistort)

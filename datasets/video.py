"""A video file read with cv2.VideoCapture, mono, frames decoded on demand.

Calibration: the `calibration=` option (`--calib FILE`), or `<video>.yaml` / `<video stem>.yaml`
beside it (schema in `calibration_file.py`); distorted frames are undistorted (alpha=0).
Timestamps: the YAML's `timestamps` file, else i / rate, the rate being the YAML's `rate_hz` or
else the container's frame rate. Random access seeks with CAP_PROP_POS_FRAMES; reading frames in
order skips the seek. A frame that fails to decode raises DatasetError naming file and frame.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import cv2

from keyplaces.core.errors import DatasetError
from keyplaces.core.sequence import Sequence, check_timestamps
from keyplaces.core.types import Frame
from keyplaces.datasets.calibration_file import (find_calibration, mono_calibration, read_calibration_yaml,
                                                 recorded_camera)
from keyplaces.datasets.registry import register

log = logging.getLogger(__name__)

# FFmpeg writes decoder complaints straight to stderr, around logging; decode failures are
# reported here as DatasetError instead. Read when OpenCV first opens a video.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

VIDEO_SUFFIXES = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv", ".ts"}


def detect(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES


def _to_gray(image):
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    return image


class VideoSequence(Sequence):
    format_name = "video"

    def __init__(self, path: Path, calibration: str | Path | None = None, undistort: bool = True):
        path = Path(path)
        if not path.is_file():
            raise DatasetError(f"{path}: video file not found")
        self.path = path
        self.source = str(path)
        self.name = f"video-{path.stem}"
        self._capture = cv2.VideoCapture(str(path))
        if not self._capture.isOpened():
            raise DatasetError(f"{path}: OpenCV cannot open this video (unknown container or codec)")
        n = int(self._capture.get(cv2.CAP_PROP_FRAME_COUNT))
        if n <= 0:
            raise DatasetError(f"{path}: the video reports {n} frames; the sequence has no frames")
        self._next = 0
        first = self._read(0, n)
        height, width = first.shape
        calib_path = find_calibration(path, calibration, [path.with_name(path.name + ".yaml"),
                                                          path.with_suffix(".yaml")])
        calib_file = read_calibration_yaml(calib_path)
        self.calibration, self.rectifier = mono_calibration(calib_file, width, height, calib_path,
                                                            f"{path} frame 0", undistort)
        self.calibration_source = str(calib_path)
        self.recorded_cameras = recorded_camera(calib_file, calib_path)
        fps = self._capture.get(cv2.CAP_PROP_FPS)
        fallback = fps if fps and fps > 0 and fps < 1e4 else None
        if calib_file.rate_hz is None and calib_file.timestamps is None and fallback is None:
            raise DatasetError(f"{path}: the video has no frame rate; add rate_hz or timestamps to {calib_path}")
        self.timestamps = check_timestamps(calib_file.frame_times(n, calib_path, fallback), str(path))

    def _read(self, i: int, n: int):
        if i != self._next:
            self._capture.set(cv2.CAP_PROP_POS_FRAMES, i)
        ok, image = self._capture.read()
        if not ok or image is None:
            self._next = -1  # position unknown: seek next time
            raise DatasetError(f"{self.path}: frame {i} of {n} cannot be decoded (truncated or damaged video?)")
        self._next = i + 1
        return _to_gray(image)

    def _load(self, i: int) -> Frame:
        image = self._read(i, len(self))
        cal = self.calibration
        if image.shape != (cal.height, cal.width):
            raise DatasetError(f"{self.path}: frame {i} is {image.shape[1]}x{image.shape[0]}, expected "
                               f"{cal.width}x{cal.height} like frame 0")
        if self.rectifier is not None:
            image = self.rectifier.apply(image)
        return Frame(index=i, timestamp=float(self.timestamps[i]), left=image)

    def close(self) -> None:
        self._capture.release()


@register("video", "a video file (OpenCV), with <video>.yaml beside it or --calib", detect)
def open_video(path: Path, calibration: str | Path | None = None, undistort: bool = True) -> Sequence:
    """calibration: YAML path (default `<video>.yaml` beside it); undistort: remap distorted frames."""
    return VideoSequence(path, calibration, undistort)

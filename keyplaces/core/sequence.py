"""The `Sequence` interface every loader implements, and a lazy start/stride/limit view of one."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator

import numpy as np

from keyplaces.core.errors import DatasetError
from keyplaces.core.types import Calibration, Frame


class Sequence(ABC):
    """A finite, randomly accessible stream of frames. Frames are read on demand, never all at once.

    Subclasses set `name`, `format_name`, `calibration` and `timestamps` ((N,) float64 seconds,
    strictly increasing), and implement `_load(i)`. `gt_poses` is (N, 4, 4) float64 `T_w_c` of
    the left camera in the frame of the first ground-truth camera, or None. `gt_place_labels` is
    (N,) int64, or None. `gt_view_labels` (N,) int64, or None: the place the camera is looking at
    where that differs from the one it stands in (the synthetic world's area filling most of the view).
    """

    name: str
    format_name: str
    calibration: Calibration
    timestamps: np.ndarray
    gt_poses: np.ndarray | None = None
    gt_place_labels: np.ndarray | None = None
    gt_view_labels: np.ndarray | None = None
    source: str = ""
    # the file the calibration was read from, and (its file, K (3, 3), distortion) of each camera as recorded
    # where the loader undistorts or rectifies its images: what the calibration checks name and inspect
    calibration_source: str = ""
    recorded_cameras: tuple = ()

    def __len__(self) -> int:
        return len(self.timestamps)

    def __getitem__(self, i: int) -> Frame:
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"frame {i} is outside sequence {self.name!r} of {n} frames")
        frame = self._load(i)
        if self.gt_poses is not None and frame.T_w_c is None:
            frame.T_w_c = self.gt_poses[i]
        if self.gt_place_labels is not None and frame.place_label is None:
            frame.place_label = int(self.gt_place_labels[i])
        return frame

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    @abstractmethod
    def _load(self, i: int) -> Frame:
        """Read frame i (0 <= i < len) from its source."""

    @property
    def rate_hz(self) -> float | None:
        if len(self.timestamps) < 2:
            return None
        return float(1.0 / np.median(np.diff(self.timestamps)))


class SequenceView(Sequence):
    """Frames start, start+stride, ... of another sequence, at most `limit` of them.

    Frame indices are renumbered from 0; the original index is kept in `frame.extras["source_index"]`.
    """

    def __init__(self, base: Sequence, start: int = 0, stride: int = 1, limit: int | None = None):
        if start < 0 or stride < 1 or (limit is not None and limit < 0):
            raise DatasetError(
                f"start={start}, stride={stride}, limit={limit}: expected start >= 0, stride >= 1, limit >= 0"
            )
        self.base = base
        indices = np.arange(start, len(base), stride)
        if limit is not None:
            indices = indices[:limit]
        self.indices = indices
        self.name = base.name
        self.format_name = base.format_name
        self.source = base.source
        self.calibration = base.calibration
        self.calibration_source = base.calibration_source
        self.recorded_cameras = base.recorded_cameras
        self.timestamps = base.timestamps[indices]
        self.gt_poses = None if base.gt_poses is None else base.gt_poses[indices]
        self.gt_place_labels = None if base.gt_place_labels is None else base.gt_place_labels[indices]
        self.gt_view_labels = None if base.gt_view_labels is None else base.gt_view_labels[indices]

    def _load(self, i: int) -> Frame:
        frame = self.base[int(self.indices[i])]
        frame.extras["source_index"] = frame.index
        frame.index = i
        return frame


def check_timestamps(timestamps: np.ndarray, where: str) -> np.ndarray:
    """Return timestamps as float64 (N,), raising DatasetError if any is not finite or not increasing."""
    ts = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    if ts.size == 0:
        raise DatasetError(f"{where}: the sequence has no frames")
    bad = np.flatnonzero(~np.isfinite(ts))
    if bad.size:
        raise DatasetError(f"{where}: timestamp of frame {bad[0]} is not a finite number")
    steps = np.diff(ts)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        kind = "repeats" if steps[bad[0]] == 0 else "goes backwards"
        raise DatasetError(
            f"{where}: timestamp of frame {i} ({float(ts[i])!r}) {kind} after frame {i - 1} ({float(ts[i - 1])!r}); "
            "expected strictly increasing times"
        )
    return ts

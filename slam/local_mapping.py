"""The local bundle adjustment of a keyframe in a worker process, so that it does not stall the
frame: `FrontEnd` hands it over at the keyframe and applies its result when the next frame's
features are extracted, before that frame is tracked, where the one-process mode ("immediate") has
it too: the results are the same, however long the adjustment takes. GTSAM holds the interpreter
lock while it optimises, so a thread would not run beside the tracking or the stages behind it; a
process does."""

from __future__ import annotations

import pickle
import subprocess
import sys
import weakref
from dataclasses import dataclass

import numpy as np

from keyplaces.slam.bundle_adjustment import BundleAdjustmentResult, LocalBundleAdjuster
from keyplaces.slam.config import BundleAdjustmentConfig


@dataclass
class AdjustmentKeyframe:
    """What the adjustment reads of a keyframe (copies: the worker sees the keyframe as it was)."""

    id: int
    T_w_c: np.ndarray
    landmark_ids: np.ndarray
    keypoints: np.ndarray
    u_right: np.ndarray
    scales: np.ndarray

    @classmethod
    def of(cls, record) -> AdjustmentKeyframe:
        return cls(record.id, record.T_w_c.copy(), record.landmark_ids.copy(), record.keypoints.copy(),
                   record.u_right.copy(), record.scales.copy())


_WORKER = "import sys; from keyplaces.slam.local_mapping import _serve; _serve(sys.stdin.buffer, sys.stdout.buffer)"


def _serve(stdin, stdout) -> None:
    """The worker: the adjuster's arguments, then jobs until None, each answered with its result."""
    adjuster_args, config = pickle.load(stdin)
    adjuster = LocalBundleAdjuster(*adjuster_args, BundleAdjustmentConfig(**config))
    while True:
        try:
            job = pickle.load(stdin)
        except EOFError:                 # the front end's process has gone
            break
        if job is None:
            break
        keyframes, point_ids, positions, n_fixed, forget = job
        if forget:
            adjuster.forget_factors()
        result = adjuster.optimise(keyframes, dict(zip(point_ids.tolist(), positions)), n_fixed)
        if result is not None:
            ids = np.fromiter(result.points, np.int64, count=len(result.points))
            result.points = (ids, np.array([result.points[i] for i in ids.tolist()], np.float64).reshape(-1, 3))
        pickle.dump(result, stdout, pickle.HIGHEST_PROTOCOL)
        stdout.flush()


def _stop(process: subprocess.Popen) -> None:
    try:
        pickle.dump(None, process.stdin)
        process.stdin.close()
    except (BrokenPipeError, OSError, ValueError):
        pass
    try:
        process.wait(timeout=5)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
    process.stdout.close()


class LocalMapper:
    """One adjustment in flight at most: submit(...) then collect() returns its result (None when
    the adjustment had too few landmarks or failed, as LocalBundleAdjuster.optimise)."""

    def __init__(self, adjuster: LocalBundleAdjuster):
        self.adjuster = adjuster
        self._pending = False
        self._forget = False
        self._process: subprocess.Popen | None = None

    @property
    def pending(self) -> bool:
        return self._pending

    def forget_factors(self) -> None:
        """The keyframes' right columns were shifted: the kept factors are stale."""
        self.adjuster.forget_factors()
        self._forget = True

    def submit(self, window: list, points: dict[int, np.ndarray], n_fixed: int) -> None:
        if self._pending:
            raise RuntimeError("LocalMapper.submit with an adjustment pending; collect() it first")
        self._pending = True
        if self._process is None:
            self._start()
        snapshot = [AdjustmentKeyframe.of(kf) for kf in window]
        ids = np.fromiter(points, np.int64, count=len(points))
        positions = np.array([points[i] for i in ids.tolist()], np.float64).reshape(-1, 3)
        self._send((snapshot, ids, positions, n_fixed, self._forget))
        self._forget = False

    def collect(self) -> BundleAdjustmentResult | None:
        if not self._pending:
            raise RuntimeError("LocalMapper.collect with no adjustment pending")
        self._pending = False
        try:
            result = pickle.load(self._process.stdout)
        except EOFError as exc:
            raise RuntimeError(f"the local-mapping worker process has stopped (exit code "
                               f"{self._process.wait()})") from exc
        if result is not None:
            ids, positions = result.points
            result.points = dict(zip(ids.tolist(), positions))
        return result

    def close(self) -> None:
        if self._process is not None:
            self._finalizer()
            self._process = None

    def _start(self) -> None:
        # a new interpreter serving adjustments: it does not import the caller's main module, as
        # multiprocessing's spawn would
        self._process = subprocess.Popen([sys.executable, "-c", _WORKER], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        a = self.adjuster
        args = (float(a.K[0, 0]), float(a.K[1, 1]), float(a.K[0, 2]), float(a.K[1, 2]), a.baseline_m)
        self._send((args, a.config.model_dump()))
        self._finalizer = weakref.finalize(self, _stop, self._process)

    def _send(self, message) -> None:
        try:
            pickle.dump(message, self._process.stdin, pickle.HIGHEST_PROTOCOL)
            self._process.stdin.flush()
        except (BrokenPipeError, OSError) as exc:
            raise RuntimeError(f"the local-mapping worker process has stopped ({exc})") from exc


"""Wall-clock time per named stage, accumulated over a run."""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager

import numpy as np


class StageTimer:
    def __init__(self) -> None:
        self.samples_s: dict[str, list[float]] = defaultdict(list)

    @contextmanager
    def stage(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.samples_s[name].append(time.perf_counter() - t0)

    def add(self, name: str, seconds: float) -> None:
        self.samples_s[name].append(seconds)

    def summary(self) -> dict[str, dict[str, float]]:
        """{stage: {calls, total_s, mean_ms, median_ms, max_ms}}."""
        out = {}
        for name, samples in self.samples_s.items():
            arr = np.asarray(samples)
            out[name] = {
                "calls": int(arr.size),
                "total_s": float(arr.sum()),
                "mean_ms": float(arr.mean() * 1e3),
                "median_ms": float(np.median(arr) * 1e3),
                "max_ms": float(arr.max() * 1e3),
            }
        return out

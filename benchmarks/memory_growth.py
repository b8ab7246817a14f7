"""Benchmark: memory of a long online run, sampled as it goes (issue 7: flat once the windows are full).

Run as `python3 benchmarks/memory_growth.py [--frames 10000] [--every 500]`. The office world is
walked for as many laps as the frames need (320x240, 2 m/s, 384 frames a lap) through the whole
MappingSystem, with no results folder. Every `--every` frames it prints the process's resident
memory (VmRSS from /proc after glibc's malloc_trim, Linux) beside what the stages hold: the
vocabulary's and the key-place map's bytes, the front end's keyframes, the topic window and the
pose graph's nodes. The slope of
the resident memory over the second half of the run, in kB per frame, is the growth figure; the
key-place map is expected to grow with the places, everything else should not.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import ctypes  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from keyplaces.datasets import open_sequence  # noqa: E402
from keyplaces.mapping.config import KeyplacesConfig  # noqa: E402
from keyplaces.mapping.system import build_mapping_system  # noqa: E402

FRAMES_PER_LAP = 384  # the default office loop (80 m) at 2 m/s and 10 Hz


def resident_mb() -> float:
    """The process's resident set size in MB (VmRSS), NaN where /proc is not available. glibc's
    freed-but-kept heap is handed back first (malloc_trim), so the figure is the memory in use."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return math.nan


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=10_000)
    parser.add_argument("--every", type=int, default=500)
    args = parser.parse_args()
    cv2.setNumThreads(1)

    laps = math.ceil(args.frames / FRAMES_PER_LAP)
    config = KeyplacesConfig(dataset={"format": "synthetic"}, synthetic={"laps": laps, "frames": args.frames})
    sequence = open_sequence("synthetic", format="synthetic", config=config.synthetic)
    system = build_mapping_system(config, sequence.calibration)
    print(f"office world, {laps} laps, {len(sequence)} frames at {config.synthetic.width}x{config.synthetic.height}")
    header = (f"{'frame':>6} {'RSS MB':>8} {'vocab MB':>9} {'words':>6} {'map MB':>7} {'key-places':>10} "
              f"{'keyframes':>9} {'graph nodes':>11} {'window docs':>11} {'frames/s':>8}")
    print(header)
    samples: list[tuple[int, float]] = []
    t0 = time.perf_counter()
    for frame in sequence:
        system.process(frame)
        done = frame.index + 1
        if done % args.every == 0 or done == len(sequence):
            rss = resident_mb()
            samples.append((done, rss))
            window = len(system.topic_model.doc_ids_) if system.topic_model.is_fitted else system.topic_model.n_pending
            print(f"{done:6d} {rss:8.1f} {system.vocabulary.memory_bytes() / 1e6:9.1f} {system.vocabulary.n_words:6d} "
                  f"{system.map_memory_bytes() / 1e6:7.2f} {len(system.keyplaces_):10d} "
                  f"{len(system.front_end.keyframes):9d} {len(system.state.keyframes_in_graph):11d} "
                  f"{window:11d} {done / (time.perf_counter() - t0):8.1f}", flush=True)
    system.finish()
    frames, rss = np.array(samples, dtype=np.float64).T
    half = frames >= frames[-1] / 2
    if half.sum() >= 2 and np.all(np.isfinite(rss[half])):
        slope_kb = 1024.0 * np.polyfit(frames[half], rss[half], 1)[0]
        print(f"resident memory growth over the second half: {slope_kb:.1f} kB/frame "
              f"({rss[half][0]:.0f} -> {rss[-1]:.0f} MB)")


if __name__ == "__main__":
    main()

"""Whole-pipeline speed, one core: `python3 benchmarks/pipeline_speed.py [kitti06|synthetic640|both] [--frames N]`.

Runs the MappingSystem (front end, vocabulary, topics, places, loop closure) over a sequence with
OpenCV, OpenMP and BLAS on one thread, and prints: frames per second by the process's CPU time
(what one core sustains; a shared machine inflates wall time far more than CPU time) and by wall
time, the per-frame CPU median and 90th percentile, the mean wall ms per frame of each stage,
the loop query plus geometric check per key-place and the pose-graph (iSAM2) update times, and
the peak resident memory. Image reading is excluded from the per-frame figures and shown apart.

kitti06: `../shared/data/kitti/sequences/06` (51 stereo frames at 1226x370), the default config.
synthetic640: the default office world at 640x480 (3 laps, 1,153 frames unless --frames).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from keyplaces.datasets import open_sequence  # noqa: E402
from keyplaces.mapping.config import KeyplacesConfig  # noqa: E402
from keyplaces.mapping.system import build_mapping_system  # noqa: E402

KITTI_06 = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti" / "sequences" / "06"


def run(name: str, sequence, config: KeyplacesConfig) -> None:
    system = build_mapping_system(config, sequence.calibration)
    cpu_ms, read_s = [], 0.0
    wall0 = time.perf_counter()
    for i in range(len(sequence)):
        t0 = time.perf_counter()
        frame = sequence[i]
        read_s += time.perf_counter() - t0
        c0 = time.process_time()
        system.process(frame)
        cpu_ms.append(1e3 * (time.process_time() - c0))
    c0 = time.process_time()
    system.finish()
    finish_ms = 1e3 * (time.process_time() - c0)
    wall_s, cpu_s = time.perf_counter() - wall0 - read_s, sum(cpu_ms) + finish_ms
    n = len(sequence)
    cpu = np.asarray(cpu_ms)
    print(f"\n{name}: {n} frames at {sequence.calibration.width}x{sequence.calibration.height}, "
          f"{len(system.front_end.keyframes)} keyframes, {len(system.keyplaces_)} key-places, "
          f"{sum(c.accepted for c in system.loops)} loops accepted")
    print(f"  frames/s (CPU time, one core): {1e3 * n / cpu_s:6.1f}   (wall, excluding reading: {n / wall_s:.1f})")
    print(f"  CPU ms per frame: median {np.median(cpu):.1f}, p90 {np.percentile(cpu, 90):.1f}, "
          f"max {cpu.max():.1f}; finish() {finish_ms:.0f} ms; reading {1e3 * read_s / n:.1f} ms/frame wall")
    for stage, stats in system.timer.summary().items():
        print(f"  {stage:<12} {1e3 * stats['total_s'] / n:7.2f} ms/frame wall (mean)")
    for part, stats in system.loop_timer.summary().items():
        print(f"  {part:<26} median {stats['median_ms']:7.2f} ms, max {stats['max_ms']:7.1f} ms, {stats['calls']} calls")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"  peak resident memory: {peak_mb:.0f} MB (the process so far)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("which", nargs="?", default="both", choices=("kitti06", "synthetic640", "both"))
    parser.add_argument("--frames", type=int, default=None, help="synthetic frames (default: 3 laps)")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    if args.which in ("kitti06", "both"):
        if not KITTI_06.exists():
            print(f"kitti06: {KITTI_06} not found, skipped", file=sys.stderr)
        else:
            run("KITTI 06 stereo", open_sequence(KITTI_06), KeyplacesConfig())
    if args.which in ("synthetic640", "both"):
        synthetic = {"width": 640, "height": 480}
        if args.frames:
            synthetic["frames"] = args.frames
        config = KeyplacesConfig(dataset={"format": "synthetic"}, synthetic=synthetic)
        run("synthetic office 640x480", open_sequence("synthetic", format="synthetic", config=config.synthetic), config)


if __name__ == "__main__":
    main()

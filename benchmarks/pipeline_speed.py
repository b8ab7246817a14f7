"""Whole-pipeline speed: `python3 benchmarks/pipeline_speed.py [kitti06|synthetic640|both] [--frames N] [--modes one-thread,threaded]`.

Runs the MappingSystem (front end, vocabulary, topics, places, loop closure) over a sequence with
OpenCV, OpenMP and BLAS on one thread each, once per mode on the same frames (read into memory
first, so that reading and rendering are not timed): `one-thread` maps each frame right after
tracking it, `threaded` maps on a thread of its own behind the front end
(`MappingSystem.start_back_end_thread`). Per mode it prints frames per second by wall time and by
the process's CPU time (what one core sustains; a shared machine inflates wall time far more than
CPU time), the CPU time of the calling thread (the front end, and the back end too on one thread),
the per-frame median and 90th percentile of that thread, the back end's queue (its most frames,
how often the front end waited for room), the mean wall ms per frame of each stage (stages on the
two threads overlap), the loop query plus geometric check per key-place and the pose-graph (iSAM2)
update times, and the peak resident memory. Compare the modes by the ratio in one run: the
machine's load moves every absolute figure (`uptime` is printed).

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


def run(name: str, frames: list, calibration, config: KeyplacesConfig, threaded: bool) -> float:
    """One mode over `frames`; prints its figures and returns its wall frames/s."""
    system = build_mapping_system(config, calibration)
    if threaded:
        system.start_back_end_thread()
    thread_ms = []
    wall0, cpu0, thread0 = time.perf_counter(), time.process_time(), time.thread_time()
    for frame in frames:
        t0 = time.thread_time()
        system.process(frame)
        thread_ms.append(1e3 * (time.thread_time() - t0))
    f0 = time.perf_counter()
    system.finish()
    finish_ms = 1e3 * (time.perf_counter() - f0)
    wall_s, cpu_s, thread_s = (time.perf_counter() - wall0, time.process_time() - cpu0,
                               time.thread_time() - thread0)
    n = len(frames)
    per_frame = np.asarray(thread_ms)
    mode = "threaded" if threaded else "one-thread"
    print(f"\n{name} [{mode}]: {n} frames at {calibration.width}x{calibration.height}, "
          f"{len(system.front_end.keyframes)} keyframes, {len(system.keyplaces_)} key-places, "
          f"{sum(c.accepted for c in system.loops)} loops accepted")
    print(f"  frames/s wall: {n / wall_s:6.1f}   by the process's CPU time: {n / cpu_s:6.1f}   "
          f"(wall {wall_s:.1f} s, CPU {cpu_s:.1f} s: {cpu_s / wall_s:.2f} cores busy on average)")
    print(f"  calling thread: CPU {thread_s:.1f} s, per frame median {np.median(per_frame):.1f} ms, "
          f"p90 {np.percentile(per_frame, 90):.1f}, max {per_frame.max():.1f}; finish() {finish_ms:.0f} ms wall")
    if system.back_end_queue_ is not None:
        queue = system.back_end_queue_
        print(f"  back-end thread: CPU {queue['thread_cpu_s']:.1f} s; its queue held at most {queue['max_length']} "
              f"of {queue['capacity']} frames, the front end waited for room {queue['blocked_puts']} times")
    for stage, stats in system.timer.summary().items():
        print(f"  {stage:<12} {1e3 * stats['total_s'] / n:7.2f} ms/frame wall (mean)")
    for part, stats in system.loop_timer.summary().items():
        print(f"  {part:<26} median {stats['median_ms']:7.2f} ms, max {stats['max_ms']:7.1f} ms, {stats['calls']} calls")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"  peak resident memory: {peak_mb:.0f} MB (the process so far, frames in memory included)")
    return n / wall_s


def run_modes(name: str, sequence, config: KeyplacesConfig, modes: list[str]) -> None:
    t0 = time.perf_counter()
    frames = [sequence[i] for i in range(len(sequence))]
    print(f"\n{name}: {len(frames)} frames read in {time.perf_counter() - t0:.1f} s (not timed below); "
          f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    rates = {mode: run(name, frames, sequence.calibration, config, mode == "threaded") for mode in modes}
    if len(rates) == 2:
        print(f"  threaded / one-thread, frames/s wall: {rates['threaded'] / rates['one-thread']:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("which", nargs="?", default="both", choices=("kitti06", "synthetic640", "both"))
    parser.add_argument("--frames", type=int, default=None, help="synthetic frames (default: 3 laps)")
    parser.add_argument("--modes", default="one-thread,threaded",
                        help="comma-separated, run in this order: one-thread, threaded")
    args = parser.parse_args()
    modes = args.modes.split(",")
    if not modes or any(m not in ("one-thread", "threaded") for m in modes):
        parser.error(f"--modes {args.modes}: expected one-thread and/or threaded")
    cv2.setNumThreads(1)
    if args.which in ("kitti06", "both"):
        if not KITTI_06.exists():
            print(f"kitti06: {KITTI_06} not found, skipped", file=sys.stderr)
        else:
            run_modes("KITTI 06 stereo", open_sequence(KITTI_06), KeyplacesConfig(), modes)
    if args.which in ("synthetic640", "both"):
        synthetic = {"width": 640, "height": 480}
        if args.frames:
            synthetic["frames"] = args.frames
        config = KeyplacesConfig(dataset={"format": "synthetic"}, synthetic=synthetic)
        run_modes("synthetic office 640x480", open_sequence("synthetic", format="synthetic",
                                                            config=config.synthetic), config, modes)


if __name__ == "__main__":
    main()

"""Front-end accuracy and speed: `python3 benchmarks/frontend.py [kitti06|euroc|kitti00|synthetic|all]`.

Prints, per sequence: median/mean ms per frame of the front end (process() only, image reading
excluded), each step's share of the time, frames/s, peak resident memory, the final-position error
as a share of the distance travelled, ATE after SE(3) (Sim(3) for mono) alignment, and for long
runs the KITTI relative errors; on the synthetic world, the share of feature-track observations
within 2 px of the ground-truth correspondence (keyplaces.slam.track_agreement). Numbers are from
one process on one core (OpenCV and OpenMP set to one thread); the machine may be shared, so
beside wall-clock milliseconds the CPU milliseconds of the front end's thread are printed (keyframes
and the other frames apart), which a loaded machine does not inflate as much; with --local-mapping
process, the CPU seconds of the worker that adjusts the keyframes are printed too. The synthetic run's peak memory includes the ground-truth depth
maps held for scoring the open tracks.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

cv2.setNumThreads(1)

from keyplaces.datasets import open_sequence  # noqa: E402
from keyplaces.evaluation import absolute_trajectory_error, kitti_odometry_error  # noqa: E402
from keyplaces.slam import STEPS, FrontEndConfig, build_front_end  # noqa: E402
from keyplaces.slam.track_agreement import TrackAgreement, score_tracks  # noqa: E402

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def run(name: str, seq, config: FrontEndConfig, alignment: str, kitti_metric: bool = False,
        score_against_depth: bool = False) -> dict:
    """score_against_depth: the sequence's frames carry ground-truth depth (the synthetic world); the
    feature tracks are scored against it as they end (keyplaces.slam.track_agreement)."""
    front_end = build_front_end(config, seq.calibration, seed=0)
    per_frame, per_frame_cpu = [], []
    steps = {s: 0.0 for s in STEPS}
    read_s = 0.0
    keyframe_flags = []
    agreements = [TrackAgreement(tolerance_px=2.0)]
    depth: dict[int, np.ndarray] = {}
    for i in range(len(seq)):
        t0 = time.perf_counter()
        frame = seq[i]
        t1, c1 = time.perf_counter(), time.thread_time()
        out = front_end.process(frame)
        per_frame.append(time.perf_counter() - t1)
        per_frame_cpu.append(time.thread_time() - c1)
        read_s += t1 - t0
        keyframe_flags.append(out.is_keyframe)
        for s, v in out.timing_s.items():
            steps[s] += v
        if score_against_depth:
            depth[frame.index] = frame.depth_m
            agreements.append(score_tracks(out.ended_tracks, depth, seq.gt_poses, seq.calibration.K))
            # keep the depth of the frames an open track still starts at or observes after
            landmarks = front_end.store.landmarks
            oldest = min((landmarks[i].frames[0] for i in front_end.store.active), default=frame.index)
            for index in [k for k in depth if k < oldest]:
                del depth[index]
    ended = front_end.finish()
    worker_cpu_s = None
    if front_end.local_mapper is not None:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        front_end.local_mapper.close()
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        worker_cpu_s = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
    if score_against_depth:
        agreements.append(score_tracks(ended, depth, seq.gt_poses, seq.calibration.K))
    agreement = TrackAgreement.combine(agreements)
    is_keyframe = np.array(keyframe_flags, dtype=bool)
    indices, poses, measured = front_end.trajectory()
    gt = seq.gt_poses[indices]
    ms = np.array(per_frame) * 1e3
    cpu_ms = np.array(per_frame_cpu) * 1e3
    total = sum(steps.values())
    path = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())
    report = {
        "frames": len(seq), "resolution": f"{seq.calibration.width}x{seq.calibration.height}",
        "sensor": seq.calibration.sensor.value, "keyframes": len(front_end.keyframes),
        "segments": len(front_end.segments), "unmeasured_frames": int((~measured).sum()),
        "median_ms": float(np.median(ms)), "mean_ms": float(ms.mean()), "p90_ms": float(np.percentile(ms, 90)),
        "fps_median": float(1e3 / np.median(ms)),
        # CPU time of this process (one thread): what one free core would take, whatever the load
        "median_cpu_ms": float(np.median(cpu_ms)), "mean_cpu_ms": float(cpu_ms.mean()),
        "cpu_ms_keyframe": _spread(cpu_ms[is_keyframe]), "cpu_ms_non_keyframe": _spread(cpu_ms[~is_keyframe]),
        "cpu_ms_all": _spread(cpu_ms),
        "local_mapping": config.bundle_adjustment.local_mapping, "local_mapping_worker_cpu_s": worker_cpu_s,
        "share": {s: steps[s] / total for s in STEPS},
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "path_m": path,
    }
    if score_against_depth:
        report["track_agreement_2px"] = agreement.fraction
        report["track_agreement"] = agreement.summary()
    ok = measured
    if alignment == "se3":
        report["final_error_percent"] = float(100 * np.linalg.norm(poses[-1, :3, 3] - gt[-1, :3, 3]) / path)
    ate = absolute_trajectory_error(poses[ok], gt[ok], alignment)
    report[f"ate_{alignment}_rmse_m"] = float(ate.stats.rmse)
    if alignment == "sim3":
        report["first_measured_frame"] = int(indices[ok][0])
        report["sim3_scale"] = float(ate.alignment.scale)
        report["scale_per_segment"] = scale_per_segment(poses[ok], gt[ok], ate.alignment.scale)
    if kitti_metric:
        kitti = kitti_odometry_error(poses, gt)
        report["kitti_t_err_percent"] = kitti.t_err_percent
        report["kitti_r_err_deg_per_100m"] = kitti.r_err_deg_per_100m
        report["kitti_lengths_m"] = [round(x, 1) for x in kitti.segment_lengths_m]
        report["kitti_note"] = kitti.note
    print(f"== {name}")
    for key, value in report.items():
        if key == "share":
            print("  share of front-end time: " + ", ".join(f"{s} {100 * v:.0f}%" for s, v in value.items()))
        elif isinstance(value, float):
            print(f"  {key}: {value:.4g}")
        else:
            print(f"  {key}: {value}")
    sys.stdout.flush()
    return report


def _spread(ms: np.ndarray) -> str | None:
    if len(ms) == 0:
        return None
    return f"mean {ms.mean():.1f}, median {np.median(ms):.1f}, p90 {np.percentile(ms, 90):.1f} ({len(ms)} frames)"


def scale_per_segment(poses: np.ndarray, gt: np.ndarray, global_scale: float, frames: int = 20) -> list[float]:
    """Mono scale drift: per run of `frames` poses, the estimated path length times the Sim(3) scale
    over the ground-truth path length (1.0 everywhere = no drift)."""
    out = []
    for a in range(0, len(poses) - frames + 1, frames):
        est = np.linalg.norm(np.diff(poses[a:a + frames, :3, 3], axis=0), axis=1).sum()
        ref = np.linalg.norm(np.diff(gt[a:a + frames, :3, 3], axis=0), axis=1).sum()
        out.append(round(float(global_scale * est / max(ref, 1e-9)), 3))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("which", nargs="?", default="all", choices=["kitti06", "euroc", "kitti00", "synthetic", "all"])
    parser.add_argument("--synthetic-frames", type=int, default=None,
                        help="frames of the synthetic office route (default: two whole laps, 1,500+ frames)")
    parser.add_argument("--local-mapping", choices=("immediate", "process"), default=None,
                        help="where the keyframes' local bundle adjustment runs (bundle_adjustment.local_mapping; "
                             "default: the config's)")
    parser.add_argument("--track-anchor-px", type=float, default=None,
                        help="end a track whose keypoint drifts this far from its first observation's ray "
                             "(tracking.track_anchor_px; default: the config's)")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    which = args.which
    overrides = {}
    if args.track_anchor_px is not None:
        overrides["tracking"] = {"track_anchor_px": args.track_anchor_px}
    if args.local_mapping is not None:
        overrides["bundle_adjustment"] = {"local_mapping": args.local_mapping}
    config = FrontEndConfig(**overrides)
    if which in ("kitti06", "all"):
        run("KITTI 06 stereo, full resolution", open_sequence(DATA / "kitti" / "sequences" / "06"), config, "se3")
    if which in ("euroc", "all"):
        run("EuRoC V1_01 micro stereo (rectified by the loader)",
            open_sequence(DATA / "euroc" / "V1_01_easy_micro"), config, "se3")
    if which in ("kitti00", "all"):
        run("KITTI 00 mono", open_sequence(DATA / "kitti" / "sequences" / "00"), config, "sim3")
    if which in ("synthetic", "all"):
        from keyplaces.datasets.synthetic.config import SyntheticConfig

        # the world, explicitly (the dataset's default is a quicker 320x240 at 2 m/s)
        world = SyntheticConfig(width=640, height=480, speed_m_s=1.0, laps=2, frames=args.synthetic_frames)
        seq = open_sequence("synthetic", format="synthetic", config=world)
        run(f"synthetic world stereo 640x480, {len(seq)} frames", seq, config, "se3", kitti_metric=True,
            score_against_depth=True)


if __name__ == "__main__":
    main()

"""keyplaces' front end beside ORB-SLAM3 on the same clips: `python3 benchmarks/peers.py [kitti06|kitti00|both]
[--orb-vocabulary FILE] [--config FILE] [--disparity-offset] [--local-mapping MODE]`.

Prints one table: per sequence and system, the frames with a pose, ATE (SE(3) for stereo, Sim(3) for
mono, over the frames both systems give a pose for), the final-position error as a share of the
path (stereo), RPE (translation, 1 frame), frames/s by wall time and the CPU seconds of the run.

kitti06: `../shared/data/kitti/sequences/06`, stereo, 51 frames. kitti00: `.../sequences/00`, mono,
160 frames; ORB-SLAM3 mono writes only its keyframes' poses, so the mono comparison is over those.

ORB-SLAM3 is an optional peer, run in this process through the `pyorbslam3` wheel (GPL-3: for
benchmarks only, never a dependency of keyplaces). Where it is not importable the script says how
to install it and prints keyplaces alone. It needs a DBoW2 ORB vocabulary in ORB-SLAM's text format
(--orb-vocabulary); `../shared/peers/make_orbvoc.py` trains one from the KITTI 00 clip (k=8, L=6).
Its settings file is written here from the sequence's calibration (ORB-SLAM3's old-style keys,
2,000 ORB features on 8 levels, far points beyond 40 baselines). CPU time is the whole process's,
so ORB-SLAM3's tracking, local-mapping and loop-closing threads are all counted; OpenCV, OpenMP and
BLAS are set to one thread; with --local-mapping process, the CPU time of keyplaces' worker process
is added to its own. --disparity-offset runs keyplaces with the stereo pair's disparity offset
estimated online (frontend.stereo.estimate_disparity_offset), the stereo refinement of every tracked
frame kept (frontend.tracking.refine_min_inlier_share 0.5) and ORB-SLAM3's 2,000 features.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from keyplaces.core.trajectory_io import read_kitti_poses, read_tum_trajectory  # noqa: E402
from keyplaces.datasets import open_sequence  # noqa: E402
from keyplaces.evaluation.evaluate import evaluate_trajectory  # noqa: E402
from keyplaces.mapping.config import KeyplacesConfig, load_config  # noqa: E402
from keyplaces.slam import build_front_end  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
SEQUENCES = {"kitti06": (DATA / "kitti" / "sequences" / "06", "stereo"),
             "kitti00": (DATA / "kitti" / "sequences" / "00", "mono")}
INSTALL = ("pyorbslam3 is not importable here; ORB-SLAM3 is left out. To run it beside keyplaces:\n"
           "  python3 -m pip install pyorbslam3   (GPL-3; a benchmark peer, not a keyplaces dependency)\n"
           "  python3 ../shared/peers/make_orbvoc.py orbvoc.txt '../shared/data/kitti/sequences/00/image_0/*.png' 8 6 160\n"
           "  python3 benchmarks/peers.py --orb-vocabulary orbvoc.txt")


@dataclass
class Run:
    """poses: (N, 4, 4) T_w_c of the frames `frames` (N,) int64 that have one."""

    system: str
    frames: np.ndarray
    poses: np.ndarray
    wall_s: float
    cpu_s: float


def run_keyplaces(sequence, config: KeyplacesConfig) -> Run:
    front_end = build_front_end(config.frontend, sequence.calibration, seed=config.seed)
    wall = cpu = 0.0
    for i in range(len(sequence)):
        frame = sequence[i]
        w0, c0 = time.perf_counter(), time.process_time()
        front_end.process(frame)
        wall += time.perf_counter() - w0
        cpu += time.process_time() - c0
    w0 = time.perf_counter()
    front_end.finish()
    if front_end.local_mapper is not None:
        # the worker's CPU time counts as the run's (as ORB-SLAM3's local-mapping thread's does)
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        front_end.local_mapper.close()
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu += after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
    wall += time.perf_counter() - w0
    indices, poses, measured = front_end.trajectory()
    return Run("keyplaces", indices[measured], poses[measured], wall, cpu)


def orb_settings(calibration, stereo: bool) -> str:
    """ORB-SLAM3's old-style settings (the v1.0 'Rectified' format crashes the wheel's stereo)."""
    lines = ["%YAML:1.0", 'Camera.type: "PinHole"', f"Camera.fx: {calibration.fx}", f"Camera.fy: {calibration.fy}",
             f"Camera.cx: {calibration.cx}", f"Camera.cy: {calibration.cy}", "Camera.k1: 0.0", "Camera.k2: 0.0",
             "Camera.p1: 0.0", "Camera.p2: 0.0", f"Camera.width: {calibration.width}",
             f"Camera.height: {calibration.height}", "Camera.fps: 10.0", "Camera.RGB: 1",
             "ORBextractor.nFeatures: 2000", "ORBextractor.scaleFactor: 1.2", "ORBextractor.nLevels: 8",
             f"ORBextractor.iniThFAST: {12 if stereo else 20}", "ORBextractor.minThFAST: 7",
             # the wheel reads the viewer's keys even with no viewer
             "Viewer.KeyFrameSize: 0.6", "Viewer.KeyFrameLineWidth: 2", "Viewer.GraphLineWidth: 1",
             "Viewer.PointSize: 2", "Viewer.CameraSize: 0.7", "Viewer.CameraLineWidth: 3", "Viewer.ViewpointX: 0",
             "Viewer.ViewpointY: -100", "Viewer.ViewpointZ: -0.1", "Viewer.ViewpointF: 2000"]
    if stereo:
        lines[13:13] = [f"Camera.bf: {calibration.fx * calibration.baseline_m}", "ThDepth: 40.0"]
    return "\n".join(lines) + "\n"


def run_orbslam3(sequence, vocabulary: Path, stereo: bool, workdir: Path) -> Run:
    import pyorbslam3

    settings = workdir / "orb_settings.yaml"
    settings.write_text(orb_settings(sequence.calibration, stereo))
    sensor = pyorbslam3.Sensor.STEREO if stereo else pyorbslam3.Sensor.MONOCULAR
    slam = pyorbslam3.Slam(str(vocabulary), str(settings), sensor, use_viewer=False)
    frames = [sequence[i] for i in range(len(sequence))]
    w0, c0 = time.perf_counter(), time.process_time()
    for frame in frames:
        if stereo:
            slam.track_stereo(frame.left, frame.right, float(frame.timestamp))
        else:
            slam.track_monocular(frame.left, float(frame.timestamp))
    slam.shutdown()
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    times = np.array([f.timestamp for f in frames])
    if stereo:
        out = workdir / "orb.kitti"
        slam.save_trajectory_kitti(str(out))
        poses = read_kitti_poses(out)
        return Run("ORB-SLAM3", np.arange(len(poses)), poses, wall, cpu)
    out = workdir / "orb_keyframes.tum"
    slam.save_keyframe_trajectory_tum(str(out))
    stamps, poses = read_tum_trajectory(out)
    nearest = np.abs(times[None, :] - stamps[:, None]).argmin(axis=1)
    return Run("ORB-SLAM3", nearest.astype(np.int64), poses, wall, cpu)


def score(run: Run, frames: np.ndarray, gt: np.ndarray, stereo: bool) -> dict:
    """ATE, RPE and final error of run over `frames` (those every system gives a pose for)."""
    rows = np.searchsorted(run.frames, frames)
    estimate = run.poses[rows]
    metrics = evaluate_trajectory(estimate, gt[frames], alignment="se3" if stereo else "sim3")
    path = float(np.linalg.norm(np.diff(gt[frames, :3, 3], axis=0), axis=1).sum())
    final = 100 * float(np.linalg.norm(estimate[-1, :3, 3] - gt[frames[-1], :3, 3])) / path if stereo else None
    return {"ate_m": metrics["ate_m"]["rmse"], "rpe_m": metrics["rpe"]["translation_m"]["rmse"], "final_percent": final}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("which", nargs="?", default="both", choices=("kitti06", "kitti00", "both"))
    parser.add_argument("--orb-vocabulary", type=Path, default=None, help="DBoW2 ORB vocabulary (text) for ORB-SLAM3")
    parser.add_argument("--config", type=Path, default=None, help="keyplaces YAML config (default: the defaults)")
    parser.add_argument("--disparity-offset", action="store_true",
                        help="keyplaces with the disparity offset estimated, the stereo refinement kept, 2,000 features")
    parser.add_argument("--local-mapping", choices=("immediate", "process"), default=None,
                        help="where keyplaces adjusts its keyframes (frontend.bundle_adjustment.local_mapping)")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    overrides = {"frontend": {}}
    if args.disparity_offset:
        overrides["frontend"].update({"stereo": {"estimate_disparity_offset": True},
                                      "tracking": {"refine_min_inlier_share": 0.5}, "features": {"n_features": 2000}})
    if args.local_mapping is not None:
        overrides["frontend"]["bundle_adjustment"] = {"local_mapping": args.local_mapping}
    config = load_config(args.config, overrides)
    have_orb = importlib.util.find_spec("pyorbslam3") is not None
    if not have_orb:
        print(INSTALL, file=sys.stderr)
    elif args.orb_vocabulary is None or not args.orb_vocabulary.is_file():
        print("ORB-SLAM3 needs --orb-vocabulary FILE (see ../shared/peers/make_orbvoc.py); it is left out",
              file=sys.stderr)
        have_orb = False
    table = []
    names = ("kitti06", "kitti00") if args.which == "both" else (args.which,)
    for name in names:
        path, kind = SEQUENCES[name]
        if not path.exists():
            print(f"{name}: {path} not found, skipped", file=sys.stderr)
            continue
        stereo = kind == "stereo"
        sequence = open_sequence(path)
        runs = [run_keyplaces(sequence, config)]
        if have_orb:
            with tempfile.TemporaryDirectory() as workdir:
                runs.append(run_orbslam3(sequence, args.orb_vocabulary, stereo, Path(workdir)))
        common = runs[0].frames
        for run in runs[1:]:
            common = np.intersect1d(common, run.frames)
        for run in runs:
            figures = score(run, common, sequence.gt_poses, stereo)
            table.append((name, kind, run, len(run.frames), len(sequence), len(common), figures))
    header = (f"{'sequence':<9} {'system':<10} {'posed':>9} {'scored':>6} {'ATE m':>7} {'final %':>7} "
              f"{'RPE m':>7} {'frames/s':>8} {'CPU s':>6}")
    print(header + "\n" + "-" * len(header))
    for name, kind, run, posed, total, scored, f in table:
        final = "-" if f["final_percent"] is None else f"{f['final_percent']:.2f}"
        print(f"{name:<9} {run.system:<10} {posed:>4}/{total:<4} {scored:>6} {f['ate_m']:>7.3f} {final:>7} "
              f"{f['rpe_m']:>7.3f} {total / run.wall_s:>8.1f} {run.cpu_s:>6.1f}")
    print("ATE: SE(3) alignment for stereo, Sim(3) for mono, over the frames every system posed (mono ORB-SLAM3: "
          "its keyframes); RPE: translation, consecutive scored frames")


if __name__ == "__main__":
    main()

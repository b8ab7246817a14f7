"""Benchmark: iSAM2 update time per node and per loop on a 5,000-node graph; verify_loop time.

Run as `python3 benchmarks/posegraph.py [--nodes 5000] [--lap 500]`. The trajectory is a circle
driven `nodes / lap` times with noisy odometry; from the second lap on, every 50th node closes a
loop to the same place one lap earlier. Figures are wall-clock on whatever the machine is doing.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import gtsam
import numpy as np

from keyplaces.core.types import Calibration
from keyplaces.loopclosure.posegraph import PoseGraph
from keyplaces.loopclosure.verification import KeyframeData, LoopVerifier

ODOMETRY_COV = np.diag([0.002, 0.002, 0.002, 0.02, 0.02, 0.02]) ** 2
LOOP_COV = np.diag([0.003, 0.003, 0.003, 0.02, 0.02, 0.02]) ** 2


def circle(n_nodes: int, lap: int, radius_m: float = 80.0) -> np.ndarray:
    angles = 2 * np.pi * np.arange(n_nodes) / lap
    poses = np.tile(np.eye(4), (n_nodes, 1, 1))
    for i, a in enumerate(angles):
        poses[i, :3, :3] = gtsam.Rot3.Yaw(a + np.pi / 2).matrix()
        poses[i, :3, 3] = [radius_m * np.cos(a), radius_m * np.sin(a), 0.0]
    return poses


def perturb(T, covariance, rng):
    return (gtsam.Pose3(T) * gtsam.Pose3.Expmap(rng.multivariate_normal(np.zeros(6), covariance))).matrix()


def ms_stats(seconds: list[float]) -> str:
    a = np.asarray(seconds) * 1e3
    return f"median {np.median(a):7.3f} ms  p95 {np.percentile(a, 95):7.3f} ms  max {a.max():8.3f} ms  (n={len(a)})"


def bench_isam2(n_nodes: int, lap: int, loop_every: int, seed: int, kernel: str) -> None:
    rng = np.random.default_rng(seed)
    gt = circle(n_nodes, lap)
    graph = PoseGraph()
    graph.add_node(0, gt[0])
    graph.update()
    T = gt[0]
    node_times, loop_times, loop_settle_times, settle_iters = [], [], [], []
    for i in range(1, n_nodes):
        T_step = perturb(np.linalg.inv(gt[i - 1]) @ gt[i], ODOMETRY_COV, rng)
        T = T @ T_step
        graph.add_node(i, T)
        graph.add_odometry(i - 1, i, T_step, ODOMETRY_COV)
        is_loop = i >= lap and i % loop_every == 0
        if is_loop:
            graph.add_loop(i - lap, i, perturb(np.linalg.inv(gt[i - lap]) @ gt[i], LOOP_COV, rng), LOOP_COV,
                           robust=kernel, k=1.0 if kernel == "cauchy" else 1.345)
        t0 = time.perf_counter()
        graph.update()
        t1 = time.perf_counter()
        (loop_times if is_loop else node_times).append(t1 - t0)
        if is_loop:
            t0 = time.perf_counter()
            graph.update(max_extra_iterations=50)
            loop_settle_times.append(time.perf_counter() - t0)
    poses = graph.poses()
    ate = np.sqrt(np.mean([np.sum((poses[i][:3, 3] - gt[i][:3, 3]) ** 2) for i in range(n_nodes)]))
    odo = np.sqrt(np.mean([np.sum((graph.initial_[i][:3, 3] - gt[i][:3, 3]) ** 2) for i in range(n_nodes)]))
    t0 = time.perf_counter()
    batch = graph.optimize_batch()
    batch_s = time.perf_counter() - t0
    gap = max(np.linalg.norm(batch[i][:3, 3] - poses[i][:3, 3]) for i in range(n_nodes))
    print(f"iSAM2, {n_nodes} nodes, {len(graph.loop_ids())} loops ({kernel}), one lap = {lap} nodes")
    print(f"  update, odometry node      : {ms_stats(node_times)}")
    print(f"  update, node + loop        : {ms_stats(loop_times)}")
    print(f"  settle after loop (<=50 it): {ms_stats(loop_settle_times)}")
    last = node_times[-500:]
    print(f"  update, last 500 nodes     : {ms_stats(last)}")
    print(f"  ATE odometry {odo:.3f} m -> iSAM2 {ate:.3f} m; batch LM {batch_s:.2f} s, max |iSAM2 - LM| {gap:.4f} m")


def synthetic_keyframes(n_features: int, seed: int, calib: Calibration):
    rng = np.random.default_rng(seed)
    T_c_q = np.eye(4)
    T_c_q[:3, :3] = cv2.Rodrigues(np.array([0.01, 0.1, 0.0]))[0]
    T_c_q[:3, 3] = [0.5, 0.0, 1.5]
    pts, uv_c, uv_q = [], [], []
    T_q_c = np.linalg.inv(T_c_q)
    while sum(len(p) for p in pts) < n_features:
        p = np.column_stack([rng.uniform(-20, 20, 4000), rng.uniform(-5, 5, 4000), rng.uniform(4, 50, 4000)])
        q = p @ T_q_c[:3, :3].T + T_q_c[:3, 3]
        a = p[:, :2] / p[:, 2:] * calib.fx + [calib.cx, calib.cy]
        b = q[:, :2] / q[:, 2:] * calib.fx + [calib.cx, calib.cy]
        ok = (q[:, 2] > 0.5) & np.all((a >= 0) & (a < [calib.width, calib.height]), 1) \
            & np.all((b >= 0) & (b < [calib.width, calib.height]), 1)
        pts.append(p[ok]), uv_c.append(a[ok]), uv_q.append(b[ok])
    pts, uv_c, uv_q = (np.concatenate(x)[:n_features] for x in (pts, uv_c, uv_q))
    desc = rng.integers(0, 256, (n_features, 32), dtype=np.uint8)
    noisy = desc ^ (rng.random((n_features, 32)) < 0.03).astype(np.uint8)
    outliers = rng.random(n_features) < 0.3
    uv_q[outliers] = rng.uniform([0, 0], [calib.width, calib.height], (outliers.sum(), 2))
    candidate = KeyframeData(uv_c + rng.normal(0, 0.5, uv_c.shape), desc, pts)
    query = KeyframeData(uv_q + rng.normal(0, 0.5, uv_q.shape), noisy, np.full((n_features, 3), np.nan))
    return query, candidate


def bench_verification(repeats: int) -> None:
    calib = Calibration(fx=700.0, fy=700.0, cx=613.0, cy=185.0, width=1226, height=370, baseline_m=0.54)
    verifier = LoopVerifier(min_inliers=30)
    for n in (1000, 2000):
        query, candidate = synthetic_keyframes(n, seed=n, calib=calib)
        times, result = [], None
        for _ in range(repeats):
            t0 = time.perf_counter()
            result = verifier.verify(query, candidate, calib)
            times.append(time.perf_counter() - t0)
        print(f"verify_loop, {n} features (30 % outliers), accepted={result.accepted} "
              f"inliers={result.n_inliers}: {ms_stats(times)}")
        _, other = synthetic_keyframes(n, seed=n + 1, calib=calib)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            rejected = verifier.verify(query, other, calib)
            times.append(time.perf_counter() - t0)
        print(f"verify_loop, {n} features, non-matching pair ({rejected.reason}): {ms_stats(times)}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", type=int, default=5000)
    parser.add_argument("--lap", type=int, default=500)
    parser.add_argument("--loop-every", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--kernel", choices=["huber", "cauchy"], default="huber", help="loops' robust kernel")
    parser.add_argument("--skip-isam2", action="store_true")
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    print(f"(python {sys.version.split()[0]}, opencv {cv2.__version__}, cv2 threads 1; {Path(__file__).name})")
    if not args.skip_isam2:
        bench_isam2(args.nodes, args.lap, args.loop_every, args.seed, args.kernel)
    bench_verification(args.repeats)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

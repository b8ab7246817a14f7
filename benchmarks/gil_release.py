"""Which of the back end's and front end's libraries let another Python thread run while they work:
`python3 benchmarks/gil_release.py`.

A spinner thread counts loop turns while the main thread sits in one long call (GTSAM's
Levenberg-Marquardt on a pose graph, OpenCV's ORB on a large image, an IpLSI fit through the numba
kernels). It prints the spinner's speed during the call over its speed just after: near 1 where the
call releases the GIL (on a free second core), near 0 where it holds it. A loaded machine lowers
every ratio; compare them with each other.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"

import threading  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import gtsam  # noqa: E402
import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402

from keyplaces.topics import IncrementalPLSI  # noqa: E402


def spinner_ratio(call) -> tuple[float, float]:
    """(spinner speed during `call` / its speed after, the call's wall seconds)."""
    count, stop = [0], [False]

    def spin():
        while not stop[0]:
            count[0] += 1

    thread = threading.Thread(target=spin)
    thread.start()
    time.sleep(0.2)
    c0, t0 = count[0], time.perf_counter()
    call()
    c1, t1 = count[0], time.perf_counter()
    time.sleep(0.3)
    c2, t2 = count[0], time.perf_counter()
    stop[0] = True
    thread.join()
    return ((c1 - c0) / (t1 - t0)) / ((c2 - c1) / (t2 - t1)), t1 - t0


def gtsam_optimisation():
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.full(6, 0.1))
    graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(), noise))
    rng = np.random.default_rng(0)
    n = 3000
    for i in range(n):
        values.insert(i, gtsam.Pose3(gtsam.Rot3(), np.array([i + rng.normal(0, 0.3), 0.0, 0.0])))
        if i:
            graph.add(gtsam.BetweenFactorPose3(i - 1, i, gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 0, 0])), noise))
    for i in range(0, n - 50, 7):
        graph.add(gtsam.BetweenFactorPose3(i, i + 50, gtsam.Pose3(gtsam.Rot3(), np.array([50.0, 0, 0])), noise))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(30)
    return lambda: gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()


def orb_detection():
    image = np.random.default_rng(1).integers(0, 255, (1500, 2000), np.uint8)
    orb = cv2.ORB_create(20000)
    return lambda: [orb.detectAndCompute(image, None) for _ in range(3)]


def iplsi_fit():
    X = sp.random(2000, 8000, density=0.02, random_state=0, format="csr") * 10
    X.data = np.round(X.data) + 1
    IncrementalPLSI(50, window=2000, fold_in=50, init_max_iter=2).partial_fit(X[:100])  # compile or load
    return lambda: IncrementalPLSI(50, window=2000, fold_in=50, init_max_iter=15, init_tol=0).partial_fit(X)


def main() -> None:
    cv2.setNumThreads(1)
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    for name, make in (("GTSAM Levenberg-Marquardt", gtsam_optimisation), ("OpenCV ORB", orb_detection),
                       ("IpLSI fit (numba kernels)", iplsi_fit)):
        ratio, seconds = spinner_ratio(make())
        print(f"  {name:<28} {seconds:5.2f} s: another thread ran at {ratio:.2f} of its speed")


if __name__ == "__main__":
    main()

"""Matching two streams by timestamp, and sampling a ground-truth trajectory at given times."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from keyplaces.core.errors import DatasetError
from keyplaces.core.sequence import check_timestamps

log = logging.getLogger(__name__)


def associate_nearest(times_a: np.ndarray, times_b: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one pairs (i, j) with |times_a[i] - times_b[j]| <= tolerance, closest pairs first.

    Every pair within the tolerance is a candidate; candidates are accepted greedily by increasing
    time difference (ties: lower i, then lower j) when neither side is taken yet, as TUM's
    `associate.py` does. The result is maximal: no unpaired i and unpaired j lie within the tolerance.
    times_a (N,), times_b (M,) float64 seconds, each sorted ascending. Returns (K,) int64 index
    arrays ordered by i.
    """
    a = np.asarray(times_a, dtype=np.float64)
    b = np.asarray(times_b, dtype=np.float64)
    lo = np.searchsorted(b, a - tolerance, side="left")
    hi = np.searchsorted(b, a + tolerance, side="right")
    counts = np.maximum(hi - lo, 0)
    ia = np.repeat(np.arange(len(a)), counts)
    # j runs from lo[i] to hi[i] - 1 for each i.
    offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    ib = np.repeat(lo, counts) + offsets
    diff = np.abs(a[ia] - b[ib])
    keep = diff <= tolerance  # the search above is on rounded sums; this is the exact test
    ia, ib, diff = ia[keep], ib[keep], diff[keep]
    order = np.lexsort((ib, ia, diff))
    taken_a = np.zeros(len(a), dtype=bool)
    taken_b = np.zeros(len(b), dtype=bool)
    pairs = []
    for k in order:
        i, j = ia[k], ib[k]
        if not taken_a[i] and not taken_b[j]:
            taken_a[i] = taken_b[j] = True
            pairs.append((i, j))
    if not pairs:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pairs.sort()
    out = np.array(pairs, dtype=np.int64)
    return out[:, 0], out[:, 1]


def sample_poses(query_times: np.ndarray, times: np.ndarray, poses: np.ndarray, max_gap: float,
                 tolerance: float) -> np.ndarray:
    """Poses at `query_times`, NaN where the trajectory does not cover them.

    Inside the trajectory, between two samples at most `max_gap` s apart: translation linear,
    rotation slerp. Outside it, or across a longer gap: the nearest sample if within `tolerance` s.
    query_times (Q,), times (N,) float64 seconds ascending; poses (N, 4, 4) float64.
    Returns (Q, 4, 4) float64.
    """
    q = np.asarray(query_times, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64)
    out = np.full((len(q), 4, 4), np.nan)
    if len(t) == 0:
        return out
    right = np.clip(np.searchsorted(t, q, side="left"), 0, len(t) - 1)
    left = np.clip(right - 1, 0, len(t) - 1)
    nearest = np.where(np.abs(t[left] - q) <= np.abs(t[right] - q), left, right)
    use_nearest = np.abs(t[nearest] - q) <= tolerance
    out[use_nearest] = poses[nearest[use_nearest]]
    inside = (q > t[0]) & (q <= t[-1]) & (t[right] - t[left] <= max_gap) & (right > left)
    if np.any(inside):
        l, r = left[inside], right[inside]
        w = (q[inside] - t[l]) / (t[r] - t[l])
        res = np.tile(np.eye(4), (int(inside.sum()), 1, 1))
        res[:, :3, 3] = (1 - w)[:, None] * poses[l, :3, 3] + w[:, None] * poses[r, :3, 3]
        rot_l = Rotation.from_matrix(poses[l, :3, :3])
        delta = rot_l.inv() * Rotation.from_matrix(poses[r, :3, :3])
        res[:, :3, :3] = (rot_l * Rotation.from_rotvec(delta.as_rotvec() * w[:, None])).as_matrix()
        out[inside] = res
    return out



def ground_truth_at_frames(gt_path: Path, gt_times: np.ndarray, gt_poses: np.ndarray, frame_times: np.ndarray,
                           max_gap: float, tolerance: float) -> np.ndarray:
    """(N, 4, 4) ground-truth poses sampled at the frames' times (`sample_poses`), NaN where the file does
    not cover a frame (logged); a DatasetError naming `gt_path` when it covers none of them."""
    check_timestamps(gt_times, str(gt_path))
    poses = sample_poses(frame_times, gt_times, gt_poses, max_gap, tolerance)
    covered = np.isfinite(poses[:, 0, 0])
    if not covered.any():
        raise DatasetError(
            f"{gt_path}: ground truth ({gt_times[0]:.3f}..{gt_times[-1]:.3f} s) covers none of the "
            f"{len(frame_times)} frames ({frame_times[0]:.3f}..{frame_times[-1]:.3f} s)"
        )
    if not covered.all():
        log.warning("%s: %d of %d frames have no ground truth (NaN poses)", gt_path, (~covered).sum(), len(covered))
    return poses

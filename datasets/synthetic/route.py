"""Camera tracks: ground position (x, z), yaw and height per frame.

A track is (N, 4) float64 rows `x, z, yaw, height` (metres, radians; the camera looks along
(sin yaw, cos yaw) in the ground plane). `track_to_poses` turns it into T_w_c matrices.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.interpolate import make_interp_spline

from keyplaces.core.errors import DatasetError
from keyplaces.core.trajectory_io import read_kitti_poses

CORNER_RADIUS_M = 1.8
MAX_TILT_DEG = 30.0


def rounded_loop(vertices: np.ndarray, radius: float, step_m: float = 0.05) -> np.ndarray:
    """(M, 2) densely sampled closed polyline whose corners are replaced by circular arcs."""
    pts = vertices[:-1]
    n = len(pts)
    out = []
    for k in range(n):
        prev, cur, nxt = pts[k - 1], pts[k], pts[(k + 1) % n]
        a = (prev - cur) / np.linalg.norm(prev - cur)
        b = (nxt - cur) / np.linalg.norm(nxt - cur)
        if abs(a[0] * b[1] - a[1] * b[0]) < 1e-9:  # straight through: no arc
            out.append(cur[None])
            continue
        half = np.arccos(np.clip(a @ b, -1, 1)) / 2
        cut = radius / np.tan(half)
        p_in, p_out = cur + a * cut, cur + b * cut
        bis = (a + b) / np.linalg.norm(a + b)
        centre = cur + bis * radius / np.sin(half)
        a0 = np.arctan2(*(p_in - centre)[::-1])
        a1 = np.arctan2(*(p_out - centre)[::-1])
        sweep = (a1 - a0 + np.pi) % (2 * np.pi) - np.pi
        m = max(2, int(abs(sweep) * radius / step_m))
        ang = a0 + sweep * np.linspace(0, 1, m)
        out.append(centre + radius * np.stack([np.cos(ang), np.sin(ang)], axis=1))
    path = np.concatenate(out + [out[0][:1]])
    # resample densely along straight parts too
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    keep = np.concatenate([[True], seg > 1e-9])
    s, path = s[keep], path[keep]
    dense = np.arange(0, s[-1], step_m)
    return np.stack([np.interp(dense, s, path[:, 0]), np.interp(dense, s, path[:, 1])], axis=1), float(s[-1])


def office_track(vertices: np.ndarray, laps: int, speed_m_s: float, rate_hz: float, jitter_m: float,
                 height_m: float, frames: int | None, seed: int) -> np.ndarray:
    """(N, 4) track of `laps` laps around the closed centre line `vertices` ((K+1, 2), closed).

    Each lap adds its own smooth lateral offset (amplitude `jitter_m`, zero at the lap seams) and
    a slightly different height, so revisits are close but never pixel-identical.
    """
    centre, lap_len = rounded_loop(vertices, CORNER_RADIUS_M)
    step = speed_m_s / rate_hz
    total = lap_len * laps
    n = int(total / step) if frames is None else frames
    s = np.arange(n) * step
    rng = np.random.default_rng([seed, 505])
    lap = np.floor(s / lap_len).astype(np.int64)
    s_lap = s - lap * lap_len
    cum = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(centre, axis=0), axis=1))])
    n_laps = int(lap.max()) + 1
    phases = rng.uniform(0, 2 * np.pi, size=(n_laps, 3))
    amps = rng.uniform(0.3, 1.0, size=(n_laps, 3))
    amps /= amps.sum(axis=1, keepdims=True)
    height_phase = rng.uniform(0, 2 * np.pi)
    # Offsets are sampled on a fine grid so headings can be taken from the offset path itself.
    fine = np.arange(0, lap_len * n_laps + 1.0, 0.02)
    fine_lap = np.minimum((fine // lap_len).astype(np.int64), n_laps - 1)
    fine_s = fine - fine_lap * lap_len
    harmonics = np.array([2.0, 5.0, 9.0])
    wave = np.sin(2 * np.pi * harmonics[None] * fine_s[:, None] / lap_len + phases[fine_lap]) * amps[fine_lap]
    taper = np.abs(np.sin(np.pi * np.clip(fine_s / lap_len, 0.0, 1.0))) ** 0.5
    offset = jitter_m * wave.sum(axis=1) * taper
    cx = np.interp(fine_s, cum, centre[:, 0], period=lap_len)
    cz = np.interp(fine_s, cum, centre[:, 1], period=lap_len)
    tang = np.stack([np.interp(fine_s + 0.01, cum, centre[:, 0], period=lap_len) - cx,
                     np.interp(fine_s + 0.01, cum, centre[:, 1], period=lap_len) - cz], axis=1)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    normal = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
    path = np.stack([cx, cz], axis=1) + offset[:, None] * normal
    spline = make_interp_spline(fine, path, k=3)
    pos = spline(s)
    vel = spline.derivative()(s)
    yaw = np.arctan2(vel[:, 0], vel[:, 1])
    height = height_m + 0.05 * np.sin(2 * np.pi * s / (1.37 * lap_len) + height_phase)
    return np.column_stack([pos, yaw, height])


def track_to_poses(track: np.ndarray) -> np.ndarray:
    """(N, 4) track -> (N, 4, 4) float64 T_world_cam, world y pointing down, floor at y = 0."""
    x, z, yaw, h = track.T
    c, s = np.cos(yaw), np.sin(yaw)
    poses = np.tile(np.eye(4), (len(track), 1, 1))
    poses[:, :3, 0] = np.stack([c, np.zeros_like(c), -s], axis=1)  # camera x: right
    poses[:, :3, 1] = np.array([0.0, 1.0, 0.0])  # camera y: down
    poses[:, :3, 2] = np.stack([s, np.zeros_like(c), c], axis=1)  # camera z: forward
    poses[:, :3, 3] = np.stack([x, -h, z], axis=1)
    return poses


def level_track(poses: np.ndarray, height_m: float) -> np.ndarray:
    """(N, 4, 4) camera poses T_w_c of a world whose y axis points down (KITTI's camera frame) -> (N, 4)
    track of their level projection: x, z of the camera centre, the yaw of its optical axis in the
    ground plane, and the constant `height_m`. Pitch, roll and the height profile are dropped."""
    forward = poses[:, :3, 2]
    yaw = np.arctan2(forward[:, 0], forward[:, 2])
    return np.column_stack([poses[:, 0, 3], poses[:, 2, 3], yaw, np.full(len(poses), height_m)])


def read_driven_poses(path: str | Path, times_path: str | Path | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Poses (N, 4, 4) float64 T_w_c of a KITTI-format pose file (camera y pointing down, like KITTI's
    ground truth) and, from `times_path` (one time per line, seconds), their (N,) timestamps (None
    without it). A missing, malformed or implausible file is a DatasetError naming it."""
    poses = read_kitti_poses(path)
    if len(poses) < 2:
        raise DatasetError(f"{path}: a trajectory needs at least 2 poses, the file has {len(poses)}")
    rotations = poses[:, :3, :3]
    error = np.abs(rotations @ rotations.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2))
    if error.max() > 1e-2 or np.any(np.linalg.det(rotations) < 0):
        bad = int(np.argmax(error)) if error.max() > 1e-2 else int(np.argmax(np.linalg.det(rotations) < 0))
        raise DatasetError(f"{path}: pose {bad} (line {bad + 1}) is not a rotation and translation "
                           "(expected KITTI's 3x4 [R | t] rows)")
    tilt = np.degrees(np.arcsin(np.clip(np.abs(poses[:, 1, 2]), 0.0, 1.0)))
    if tilt.max() > MAX_TILT_DEG:
        bad = int(np.argmax(tilt))
        raise DatasetError(f"{path}: pose {bad} looks {tilt[bad]:.0f} degrees up or down; expected a road "
                           f"vehicle's camera in KITTI's frame (y down, nearly level, at most {MAX_TILT_DEG:g} degrees)")
    if times_path is None:
        return poses, None
    try:
        times = np.loadtxt(times_path, dtype=np.float64, ndmin=1)
    except FileNotFoundError:
        raise DatasetError(f"{times_path}: times file not found") from None
    except ValueError as exc:
        raise DatasetError(f"{times_path}: expected one time in seconds per line ({exc})") from None
    if times.ndim != 1 or len(times) != len(poses):
        raise DatasetError(f"{times_path}: {times.size} times for the {len(poses)} poses of {path}")
    if np.any(np.diff(times) <= 0):
        raise DatasetError(f"{times_path}: times must increase")
    return poses, times

"""`SyntheticSequence`: the rendered world as a keyplaces `Sequence`, registered as loader "synthetic"."""

from __future__ import annotations

import functools
import logging
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from keyplaces.core.errors import ConfigError
from keyplaces.core.sequence import Sequence
from keyplaces.core.types import Calibration, Frame
from keyplaces.datasets.registry import register
from keyplaces.datasets.synthetic import lighting
from keyplaces.datasets.synthetic.config import SyntheticConfig
from keyplaces.datasets.synthetic.office import build_office
from keyplaces.datasets.synthetic.render import Renderer
from keyplaces.datasets.synthetic.route import level_track, office_track, read_driven_poses, track_to_poses
from keyplaces.datasets.synthetic.town import build_town
from keyplaces.datasets.synthetic.world import World

log = logging.getLogger(__name__)

STATIC_FRAMES = 1008  # one week at 10-minute intervals
OFFICE_CAMERA_HEIGHT_M = 1.2
KITTI_CAMERA_HEIGHT_M = 1.65


@functools.lru_cache(maxsize=4)
def office_world(areas: int, seed: int, texels_per_m: float, shared_poster_fraction: float) -> World:
    """The office world, built once per process for each set of options (textures take ~1 s)."""
    log.info("building the synthetic office: %d areas, seed %d", areas, seed)
    return build_office(areas, seed, texels_per_m, shared_poster_fraction)


@functools.lru_cache(maxsize=4)
def _town_world(path_bytes: bytes, seed: int, road_half_width_m: float, block_m: float, facade_texels_per_m: float,
                shared_poster_fraction: float, view_distance_m: float) -> World:
    path_xz = np.frombuffer(path_bytes, dtype=np.float64).reshape(-1, 2)
    log.info("building the synthetic town along %d poses, seed %d", len(path_xz), seed)
    return build_town(path_xz, seed, road_half_width_m, block_m, facade_texels_per_m, shared_poster_fraction,
                      view_distance_m)


def town_world(path_xz: np.ndarray, config: SyntheticConfig) -> World:
    """The town along the whole driven path `path_xz` ((N, 2) float64), built once per process for each
    path and set of options."""
    return _town_world(np.ascontiguousarray(path_xz, dtype=np.float64).tobytes(), config.seed,
                       config.road_half_width_m, config.block_m, config.facade_texels_per_m,
                       config.shared_poster_fraction, config.view_distance_m)


class SyntheticSequence(Sequence):
    """Frames rendered on demand from the synthetic world of `config`.

    gt_poses: (N, 4, 4) float64 T_w_c of the left camera relative to the first one. gt_place_labels:
    (N,) int64, the area holding the camera centre (office; trajectory: the town block) or the
    time-of-day phase (static: lighting.PHASE_NAMES); `area_labels` (N,) int64 is always the area.
    gt_view_labels: (N,) int64, the area whose surfaces fill most of the view (`Renderer.area_in_view`):
    the camera sees the next area 2-3 m before it enters it (None for the static camera).
    Trajectory route: the camera drives the file's poses kept level (x, z and yaw; the small
    pitch, roll and height changes are dropped), so gt_poses are the rendered level poses, not the
    file's; `file_indices` (N,) int64 are the file's pose numbers of the frames. `Frame.depth_m` is the left camera's ground-truth z-depth, (H, W) float32 metres, 0
    where a ray meets nothing (sky). `track` is the (N, 4) float64 `x, z, yaw, height` ground track
    in the world's own frame; `T_world_first` takes the ground-truth frame to that world frame.
    """

    format_name = "synthetic"

    def __init__(self, config: SyntheticConfig | None = None):
        self.config = config = config or SyntheticConfig()
        self.name = f"synthetic-{config.route}-seed{config.seed}"
        self.source = f"synthetic:{config.route}"
        self.file_indices: np.ndarray | None = None
        if config.route == "trajectory":
            self._drive_trajectory(config)
        else:
            self.world = office_world(config.areas, config.seed, config.texels_per_m, config.shared_poster_fraction)
        camera_height_m = config.camera_height_m or OFFICE_CAMERA_HEIGHT_M
        if config.route == "office":
            self.track = office_track(self.world.loop.vertices, config.laps, config.speed_m_s, config.rate_hz,
                                      config.lateral_jitter_m, camera_height_m, config.frames, config.seed)
            self.timestamps = np.arange(len(self.track), dtype=np.float64) / config.rate_hz
        elif config.route == "static":
            first = office_track(self.world.loop.vertices, 1, config.speed_m_s, config.rate_hz, 0.0,
                                 camera_height_m, 1, config.seed)
            n = config.frames or STATIC_FRAMES
            self.track = np.repeat(first, n, axis=0)
            self.timestamps = np.arange(n, dtype=np.float64) * config.static_interval_s
        fx = (config.width / 2) / np.tan(np.radians(config.hfov_deg) / 2)
        self.calibration = Calibration(fx=float(fx), fy=float(fx), cx=(config.width - 1) / 2,
                                       cy=(config.height - 1) / 2, width=config.width, height=config.height,
                                       baseline_m=config.baseline_m)
        self.renderer = Renderer(self.world, config.width, config.height, fx, fx, self.calibration.cx,
                                 self.calibration.cy)
        world_poses = track_to_poses(self.track)
        self.T_world_first = world_poses[0].copy()
        self.gt_poses = np.linalg.inv(self.T_world_first)[None] @ world_poses
        self.area_labels = self.world.area_at(self.track[:, 0], self.track[:, 1])
        if np.any(self.area_labels < 0):
            raise RuntimeError("synthetic route leaves the floor plan")  # internal bug, not a user error
        day_length = config.day_length_s
        self.clock_h = lighting.clock_hours(self.timestamps, config.start_time_of_day_h, day_length)
        self.day = lighting.day_index(self.timestamps, config.start_time_of_day_h, day_length)
        self.lit = config.illumination == "daynight" or config.route == "static"
        if config.route == "static":
            self.gt_place_labels = lighting.time_of_day_phase(self.clock_h)
        else:
            self.gt_place_labels = self.area_labels
            self.gt_view_labels = self._view_labels()
        self.gains = (lighting.exposure_gain(self.timestamps, config.exposure_jitter, config.seed)
                      if config.exposure_jitter > 0 else np.ones(len(self.track)))
        x_min, _, x_max, _ = self.world.extent
        self._x_mid = (x_min + x_max) / 2

    def _view_labels(self) -> np.ndarray:
        """(N,) int64 area filling most of each frame's view; the camera's own area where no
        surface of any area is in view."""
        labels = self.area_labels.copy()
        for i, row in enumerate(self.track):
            pixels = self.renderer.area_in_view(*row)
            if pixels.any():
                labels[i] = int(pixels.argmax())
        return labels

    def _drive_trajectory(self, config: SyntheticConfig) -> None:
        """World, track and timestamps of the trajectory route: the town is built along the file's whole
        path, whatever part of it is driven, so any part renders the same town."""
        if config.trajectory_file is None:
            raise ConfigError('synthetic route "trajectory" needs trajectory_file (a KITTI-format pose file)')
        poses, times = read_driven_poses(config.trajectory_file, config.trajectory_times_file)
        full = level_track(poses, config.camera_height_m or KITTI_CAMERA_HEIGHT_M)
        self.world = town_world(full[:, :2], config)
        taken = np.arange(config.trajectory_start, len(poses), config.trajectory_stride)
        if config.frames is not None:
            taken = taken[: config.frames]
        if taken.size == 0:
            raise ConfigError(f"synthetic trajectory_start {config.trajectory_start}: {config.trajectory_file} "
                              f"has only {len(poses)} poses")
        self.file_indices = taken
        self.track = full[taken]
        self.timestamps = (times[taken] - times[taken[0]] if times is not None
                           else (taken - taken[0]).astype(np.float64) / config.rate_hz)
        self.name = f"synthetic-trajectory-{Path(config.trajectory_file).stem}-seed{config.seed}"
        self.source = f"synthetic:trajectory:{config.trajectory_file}"

    def render_view(self, track_row: np.ndarray, right_offset_m: float = 0.0, frame: int | None = None,
                    want_depth: bool = True):
        """Image (H, W) (uint8 under unit light, float32 once lit) and float32 depth (None unless
        `want_depth`) of a camera at `track_row` shifted `right_offset_m` along its x, lit as frame
        `frame` (None: the world's albedo under unit light)."""
        x, z, yaw, h = track_row
        x = x + right_offset_m * np.cos(yaw)
        z = z - right_offset_m * np.sin(yaw)
        if frame is None or not self.lit:
            return self.renderer.render(x, z, yaw, h, want_depth=want_depth)
        image, depth, ground_x = self.renderer.render(x, z, yaw, h, want_ground_x=True)
        return lighting.light(image.astype(np.float32), ground_x, float(self.clock_h[frame]), int(self.day[frame]),
                              self._x_mid), depth

    def render_camera(self, i: int, camera: int) -> tuple[np.ndarray, np.ndarray | None]:
        """Frame i of camera 0 (left, with its float32 depth) or 1 (right, depth None): (H, W) uint8 image."""
        cfg = self.config
        offset = cfg.baseline_m * camera
        want_depth = camera == 0
        rows = lighting.blur_track(self.track, i, cfg.motion_blur_samples, cfg.exposure_fraction)
        if len(rows) == 1:
            image, depth = self.render_view(rows[0], offset, i, want_depth)
        else:
            depth = self.render_view(self.track[i], offset, i, want_depth)[1] if want_depth else None
            image = np.mean([self.render_view(r, offset, i, False)[0].astype(np.float32) for r in rows], axis=0)
        if self.gains[i] != 1.0:
            image = image * np.float32(self.gains[i])
        if cfg.noise_sigma > 0:
            image = lighting.add_noise(image.astype(np.float32), cfg.noise_sigma, cfg.seed, i, camera)
        return (image if image.dtype == np.uint8 else _to_uint8(image)), depth

    def _load(self, i: int) -> Frame:
        left, depth = self.render_camera(i, 0)
        right, _ = self.render_camera(i, 1)
        area = int(self.area_labels[i])
        return Frame(index=i, timestamp=float(self.timestamps[i]), left=left, right=right, depth_m=depth,
                     extras={"area": area, "area_name": self.world.area_names[area],
                             "clock_h": float(self.clock_h[i])})


def _to_uint8(image: np.ndarray) -> np.ndarray:
    return np.clip(image + 0.5, 0, 255).astype(np.uint8)


def _never(path: Path) -> bool:
    return False


@register("synthetic", "the rendered synthetic world (no files; options of SyntheticConfig)", _never)
def open_synthetic(path: Path | None = None, config: SyntheticConfig | None = None, **options) -> Sequence:
    """The synthetic world; `options` are SyntheticConfig fields overriding `config`'s."""
    base = config.model_dump() if config is not None else {}
    try:
        cfg = SyntheticConfig.model_validate({**base, **options})
    except ValidationError as exc:
        err = exc.errors()[0]
        key = ".".join(str(p) for p in err["loc"])
        raise ConfigError(f"synthetic world option {key!r}: {err['msg']} (got {err.get('input')!r})") from None
    return SyntheticSequence(cfg)

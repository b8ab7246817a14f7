"""Options of the synthetic world: its size, route, look over time and sensor."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from keyplaces.core.config_base import StrictModel


class SyntheticConfig(StrictModel):
    """The rendered world `keyplaces.datasets.synthetic` builds; the same values give the same images.

    route: "office" (a looped walk through the floor's areas), "static" (one camera watching one
    area for `frames` frames `static_interval_s` apart, labelled by time-of-day phase) or
    "trajectory": the level projection (ground-plane x, z and yaw) of the poses in
    `trajectory_file` (KITTI format), driven through a town of street blocks built along it, every
    `trajectory_stride`-th pose from `trajectory_start`, labelled by block.
    """

    width: int = Field(320, ge=32, le=4096, description="image width, pixels")
    height: int = Field(240, ge=32, le=4096, description="image height, pixels")
    hfov_deg: float = Field(70.0, gt=10.0, lt=150.0, description="horizontal field of view, degrees")
    baseline_m: float = Field(0.12, gt=0.0, le=2.0, description="rectified stereo baseline, metres")
    route: Literal["office", "static", "trajectory"] = Field("office", description="camera route")
    frames: int | None = Field(None, ge=1, description="number of frames; None: the whole route "
                               "(office: all laps; static: 1008; trajectory: every pose taken)")
    areas: int = Field(8, ge=4, le=16, description="office areas (rooms and corridors) around the loop")
    laps: int = Field(3, ge=1, description="office laps")
    speed_m_s: float = Field(2.0, gt=0.0, le=30.0, description="office walking speed, m/s")
    rate_hz: float = Field(10.0, gt=0.0, le=1000.0, description="frame rate, Hz")
    lateral_jitter_m: float = Field(0.25, ge=0.0, le=0.6, description="office per-lap lateral offset amplitude")
    camera_height_m: float | None = Field(None, gt=0.2, lt=2.8, description="camera height above the floor; "
                                          "None: 1.2 m (office, static) or 1.65 m (trajectory, KITTI's)")
    trajectory_file: str | None = Field(None, description="trajectory route: KITTI-format pose file (T_w_c rows, "
                                        "camera y down) whose ground track is driven and built along")
    trajectory_times_file: str | None = Field(None, description="trajectory route: one time per pose (seconds, "
                                              "KITTI's times.txt); None: poses are 1 / rate_hz apart")
    trajectory_start: int = Field(0, ge=0, description="trajectory route: first pose taken")
    trajectory_stride: int = Field(1, ge=1, description="trajectory route: take every n-th pose")
    road_half_width_m: float = Field(7.0, ge=3.0, le=30.0, description="town: road centre to façade, metres")
    block_m: float = Field(60.0, ge=10.0, le=1000.0, description="town: side of the grid squares cutting the "
                           "road into blocks (places), metres")
    facade_texels_per_m: float = Field(40.0, ge=10.0, le=200.0, description="town: façade texture resolution")
    view_distance_m: float = Field(150.0, gt=10.0, description="town: façades farther away are not drawn")
    shared_poster_fraction: float = Field(0.25, ge=0.0, le=1.0,
                                          description="share of posters drawn from a library common to all areas")
    illumination: Literal["constant", "daynight"] = Field("constant", description="lighting over time")
    day_length_s: float = Field(86400.0, gt=0.0, description="period of the day/night cycle, seconds")
    start_time_of_day_h: float = Field(9.0, ge=0.0, lt=24.0, description="clock time of the first frame, hours")
    static_interval_s: float = Field(600.0, gt=0.0, description="static mode: seconds between frames")
    exposure_jitter: float = Field(0.0, ge=0.0, le=0.5, description="relative amplitude of slow exposure changes")
    noise_sigma: float = Field(0.0, ge=0.0, le=50.0, description="Gaussian sensor noise, grey levels")
    motion_blur_samples: int = Field(1, ge=1, le=16, description="sub-frames averaged over the exposure (1: none)")
    exposure_fraction: float = Field(0.5, gt=0.0, le=1.0, description="exposure time as a fraction of the frame interval")
    texels_per_m: float = Field(100.0, ge=10.0, le=400.0, description="wall texture resolution")
    seed: int = Field(0, description="seed of the world's textures, route variation and noise")

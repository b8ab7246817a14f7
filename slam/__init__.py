"""Visual odometry front end: features, depth, tracking, keyframes, local bundle adjustment,
feature tracks and the covisibility graph. `build_front_end(config, calibration, seed)` makes one."""

from __future__ import annotations

from keyplaces.core.types import Calibration, SensorKind
from keyplaces.slam.bundle_adjustment import LocalBundleAdjuster
from keyplaces.slam.config import FrontEndConfig
from keyplaces.slam.covisibility import CovisibilityGraph
from keyplaces.slam.features import build_feature_extractor
from keyplaces.slam.frontend import STEPS, FrontEnd
from keyplaces.slam.keyframes import KeyframePolicy
from keyplaces.slam.stereo import StereoMatcher
from keyplaces.slam.types import FrameOdometry, KeyframeRecord

__all__ = ["FrontEnd", "FrontEndConfig", "FrameOdometry", "KeyframeRecord", "CovisibilityGraph", "STEPS",
           "build_front_end"]


def build_front_end(config: FrontEndConfig, calibration: Calibration, seed: int) -> FrontEnd:
    """The front end for this calibration's sensor (stereo, RGB-D or mono)."""
    sensor = calibration.sensor
    baseline = calibration.baseline_m
    if sensor is SensorKind.RGBD:
        baseline = config.stereo.rgbd_virtual_baseline_m
    stereo = StereoMatcher(calibration.fx, baseline, config.stereo) if sensor is SensorKind.STEREO else None
    adjuster = LocalBundleAdjuster(calibration.fx, calibration.fy, calibration.cx, calibration.cy, baseline,
                                   config.bundle_adjustment)
    policy = KeyframePolicy(config.keyframes, metric=sensor is not SensorKind.MONO)
    return FrontEnd(calibration, config, seed, build_feature_extractor(config.features), stereo, adjuster, policy)

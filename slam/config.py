"""Configuration of the visual odometry front end (`keyplaces.slam`)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from keyplaces.core.config_base import StrictModel


class FeatureConfig(StrictModel):
    """Keypoints and descriptors, spread over the image by grid bucketing."""

    kind: Literal["orb", "sift"] = Field("orb", description="ORB (binary, 32 bytes) or SIFT (float32, 128)")
    n_features: int = Field(1500, ge=50, description="keypoints kept per image after bucketing")
    grid_cols: int = Field(12, ge=1, description="bucketing grid columns")
    grid_rows: int = Field(4, ge=1, description="bucketing grid rows")
    fast_threshold: int = Field(20, ge=1, description="ORB's FAST threshold")
    n_levels: int = Field(4, ge=1, description="ORB pyramid levels (more levels measured less accurate on KITTI)")
    scale_factor: float = Field(1.2, gt=1.0, description="ORB pyramid scale step")
    refine_corners: bool = Field(False, description="ORB: sub-pixel corner refinement (cv2.cornerSubPix) of the "
                                 "full-resolution keypoints")


class StereoConfig(StrictModel):
    """Matching left keypoints to right keypoints along rectified rows."""

    min_disparity_px: float = Field(0.5, ge=0.0)
    max_disparity_px: float = Field(160.0, gt=0.0)
    row_tolerance_px: float = Field(2.0, ge=0.0, description="allowed |v_left - v_right| (times the octave scale)")
    max_descriptor_distance: float = Field(60.0, gt=0, description="Hamming bits (ORB) or L2 (SIFT)")
    subpixel_window_px: int = Field(5, ge=1, description="half-size of the SAD patch for sub-pixel refinement")
    max_depth_m: float = Field(80.0, gt=0.0, description="points farther than this are not used as 3D")
    guided_search_px: int = Field(3, ge=1, description="tracked frames: patch search either side of the right "
                                  "column a landmark predicts")
    rgbd_virtual_baseline_m: float = Field(0.08, gt=0.0, description="baseline of the virtual right camera for RGB-D")
    estimate_disparity_offset: bool = Field(
        False, description="stereo: estimate, online, a constant offset of the measured disparities (a calibration "
        "error of the rectified pair) from landmarks triangulated by the motion between keyframes, and correct it")
    min_disparity_offset_px: float = Field(
        0.15, ge=0.0, description="an estimated offset smaller than this is not applied (the estimate's systematic "
        "uncertainty)")
    offset_min_motion_baselines: float = Field(
        4.0, gt=0.0, description="a landmark serves that estimate when the two keyframes it is triangulated from "
        "are at least this many stereo baselines apart")


class TrackingConfig(StrictModel):
    """Projection search of the local map, then PnP + RANSAC and a nonlinear refinement."""

    search_radius_px: float = Field(15.0, gt=0.0, description="radius of the projection search (level 0)")
    wide_search_radius_px: float = Field(60.0, gt=0.0, description="radius when the narrow search finds too few")
    max_descriptor_distance: float = Field(64.0, gt=0.0, description="Hamming bits (ORB) or L2 (SIFT)")
    ratio: float = Field(0.9, gt=0.0, le=1.0, description="best/second-best descriptor distance ratio")
    relocalise_ratio: float = Field(0.8, gt=0.0, le=1.0, description="ratio test of the appearance-only "
                                    "matching used when the motion prediction fails")
    ransac_reprojection_px: float = Field(2.5, gt=0.0)
    ransac_iterations: int = Field(100, ge=10)
    skip_ransac_inlier_ratio: float | None = Field(0.6, gt=0.0, le=1.0, description="no RANSAC when refining the "
                                                   "motion prediction makes this share of the matches inliers")
    min_inliers: int = Field(25, ge=6, description="fewer PnP inliers than this is a tracking loss")
    refine_min_inlier_share: float = Field(
        1.0, gt=0.0, description="the stereo motion-only refinement over the second, narrower search is kept when "
        "its inliers are at least this share of the first search's PnP inliers (else the PnP pose is kept and the "
        "frame's stereo is not used). The second search's alignment drops matches, so 1.0 rejects most "
        "refinements; 0.5 keeps them, which pays only with stereo.estimate_disparity_offset where the pair's "
        "disparities carry an offset")
    max_jump_m: float = Field(10.0, gt=0.0, description="a pose farther than this from the prediction is a loss")
    max_jump_deg: float = Field(45.0, gt=0.0)
    align_tracks: bool = Field(True, description="move tracked keypoints to sub-pixel positions by KLT from the "
                               "landmark's observation in the previous frame")
    alignment_window_px: int = Field(7, ge=5, description="KLT window of that alignment")
    max_alignment_px: float = Field(1.5, gt=0.0, description="an alignment moving a detection farther than this "
                                    "(times its scale) is not used")
    drop_misaligned: bool = Field(True, description="drop an association whose alignment failed")
    track_anchor_px: float | None = Field(
        1.5, gt=0.0, description="a tracked keypoint farther than this from where its track's first observation "
        "puts the landmark (that ray at the landmark's depth, under the first frame's and this frame's poses) is "
        "handled by track_anchor_action, though it still serves the pose; None: no check. Measured (benchmarks/"
        "frontend.py synthetic, 1,538 frames): track agreement with ground truth 89.5% without, 96.3% with skip")
    track_anchor_action: Literal["skip", "end"] = Field(
        "skip", description="skip: that observation is left out of the track, the landmark stays matched and "
        "tracked (the track keeps its length in frames, its observations stay on the first one's ray); end: the "
        "track ends there (shorter tracks, measured to starve the vocabulary: 2,903 -> 381 words on the default run)")
    track_max_gap: int = Field(2, ge=0, description="frames a landmark may go unseen before its track ends")
    min_track_length: int = Field(2, ge=1, description="shorter feature tracks are not handed on")


class KeyframeConfig(StrictModel):
    """When a frame becomes a keyframe."""

    min_tracked_ratio: float = Field(0.45, gt=0.0, le=1.0, description="tracked landmarks / reference keyframe's")
    max_distance_m: float = Field(3.0, gt=0.0, description="distance to the reference keyframe (metric sensors)")
    max_rotation_deg: float = Field(10.0, gt=0.0)
    min_parallax_px: float = Field(30.0, gt=0.0, description="median parallax to the reference keyframe (mono)")
    max_frames: int = Field(10, ge=1, description="frames between keyframes at most")


class BundleAdjustmentConfig(StrictModel):
    """Local bundle adjustment over a sliding window of keyframes (GTSAM)."""

    enabled: bool = True
    local_mapping: Literal["immediate", "process"] = Field(
        "immediate", description="immediate: a keyframe's adjustment runs before the keyframe's frame returns; "
        "process: it runs in a worker process while the caller goes on and the next frame's features are "
        "extracted, and is applied then, before that frame is tracked (the same results)")
    window: int = Field(6, ge=2, description="keyframes optimised together")
    max_iterations: int = Field(8, ge=1)
    pixel_sigma: float = Field(1.0, gt=0.0, description="measurement noise of a keypoint, pixels (level 0)")
    huber_k: float = Field(1.345, gt=0.0, description="Huber threshold in whitened units")
    max_landmarks: int = Field(1200, ge=50, description="landmarks in one adjustment at most")
    outlier_chi2: float = Field(7.815, gt=0.0, description="observations above this whitened error are dropped")
    weak_link_tracked_fraction: float = Field(
        0.1, ge=0.0, le=1.0, description="a keyframe tracking fewer than this share of the previous keyframe's "
        "landmarks has a weak link to it (its associations are suspect)")
    weak_link_sigma_scale: float = Field(
        10.0, ge=1.0, description="a weak link's standard deviations are the adjustment's times this")


class MonoConfig(StrictModel):
    """Monocular initialisation from an essential matrix, and the triangulation of new landmarks."""

    init_min_parallax_px: float = Field(20.0, gt=0.0)
    init_min_inliers: int = Field(80, ge=8)
    max_init_frames: int = Field(30, ge=1, description="frames to wait for parallax before restarting the reference")
    init_baseline_sigma: float = Field(0.01, gt=0.0, description="sigma of the two-view start's baseline length "
                                       "(the scale gauge), as a fraction of it")
    triangulation_keyframes: int = Field(
        3, ge=1, description="earlier keyframes of the adjustment window a new keyframe's unmatched keypoints are "
                             "triangulated against (mono): the previous one and the widest baselines")


class LossConfig(StrictModel):
    """Tracking loss and recovery."""

    min_features: int = Field(60, ge=6, description="a frame with fewer keypoints cannot be tracked")
    min_init_points: int = Field(60, ge=6, description="3D points needed to start a new segment (stereo/RGB-D)")
    prior_sigma_rot_rad: float = Field(0.5, gt=0.0, description="rotation sigma of the motion prior linking segments")
    prior_sigma_trans_m: float = Field(10.0, gt=0.0, description="translation sigma of that motion prior")


class AppearanceConfig(StrictModel):
    """Feature tracks for the frames without a pose: consecutive frames' descriptors matched and
    checked by a fundamental matrix (`keyplaces.slam.appearance`)."""

    enabled: bool = Field(True, description="track by appearance where the metric front end has no pose")
    ratio: float = Field(0.8, gt=0.0, le=1.0, description="Lowe's ratio test of the frame-to-frame matches")
    epipolar_threshold_px: float = Field(2.0, gt=0.0, description="fundamental-matrix RANSAC inlier threshold, "
                                                                  "pixels")
    ransac_confidence: float = Field(0.999, gt=0.0, lt=1.0)
    ransac_iterations: int = Field(2000, ge=1)
    min_inliers: int = Field(15, ge=8, description="fewer epipolar inliers: the two frames share no view, and no "
                                                   "track goes on")


class FrontEndConfig(StrictModel):
    """The whole front end."""

    features: FeatureConfig = Field(default_factory=FeatureConfig)
    stereo: StereoConfig = Field(default_factory=StereoConfig)
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)
    keyframes: KeyframeConfig = Field(default_factory=KeyframeConfig)
    bundle_adjustment: BundleAdjustmentConfig = Field(default_factory=BundleAdjustmentConfig)
    mono: MonoConfig = Field(default_factory=MonoConfig)
    loss: LossConfig = Field(default_factory=LossConfig)
    appearance: AppearanceConfig = Field(default_factory=AppearanceConfig)

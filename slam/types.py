"""What the front end hands on: per-frame odometry and keyframe records."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from keyplaces.core.types import FeatureTrack

STATUSES = ("tracked", "lost", "predicted", "initializing")


@dataclass
class FrameOdometry:
    """The front end's result for one frame.

    T_w_c: (4, 4) float64 camera-to-world estimate, the composition of relative keyframe poses.
    status: "tracked" (pose measured against the map), "initializing" (first frame of a segment,
    or mono waiting for parallax), "lost" (tracking failed at this frame), "predicted" (still lost;
    pose extrapolated by the motion model). `pose_measured` is False for guessed poses.
    keypoints: (N, 2) float32 pixels; descriptors: (N, D) uint8 (ORB) or float32 (SIFT);
    points_c: (N, 3) float32 camera-frame points, NaN where the depth is unknown;
    landmark_ids: (N,) int64 landmark of each keypoint, -1 when none.
    T_prev_cur: (4, 4) float64 pose of this keyframe in the previous keyframe's frame (keyframes only);
    covariance: (6, 6) float64 of T_prev_cur, GTSAM order (rotation rad, then translation m), right
    perturbation; linked_by_prior: True when that link is the motion prior across a tracking loss.
    With bundle_adjustment.local_mapping "process" a keyframe's T_w_c and T_prev_cur are those before
    its local adjustment and its covariance is None: the adjustment lands in the next frame, on the
    KeyframeRecord (`FrontEnd.keyframe`), which holds the current ones in either mode.
    """

    index: int
    timestamp: float
    T_w_c: np.ndarray
    status: str
    pose_measured: bool
    is_keyframe: bool
    keyframe_id: int
    segment: int
    keypoints: np.ndarray
    descriptors: np.ndarray
    points_c: np.ndarray
    landmark_ids: np.ndarray
    ended_tracks: list[FeatureTrack] = field(default_factory=list)
    n_tracked: int = 0
    T_prev_cur: np.ndarray | None = None
    covariance: np.ndarray | None = None
    linked_by_prior: bool = False
    timing_s: dict[str, float] = field(default_factory=dict)


@dataclass
class KeyframeRecord:
    """A keyframe as loop closure needs it (no images are kept).

    T_prev_cur: (4, 4) float64 pose relative to the previous keyframe (identity for the first);
    covariance: (6, 6) float64 of it; T_w_c: (4, 4) float64 the composed global pose (kept current
    after each bundle adjustment). keypoints (N, 2) float32, descriptors (N, D), points_c (N, 3)
    float32 camera-frame points (NaN unknown), landmark_ids (N,) int64 (-1 none), u_right (N,)
    float32 (NaN none), scales (N,) float32 keypoint octave scales. Once the keyframe has left the
    bundle-adjustment window, landmark_ids keeps only the ids of the landmarks it observed (no -1)
    and the other per-keypoint arrays are emptied (0 rows).
    """

    id: int
    frame_index: int
    timestamp: float
    segment: int
    previous_id: int | None
    T_prev_cur: np.ndarray
    covariance: np.ndarray
    T_w_c: np.ndarray
    keypoints: np.ndarray
    descriptors: np.ndarray
    points_c: np.ndarray
    landmark_ids: np.ndarray
    u_right: np.ndarray
    scales: np.ndarray
    linked_by_prior: bool = False

"""The relative visual odometry front end: one call per frame.

Each keyframe's pose is held relative to the previous keyframe (`T_prev_cur`, with its covariance
from the local bundle adjustment); global poses are their composition, and every other frame is
held relative to its reference keyframe, so that `trajectory()` re-composes all poses after the
last adjustment. A tracking loss ends the segment; the next segment starts where the motion
model puts it, linked by a prior with a large covariance and flagged `linked_by_prior`.

Mono: a reference frame's keypoints are followed frame to frame by KLT (forward-backward
checked) until their median parallax is enough; the essential matrix of the followed points gives
the relative pose, and the followed points landing on a keypoint of the current frame are
triangulated (reprojection and triangulation-angle checks). The reference restarts when too few
points survive or it waits too long. The first segment's scale is set by this start (unit
baseline); a two-view bundle adjustment with the baseline held by a range factor refines it and
gives the start link its covariance (conditional on that scale, so nearly zero along the
baseline). PnP on the map carries the scale on, and it drifts, as monocular scale does (no
absolute scale is observed; a Sim(3) alignment is the fair comparison, and
benchmarks/frontend.py kitti00 prints the scale per 20-frame run). A later mono segment takes its
initial baseline from the last speed of the motion model, so it is only roughly at the previous
segment's scale.

Speed: a tracked stereo frame describes the left image only; the right column of its tracked
keypoints is measured by a short patch search around the column each landmark predicts. The
right image is described and row-matched in full only for keyframes and segment starts, whose new
landmarks need it.
"""

from __future__ import annotations

import logging
import time

import cv2
import numpy as np
from scipy.spatial import cKDTree

from keyplaces.core.errors import DatasetError
from keyplaces.core.types import Calibration, FeatureTrack, Frame, SensorKind
from keyplaces.slam.appearance import AppearanceTracker
from keyplaces.slam.bundle_adjustment import LocalBundleAdjuster
from keyplaces.slam.config import FrontEndConfig
from keyplaces.slam.covisibility import CovisibilityGraph
from keyplaces.slam.features import FeatureExtractor, Features
from keyplaces.slam.geometry import back_project, invert, project, rotation_angle_deg, transform, triangulate
from keyplaces.slam.keyframes import KeyframePolicy
from keyplaces.slam.landmarks import LandmarkStore
from keyplaces.slam.local_mapping import LocalMapper
from keyplaces.slam.mono_start import MonoReference, two_view_start
from keyplaces.slam.stereo import DepthMeasurements, StereoMatcher, depth_from_rgbd
from keyplaces.slam.stereo_offset import DisparityOffsetEstimator
from keyplaces.slam.tracking import Matches, estimate_pose, match_by_descriptor, projection_search, refine_pose_stereo
from keyplaces.slam.types import FrameOdometry, KeyframeRecord

log = logging.getLogger(__name__)

STEPS = ("features", "stereo", "tracking", "pose", "bundle_adjustment", "bookkeeping")


class FrontEnd:
    """Stereo, RGB-D or mono visual odometry with feature tracks and a covisibility graph.

    Public state: `keyframes` {id: KeyframeRecord}, `covisibility` (CovisibilityGraph),
    `timing_s` {step: total seconds}, `segments` [{segment, start_frame, start_keyframe,
    linked_by_prior}].
    """

    def __init__(self, calibration: Calibration, config: FrontEndConfig, seed: int, extractor: FeatureExtractor,
                 stereo_matcher: StereoMatcher | None, adjuster: LocalBundleAdjuster, policy: KeyframePolicy):
        self.calibration = calibration
        self.config = config
        self.seed = seed
        self.extractor = extractor
        self.stereo_matcher = stereo_matcher
        self.adjuster = adjuster
        self.policy = policy
        self.sensor = calibration.sensor
        self.K = calibration.K
        self.image_size = (calibration.width, calibration.height)
        self.keyframes: dict[int, KeyframeRecord] = {}
        self.covisibility = CovisibilityGraph()
        self.store = LandmarkStore()
        self.timing_s: dict[str, float] = dict.fromkeys(STEPS, 0.0)
        self.segments: list[dict] = []
        self._frame_refs: dict[int, tuple[int | None, np.ndarray, bool]] = {}
        self._window: list[int] = []
        self._last_keyframe: KeyframeRecord | None = None
        self._map_ready = False
        self._lost = False
        self._started = False
        self._T_w_last = np.eye(4)
        self._velocity = np.eye(4)       # T_prev_cur of the last tracked step
        self._next_keyframe_id = 0
        self._mono_reference: MonoReference | None = None
        self._last_index = -1
        self._recent_left: dict[int, np.ndarray] = {}   # left images of the last track_max_gap + 1 frames
        self.appearance = AppearanceTracker(config.appearance, config.tracking.min_track_length)
        self.local_mapper = LocalMapper(adjuster) if config.bundle_adjustment.local_mapping == "process" else None
        self._pending_adjustment: tuple[KeyframeRecord, list[int], int] | None = None
        self.disparity_offset = (DisparityOffsetEstimator(config.stereo.min_disparity_offset_px)
                                 if stereo_matcher is not None
                                 and config.stereo.estimate_disparity_offset else None)

    # ------------------------------------------------------------------ per frame
    def process(self, frame: Frame) -> FrameOdometry:
        """Track one frame. Never raises on hard images (blank, textureless, a jump): they are losses.

        Stereo: the right image is only described and matched (full row search) for frames that start
        a segment or become keyframes; a tracked frame measures the right column of its tracked
        keypoints alone, by a patch search around the column its landmark predicts."""
        self._check(frame)
        timing = dict.fromkeys(STEPS, 0.0)
        t0 = time.process_time()
        features = self.extractor.extract(frame.left)
        t1 = time.process_time()
        timing["features"] = t1 - t0
        self._collect_adjustment()
        timing["bundle_adjustment"] += time.process_time() - t1
        T_w_pred = self._T_w_last @ self._velocity if self._started else np.eye(4)
        if len(features) < self.config.loss.min_features:
            result = self._lose(frame, features, self._no_points(features), T_w_pred, f"{len(features)} keypoints")
        elif not self._map_ready:
            if self.sensor is SensorKind.MONO:
                result = self._initialise_mono(frame, features, self._no_points(features), T_w_pred, timing)
            else:
                depth = self._depth(frame, features, timing)
                points_c = back_project(features.keypoints, depth.depth_m, self.K)
                result = self._initialise_metric(frame, features, depth, points_c, T_w_pred, timing)
        else:
            result = self._track(frame, features, T_w_pred, timing)
        t2 = time.process_time()
        result.ended_tracks.extend(self._end_stale_tracks(frame.index))
        timing["bookkeeping"] += time.process_time() - t2
        t3 = time.process_time()
        # frames without a pose still give the vocabulary tracks (keyplaces.slam.appearance)
        result.ended_tracks.extend(self.appearance.process(frame.index, features.keypoints, features.descriptors,
                                                           result.pose_measured))
        timing["tracking"] += time.process_time() - t3
        result.timing_s = timing
        for step, seconds in timing.items():
            self.timing_s[step] += seconds
        self._last_index = frame.index
        self._recent_left[frame.index] = frame.left
        for index in [i for i in self._recent_left if i < frame.index - self.config.tracking.track_max_gap]:
            del self._recent_left[index]
        return result

    def finish(self) -> list[FeatureTrack]:
        """Apply the pending local adjustment, end every open track and return them (those at least
        min_track_length long)."""
        self._collect_adjustment()
        return (self.store.end_tracks(list(self.store.active), self.config.tracking.min_track_length)
                + self.appearance.finish())

    def trajectory(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frame indices (N,) int64, poses (N, 4, 4) float64 T_w_c re-composed from the current keyframe
        poses, and (N,) bool pose_measured, for every frame processed."""
        indices = np.array(sorted(self._frame_refs), dtype=np.int64)
        poses = np.zeros((len(indices), 4, 4))
        measured = np.zeros(len(indices), dtype=bool)
        for row, i in enumerate(indices.tolist()):
            poses[row] = self._pose_of(i)
            measured[row] = self._frame_refs[i][2]
        return indices, poses, measured

    def _pose_of(self, index: int) -> np.ndarray:
        """T_w_c (4, 4) of processed frame `index`, composed from its keyframe's current pose."""
        kf_id, T_ref_c, _ = self._frame_refs[index]
        T_w_ref = self.keyframes[kf_id].T_w_c if kf_id is not None and kf_id in self.keyframes else np.eye(4)
        return T_w_ref @ T_ref_c

    def keyframe(self, kf_id: int) -> KeyframeRecord:
        return self.keyframes[kf_id]

    # ------------------------------------------------------------------ steps
    def _check(self, frame: Frame) -> None:
        h, w = self.calibration.height, self.calibration.width
        images = [("left", frame.left)]
        if self.sensor is SensorKind.STEREO:
            images.append(("right", frame.right))
        if self.sensor is SensorKind.RGBD:
            images.append(("depth_m", frame.depth_m))
        for name, image in images:
            if image is None:
                raise DatasetError(f"frame {frame.index}: no {name} image, but the calibration is {self.sensor.value}")
            if image.shape[:2] != (h, w) or image.ndim != 2:
                raise DatasetError(f"frame {frame.index}: {name} image is {image.shape}, expected ({h}, {w}) "
                                   "like the calibration")
        if frame.left.dtype != np.uint8 or (frame.right is not None and frame.right.dtype != np.uint8):
            raise DatasetError(f"frame {frame.index}: images must be uint8 grayscale, got {frame.left.dtype}")
        if frame.index <= self._last_index:
            raise DatasetError(f"frame {frame.index} comes after frame {self._last_index}; expected increasing indices")

    @staticmethod
    def _no_points(features: Features) -> np.ndarray:
        return np.full((len(features), 3), np.nan, np.float32)

    def _depth(self, frame: Frame, features: Features, timing: dict[str, float]) -> DepthMeasurements:
        """Depth of every keypoint (stereo: right-image features and row matching), timed as "stereo"."""
        t0 = time.process_time()
        n = len(features)
        if self.sensor is SensorKind.STEREO:
            right = self.extractor.extract(frame.right)
            depth = self.stereo_matcher.match(features, right, frame.left, frame.right)
        elif self.sensor is SensorKind.RGBD:
            depth = depth_from_rgbd(features.keypoints, frame.depth_m, self.calibration.fx,
                                    self.config.stereo.rgbd_virtual_baseline_m, self.config.stereo.max_depth_m)
        else:
            depth = DepthMeasurements(np.full(n, np.nan, np.float32), np.full(n, np.nan, np.float32))
        timing["stereo"] += time.process_time() - t0
        return depth

    def _depth_of_tracked(self, frame: Frame, features: Features, kp_ids: np.ndarray, points_w: np.ndarray,
                          T_c_w: np.ndarray) -> DepthMeasurements:
        """Depth and right column of the keypoints kp_ids (M,) matched to landmarks points_w (M, 3)."""
        m = len(kp_ids)
        if self.sensor is SensorKind.STEREO and m:
            pc = transform(T_c_w, points_w)
            z = np.where(pc[:, 2] > 1e-3, pc[:, 2], np.nan)
            u_pred = (features.keypoints[kp_ids, 0] - self.calibration.fx * self.adjuster.baseline_m / z)
            return self.stereo_matcher.guided(features.keypoints[kp_ids], u_pred.astype(np.float32), frame.left,
                                              frame.right, self.config.stereo.guided_search_px)
        if self.sensor is SensorKind.RGBD and m:
            return depth_from_rgbd(features.keypoints[kp_ids], frame.depth_m, self.calibration.fx,
                                   self.config.stereo.rgbd_virtual_baseline_m, self.config.stereo.max_depth_m)
        return DepthMeasurements(np.full(m, np.nan, np.float32), np.full(m, np.nan, np.float32))

    def _output(self, frame, features, points_c, landmark_ids, T_w_c, status, measured, record=None,
                n_tracked=0) -> FrameOdometry:
        ref = record if record is not None else self._last_keyframe
        ref_id = ref.id if ref is not None else None
        # a keyframe is its own reference: exactly the identity, whenever its pose is adjusted
        T_ref_c = np.eye(4) if record is not None else invert(ref.T_w_c) @ T_w_c if ref is not None else T_w_c.copy()
        self._frame_refs[frame.index] = (ref_id, T_ref_c, measured)
        return FrameOdometry(
            index=frame.index, timestamp=frame.timestamp, T_w_c=T_w_c.copy(), status=status, pose_measured=measured,
            is_keyframe=record is not None, keyframe_id=-1 if ref_id is None else ref_id,
            segment=max(len(self.segments) - 1, 0), keypoints=features.keypoints, descriptors=features.descriptors,
            points_c=points_c, landmark_ids=landmark_ids, n_tracked=n_tracked,
            T_prev_cur=None if record is None else record.T_prev_cur.copy(),
            covariance=None if record is None or record.covariance is None else record.covariance.copy(),
            linked_by_prior=bool(record is not None and record.linked_by_prior),
        )

    def _lose(self, frame, features, points_c, T_w_pred, why: str) -> FrameOdometry:
        status = "predicted" if (self._lost or not self._started) else "lost"
        if status == "lost":
            log.warning("frame %d: tracking lost (%s); segment %d ends", frame.index, why, len(self.segments) - 1)
        if self._started:
            self._lost = True
        self._map_ready = False
        self._mono_reference = None
        ended = self.store.end_tracks(list(self.store.active), self.config.tracking.min_track_length)
        self._T_w_last = T_w_pred
        if not self._started:
            status = "initializing"
        out = self._output(frame, features, points_c, np.full(len(features), -1, np.int64), T_w_pred, status, False)
        out.ended_tracks.extend(ended)
        return out

    def _start_segment(self, frame_index: int) -> tuple[bool, np.ndarray | None]:
        linked = bool(self.segments)
        self.segments.append({"segment": len(self.segments), "start_frame": frame_index,
                              "start_keyframe": self._next_keyframe_id, "linked_by_prior": linked})
        for kf_id in self._window:
            self._slim(self.keyframes[kf_id])
        self._window = []
        if linked:
            log.info("frame %d: segment %d starts, linked to the last by the motion prior", frame_index,
                     len(self.segments) - 1)
        loss = self.config.loss
        cov = np.diag([loss.prior_sigma_rot_rad ** 2] * 3 + [loss.prior_sigma_trans_m ** 2] * 3) if linked else None
        return linked, cov

    def _initialise_metric(self, frame, features, depth, points_c, T_w_pred, timing) -> FrameOdometry:
        n3d = int(np.isfinite(depth.depth_m).sum())
        if n3d < self.config.loss.min_init_points:
            return self._lose(frame, features, points_c, T_w_pred, f"{n3d} keypoints with depth")
        t0 = time.process_time()
        linked, cov = self._start_segment(frame.index)
        record = self._insert_keyframe(frame, features, depth.u_right, points_c, np.full(len(features), -1, np.int64),
                                       T_w_pred, linked, cov)
        self._map_ready, self._lost, self._started = True, False, True
        self._T_w_last = record.T_w_c
        timing["bookkeeping"] += time.process_time() - t0
        return self._output(frame, features, points_c, record.landmark_ids.copy(), record.T_w_c, "initializing",
                            True, record)

    def _track(self, frame, features, T_w_pred, timing) -> FrameOdometry:
        cfg = self.config.tracking
        t0 = time.process_time()
        ids, positions, descriptors = self.store.active_arrays()
        tree = cKDTree(features.keypoints) if len(features) else None
        T_c_w_pred = invert(T_w_pred)

        def search(T_c_w, radius):
            return projection_search(positions, descriptors, T_c_w, self.K, self.image_size, features, tree, radius,
                                     cfg.max_descriptor_distance, cfg.ratio)

        matches = search(T_c_w_pred, cfg.search_radius_px)
        if len(matches) < 2 * cfg.min_inliers:
            wide = search(T_c_w_pred, cfg.wide_search_radius_px)
            if len(wide) > len(matches):
                matches = wide
        t1 = time.process_time()
        timing["tracking"] += t1 - t0
        estimate = estimate_pose(positions[matches.landmark_rows], features.keypoints[matches.keypoint_ids], self.K,
                                 T_c_w_pred, cfg.ransac_reprojection_px, cfg.ransac_iterations,
                                 self.seed + frame.index, cfg.skip_ransac_inlier_ratio)
        if (estimate is None or estimate.inliers.sum() < cfg.min_inliers) and descriptors is not None:
            # The motion prediction was wrong (a sudden turn): match by appearance alone, then PnP.
            t2 = time.process_time()
            matches = match_by_descriptor(descriptors, features.descriptors, cfg.relocalise_ratio,
                                          cfg.max_descriptor_distance)
            timing["tracking"] += time.process_time() - t2
            estimate = estimate_pose(positions[matches.landmark_rows], features.keypoints[matches.keypoint_ids],
                                     self.K, T_c_w_pred, cfg.ransac_reprojection_px, 4 * cfg.ransac_iterations,
                                     self.seed + frame.index)
            if estimate is not None and estimate.inliers.sum() >= cfg.min_inliers:
                log.info("frame %d: tracked by appearance matching after the motion prediction failed", frame.index)
        t2 = time.process_time()
        timing["pose"] += t2 - t1
        if estimate is None or estimate.inliers.sum() < cfg.min_inliers:
            n = 0 if estimate is None else int(estimate.inliers.sum())
            return self._lose(frame, features, self._no_points(features), T_w_pred,
                              f"{n} PnP inliers of {len(matches)} matches")
        first_rows, first_kps = matches.landmark_rows, matches.keypoint_ids
        T_w_c = invert(estimate.T_c_w)
        jump = invert(T_w_pred) @ T_w_c
        if np.linalg.norm(jump[:3, 3]) > cfg.max_jump_m or rotation_angle_deg(jump) > cfg.max_jump_deg:
            return self._lose(frame, features, self._no_points(features), T_w_pred,
                              "pose jumped away from the motion prediction")
        # A second, narrower search around the measured pose finds the landmarks the prediction missed.
        matches = search(estimate.T_c_w, max(cfg.search_radius_px * 0.5, 4.0))
        aligned = self._align_to_previous(frame, features, ids[matches.landmark_rows], matches.keypoint_ids)
        if not aligned.all():
            matches = Matches(matches.landmark_rows[aligned], matches.keypoint_ids[aligned])
        kp_ids = matches.keypoint_ids
        t3 = time.process_time()
        timing["tracking"] += t3 - t2
        tracked_depth = self._depth_of_tracked(frame, features, kp_ids, positions[matches.landmark_rows],
                                               estimate.T_c_w)
        t4 = time.process_time()
        timing["stereo"] += t4 - t3
        refined = refine_pose_stereo(positions[matches.landmark_rows], features.keypoints[kp_ids],
                                     tracked_depth.u_right, features.scales[kp_ids], self.K, self.adjuster.baseline_m,
                                     estimate.T_c_w)
        u_right = np.full(len(features), np.nan, np.float32)
        depth_m = np.full(len(features), np.nan, np.float32)
        if refined is not None and refined.inliers.sum() >= max(cfg.min_inliers,
                                                              cfg.refine_min_inlier_share * estimate.inliers.sum()):
            T_w_c = invert(refined.T_c_w)
            inlier_rows = matches.landmark_rows[refined.inliers]
            inlier_kps = kp_ids[refined.inliers]
            u_right[inlier_kps] = tracked_depth.u_right[refined.inliers]
            depth_m[inlier_kps] = tracked_depth.depth_m[refined.inliers]
        else:
            # The second search's refinement kept too few inliers: keep the RANSAC inliers of the first search.
            inlier_rows, inlier_kps = first_rows[estimate.inliers], first_kps[estimate.inliers]
        # A keypoint that has slid away from its track's first observation is not recorded in the track
        # ("skip": the landmark is still matched and carried on from it) or ends the track there
        # ("end": the keypoint is free to start a new landmark at the next keyframe).
        ended_here: list[FeatureTrack] = []
        drifted = np.zeros(len(inlier_kps), dtype=bool)
        if cfg.track_anchor_px is not None and len(inlier_kps):
            drifted = self._anchor_drift_px(ids[inlier_rows], positions[inlier_rows], features.keypoints[inlier_kps],
                                            invert(T_w_c)) > cfg.track_anchor_px
            if drifted.any() and cfg.track_anchor_action == "end":
                ended_here = self.store.end_tracks(ids[inlier_rows[drifted]].tolist(), cfg.min_track_length)
                u_right[inlier_kps[drifted]] = np.nan
                depth_m[inlier_kps[drifted]] = np.nan
                inlier_rows, inlier_kps = inlier_rows[~drifted], inlier_kps[~drifted]
                drifted = drifted[~drifted]
        t5 = time.process_time()
        timing["pose"] += t5 - t4
        landmark_ids = np.full(len(features), -1, np.int64)
        landmark_ids[inlier_kps] = ids[inlier_rows]
        self.store.record_matches(ids[inlier_rows], frame.index, features.keypoints[inlier_kps],
                                  features.descriptors[inlier_kps], drifted)
        self._velocity = invert(self._T_w_last) @ T_w_c
        self._T_w_last = T_w_c
        n_tracked = len(inlier_kps)
        reason = self._keyframe_reason(frame.index, landmark_ids, features, T_w_c)
        timing["tracking"] += time.process_time() - t5
        if reason is not None and self.sensor is not SensorKind.MONO:
            # the full row search measures only the keypoints that would become new landmarks
            new = np.flatnonzero(landmark_ids < 0)
            subset = Features(features.keypoints[new], features.octaves[new], features.scales[new],
                              features.responses[new], features.descriptors[new])
            full = self._depth(frame, subset, timing)
            have = np.isfinite(full.depth_m)
            u_right[new[have]], depth_m[new[have]] = full.u_right[have], full.depth_m[have]
        points_c = back_project(features.keypoints, depth_m, self.K)
        unknown = ~np.isfinite(points_c[inlier_kps, 2])
        if unknown.any():
            points_c[inlier_kps[unknown]] = transform(invert(T_w_c), positions[inlier_rows[unknown]]).astype(np.float32)
        if reason is None:
            out = self._output(frame, features, points_c, landmark_ids, T_w_c, "tracked", True, n_tracked=n_tracked)
            out.ended_tracks.extend(ended_here)
            return out
        log.debug("frame %d: keyframe (%s)", frame.index, reason)
        t6 = time.process_time()
        record = self._insert_keyframe(frame, features, u_right, points_c, landmark_ids, T_w_c, False, None)
        timing["bookkeeping"] += time.process_time() - t6
        t7 = time.process_time()
        self._adjust(record)
        timing["bundle_adjustment"] += time.process_time() - t7
        self._T_w_last = record.T_w_c
        out = self._output(frame, features, points_c, record.landmark_ids.copy(), record.T_w_c, "tracked", True,
                           record, n_tracked)
        out.ended_tracks.extend(ended_here)
        return out

    def _anchor_drift_px(self, landmark_ids: np.ndarray, points_w: np.ndarray, keypoints: np.ndarray,
                         T_c_w: np.ndarray) -> np.ndarray:
        """(M,) pixel distance from each keypoint (M, 2) to where its track's first observation
        places its landmark in this frame: the first observation's ray, at the depth the landmark
        (points_w (M, 3)) has in that first frame, under the current estimates of that frame's and
        this frame's (T_c_w) poses. A track that slides over the surface (a patch followed as it is
        magnified) drifts from its first ray even where the landmark, adjusted to the slid
        observations, still reprojects well."""
        tracked = [self.store.landmarks[i] for i in landmark_ids.tolist()]
        first_frames = np.fromiter((lm.frames[0] for lm in tracked), np.int64, count=len(tracked))
        first_keypoints = np.array([lm.keypoints[0] for lm in tracked], np.float64)
        anchored = np.empty_like(points_w)
        for f0 in np.unique(first_frames).tolist():
            rows = np.flatnonzero(first_frames == f0)
            T_w_a = self._pose_of(f0)
            depth = transform(invert(T_w_a), points_w[rows])[:, 2]
            anchored[rows] = transform(T_w_a, back_project(first_keypoints[rows], depth, self.K))
        uv, z = project(anchored, T_c_w, self.K)
        return np.where(z > 0, np.linalg.norm(uv - keypoints, axis=1), np.inf)

    def _align_to_previous(self, frame: Frame, features: Features, landmark_ids: np.ndarray,
                           kp_ids: np.ndarray) -> np.ndarray:
        """Sub-pixel positions for the tracked keypoints kp_ids (M,) of landmarks landmark_ids (M,):
        each detection is moved to where pyramidal KLT carries the landmark's last followed keypoint
        (in one of the last few frames) into this frame, starting from the detection, so that a track
        follows one image point rather than re-detected, pixel-quantised corners.

        Returns (M,) bool: False where KLT failed or moved the detection farther than
        max_alignment_px times its scale (the detection is then another corner than the track's:
        the caller drops that association); True where aligned or where no earlier image is kept."""
        cfg = self.config.tracking
        keep = np.ones(len(kp_ids), dtype=bool)
        if not cfg.align_tracks or len(kp_ids) == 0 or not self._recent_left:
            return keep
        tracked = [self.store.landmarks[lm_id] for lm_id in landmark_ids.tolist()]
        last_seen = np.fromiter((lm.last_seen for lm in tracked), np.int64, count=len(tracked))
        last_keypoints = np.array([lm.last_keypoint for lm in tracked], np.float32)
        w = cfg.alignment_window_px
        for index, image in self._recent_left.items():
            rows = np.flatnonzero(last_seen == index)
            if len(rows) == 0:
                continue
            prev_xy = last_keypoints[rows]
            detected = features.keypoints[kp_ids[rows]]
            moved, status, _ = cv2.calcOpticalFlowPyrLK(
                image, frame.left, prev_xy.reshape(-1, 1, 2), detected.reshape(-1, 1, 2).copy(), winSize=(w, w),
                maxLevel=0, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.01),
                flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
            moved, status = moved.reshape(-1, 2), status.ravel() == 1
            shift = np.linalg.norm(moved - detected, axis=1)
            ok = status & (shift <= cfg.max_alignment_px * features.scales[kp_ids[rows]])
            features.keypoints[kp_ids[rows[ok]]] = moved[ok]
            keep[rows[~ok]] = not cfg.drop_misaligned
        return keep

    def _keyframe_reason(self, index, landmark_ids, features, T_w_c) -> str | None:
        ref = self._last_keyframe
        ref_ids = ref.landmark_ids[ref.landmark_ids >= 0]
        landmarks = self.store.landmarks
        ref_ids = np.array([i for i in ref_ids.tolist() if i in landmarks and len(landmarks[i].frames) >= 2], np.int64)
        tracked = landmark_ids >= 0
        common = np.isin(landmark_ids, ref_ids) & tracked
        parallax = 0.0
        if common.any():
            cur_f = np.flatnonzero(common)
            ref_f = np.array([landmarks[lm_id].keyframe_features.get(ref.id, -1)
                              for lm_id in landmark_ids[cur_f].tolist()], np.int64)
            ok = ref_f >= 0
            if ok.any():
                parallax = float(np.median(np.linalg.norm(features.keypoints[cur_f[ok]] - ref.keypoints[ref_f[ok]],
                                                          axis=1)))
        return self.policy.reason(ref.T_w_c, T_w_c, int(common.sum()), len(ref_ids), parallax,
                                  index - ref.frame_index)

    # ------------------------------------------------------------------ keyframes and the map
    def _insert_keyframe(self, frame, features, u_right, points_c, landmark_ids, T_w_c, linked_by_prior,
                         covariance, create_landmarks: bool = True) -> KeyframeRecord:
        prev = self._last_keyframe
        kf_id = self._next_keyframe_id
        self._next_keyframe_id += 1
        landmark_ids = landmark_ids.copy()
        if create_landmarks and self.sensor is not SensorKind.MONO:
            new = np.flatnonzero((landmark_ids < 0) & np.isfinite(points_c[:, 2]))
            positions = transform(T_w_c, points_c[new].astype(np.float64))
            for f, p in zip(new, positions):
                lm = self.store.create(p, features.descriptors[f])
                lm.observe(frame.index, features.keypoints[f], features.descriptors[f])
                landmark_ids[f] = lm.id
        record = KeyframeRecord(
            id=kf_id, frame_index=frame.index, timestamp=frame.timestamp, segment=len(self.segments) - 1,
            previous_id=None if prev is None else prev.id,
            T_prev_cur=np.eye(4) if prev is None else invert(prev.T_w_c) @ T_w_c,
            covariance=covariance, T_w_c=T_w_c.copy(), keypoints=features.keypoints,
            descriptors=features.descriptors, points_c=points_c.copy(), landmark_ids=landmark_ids,
            u_right=np.asarray(u_right, np.float32).copy(), scales=features.scales, linked_by_prior=linked_by_prior,
        )
        for f in np.flatnonzero(landmark_ids >= 0):
            self.store.landmarks[int(landmark_ids[f])].keyframe_features[kf_id] = int(f)
        self.covisibility.add_keyframe(kf_id, landmark_ids[landmark_ids >= 0])
        self.keyframes[kf_id] = record
        self._window.append(kf_id)
        self._last_keyframe = record
        if self.sensor is SensorKind.MONO and prev is not None and prev.segment == record.segment and create_landmarks:
            self._triangulate_new(prev, record)
        self._prune()
        return record

    def _prune(self) -> None:
        window = self.config.bundle_adjustment.window
        for kf_id in self._window[:-window]:
            self._slim(self.keyframes[kf_id])
        self._window = self._window[-window:]
        self.covisibility.forget_landmarks(self.store.forget(set(self._window)))

    @staticmethod
    def _slim(record: KeyframeRecord) -> None:
        """A keyframe that left the adjustment window keeps its pose, link and the ids of the
        landmarks it observed (the covisibility evidence) but not its features: nothing reads them
        again (loop closure keeps its own copy), and keeping them made memory grow by ~90 kB per
        keyframe. The empty arrays are new ones: an empty slice would be a view that keeps the whole
        frame's array alive."""
        record.landmark_ids = record.landmark_ids[record.landmark_ids >= 0]
        record.keypoints = np.zeros((0, 2), np.float32)
        record.descriptors = np.empty((0, *record.descriptors.shape[1:]), record.descriptors.dtype)
        record.points_c = np.zeros((0, 3), np.float32)
        record.u_right = np.zeros(0, np.float32)
        record.scales = np.zeros(0, np.float32)

    def _adjust(self, record: KeyframeRecord) -> None:
        """The local bundle adjustment of the window ending at the new keyframe `record`: applied at
        once ("immediate"), or handed to the local mapper and applied when the next frame's features
        are extracted ("process")."""
        if not self.config.bundle_adjustment.enabled:
            return
        window = [self.keyframes[i] for i in self._window]
        n_fixed = 2 if self.sensor is SensorKind.MONO else 1
        ids = set()
        for kf in window:
            ids.update(int(i) for i in kf.landmark_ids[kf.landmark_ids >= 0])
        points = {i: self.store.landmarks[i].position_w for i in ids if i in self.store.landmarks}
        if self.local_mapper is None:
            self._apply_adjustment(record, window, n_fixed, self.adjuster.optimise(window, points, n_fixed))
            self._measure_disparity_offset(record)
            return
        self.local_mapper.submit(window, points, n_fixed)
        self._pending_adjustment = (record, [kf.id for kf in window], n_fixed)

    def _collect_adjustment(self) -> None:
        """Apply the adjustment handed to the local mapper at the last keyframe, if any; the last
        pose (that keyframe's) moves with it. Called before anything reads the map again (the next
        frame's prediction, finish), so the results are those of "immediate"."""
        if self._pending_adjustment is None:
            return
        record, window_ids, n_fixed = self._pending_adjustment
        self._pending_adjustment = None
        before = record.T_w_c.copy()
        self._apply_adjustment(record, [self.keyframes[i] for i in window_ids], n_fixed, self.local_mapper.collect())
        self._measure_disparity_offset(record)
        # the last pose is that keyframe's (it was submitted at the end of the last frame)
        self._T_w_last = (record.T_w_c if np.array_equal(self._T_w_last, before)
                          else record.T_w_c @ invert(before) @ self._T_w_last)

    def _apply_adjustment(self, record: KeyframeRecord, window: list[KeyframeRecord], n_fixed: int,
                          result) -> None:
        if result is None:
            return
        for kf_id, T in result.poses.items():
            self.keyframes[kf_id].T_w_c = T
        for lm_id, p in result.points.items():
            self.store.set_position(lm_id, p)
        for kf_id, f in result.outliers:
            kf = self.keyframes[kf_id]
            lm_id = int(kf.landmark_ids[f])
            if lm_id < 0:
                continue
            kf.landmark_ids[f] = -1
            self.covisibility.remove_observation(kf_id, lm_id)
            lm = self.store.landmarks.get(lm_id)
            if lm is not None:
                lm.keyframe_features.pop(kf_id, None)
        for kf in window[n_fixed:]:
            if kf.previous_id is not None and kf.previous_id in self.keyframes:
                kf.T_prev_cur = invert(self.keyframes[kf.previous_id].T_w_c) @ kf.T_w_c
        if result.covariance_last is not None and window[-1].id == record.id:
            record.covariance = self._link_covariance(record, result.covariance_last)

    def _measure_disparity_offset(self, record: KeyframeRecord) -> None:
        """Stereo: pair the new keyframe's stereo disparities with the depths its landmarks get by
        triangulation from it and the window keyframe farthest from it that sees them (the motion
        baseline), feed the disparity-offset estimator, and apply its new estimate to the matcher
        and to the window's right-image columns."""
        estimator = self.disparity_offset
        if estimator is None:
            return
        bf = self.calibration.fx * self.adjuster.baseline_m
        min_distance = self.config.stereo.offset_min_motion_baselines * self.adjuster.baseline_m
        centre = record.T_w_c[:3, 3]
        window = set(self._window) - {record.id}
        by_keyframe: dict[int, list[tuple[int, int]]] = {}
        for f in np.flatnonzero((record.landmark_ids >= 0) & np.isfinite(record.u_right)).tolist():
            lm = self.store.landmarks.get(int(record.landmark_ids[f]))
            if lm is None:
                continue
            seen = [(float(np.linalg.norm(self.keyframes[k].T_w_c[:3, 3] - centre)), k, fk)
                    for k, fk in lm.keyframe_features.items() if k in window]
            if seen:
                distance, k, fk = max(seen)
                if distance >= min_distance:
                    by_keyframe.setdefault(k, []).append((fk, f))
        motion, measured = [], []
        T_c_w = invert(record.T_w_c)
        for k, pairs in sorted(by_keyframe.items()):
            earlier = self.keyframes[k]
            fa, fb = np.array(pairs, np.int64).T
            X, ok = triangulate(earlier.keypoints[fa].astype(np.float64), record.keypoints[fb].astype(np.float64),
                                invert(earlier.T_w_c), T_c_w, self.K)
            z = transform(T_c_w, X[ok])[:, 2]
            motion.append(bf / z)
            measured.append(record.keypoints[fb[ok], 0] - record.u_right[fb[ok]] + estimator.offset_px)
        if not motion:
            return
        change = estimator.add(np.concatenate(motion), np.concatenate(measured))
        if change:
            self.stereo_matcher.disparity_offset_px = estimator.offset_px
            for kf_id in self._window:
                self.keyframes[kf_id].u_right += np.float32(change)
            (self.local_mapper or self.adjuster).forget_factors()
            log.debug("disparity offset %.3f px", estimator.offset_px)

    def _link_covariance(self, record: KeyframeRecord, covariance: np.ndarray) -> np.ndarray:
        """The adjustment's covariance of a keyframe's link assumes its associations are right. A
        keyframe reached through few landmarks of earlier keyframes (a sharp turn, a repetitive
        texture) is where they are not, so its link is trusted less: the covariance is scaled."""
        cfg = self.config.bundle_adjustment
        previous = self.keyframes.get(record.previous_id) if record.previous_id is not None else None
        if previous is None:
            return self._at_most_the_motion_prior(covariance)
        tracked = sum(1 for i in record.landmark_ids[record.landmark_ids >= 0]
                      if (lm := self.store.landmarks.get(int(i))) is not None and min(lm.keyframe_features) < record.id)
        available = int(np.count_nonzero(previous.landmark_ids >= 0))
        log.debug("keyframe %d (frame %d): %d of the previous keyframe's %d landmarks tracked", record.id,
                  record.frame_index, tracked, available)
        if tracked >= cfg.weak_link_tracked_fraction * available:
            return self._at_most_the_motion_prior(covariance)
        log.info("keyframe %d (frame %d): link through %d tracked landmarks of %d; covariance scaled by %g^2",
                 record.id, record.frame_index, tracked, available, cfg.weak_link_sigma_scale)
        return self._at_most_the_motion_prior(covariance * cfg.weak_link_sigma_scale ** 2)

    def _at_most_the_motion_prior(self, covariance: np.ndarray) -> np.ndarray:
        """The covariance with no direction less certain than the motion prior across a tracking loss:
        eigenvalues clipped to 1 in the prior's whitened units. A nearly unobservable direction of the
        adjustment (sigmas of metres or radians) otherwise makes the pose graph's system indeterminate."""
        loss = self.config.loss
        sigmas = np.array([loss.prior_sigma_rot_rad] * 3 + [loss.prior_sigma_trans_m] * 3)
        whitened = covariance / np.outer(sigmas, sigmas)
        values, vectors = np.linalg.eigh(0.5 * (whitened + whitened.T))
        if values.max() <= 1.0:
            return covariance
        clipped = (vectors * np.minimum(values, 1.0)) @ vectors.T
        return clipped * np.outer(sigmas, sigmas)

    def _end_stale_tracks(self, index: int) -> list[FeatureTrack]:
        gap = self.config.tracking.track_max_gap
        stale = [i for i in self.store.active if self.store.landmarks[i].last_seen < index - gap]
        return self.store.end_tracks(stale, self.config.tracking.min_track_length)

    # ------------------------------------------------------------------ mono
    def _match_descriptors(self, a: Features, b: Features, ratio: float = 0.8):
        """Ratio-test matches of a's to b's descriptors: (M,) index arrays into a and b."""
        matches = match_by_descriptor(a.descriptors, b.descriptors, ratio, np.inf)
        return matches.landmark_rows, matches.keypoint_ids

    def _initialise_mono(self, frame, features, points_c, T_w_pred, timing) -> FrameOdometry:
        cfg = self.config.mono
        ref = self._mono_reference
        nothing = np.full(len(features), -1, np.int64)
        t0 = time.process_time()
        followed = ref is not None and ref.follow(frame.left, cfg.init_min_inliers)
        if not followed or frame.index - ref.frame.index > cfg.max_init_frames:
            # (Re)start the reference here: its keypoints are followed frame to frame by KLT until the
            # parallax to it is enough for a two-view start.
            self._mono_reference = MonoReference.start(frame, features, T_w_pred)
            self._T_w_last = T_w_pred
            timing["tracking"] += time.process_time() - t0
            status = "predicted" if self._lost else "initializing"
            return self._output(frame, features, points_c, nothing, T_w_pred, status, False)
        # The geometry comes from all followed points; landmarks from those landing on a keypoint.
        two_view = None
        if ref.parallax_px() >= cfg.init_min_parallax_px:
            # a restart after a loss keeps the segment's scale: the distance the motion model gives
            scale = 1.0
            if self.segments:
                scale = max(float(np.linalg.norm(self._velocity[:3, 3])) * (frame.index - ref.frame.index), 1e-3)
            two_view = two_view_start(ref.features.keypoints[ref.rows].astype(np.float64),
                                      ref.positions.astype(np.float64), self.K, scale, cfg.init_min_inliers)
        if two_view is not None:
            T_cur_ref = two_view[0]
            ia, ib = ref.associate(features)
            X_ref, good = triangulate(ref.features.keypoints[ia].astype(np.float64),
                                      features.keypoints[ib].astype(np.float64), np.eye(4), T_cur_ref, self.K)
            two_view = (T_cur_ref, good, X_ref[good].astype(np.float32)) if good.sum() >= cfg.init_min_inliers else None
        timing["tracking"] += time.process_time() - t0
        if two_view is None:
            status = "predicted" if self._lost else "initializing"
            return self._output(frame, features, points_c, nothing, T_w_pred, status, False)
        T_cur_ref, good, X_ref = two_view
        ia, ib = ia[good], ib[good]
        linked, cov = self._start_segment(ref.frame.index)
        T_w_ref = ref.T_w_c
        ref_features = ref.features
        ref_points = np.full((len(ref_features), 3), np.nan, np.float32)
        ref_points[ia] = X_ref
        cur_points = points_c.copy()
        cur_points[ib] = transform(T_cur_ref, X_ref.astype(np.float64)).astype(np.float32)
        ref_ids = np.full(len(ref_features), -1, np.int64)
        cur_ids = np.full(len(features), -1, np.int64)
        for fa, fb, X in zip(ia, ib, transform(T_w_ref, X_ref.astype(np.float64))):
            lm = self.store.create(X, features.descriptors[fb])
            lm.observe(ref.frame.index, ref_features.keypoints[fa], ref_features.descriptors[fa])
            lm.observe(frame.index, features.keypoints[fb], features.descriptors[fb])
            ref_ids[fa], cur_ids[fb] = lm.id, lm.id
        nan_r = np.full(len(ref_features), np.nan, np.float32)
        first = self._insert_keyframe(ref.frame, ref_features, nan_r, ref_points, ref_ids, T_w_ref, linked, cov,
                                      create_landmarks=False)
        self._frame_refs[ref.frame.index] = (first.id, np.eye(4), True)
        T_w_cur = T_w_ref @ invert(T_cur_ref)
        record = self._insert_keyframe(frame, features, np.full(len(features), np.nan, np.float32), cur_points,
                                       cur_ids, T_w_cur, False, None, create_landmarks=False)
        self._map_ready, self._lost, self._started = True, False, True
        self._adjust_two_view(first, record)
        T_cur_ref = invert(record.T_w_c) @ first.T_w_c
        T_w_cur = record.T_w_c
        steps = max(frame.index - ref.frame.index, 1)
        self._velocity = _fractional_motion(invert(T_cur_ref), steps)
        self._T_w_last = T_w_cur
        self._mono_reference = None
        log.info("frame %d: mono map initialised from frame %d with %d points", frame.index, ref.frame.index,
                 len(ia))
        return self._output(frame, features, cur_points, cur_ids, T_w_cur, "initializing", True, record, len(ia))

    def _adjust_two_view(self, first: KeyframeRecord, second: KeyframeRecord) -> None:
        """Mono start: bundle adjustment of the two keyframes with the first held and their distance
        (the unit of the map's scale) held by a range factor; it refines the two-view pose and points
        and gives the link its covariance. The covariance is conditional on that scale: its
        translation along the baseline is near zero, as the scale is the gauge, not a measurement."""
        ids = [int(i) for i in second.landmark_ids[second.landmark_ids >= 0]]
        points = {i: self.store.landmarks[i].position_w for i in ids}
        baseline = float(np.linalg.norm(second.T_prev_cur[:3, 3]))
        result = self.adjuster.optimise([first, second], points, 1,
                                        baseline_sigma_m=self.config.mono.init_baseline_sigma * baseline)
        if result is None:
            return
        second.T_w_c = result.poses[second.id]
        second.T_prev_cur = invert(first.T_w_c) @ second.T_w_c
        for lm_id, p in result.points.items():
            self.store.set_position(lm_id, p)
        second.covariance = result.covariance_last

    def _triangulate_new(self, prev: KeyframeRecord, cur: KeyframeRecord) -> None:
        """Mono: new landmarks from the new keyframe's unmatched keypoints, matched to those of
        earlier keyframes of the adjustment window (this segment's): the widest baselines first,
        then the previous keyframe, which shares the most keypoints. Where keyframes come close
        together (a turn, or slow forward motion, makes one every frame) the previous keyframe alone
        gives most points too small a triangulation angle: on KITTI 00 the map thinned out after
        the first turn until tracking was lost."""
        centre = cur.T_w_c[:3, 3]
        wider = [self.keyframes[k] for k in self._window
                 if k not in (cur.id, prev.id) and self.keyframes[k].segment == cur.segment]
        wider.sort(key=lambda kf: -float(np.linalg.norm(kf.T_w_c[:3, 3] - centre)))
        for kf in wider[:self.config.mono.triangulation_keyframes - 1] + [prev]:
            self._triangulate_pair(kf, cur)

    def _triangulate_pair(self, earlier: KeyframeRecord, cur: KeyframeRecord) -> None:
        """Mono: new landmarks from the keypoints unmatched in both an earlier keyframe and the new one."""
        fa = np.flatnonzero(earlier.landmark_ids < 0)
        fb = np.flatnonzero(cur.landmark_ids < 0)
        if len(fa) < 8 or len(fb) < 8:
            return
        a = Features(earlier.keypoints[fa], np.zeros(len(fa), np.int16), earlier.scales[fa],
                     np.zeros(len(fa), np.float32), earlier.descriptors[fa])
        b = Features(cur.keypoints[fb], np.zeros(len(fb), np.int16), cur.scales[fb], np.zeros(len(fb), np.float32),
                     cur.descriptors[fb])
        ia, ib = self._match_descriptors(a, b)
        if len(ia) == 0:
            return
        T_a_w, T_b_w = invert(earlier.T_w_c), invert(cur.T_w_c)
        T_b_a = T_b_w @ earlier.T_w_c
        t = T_b_a[:3, 3]
        t_hat = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        Kinv = np.linalg.inv(self.K)
        F = Kinv.T @ t_hat @ T_b_a[:3, :3] @ Kinv
        pa = earlier.keypoints[fa[ia]].astype(np.float64)
        pb = cur.keypoints[fb[ib]].astype(np.float64)
        lines = np.hstack([pa, np.ones((len(pa), 1))]) @ F.T
        dist = np.abs((lines[:, :2] * pb).sum(1) + lines[:, 2]) / np.maximum(np.linalg.norm(lines[:, :2], axis=1), 1e-12)
        epi = dist < 2.0 * cur.scales[fb[ib]]
        X, ok = triangulate(pa, pb, T_a_w, T_b_w, self.K)
        ok &= epi
        for k in np.flatnonzero(ok):
            f_earlier, f_cur = int(fa[ia[k]]), int(fb[ib[k]])
            lm = self.store.create(X[k], cur.descriptors[f_cur])
            lm.observe(earlier.frame_index, earlier.keypoints[f_earlier], earlier.descriptors[f_earlier])
            lm.observe(cur.frame_index, cur.keypoints[f_cur], cur.descriptors[f_cur])
            earlier.landmark_ids[f_earlier], cur.landmark_ids[f_cur] = lm.id, lm.id
            earlier.points_c[f_earlier] = transform(T_a_w, X[k:k + 1])[0]
            cur.points_c[f_cur] = transform(T_b_w, X[k:k + 1])[0]
            lm.keyframe_features[earlier.id] = f_earlier
            lm.keyframe_features[cur.id] = f_cur
            self.covisibility.add_observation(earlier.id, lm.id)
            self.covisibility.add_observation(cur.id, lm.id)


def _fractional_motion(T: np.ndarray, steps: int) -> np.ndarray:
    """The per-frame motion M with M^steps ~ T (rotation angle and translation divided evenly)."""
    if steps <= 1:
        return T.copy()
    rvec, _ = cv2.Rodrigues(np.ascontiguousarray(T[:3, :3]))
    out = np.eye(4)
    out[:3, :3], _ = cv2.Rodrigues(rvec / steps)
    out[:3, 3] = T[:3, 3] / steps
    return out

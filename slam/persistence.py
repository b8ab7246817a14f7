"""The front end's state as plain arrays and JSON metadata (for `keyplaces.core.state`), and back.

Everything a FrontEnd learns while it runs: keyframe records, landmarks with their open tracks,
the covisibility graph, the bundle-adjustment window, the motion model, the left images of the
last few frames (the tracks' sub-pixel alignment starts from them), the segments, every
frame's reference for `trajectory()`, and the mono start's reference frame while one is pending.
The extractor, stereo matcher, adjuster and keyframe policy hold no learned state; they come from
the config (RANSAC is seeded per frame from the run seed, so there is no RNG state to keep).
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from keyplaces.core.state import StateArrays, int_or_none, optional_int, pack_ragged
from keyplaces.core.types import Frame
from keyplaces.slam.features import Features
from keyplaces.slam.frontend import FrontEnd
from keyplaces.slam.landmarks import Landmark
from keyplaces.slam.mono_start import MonoReference
from keyplaces.slam.types import KeyframeRecord

DESCRIPTOR_DTYPES = (np.uint8, np.float32)


def _descriptor_dtype(front_end: FrontEnd):
    return np.dtype(front_end.extractor.descriptor_dtype)


def front_end_state_arrays(front_end: FrontEnd) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays, metadata) of a front end's learned state."""
    fe = front_end
    dtype = _descriptor_dtype(fe)
    dim = int(fe.extractor.descriptor_size)
    arrays: dict[str, np.ndarray] = {}
    records = list(fe.keyframes.values())
    arrays.update({
        "kf_id": np.array([r.id for r in records], np.int64),
        "kf_frame": np.array([r.frame_index for r in records], np.int64),
        "kf_timestamp": np.array([r.timestamp for r in records], np.float64),
        "kf_segment": np.array([r.segment for r in records], np.int64),
        "kf_previous": np.array([optional_int(r.previous_id) for r in records], np.int64),
        "kf_T_prev_cur": np.array([r.T_prev_cur for r in records], np.float64).reshape(-1, 4, 4),
        "kf_has_covariance": np.array([r.covariance is not None for r in records], bool),
        "kf_covariance": np.array([np.zeros((6, 6)) if r.covariance is None else r.covariance for r in records],
                                  np.float64).reshape(-1, 6, 6),
        "kf_T_w_c": np.array([r.T_w_c for r in records], np.float64).reshape(-1, 4, 4),
        "kf_linked_by_prior": np.array([r.linked_by_prior for r in records], bool),
    })
    arrays.update(pack_ragged("kf_keypoints", [r.keypoints for r in records], np.float32, (2,)))
    arrays.update(pack_ragged("kf_descriptors", [r.descriptors for r in records], dtype, (dim,)))
    arrays.update(pack_ragged("kf_points_c", [r.points_c for r in records], np.float32, (3,)))
    arrays.update(pack_ragged("kf_landmark_ids", [r.landmark_ids for r in records], np.int64))
    arrays.update(pack_ragged("kf_u_right", [r.u_right for r in records], np.float32))
    arrays.update(pack_ragged("kf_scales", [r.scales for r in records], np.float32))

    landmarks = list(fe.store.landmarks.values())
    arrays.update({
        "lm_id": np.array([lm.id for lm in landmarks], np.int64),
        "lm_position_w": np.array([lm.position_w for lm in landmarks], np.float64).reshape(-1, 3),
        "lm_descriptor": np.array([lm.descriptor for lm in landmarks], dtype).reshape(-1, dim),
        "lm_last_seen": np.array([lm.last_seen for lm in landmarks], np.int64),
        "lm_last_keypoint": np.array([lm.last_keypoint for lm in landmarks], np.float32).reshape(-1, 2),
        "lm_active": np.array(sorted(fe.store.active), np.int64),
    })
    arrays.update(pack_ragged("lm_frames", [lm.frames for lm in landmarks], np.int64))
    arrays.update(pack_ragged("lm_keypoints", [np.reshape(lm.keypoints, (-1, 2)) for lm in landmarks],
                              np.float32, (2,)))
    arrays.update(pack_ragged("lm_descriptors", [np.reshape(lm.descriptors, (-1, dim)) for lm in landmarks],
                              dtype, (dim,)))
    arrays.update(pack_ragged("lm_keyframe_features",
                              [np.array(list(lm.keyframe_features.items()), np.int64).reshape(-1, 2)
                               for lm in landmarks], np.int64, (2,)))

    cov = fe.covisibility
    arrays["covis_observers"] = np.array([(lm, kf) for lm, kfs in cov._observers.items() for kf in sorted(kfs)],
                                         np.int64).reshape(-1, 2)
    arrays["covis_weights"] = np.array([(a, b, w) for a, row in cov._weights.items() for b, w in row.items()],
                                       np.int64).reshape(-1, 3)
    arrays["covis_keyframes"] = np.array(sorted(cov._keyframes), np.int64)

    refs = list(fe._frame_refs.items())
    arrays.update({
        "ref_frame": np.array([f for f, _ in refs], np.int64),
        "ref_keyframe": np.array([optional_int(kf) for _, (kf, _, _) in refs], np.int64),
        "ref_T_ref_c": np.array([T for _, (_, T, _) in refs], np.float64).reshape(-1, 4, 4),
        "ref_measured": np.array([ok for _, (_, _, ok) in refs], bool),
        "window": np.array(fe._window, np.int64),
        "T_w_last": np.asarray(fe._T_w_last, np.float64),
        "velocity": np.asarray(fe._velocity, np.float64),
        "recent_left_frame": np.array(sorted(fe._recent_left), np.int64),
        "recent_left": np.array([fe._recent_left[i] for i in sorted(fe._recent_left)], np.uint8).reshape(
            -1, fe.calibration.height, fe.calibration.width),
    })
    if fe.disparity_offset is not None:
        arrays["disparity_offset_samples"] = np.asarray(fe.disparity_offset.samples_, np.float64).reshape(-1, 3)
    meta = {
        "disparity_offset": None if fe.disparity_offset is None else {
            "offset_px": fe.disparity_offset.offset_px, "batches": fe.disparity_offset.batches_},
        "segments": fe.segments,
        "timing_s": fe.timing_s,
        "last_keyframe": None if fe._last_keyframe is None else fe._last_keyframe.id,
        "map_ready": fe._map_ready, "lost": fe._lost, "started": fe._started,
        "next_keyframe_id": fe._next_keyframe_id, "next_landmark_id": fe.store._next_id,
        "last_index": fe._last_index,
        "mono_reference": None,
        # the adjustment handed to the local mapper and not yet applied: its inputs are the saved
        # window as it is, so the restored front end submits it again
        "pending_adjustment": None if fe._pending_adjustment is None else fe._pending_adjustment[0].id,
    }
    appearance_arrays, meta["appearance"] = fe.appearance.state_arrays(dtype, dim)
    arrays.update({f"appearance_{name}": value for name, value in appearance_arrays.items()})
    ref = fe._mono_reference
    if ref is not None:
        frame, features = ref.frame, ref.features
        meta["mono_reference"] = {"frame_index": frame.index, "timestamp": frame.timestamp}
        arrays.update({
            "mono_frame_left": frame.left, "mono_image": ref.image, "mono_T_w_c": np.asarray(ref.T_w_c),
            "mono_rows": np.asarray(ref.rows, np.int64), "mono_positions": np.asarray(ref.positions, np.float32),
            "mono_keypoints": features.keypoints, "mono_octaves": features.octaves, "mono_scales": features.scales,
            "mono_responses": features.responses, "mono_descriptors": features.descriptors,
        })
    return arrays, meta


def restore_front_end(front_end: FrontEnd, arrays: StateArrays, meta: dict) -> FrontEnd:
    """Put the saved state into a front end freshly built from the same config and calibration."""
    fe = front_end
    dtype = _descriptor_dtype(fe)
    dim = int(fe.extractor.descriptor_size)
    ids = arrays.get("kf_id", np.int64, (None,))
    k = len(ids)
    frames = arrays.get("kf_frame", np.int64, (k,))
    timestamps = arrays.get("kf_timestamp", np.float64, (k,))
    segments = arrays.get("kf_segment", np.int64, (k,))
    previous = arrays.get("kf_previous", np.int64, (k,))
    T_prev_cur = arrays.get("kf_T_prev_cur", np.float64, (k, 4, 4))
    has_cov = arrays.get("kf_has_covariance", bool, (k,))
    covariance = arrays.get("kf_covariance", np.float64, (k, 6, 6))
    T_w_c = arrays.get("kf_T_w_c", np.float64, (k, 4, 4))
    linked = arrays.get("kf_linked_by_prior", bool, (k,))
    ragged = {
        "keypoints": arrays.ragged("kf_keypoints", np.float32, (2,)),
        "descriptors": arrays.ragged("kf_descriptors", dtype, (dim,)),
        "points_c": arrays.ragged("kf_points_c", np.float32, (3,)),
        "landmark_ids": arrays.ragged("kf_landmark_ids", np.int64),
        "u_right": arrays.ragged("kf_u_right", np.float32),
        "scales": arrays.ragged("kf_scales", np.float32),
    }
    if any(len(parts) != k for parts in ragged.values()):
        raise arrays.error("front-end keyframe arrays disagree on the number of keyframes")
    fe.keyframes = {}
    for i in range(k):
        parts = {name: ragged[name][i].copy() for name in ragged}
        n = len(parts["keypoints"])
        if any(len(p) != n for name, p in parts.items() if name != "landmark_ids") \
                or len(parts["landmark_ids"]) < n:
            raise arrays.error(f"front-end keyframe {int(ids[i])}: its per-keypoint arrays differ in length "
                               f"(landmark ids may outnumber the others only in a keyframe outside the window)")
        fe.keyframes[int(ids[i])] = KeyframeRecord(
            id=int(ids[i]), frame_index=int(frames[i]), timestamp=float(timestamps[i]), segment=int(segments[i]),
            previous_id=int_or_none(previous[i]), T_prev_cur=T_prev_cur[i].copy(),
            covariance=covariance[i].copy() if has_cov[i] else None, T_w_c=T_w_c[i].copy(),
            linked_by_prior=bool(linked[i]), **parts)

    lm_ids = arrays.get("lm_id", np.int64, (None,))
    n_lm = len(lm_ids)
    positions = arrays.get("lm_position_w", np.float64, (n_lm, 3))
    descriptor = arrays.get("lm_descriptor", dtype, (n_lm, dim))
    last_seen = arrays.get("lm_last_seen", np.int64, (n_lm,))
    last_keypoint = arrays.get("lm_last_keypoint", np.float32, (n_lm, 2))
    lm_frames = arrays.ragged("lm_frames", np.int64)
    lm_keypoints = arrays.ragged("lm_keypoints", np.float32, (2,))
    lm_descriptors = arrays.ragged("lm_descriptors", dtype, (dim,))
    lm_kf = arrays.ragged("lm_keyframe_features", np.int64, (2,))
    if not (len(lm_frames) == len(lm_keypoints) == len(lm_descriptors) == len(lm_kf) == n_lm):
        raise arrays.error("front-end landmark arrays disagree on the number of landmarks")
    fe.store.landmarks = {}
    for i in range(n_lm):
        lm = Landmark(int(lm_ids[i]), positions[i].copy(), descriptor[i].copy())
        lm.frames = [int(f) for f in lm_frames[i]]
        lm.keypoints = list(lm_keypoints[i].copy())
        lm.descriptors = list(lm_descriptors[i].copy())
        lm.last_seen = int(last_seen[i])
        lm.last_keypoint = last_keypoint[i].copy()
        lm.keyframe_features = {int(a): int(b) for a, b in lm_kf[i]}
        fe.store.landmarks[lm.id] = lm
    active = arrays.get("lm_active", np.int64, (None,))
    if not set(active.tolist()) <= fe.store.landmarks.keys():
        raise arrays.error("front-end active landmarks are not all among the saved landmarks")
    fe.store.active = set(active.tolist())
    fe.store._next_id = int(meta["next_landmark_id"])

    cov = fe.covisibility
    cov._observers = defaultdict(set)
    for lm, kf in arrays.get("covis_observers", np.int64, (None, 2)).tolist():
        cov._observers[lm].add(kf)
    cov._weights = defaultdict(dict)
    for a, b, w in arrays.get("covis_weights", np.int64, (None, 3)).tolist():
        cov._weights[a][b] = w
    cov._keyframes = set(arrays.get("covis_keyframes", np.int64, (None,)).tolist())

    ref_frames = arrays.get("ref_frame", np.int64, (None,))
    n_refs = len(ref_frames)
    ref_kf = arrays.get("ref_keyframe", np.int64, (n_refs,))
    ref_T = arrays.get("ref_T_ref_c", np.float64, (n_refs, 4, 4))
    ref_ok = arrays.get("ref_measured", bool, (n_refs,))
    fe._frame_refs = {int(f): (int_or_none(kf), T.copy(), bool(ok))
                      for f, kf, T, ok in zip(ref_frames, ref_kf, ref_T, ref_ok)}
    fe._window = [int(i) for i in arrays.get("window", np.int64, (None,))]
    fe._T_w_last = arrays.get("T_w_last", np.float64, (4, 4)).copy()
    fe._velocity = arrays.get("velocity", np.float64, (4, 4)).copy()
    recent = arrays.get("recent_left_frame", np.int64, (None,))
    images = arrays.get("recent_left", np.uint8, (len(recent), fe.calibration.height, fe.calibration.width))
    fe._recent_left = {int(i): image.copy() for i, image in zip(recent, images)}
    saved_offset = meta.get("disparity_offset")     # maps from before the estimator: none
    if fe.disparity_offset is not None and saved_offset is not None:
        fe.disparity_offset.samples_ = arrays.get("disparity_offset_samples", np.float64, (None, 3)).copy()
        fe.disparity_offset.offset_px = float(saved_offset["offset_px"])
        fe.disparity_offset.batches_ = int(saved_offset["batches"])
        fe.stereo_matcher.disparity_offset_px = fe.disparity_offset.offset_px
    fe.segments = [dict(s) for s in meta["segments"]]
    fe.timing_s = {step: float(meta["timing_s"].get(step, 0.0)) for step in fe.timing_s}
    last = meta["last_keyframe"]
    if last is not None and last not in fe.keyframes:
        raise arrays.error(f"front end's last keyframe {last} is not among the saved keyframes")
    fe._last_keyframe = None if last is None else fe.keyframes[last]
    fe._map_ready, fe._lost, fe._started = bool(meta["map_ready"]), bool(meta["lost"]), bool(meta["started"])
    fe._next_keyframe_id = int(meta["next_keyframe_id"])
    fe._last_index = int(meta["last_index"])
    if meta.get("appearance") is not None:  # maps saved before appearance tracks have none
        fe.appearance.restore(arrays.scoped("appearance_"), meta["appearance"], dtype, dim)
    fe._mono_reference = None
    mono = meta["mono_reference"]
    if mono is not None:
        keypoints = arrays.get("mono_keypoints", np.float32, (None, 2))
        n = len(keypoints)
        features = Features(keypoints, arrays.get("mono_octaves", (np.int16, np.int32, np.int64), (n,)),
                            arrays.get("mono_scales", np.float32, (n,)), arrays.get("mono_responses", np.float32, (n,)),
                            arrays.get("mono_descriptors", dtype, (n, dim)))
        left = arrays.get("mono_frame_left", np.uint8, (fe.calibration.height, fe.calibration.width))
        fe._mono_reference = MonoReference(
            frame=Frame(index=int(mono["frame_index"]), timestamp=float(mono["timestamp"]), left=left),
            features=features, T_w_c=arrays.get("mono_T_w_c", np.float64, (4, 4)),
            rows=arrays.get("mono_rows", np.int64, (None,)),
            positions=arrays.get("mono_positions", np.float32, (None, 2)),
            image=arrays.get("mono_image", np.uint8, (fe.calibration.height, fe.calibration.width)))
    pending = meta.get("pending_adjustment")
    if pending is not None:
        if pending not in fe.keyframes:
            raise arrays.error(f"front end's pending adjustment is of keyframe {pending}, not among the saved ones")
        fe._adjust(fe.keyframes[pending])
    return fe

"""Live view of a run with rerun-sdk (the optional extra `viz`): images with their keypoints, the
camera and its trajectory, key-places as they are selected, loop edges as they are accepted.

Off by default. A disabled `LiveView` does nothing in every method and never imports rerun, so
the pipeline can call it unconditionally. Entities (the world is the first camera's frame, x
right, y down, z forward, like every camera):

    world/camera              the current camera (T_w_c) with a pinhole when intrinsics are given
    world/camera/image        the frame's image; .../keypoints its keypoints (pixels)
    world/trajectory          the camera centres so far (re-logged every `trajectory_every` frames)
    world/keyplaces           key-place positions, labelled by id
    world/loops               accepted loop edges between key-places (rejected ones in world/loops_rejected)
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from keyplaces.core.errors import ConfigError

log = logging.getLogger(__name__)

TIMELINE = "frame"


class LiveView:
    """Rerun logging of a run; a no-op unless `enabled`.

    sink: where the recording goes: "spawn" (start a viewer), "grpc" or a "rerun+http://..." URL
    (a running viewer), or a path ending in ".rrd" (a file to open later with `rerun FILE`).
    image_every: log every n-th frame's image (images dominate the recording's size).
    """

    def __init__(self, enabled: bool = False, sink: str = "spawn", application_id: str = "keyplaces",
                 image_every: int = 1, trajectory_every: int = 10):
        self.enabled = enabled
        self.sink = sink
        self.image_every = max(1, int(image_every))
        self.trajectory_every = max(1, int(trajectory_every))
        self._centres: list[np.ndarray] = []
        self._keyplaces: dict[int, np.ndarray] = {}
        self._loops: list[np.ndarray] = []
        self._rejected: list[np.ndarray] = []
        self._frame_poses: dict[int, np.ndarray] = {}
        self._keyplace_poses: dict[int, np.ndarray] = {}
        self._rec = None
        self._rr = None
        if enabled:
            self._rr, self._rec = _open_recording(application_id, sink)

    # ------------------------------------------------------------------ the pipeline's hook

    def after_frame(self, frame, result, calibration) -> None:
        """Log what `MappingSystem.process(frame)` just did: the image and its keypoints, the camera
        pose, the key-places and loop checks the frame result brings.

        frame: keyplaces.core.types.Frame; result: the keyplaces.mapping.system.FrameResult process() returned;
        calibration: the sequence's keyplaces.core.types.Calibration.
        """
        if not self.enabled:
            return
        odometry = result.odometry
        K = np.array([[calibration.fx, 0.0, calibration.cx], [0.0, calibration.fy, calibration.cy], [0.0, 0.0, 1.0]])
        self.log_frame(frame.index, frame.timestamp, frame.left, odometry.keypoints)
        self.log_pose(frame.index, frame.timestamp, odometry.T_w_c, K, (calibration.width, calibration.height))
        self._frame_poses[frame.index] = np.asarray(odometry.T_w_c, dtype=np.float64)
        self.log_mapped(result.mapped)

    def log_mapped(self, mapped) -> None:
        """The key-places and loop checks of the mapped frames (keyplaces.mapping.system.MappedFrame; also
        what `finish()` returns)."""
        if not self.enabled:
            return
        for frame in mapped:
            for record in frame.keyplaces:
                pose = self._frame_poses.get(record.keyplace.representative_id)
                if pose is not None:
                    self.log_keyplace(record.keyplace.id, record.keyplace.representative_id, pose)
            for loop in frame.loops:
                a = self._keyplace_poses.get(loop.query_keyplace)
                b = self._keyplace_poses.get(loop.candidate_keyplace)
                if a is not None and b is not None:
                    self.log_loop(loop.query_keyplace, loop.candidate_keyplace, a, b, loop.accepted)

    # ------------------------------------------------------------------ per frame

    def log_frame(self, index: int, timestamp: float, image: np.ndarray, keypoints: np.ndarray | None = None) -> None:
        """image: (H, W) or (H, W, 3) uint8 (BGR, as OpenCV reads it); keypoints: (N, 2) float32 pixels."""
        if not self.enabled:
            return
        rr = self._rr
        self._set_time(index, timestamp)
        if index % self.image_every == 0:
            shown = image[..., ::-1] if image.ndim == 3 else image
            self._rec.log("world/camera/image", rr.Image(np.ascontiguousarray(shown)))
        if keypoints is not None and len(keypoints):
            self._rec.log("world/camera/image/keypoints",
                          rr.Points2D(np.asarray(keypoints, dtype=np.float32).reshape(-1, 2), radii=1.5,
                                      colors=[0, 255, 0]))

    def log_pose(self, index: int, timestamp: float, T_w_c: np.ndarray, intrinsics: np.ndarray | None = None,
                 resolution: tuple[int, int] | None = None) -> None:
        """T_w_c: (4, 4) float64 camera-to-world; intrinsics: (3, 3) K; resolution: (width, height) pixels."""
        if not self.enabled or not np.isfinite(T_w_c).all():
            return
        rr = self._rr
        self._set_time(index, timestamp)
        T_w_c = np.asarray(T_w_c, dtype=np.float64)
        self._rec.log("world/camera", rr.Transform3D(translation=T_w_c[:3, 3], mat3x3=T_w_c[:3, :3]))
        if intrinsics is not None and resolution is not None:
            self._rec.log("world/camera/image", rr.Pinhole(image_from_camera=np.asarray(intrinsics, dtype=np.float64),
                                                           resolution=list(resolution),
                                                           camera_xyz=rr.ViewCoordinates.RDF))
        self._centres.append(T_w_c[:3, 3].copy())
        if len(self._centres) % self.trajectory_every == 0:
            self._log_trajectory()

    def log_keyplace(self, keyplace_id: int, frame_index: int, T_w_c: np.ndarray) -> None:
        """A key-place selected with representative frame `frame_index` at camera pose T_w_c (4, 4)."""
        if not self.enabled or not np.isfinite(T_w_c).all():
            return
        rr = self._rr
        self._keyplace_poses[int(keyplace_id)] = np.asarray(T_w_c, dtype=np.float64)
        self._keyplaces[int(keyplace_id)] = self._keyplace_poses[int(keyplace_id)][:3, 3].copy()
        ids = sorted(self._keyplaces)
        self._rec.log("world/keyplaces", rr.Points3D(np.array([self._keyplaces[i] for i in ids]), radii=0.3,
                                                     colors=[255, 60, 60], labels=[f"#{i}" for i in ids]))
        self._rec.log("log/keyplaces", rr.TextLog(f"key-place #{keyplace_id} selected, frame {frame_index}"))

    def log_loop(self, query_keyplace: int, candidate_keyplace: int, T_w_query: np.ndarray, T_w_candidate: np.ndarray,
                 accepted: bool = True) -> None:
        """A verified loop between two key-places (poses (4, 4) T_w_c); rejected ones are drawn apart."""
        if not self.enabled:
            return
        rr = self._rr
        edge = np.stack([np.asarray(T_w_query)[:3, 3], np.asarray(T_w_candidate)[:3, 3]]).astype(np.float64)
        edges, path, colour = ((self._loops, "world/loops", [40, 200, 40]) if accepted
                               else (self._rejected, "world/loops_rejected", [150, 150, 150]))
        edges.append(edge)
        self._rec.log(path, rr.LineStrips3D(edges, colors=colour, radii=0.05))
        verdict = "accepted" if accepted else "rejected"
        self._rec.log("log/loops", rr.TextLog(f"loop {verdict}: key-place #{query_keyplace} -> #{candidate_keyplace}"))

    def close(self) -> None:
        """Log the whole trajectory and flush the recording."""
        if not self.enabled or self._rec is None:
            return
        if self._centres:
            self._log_trajectory()
        self._rec.flush()
        if hasattr(self._rec, "disconnect"):
            self._rec.disconnect()
        self._rec = None
        self.enabled = False

    # ------------------------------------------------------------------ internals

    def _set_time(self, index: int, timestamp: float) -> None:
        self._rec.set_time(TIMELINE, sequence=int(index))
        self._rec.set_time("time", duration=float(timestamp))

    def _log_trajectory(self) -> None:
        self._rec.log("world/trajectory", self._rr.LineStrips3D([np.array(self._centres)], colors=[60, 120, 255]))


def _open_recording(application_id: str, sink: str):
    try:
        import rerun as rr
    except ImportError:
        raise ConfigError("the live view needs rerun-sdk: pip install 'keyplaces[viz]'") from None
    rec = rr.RecordingStream(application_id)
    if sink == "spawn":
        rec.spawn()
    elif sink == "grpc" or sink.startswith("rerun+http://"):
        rec.connect_grpc() if sink == "grpc" else rec.connect_grpc(sink)
    elif sink.endswith(".rrd"):
        Path(sink).parent.mkdir(parents=True, exist_ok=True)
        rec.save(sink)
    else:
        raise ConfigError(f"live view sink {sink!r}: expected spawn, grpc, a rerun+http:// URL or a path ending in .rrd")
    rec.log("world", rr.ViewCoordinates.RDF, static=True)
    log.info("live view: rerun recording to %s", sink)
    return rr, rec

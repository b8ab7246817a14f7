"""The dataset-level run: read a sequence, feed the online system, write the results folder.

`Pipeline.run()` is a list of named steps; this is the only place, with the CLI, that does I/O.
"""

from __future__ import annotations

import logging
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import keyplaces
from keyplaces.config import KeyplacesConfig, dump_config
from keyplaces.errors import ConfigError, StateFileError
from keyplaces.datasets import open_sequence
from keyplaces.datasets.synthetic import contact_sheet as place_contact_sheet
from keyplaces.evaluation import (
    EvaluationError,
    absolute_trajectory_error,
    revisit_ground_truth,
    segmentation_scores,
    visits_with_selection,
)
from keyplaces.evaluation.config import EvaluationConfig
from keyplaces.evaluation.frame_words import FILE_NAME as FRAME_WORDS_FILE, write_frame_words
from keyplaces.figures import contact_sheet, write_png
from keyplaces.loopclosure.closer import LoopCandidate
from keyplaces.liveview import LiveView
from keyplaces.places.figures import plot_windows
from keyplaces.pointcloud import write_point_cloud
from keyplaces.results import atomic_write_text, write_json, write_trajectories
from keyplaces.sequence import Sequence
from keyplaces.system import MappingSystem, build_mapping_system
from keyplaces.timing import StageTimer

log = logging.getLogger(__name__)

# An accepted loop is true when its measured relative pose agrees with the ground truth's this well.
LOOP_TRUE_TRANSLATION_M = 0.5
LOOP_TRUE_ROTATION_DEG = 5.0
# The checkpoint a run writes into its results folder (`keyplaces run --checkpoint-every N`).
CHECKPOINT_NAME = "map.kpmap"


@dataclass
class RunResult:
    out_dir: Path
    summary: dict = field(default_factory=dict)


class Pipeline:
    def __init__(self, data: str | Path, out_dir: str | Path, config: KeyplacesConfig,
                 progress: bool = True, live_view: LiveView | None = None, checkpoint_every: int | None = None,
                 resume: str | Path | None = None, keep_descriptors: bool = False):
        """checkpoint_every: write out_dir/map.kpmap (atomically) every this many frames and after the
        last frame (before the stages are flushed). resume: a map file to continue from: the frames
        after its last one are processed (config: pass the map's own, see keyplaces.map_state).
        keep_descriptors: keep every frame's descriptors during the run and write their bags in the
        final vocabulary to out_dir/frame_words.npz (`keyplaces compression` reads it)."""
        if keep_descriptors and resume is not None:
            raise ConfigError(f"--keep-descriptors with --resume {resume}: the map file does not hold the "
                              "descriptors of the frames before it; run the whole sequence with --keep-descriptors")
        self.keep_descriptors = keep_descriptors
        self.data = data
        self.checkpoint_every = checkpoint_every
        self.resume = None if resume is None else Path(resume)
        self.out_dir = Path(out_dir)
        self.config = config
        self.progress = progress
        self.live_view = live_view if live_view is not None else LiveView()  # disabled: a no-op
        self.timer = StageTimer()
        self.sequence: Sequence | None = None
        self.system: MappingSystem | None = None
        self.summary: dict = {}

    def run(self) -> RunResult:
        t0 = time.perf_counter()
        for step in (self.open_sequence, self.write_config, self.process_frames, self.write_results):
            step()
        self.summary["wall_time_s"] = time.perf_counter() - t0
        write_json(self.out_dir / "summary.json", self.summary)
        return RunResult(self.out_dir, self.summary)

    def open_sequence(self) -> None:
        ds = self.config.dataset
        options = dict(ds.options, **({"calibration": ds.calibration} if ds.calibration else {}))
        if ds.format == "synthetic":
            options["config"] = self.config.synthetic
        self.sequence = open_sequence(self.data, ds.format, ds.start, ds.stride, ds.limit, **options)

    def write_config(self) -> None:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.out_dir / "config.yaml", dump_config(self.config))

    def process_frames(self) -> None:
        seq = self.sequence
        if self.resume is not None:
            self.system = MappingSystem.load(self.resume)
            if self.system._finished:
                raise StateFileError(f"{self.resume}: this map was saved after its run finished; it cannot continue")
            log.info("resuming from %s after frame %d", self.resume, self.system.last_frame)
        else:
            self.system = build_mapping_system(self.config, seq.calibration, self.keep_descriptors)
        first = self.system.last_frame + 1
        for frame in self._frames(seq, first):
            odometry = self.system.process(frame)
            self.live_view.after_frame(frame, odometry, self.system)
            if self.checkpoint_every and (frame.index + 1) % self.checkpoint_every == 0:
                self._checkpoint()
        if self.checkpoint_every:
            self._checkpoint()
        self.system.finish()
        self.live_view.log_new_results(self.system)
        self.live_view.close()
        for name, stats in self.system.timer.samples_s.items():
            self.timer.samples_s[name].extend(stats)

    def _checkpoint(self) -> None:
        with self.timer.stage("checkpoint"):
            self.system.save(self.out_dir / CHECKPOINT_NAME)

    def _frames(self, seq: Sequence, first: int = 0):
        """Frames first.. of `seq`, read under the timer's 'read' stage, with a progress bar when asked."""
        n = len(seq)

        def read_all():
            for i in range(first, n):
                with self.timer.stage("read"):
                    frame = seq[i]
                yield frame

        if not self.progress:
            yield from read_all()
            return
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                                   TimeRemainingColumn)

        columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TextColumn("{task.fields[rate]:>6.1f} fps"), TimeElapsedColumn(), TimeRemainingColumn())
        with Progress(*columns, transient=False) as bar:
            task = bar.add_task(seq.name, total=n, rate=0.0, completed=first)
            t0 = time.perf_counter()
            for i, frame in enumerate(read_all(), 1):
                yield frame
                bar.update(task, advance=1, rate=i / max(time.perf_counter() - t0, 1e-9))

    def write_results(self) -> None:
        seq, system, out = self.sequence, self.system, self.out_dir
        n = len(seq)
        odometry = np.full((n, 4, 4), np.nan)
        optimised = np.full((n, 4, 4), np.nan)
        indices, poses, measured = system.odometry_trajectory()
        odometry[indices] = poses
        indices, poses, _ = system.trajectory()
        optimised[indices] = poses
        statuses = np.array([system.state.frame_status.get(i, "") for i in range(n)], dtype=object)
        has_estimate = np.isfinite(optimised).all(axis=(1, 2))
        # Predicted poses (after a tracking loss) are written too; summary.json lists them as predicted.
        write_trajectories(out, "trajectory", seq.timestamps, optimised, has_estimate)
        write_trajectories(out, "trajectory_odometry", seq.timestamps, odometry, has_estimate)
        if seq.gt_poses is not None:
            write_trajectories(out, "groundtruth", seq.timestamps, seq.gt_poses,
                               np.isfinite(seq.gt_poses).all(axis=(1, 2)))
        system.pose_graph.export_g2o(out / "graph.g2o")
        keyplace_rows = self._keyplace_rows(optimised)
        write_json(out / "keyplaces.json", {"key_places": keyplace_rows})
        write_json(out / "loops.json", {"candidates": [c.to_json() for c in system.loops]})
        self._write_frame_places(out / "frame_places.csv")
        self._write_map(out / "map.ply")
        self._write_figures()
        if self.keep_descriptors:
            write_frame_words(out / FRAME_WORDS_FILE, system.frame_words(n, seq.timestamps))
        self.summary.update({
            "keyplaces_version": keyplaces.__version__,
            "python": platform.python_version(),
            "sequence": {"name": seq.name, "format": seq.format_name, "source": seq.source,
                         "frames": n, **seq.calibration.summary()},
            "frames": n,
            **system.figures(),
            "kept_percent": 100.0 * len(keyplace_rows) / n,
            "frames_without_estimate": np.flatnonzero(~has_estimate).tolist(),
            "lost_frames": np.flatnonzero(statuses == "lost").tolist(),
            "predicted_frames": np.flatnonzero(has_estimate & ~self._measured(measured, n)).tolist(),
            "status_counts": {s: int((statuses == s).sum()) for s in ("tracked", "initializing", "lost", "predicted")},
            "time_per_stage": self.timer.summary(),
            "loop_closure_time": system.loop_timer.summary(),
        })
        if not self.summary["keyframes"]:
            # Nothing downstream ran; say why here rather than leave a folder of empty results to decode.
            if seq.calibration.sensor.value == "mono":
                why = (f"monocular initialisation never found {system.front_end.config.mono.init_min_parallax_px:g} "
                       "px of parallax (a camera that barely moves, or too few keypoints followed)")
            else:
                why = "every frame had too few keypoints, or too few with depth, to start a map"
            log.warning("%s: no keyframe in %d frames: %s", seq.name, n, why)
        if seq.gt_poses is not None or seq.gt_place_labels is not None:
            self.summary["ground_truth"] = evaluate_against_ground_truth(seq, system, odometry, optimised)

    def _measured(self, measured: np.ndarray, n: int) -> np.ndarray:
        out = np.zeros(n, dtype=bool)
        indices, _, _ = self.system.odometry_trajectory()
        out[indices] = measured
        return out

    def _keyplace_rows(self, optimised: np.ndarray) -> list[dict]:
        groups = self.system.place_groups()
        rows = []
        for record, group in zip(self.system.keyplaces_, groups):
            kp = record.keyplace
            rep = kp.representative_id
            rows.append({
                "id": kp.id, "kind": kp.kind, "place_group": int(group), "representative_frame": rep,
                "timestamp": float(self.sequence.timestamps[rep]), "first_frame": int(kp.member_ids[0]),
                "last_frame": int(kp.member_ids[-1]), "members": int(len(kp.member_ids)),
                "window": kp.window_index, "node_id": record.node_id, "note": record.note,
                "T_w_c": optimised[rep].tolist(), "topic_signature": kp.topic_signature.tolist(),
            })
        return rows

    def _write_frame_places(self, path: Path) -> None:
        """Per frame: its key-place (the class that held it) and that key-place's place group; -1 for both
        where no key-place's class reached the frame (DBSCAN noise)."""
        frames = np.arange(len(self.sequence))
        key_places = self.system.discovery.frame_labels(frames)
        groups = self.system.frame_place_labels(frames)
        lines = ["frame,timestamp,key_place,place_group"]
        lines += [f"{f},{t:.6f},{k},{g}" for f, t, k, g in zip(frames, self.sequence.timestamps, key_places, groups)]
        atomic_write_text(path, "\n".join(lines) + "\n")

    def _write_map(self, path: Path) -> None:
        """The key-places' landmarks in the world frame, coloured by key-place."""
        poses = self.system.keyframe_poses()
        clouds, colours = [], []
        palette = np.random.default_rng(0).uniform(0.2, 1.0, size=(max(len(self.system.keyplaces_), 1), 3))
        for entry in self.system.loop_closer.map.entries:
            if entry.node_id not in poses:
                continue
            points = entry.keyframe.points_c[np.isfinite(entry.keyframe.points_c).all(axis=1)].astype(np.float64)
            T = poses[entry.node_id]
            clouds.append(points @ T[:3, :3].T + T[:3, 3])
            colours.append(np.tile(palette[entry.keyplace_id % len(palette)], (len(points), 1)))
        if clouds:
            write_point_cloud(path, np.vstack(clouds), np.vstack(colours))

    def _write_figures(self) -> None:
        records = self.system.keyplaces_
        if records:
            frames = [r.keyplace.representative_id for r in records]
            images = [self.sequence[f].left for f in frames]
            captions = [f"#{r.keyplace.id} frame {f}" for r, f in zip(records, frames)]
            write_png(self.out_dir / "keyplaces.png", contact_sheet(images, captions))
        if self.system.snapshots_:
            plot_windows(self.system.snapshots_, self.out_dir / "topics.png", title=self.sequence.name)
        if self.sequence.gt_place_labels is not None:
            place_contact_sheet(self.sequence, self.out_dir / "places_gt.png")


def evaluate_against_ground_truth(seq: Sequence, system: MappingSystem, odometry: np.ndarray,
                                  optimised: np.ndarray) -> dict:
    """ATE before and after loop closure, loop precision against ground truth, place segmentation."""
    out: dict = {}
    alignment = "sim3" if seq.calibration.sensor.value == "mono" else "se3"
    if seq.gt_poses is not None:
        every_frame = np.ones(len(seq), dtype=bool)
        at_keyplaces = np.zeros(len(seq), dtype=bool)
        at_keyplaces[[r.keyplace.representative_id for r in system.keyplaces_ if r.node_id is not None]] = True
        # ate_keyplaces_m: the optimised poses of the key-places' representative frames alone (the
        # sparse map's nodes), aligned on those frames
        for name, poses, frames in (("odometry", odometry, every_frame), ("optimised", optimised, every_frame),
                                    ("keyplaces", optimised, at_keyplaces)):
            both = frames & np.isfinite(poses).all(axis=(1, 2)) & np.isfinite(seq.gt_poses).all(axis=(1, 2))
            try:
                out[f"ate_{name}_m"] = absolute_trajectory_error(poses[both], seq.gt_poses[both], alignment).stats.rmse
            except EvaluationError as exc:
                out[f"ate_{name}_m"] = None
                out[f"ate_{name}_note"] = str(exc)
        errors = [loop_error(c, seq.gt_poses) for c in system.loops if c.accepted]
        out["loops_accepted_error"] = [{"translation_m": t, "rotation_deg": r} for t, r in errors]
        out["loop_precision"] = (float(np.mean([t < LOOP_TRUE_TRANSLATION_M and r < LOOP_TRUE_ROTATION_DEG
                                                for t, r in errors])) if errors else None)
        out["loop_recall"] = keyplace_loop_recall(system, seq.gt_poses)
    if seq.gt_place_labels is not None:
        labels = system.frame_place_labels(np.arange(len(seq)))
        out["segmentation"] = segmentation_scores(labels, seq.gt_place_labels)
        # a key-place on every visit of every place (each area on each lap): visits holding a representative frame
        out["place_visits"] = visits_with_selection(seq.gt_place_labels,
                                                    [r.keyplace.representative_id for r in system.keyplaces_])
        if seq.gt_view_labels is not None:
            out["segmentation_in_view"] = segmentation_scores(labels, seq.gt_view_labels)
            # What a segmentation that follows the view exactly scores against the area the camera is in.
            out["segmentation_view_bound"] = segmentation_scores(seq.gt_view_labels, seq.gt_place_labels)
    return out


def loop_error(loop: LoopCandidate, gt_poses: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) between a loop's measured relative pose and the ground truth's."""
    T_gt = np.linalg.inv(gt_poses[loop.candidate_frame]) @ gt_poses[loop.query_frame]
    E = np.linalg.inv(T_gt) @ loop.T_candidate_query
    angle = np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(E[:3, 3])), float(angle)


def keyplace_loop_recall(system: MappingSystem, gt_poses: np.ndarray) -> dict:
    """Share of the key-places that revisit an earlier key-place (ground truth: representative
    cameras within the evaluation's revisit distance and angle, at least its frame gap apart) for
    which a true loop was accepted."""
    config = EvaluationConfig()
    frames = {r.keyplace.id: r.keyplace.representative_id for r in system.keyplaces_ if r.node_id is not None}
    revisits = revisit_ground_truth(gt_poses, config.revisit_max_distance_m, config.revisit_max_angle_deg,
                                    config.revisit_min_gap_frames)
    revisiting = [k for k, q in frames.items() if any(revisits.is_revisit([q], [c])[0] for c in frames.values() if c < q)]
    closed = {c.query_keyplace for c in system.loops if c.accepted
              and all(v < limit for v, limit in zip(loop_error(c, gt_poses),
                                                     (LOOP_TRUE_TRANSLATION_M, LOOP_TRUE_ROTATION_DEG)))}
    found = [k for k in revisiting if k in closed]
    return {"revisiting_key_places": len(revisiting), "closed": len(found),
            "recall": len(found) / len(revisiting) if revisiting else None,
            "revisit_max_distance_m": config.revisit_max_distance_m,
            "revisit_max_angle_deg": config.revisit_max_angle_deg}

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
from keyplaces.app.figures import contact_sheet, write_png
from keyplaces.app.liveview import LiveView
from keyplaces.app.pointcloud import write_point_cloud
from keyplaces.app.run_folder import CHECKPOINT_NAME, abandon_staging, prepare_results_folder, replace_run_files
from keyplaces.core.atomic_io import atomic_write_text, write_json, write_trajectories
from keyplaces.core.errors import ConfigError, StateFileError
from keyplaces.core.sequence import Sequence
from keyplaces.core.timing import StageTimer
from keyplaces.core.types import Frame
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
from keyplaces.loopclosure.closer import LoopCandidate
from keyplaces.mapping.config import KeyplacesConfig, dump_config
from keyplaces.mapping.map_state import (check_resume_data, data_source, image_digest, load_mapping_system,
                                         read_map_header, save_mapping_system)
from keyplaces.mapping.system import MappingSystem, build_mapping_system
from keyplaces.places import make_place_discovery
from keyplaces.places.figures import plot_windows
from keyplaces.topics import make_topic_model

log = logging.getLogger(__name__)

# An accepted loop is true when its measured relative pose agrees with the ground truth's this well.
LOOP_TRUE_TRANSLATION_M = 0.5
LOOP_TRUE_ROTATION_DEG = 5.0


@dataclass
class RunResult:
    out_dir: Path
    summary: dict = field(default_factory=dict)


class Pipeline:
    def __init__(self, data: str | Path, out_dir: str | Path, config: KeyplacesConfig,
                 progress: bool = True, live_view: LiveView | None = None, checkpoint_every: int | None = None,
                 resume: str | Path | None = None, overwrite: bool = False,
                 keep_descriptors: bool = False, back_end_thread: bool = True):
        """checkpoint_every: write map.kpmap (atomically) every this many frames and after the
        last frame (before the stages are flushed). resume: a map file to continue from: the frames
        after its last one are processed (config: pass the map's own, see keyplaces.mapping.map_state).

        An out_dir that holds an earlier run's files (`keyplaces.app.run_folder.RUN_FILES`) is refused unless
        `overwrite`, or unless `resume` is that folder's own map.kpmap (the run going on). Then the
        new run is written into a folder inside it (`.incoming-*`) and replaces the earlier run's
        files only when it has succeeded: a run that fails leaves the earlier results as they were.

        keep_descriptors: keep every frame's descriptors during the run and write their bags in the
        final vocabulary to frame_words.npz (`keyplaces compression` reads it).

        back_end_thread: map the frames (vocabulary, topics, places, loop closure) on a thread of
        their own behind the front end (`MappingSystem.start_back_end_thread`); off, each frame is
        mapped right after it is tracked, on this thread. The results are the same."""
        if keep_descriptors and resume is not None:
            raise ConfigError(f"--keep-descriptors with --resume {resume}: the map file does not hold the "
                              "descriptors of the frames before it; run the whole sequence with --keep-descriptors")
        self.keep_descriptors = keep_descriptors
        self.back_end_thread = back_end_thread
        self.data = data
        self.checkpoint_every = checkpoint_every
        self.resume = None if resume is None else Path(resume)
        self.out_dir = Path(out_dir)
        self.overwrite = overwrite
        self.write_dir = self.out_dir  # where the files go: out_dir, or a staging folder inside it
        self.config = config
        self.progress = progress
        self.live_view = live_view if live_view is not None else LiveView()  # disabled: a no-op
        self.timer = StageTimer()
        self.sequence: Sequence | None = None
        self.system: MappingSystem | None = None
        self.summary: dict = {}
        self._first_image: str | None = None  # digest of frame 0's image, for the checkpoints' data source

    def run(self) -> RunResult:
        t0 = time.perf_counter()
        self.open_sequence()
        self.write_dir = prepare_results_folder(self.out_dir, self.overwrite, self.resume)
        try:
            for step in (self.write_config, self.warm_up, self.process_frames, self.write_results):
                step()
            self.summary["wall_time_s"] = time.perf_counter() - t0
            write_json(self.write_dir / "summary.json", self.summary)
        except BaseException:
            if self.write_dir != self.out_dir:
                abandon_staging(self.write_dir, self.out_dir)
            raise
        if self.write_dir != self.out_dir:
            replace_run_files(self.write_dir, self.out_dir)
        return RunResult(self.out_dir, self.summary)

    def open_sequence(self) -> None:
        ds = self.config.dataset
        options = dict(ds.options, **({"calibration": ds.calibration} if ds.calibration else {}))
        if ds.format == "synthetic":
            options["config"] = self.config.synthetic
        self.sequence = open_sequence(self.data, ds.format, ds.start, ds.stride, ds.limit, **options)
        if self.resume is not None:  # before anything is written: a map continues only on its own data
            check_resume_data(read_map_header(self.resume), self.sequence, self.resume)

    def write_config(self) -> None:
        atomic_write_text(self.write_dir / "config.yaml", dump_config(self.config))

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the topic model's and the clustering's kernels before
        the timed stages, so their times are the algorithm's; the one-off cost is `warm_up_s`."""
        t0 = time.perf_counter()
        warm_up_kernels(self.config)
        self.summary["warm_up_s"] = time.perf_counter() - t0

    def process_frames(self) -> None:
        seq = self.sequence
        if self.resume is not None:
            self.system = load_mapping_system(self.resume)
            if self.system.finished:
                raise StateFileError(f"{self.resume}: this map was saved after its run finished; it cannot continue")
            log.info("resuming from %s after frame %d", self.resume, self.system.last_frame)
        else:
            self.system = build_mapping_system(self.config, seq.calibration, self.keep_descriptors)
        if self.back_end_thread:
            self.system.start_back_end_thread()
        try:
            self._feed(seq)
        finally:
            self.system.close()
        if self.system.back_end_queue_ is not None:
            self.summary["back_end_queue"] = self.system.back_end_queue_
        self.live_view.close()
        for name, stats in self.system.timer.samples_s.items():
            self.timer.samples_s[name].extend(stats)

    def _feed(self, seq: Sequence) -> None:
        """Every frame after the system's last through it, checkpoints on the way, then its finish."""
        frame = None
        for frame in self._frames(seq, self.system.last_frame + 1):
            result = self.system.process(frame)
            self.live_view.after_frame(frame, result, seq.calibration)
            if self.checkpoint_every and (frame.index + 1) % self.checkpoint_every == 0:
                self._checkpoint(frame)
        if self.checkpoint_every:
            self._checkpoint(frame if frame is not None else seq[self.system.last_frame])
        self.live_view.log_mapped(self.system.finish())

    def _checkpoint(self, last: Frame) -> None:
        """Save the map after frame `last` (the last one processed), with the data it came from."""
        with self.timer.stage("checkpoint"):
            if self._first_image is None:
                self._first_image = image_digest(last if last.index == 0 else self.sequence[0])
            ds = self.config.dataset
            selection = {"start": ds.start, "stride": ds.stride, "limit": ds.limit}
            source = data_source(self.sequence, self.data, selection, last.index, self._first_image,
                                 image_digest(last))
            save_mapping_system(self.system, self.write_dir / CHECKPOINT_NAME, source)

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
        seq, system, out = self.sequence, self.system, self.write_dir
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
                         "frames": n, **system.calibration.summary()},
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
        if not self.summary["key_places"]:
            # Say why here rather than leave a folder of empty results to decode.
            self.summary["no_key_place_reason"] = self._no_keyplace_reason()
            if not self.summary["keyframes"]:
                log.warning("%s: %s", seq.name, self.summary["no_key_place_reason"])
        if seq.gt_poses is not None or seq.gt_place_labels is not None:
            self.summary["ground_truth"] = evaluate_against_ground_truth(seq, system, odometry, optimised)

    def _no_keyplace_reason(self) -> str:
        """Why the run selected no key-place, from what the stages return (see `no_keyplace_reason`)."""
        seq, config = self.sequence, self.config
        if seq.calibration.sensor.value == "mono":
            no_keyframe = (f"monocular initialisation never found "
                           f"{config.frontend.mono.init_min_parallax_px:g} px of parallax "
                           "(a camera that barely moves, or too few keypoints followed)")
        else:
            no_keyframe = "every frame had too few keypoints, or too few with depth, to start a map"
        return no_keyplace_reason(len(seq), self.summary["keyframes"], self.system.place_windows_,
                                  config.topics.window, config.places.clustering, no_keyframe)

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
        clouds, colours = [], []
        palette = np.random.default_rng(0).uniform(0.2, 1.0, size=(max(len(self.system.keyplaces_), 1), 3))
        for keyplace_id, points_w in self.system.map_points():
            clouds.append(points_w)
            colours.append(np.tile(palette[keyplace_id % len(palette)], (len(points_w), 1)))
        if clouds:
            write_point_cloud(path, np.vstack(clouds), np.vstack(colours))

    def _write_figures(self) -> None:
        records = self.system.keyplaces_
        if records:
            frames = [r.keyplace.representative_id for r in records]
            images = [self.sequence[f].left for f in frames]
            captions = keyplace_captions(records, self.system.place_groups())
            write_png(self.write_dir / "keyplaces.png", contact_sheet(images, captions))
        if self.system.snapshots_:
            full_windows = sum(w["documents"] >= self.config.topics.window for w in self.system.place_windows_)
            plot_windows(self.system.snapshots_, self.write_dir / "topics.png", title=self.sequence.name,
                         total_windows=full_windows)
        if self.sequence.gt_place_labels is not None:
            place_contact_sheet(self.sequence, self.write_dir / "places_gt.png")


def keyplace_captions(records, groups) -> list[str]:
    """The contact sheet's caption of each key-place: its id, place group (the same group on a
    later lap is the same place) and representative frame."""
    return [f"#{r.keyplace.id} place {int(g)} frame {r.keyplace.representative_id}" for r, g in zip(records, groups)]


def warm_up_kernels(config: KeyplacesConfig) -> None:
    """Run the configured topic model and place discovery on a short made-up stream (a window, two
    fold-ins and a growing vocabulary), so numba compiles, or loads from its cache, the kernels they
    use with the run's array types, and scikit-learn's HDBSCAN path is checked, before any stage is
    timed."""
    import scipy.sparse as sp

    places = config.places
    window = max(32, 3 * places.min_cluster_size, 3 * places.min_pts)
    fold_in = max(window // 4, 1)
    topics = config.topics.model_copy(update={"window": window, "fold_in": fold_in, "initial_size": None})
    model = make_topic_model(topics, config.seed)
    discovery = make_place_discovery(places, fold_in)
    rng = np.random.default_rng(0)
    n_docs = window + 2 * fold_in
    for i in range(n_docs):
        n_words = 40 + i  # new words arrive as a vocabulary grows
        bag = sp.csr_matrix(rng.poisson(0.5, size=(1, n_words)).astype(np.float64))
        window = model.partial_fit(bag, [i])
        if window is not None:
            discovery.update(window.p_z_d, window.doc_ids, window.window_start, counts=window.counts)
    discovery.finish()


def no_keyplace_reason(frames: int, keyframes: int, place_windows: list[dict], window: int, clustering: str,
                       no_keyframe: str) -> str:
    """One line saying why a run of `frames` frames selected no key-place. place_windows:
    MappingSystem.place_windows_ ({window, documents, classes} per clustered window); window: the
    topic model's window size; no_keyframe: why the front end made no keyframe, when it made none."""
    if keyframes == 0:
        return f"no keyframe in {frames} frames: {no_keyframe}"
    short = f"; the sequence is shorter than one topic window ({frames} of {window} frames)" if frames < window else ""
    if not place_windows:
        return f"the topic model completed no window in {frames} frames{short}"
    noise = [w for w in place_windows if w["classes"] == 0]
    if len(noise) == len(place_windows):
        if len(noise) == 1:
            return (f"window {noise[0]['window']}: {clustering.upper()} left all {noise[0]['documents']} "
                    f"documents as noise{short}")
        return f"all {len(noise)} windows: {clustering.upper()} left every document as noise{short}"
    found = [w for w in place_windows if w["classes"]]
    return (f"{len(found)} of {len(place_windows)} windows found classes ({sum(w['classes'] for w in found)} in all), "
            f"but none was selected (none began in its window's selection region, or each ran on to its "
            f"window's newest frame){short}")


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

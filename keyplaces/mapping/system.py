"""The online core: front end, vocabulary, topics, places and loop closure, one frame at a time.

`MappingSystem.process(frame)` does no file I/O and no printing. Per frame:

1. the front end tracks the frame (odometry, ended feature tracks, the frame's descriptors);
2. the vocabulary takes the ended tracks and indexes the frame into a bag of words; when that
   triggers a vocabulary update, Γ is carried into the topic model and the key-place map
   re-indexes its stored keyframes;
3. the bag is a document for IpLSI; when a fold-in completes, clustering the window's p(z|d)
   may select key-places. The documents wait for their update with their descriptors (up to the
   first window's 500 frames), and those a vocabulary update made stale are indexed again when the
   update starts (`keyplaces.mapping.documents.DocumentQueue`);
4. keyframes enter the pose graph once they leave the bundle-adjustment window (their relative
   pose is final then); each new key-place becomes a map entry whose representative keyframe is
   matched against earlier key-places, and verified loops become pose-graph factors.

A frame without a pose (mono before its initialisation, a tracking loss) keeps its own features
as an appearance keyframe (`appearance_keyframe_id`; the front end's appearance tracks gave the
vocabulary its words): a key-place it represents has no pose-graph node, and loop closure links
it to its place by two-view geometry alone.

`process()` returns a `FrameResult`: the frame's odometry and what the stages after the front end
produced (`MappedFrame`: the vocabulary update, the new key-places and their loop checks).
`finish()` flushes every stage and returns what that produced; `trajectory()` gives every frame's
pose from the optimised graph.

With `start_back_end_thread()`, steps 2-4 (the back end) run on a thread of their own behind a
bounded queue, as ORB-SLAM runs local mapping and loop closing behind tracking: `process()` returns
once the frame is tracked and queued (its result then brings the frames the back end finished
since the last call), and waits while the queue is full. The back end reads the front end only
through what `process()` copied for it right after the frame (`TrackedFrame`), so it sees the
front end as a one-thread run does and the results are that run's. An exception in the back end
is raised by the next `process()`, `wait()` or `finish()`; `close()` stops the thread.
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from keyplaces.core.timing import StageTimer
from keyplaces.core.types import Calibration, Frame, VocabularyUpdate
from keyplaces.datasets.synthetic.config import SyntheticConfig
from keyplaces.datasets.synthetic.sequence import SyntheticSequence
from keyplaces.evaluation.frame_words import FrameWords
from keyplaces.loopclosure.closer import KeyPlaceEntry, LoopCandidate, LoopCloser, get_loop_closer
from keyplaces.loopclosure.config import get_pose_graph
from keyplaces.loopclosure.posegraph import PoseGraph, SparsePoseGraph
from keyplaces.loopclosure.verification import KeyframeData
from keyplaces.mapping.config import KeyplacesConfig
from keyplaces.mapping.documents import DocumentQueue
from keyplaces.mapping.worker import QueuedWorker
from keyplaces.places import PlaceDiscovery, make_place_discovery
from keyplaces.places.discovery import WindowSnapshot
from keyplaces.places.keyplace import KeyPlace
from keyplaces.slam import FrontEnd, build_front_end
from keyplaces.slam.features import build_feature_extractor
from keyplaces.slam.types import FrameOdometry
from keyplaces.topics import IncrementalPLSI, make_topic_model
from keyplaces.topics.buffer import WindowUpdate
from keyplaces.vocab import OnlineVocabulary, build_vocabulary
from keyplaces.vocab.bow import stack_bags

log = logging.getLogger(__name__)

STAGES = ("frontend", "vocabulary", "topics", "places", "loopclosure")

# Tracked frames the back end's thread may fall behind by before the front end waits for it.
BACK_END_QUEUE_FRAMES = 64
# How long stopping the back end's thread waits for the frame at hand.
BACK_END_JOIN_S = 30.0


def appearance_keyframe_id(frame_index: int) -> int:
    """The id under which a frame without a pose keeps its features: negative, so that it is never a
    front-end keyframe id nor a pose-graph node."""
    return -1 - frame_index


@dataclass
class KeyPlaceRecord:
    """A selected key-place and where it sits in the map. node_id: its pose-graph node, or None when
    its representative keyframe could not become one (then `note` says why)."""

    keyplace: KeyPlace
    node_id: int | None
    note: str = ""


@dataclass
class KeyframeState:
    """A front-end keyframe as the back end reads it, copied right after a frame: the front end goes
    on changing the poses (bundle adjustment) and, for a monocular camera, the points of the
    keyframes in its window while the back end works on earlier frames. points_c: None once the
    keyframe has left the window (the front end no longer holds its features)."""

    T_w_c: np.ndarray
    T_prev_cur: np.ndarray
    covariance: np.ndarray | None
    linked_by_prior: bool
    points_c: np.ndarray | None

    @classmethod
    def of(cls, record) -> KeyframeState:
        points = record.points_c.copy() if len(record.points_c) else None
        covariance = None if record.covariance is None else record.covariance.copy()
        return cls(record.T_w_c.copy(), record.T_prev_cur.copy(), covariance, record.linked_by_prior, points)


@dataclass
class TrackedFrame:
    """What the back end takes from the front end for one frame: its odometry, the new keyframe's
    features (when it made one) and the state of the newest keyframes after it."""

    odometry: FrameOdometry
    keyframes: dict[int, KeyframeState]
    new_keyframe: KeyframeData | None = None


@dataclass
class MappedFrame:
    """What the stages after the front end produced for frame `index`: the vocabulary update it
    triggered, the key-places selected (with the loop checks each made) when a topic window ended."""

    index: int
    vocabulary_update: VocabularyUpdate | None = None
    keyplaces: list[KeyPlaceRecord] = field(default_factory=list)
    loops: list[LoopCandidate] = field(default_factory=list)


@dataclass
class FrameResult:
    """What `MappingSystem.process(frame)` produced: the frame's odometry, and the mapping of the
    frames the back end completed since the last call (one thread: this frame's; on its own
    thread: none, one or several earlier frames', in order)."""

    odometry: FrameOdometry
    mapped: list[MappedFrame]

    @property
    def keyplaces(self) -> list[KeyPlaceRecord]:
        return [record for m in self.mapped for record in m.keyplaces]

    @property
    def loops(self) -> list[LoopCandidate]:
        return [loop for m in self.mapped for loop in m.loops]


@dataclass
class MappingState:
    """Per-frame bookkeeping that is not any one stage's."""

    frame_keyframe: dict[int, int] = field(default_factory=dict)
    frame_status: dict[int, str] = field(default_factory=dict)
    keyframes_in_graph: list[int] = field(default_factory=list)
    pending_keyframes: list[int] = field(default_factory=list)
    keyframe_frame: dict[int, int] = field(default_factory=dict)


class MappingSystem:
    """Composes the stages; see the module docstring for the flow of a frame.

    graph_lag_keyframes: a keyframe enters the pose graph when this many newer keyframes exist
    (the bundle-adjustment window, after which its pose relative to its neighbour is final).
    fallback_covariance: (6, 6) covariance of a keyframe link the front end gave none for.
    snapshot_windows: how many full windows are kept for the figure of topic evolution, evenly
    spaced over the run: when one more would exceed it, every other one is dropped and the spacing
    doubles (the first full window always stays). keep_frame_descriptors: keep every frame's
    descriptors (and the bytes it would take as a map entry) for `frame_words()`, the
    map-compression evaluation's input; off, the system keeps descriptors only while the topic
    model needs them.
    """

    def __init__(self, calibration: Calibration, front_end: FrontEnd, vocabulary: OnlineVocabulary,
                 topic_model: IncrementalPLSI, discovery: PlaceDiscovery, loop_closer: LoopCloser,
                 graph: PoseGraph | SparsePoseGraph, graph_lag_keyframes: int, fallback_covariance: np.ndarray,
                 snapshot_windows: int = 12, keep_frame_descriptors: bool = False):
        self.calibration = calibration
        self.front_end = front_end
        self.vocabulary = vocabulary
        self.topic_model = topic_model
        self.discovery = discovery
        self.loop_closer = loop_closer
        self.graph = graph
        self.graph_lag_keyframes = graph_lag_keyframes
        self.fallback_covariance = fallback_covariance
        self.fallback_links_: list[int] = []
        self.snapshot_windows = snapshot_windows
        self.timer = StageTimer()
        self.loop_timer = StageTimer()  # within the loopclosure stage: per key-place query, graph updates
        self.state = MappingState()
        self.keyplaces_: list[KeyPlaceRecord] = []
        self.snapshots_: list[WindowSnapshot] = []
        # per clustered window: {window, documents, classes}; says why a run found no key-place
        self.place_windows_: list[dict] = []
        self.vocabulary_updates_: list[dict] = []
        self._keyframe_data: dict[int, KeyframeData] = {}
        self.documents = DocumentQueue(topic_model, vocabulary, self.timer)
        self._front_keyframes: dict[int, KeyframeState] = {}  # the newest keyframes after the frame being mapped
        self._back_end: QueuedWorker | None = None
        self._incomplete = False  # the back end's thread stopped with frames unmapped
        # after the back end's thread has stopped: its queue's {capacity, max_length, blocked_puts}, its CPU time
        self.back_end_queue_: dict | None = None
        self.keep_frame_descriptors = keep_frame_descriptors
        self._kept_descriptors: dict[int, np.ndarray] = {}
        self._kept_entry_bytes: dict[int, int] = {}
        self._finished = False
        self.config: KeyplacesConfig | None = None  # set by build_mapping_system; saved with the map

    @property
    def sparse(self) -> bool:
        return isinstance(self.graph, SparsePoseGraph)

    @property
    def pose_graph(self) -> PoseGraph:
        return self.graph.graph if self.sparse else self.graph

    @property
    def finished(self) -> bool:
        """True once `finish()` has flushed the stages: the system takes no more frames."""
        return self._finished

    # ------------------------------------------------------------------ per frame

    def process(self, frame: Frame) -> FrameResult:
        """Track `frame`, then map it (vocabulary, topics, places, loop closure) now, or queue it
        for the back end's thread (`start_back_end_thread`)."""
        if self._finished:
            raise RuntimeError("MappingSystem.process after finish()")
        self._check_complete()
        with self.timer.stage("frontend"):
            odometry = self.front_end.process(frame)
        tracked = self._tracked(odometry)
        if self._back_end is None:
            return FrameResult(odometry, [self._map_frame(tracked)])
        self._back_end.put(tracked)
        return FrameResult(odometry, self._back_end.take())

    def finish(self) -> list[MappedFrame]:
        """Flush the stages: the last tracks, the pending documents, the last window's places. What
        the back end mapped since the last `process()`, then what the flush produced (under the last
        frame's index)."""
        if self._finished:
            return []
        self._check_complete()
        mapped = []
        if self._back_end is not None:
            self._back_end.wait()
            mapped = self._back_end.take()
            self.close()
        with self.timer.stage("vocabulary"):
            self.vocabulary.add_tracks(self.front_end.finish())
        window = self.documents.flush()
        selected = self._discover(window)
        with self.timer.stage("places"):
            selected += self.discovery.finish()
        flushed = MappedFrame(self.last_frame)
        self._front_keyframes = self._recent_keyframes()
        with self.timer.stage("loopclosure"):
            self._extend_graph(final=True)
            self._map_keyplaces(selected, flushed)
            self.graph.update()
        self._finished = True
        return mapped + [flushed]

    # ------------------------------------------------------------------ the back end's thread

    def start_back_end_thread(self, queue_frames: int = BACK_END_QUEUE_FRAMES) -> None:
        """Map frames on a thread of their own from now on, behind a queue of at most
        `queue_frames` tracked frames: `process()` returns once its frame is tracked and queued,
        and waits while the queue is full. The results are those of one thread."""
        if self._back_end is None:
            self._back_end = QueuedWorker(self._map_frame, queue_frames, "keyplaces back end")

    def wait(self) -> None:
        """Block until the back end has mapped every frame tracked so far (a no-op on one thread);
        the system's state is then that of a one-thread run after the same frames."""
        self._check_complete()
        if self._back_end is not None:
            self._back_end.wait()

    def close(self) -> None:
        """Stop the back end's thread: once `finish()` has waited for it, or after an error or an
        interruption. Frames still queued are then dropped, and the system, missing them, refuses
        to go on or to be saved."""
        worker, self._back_end = self._back_end, None
        if worker is not None:
            worker.close(timeout_s=BACK_END_JOIN_S)
            self._incomplete = not worker.complete
            self.back_end_queue_ = {"capacity": worker.capacity, "max_length": worker.max_length,
                                    "blocked_puts": worker.blocked_puts, "thread_cpu_s": worker.cpu_s}

    def _check_complete(self) -> None:
        if self._incomplete:
            raise RuntimeError("the back end's thread was stopped before it had mapped every tracked frame; "
                               "this system cannot go on (load its last saved map instead)")

    def _tracked(self, odometry: FrameOdometry) -> TrackedFrame:
        new_keyframe = None
        if odometry.is_keyframe:
            record = self.front_end.keyframe(odometry.keyframe_id)
            new_keyframe = KeyframeData(record.keypoints.copy(), record.descriptors.copy(), record.points_c.copy(),
                                        frame_id=odometry.index)
        return TrackedFrame(odometry, self._recent_keyframes(), new_keyframe)

    def _recent_keyframes(self) -> dict[int, KeyframeState]:
        """The newest keyframes, as many as the back end can still read: those not yet in the pose
        graph (at most graph_lag_keyframes, plus the frame's own) and the one they link to."""
        keyframes = self.front_end.keyframes
        newest = itertools.islice(reversed(keyframes), self.graph_lag_keyframes + 2)
        return {kf_id: KeyframeState.of(keyframes[kf_id]) for kf_id in newest}

    def _map_frame(self, tracked: TrackedFrame) -> MappedFrame:
        """The stages after the front end, for one tracked frame."""
        odometry = tracked.odometry
        self._front_keyframes = tracked.keyframes
        self._remember(tracked)
        with self.timer.stage("vocabulary"):
            self.vocabulary.add_tracks(odometry.ended_tracks)
            indexed_by = self.vocabulary.version  # an update the frame triggers maps its bag by Γ
            bag, update = self.vocabulary.index_frame(odometry.descriptors)
        if update is not None:
            self._apply_vocabulary_update(update)
        window = self.documents.add(odometry.index, bag, odometry.descriptors, indexed_by)
        selected = self._discover(window)
        mapped = MappedFrame(odometry.index, update)
        with self.timer.stage("loopclosure"):
            self._map_keyplaces(selected, mapped)
            self._extend_graph(final=False)
        return mapped

    # ------------------------------------------------------------------ stages

    def _remember(self, tracked: TrackedFrame) -> None:
        odometry = tracked.odometry
        self.state.frame_keyframe[odometry.index] = odometry.keyframe_id
        self.state.frame_status[odometry.index] = odometry.status
        self._follow_keyframe_points(tracked.keyframes)
        if odometry.is_keyframe:
            self._remember_keyframe(odometry.keyframe_id, tracked.new_keyframe)
        elif not odometry.pose_measured:
            self._remember_appearance_keyframe(odometry)
        if self.keep_frame_descriptors:
            self._kept_descriptors[odometry.index] = np.array(odometry.descriptors, copy=True)
            self._kept_entry_bytes[odometry.index] = (odometry.keypoints.nbytes + odometry.descriptors.nbytes
                                                      + odometry.points_c.nbytes)

    def _remember_keyframe(self, kf_id: int, data: KeyframeData) -> None:
        self.state.pending_keyframes.append(kf_id)
        self.state.keyframe_frame[kf_id] = data.frame_id
        self._keyframe_data[kf_id] = data

    def _follow_keyframe_points(self, keyframes: dict[int, KeyframeState]) -> None:
        """Carry the front end's changes to the points of the keyframes in its window (a monocular
        camera triangulates more of them as later keyframes arrive) into the kept keyframe data,
        in place: the loop-closure map's entries hold the same arrays."""
        for kf_id, state in keyframes.items():
            data = self._keyframe_data.get(kf_id)
            if state.points_c is not None and data is not None and data.points_c.shape == state.points_c.shape:
                np.copyto(data.points_c, state.points_c)

    def _remember_appearance_keyframe(self, odometry: FrameOdometry) -> None:
        """A frame without a pose keeps its own features, with no 3D points, under its appearance
        keyframe id: should it represent a key-place, loop closure checks it by two-view geometry."""
        no_points = np.full((len(odometry.keypoints), 3), np.nan, np.float32)
        self._keyframe_data[appearance_keyframe_id(odometry.index)] = KeyframeData(
            odometry.keypoints, odometry.descriptors, no_points, frame_id=odometry.index)

    def _apply_vocabulary_update(self, update: VocabularyUpdate) -> None:
        with self.timer.stage("topics"):
            self.topic_model.remap_words(update)
        with self.timer.stage("loopclosure"):
            self.loop_closer.map.requantise(self.vocabulary.bag_of_words)
        self.vocabulary_updates_.append({"version": update.version, "words_before": update.n_words_old,
                                         "words_after": update.n_words_new})

    def _discover(self, window: WindowUpdate | None) -> list[KeyPlace]:
        """Key-places selected by clustering the window a topic-model update left (none without one)."""
        if window is None:
            return []
        with self.timer.stage("places"):
            selected = self.discovery.update(window.p_z_d, window.doc_ids, window.window_start, counts=window.counts)
        n_docs = len(window.doc_ids)
        classes = self.discovery.classes_ if n_docs else np.zeros(0, dtype=np.int64)
        self.place_windows_.append({"window": self.discovery.n_windows_ - 1, "documents": int(n_docs),
                                    "classes": int(classes.max(initial=-1)) + 1})
        if n_docs >= self.topic_model.window:
            self._keep_snapshot()
        self._forget_keyframe_data(int(window.doc_ids[0]))
        return selected

    def _map_keyplaces(self, selected: list[KeyPlace], mapped: MappedFrame) -> None:
        for keyplace in selected:
            record, loops = self._add_keyplace(keyplace)
            mapped.keyplaces.append(record)
            mapped.loops.extend(loops)

    def _keep_snapshot(self) -> None:
        kept = self.snapshots_
        spacing = kept[1].window_index - kept[0].window_index if len(kept) > 1 else 1
        snapshot = self.discovery.window_snapshot()
        if kept and snapshot.window_index - kept[-1].window_index < spacing:
            return
        kept.append(snapshot)
        if len(kept) > self.snapshot_windows:
            self.snapshots_ = kept[::2]

    def _forget_keyframe_data(self, oldest_frame_in_window: int) -> None:
        """Keyframes older than the window can no longer represent a key-place."""
        for kf_id in [k for k, d in self._keyframe_data.items() if d.frame_id < oldest_frame_in_window]:
            del self._keyframe_data[kf_id]

    def _extend_graph(self, final: bool) -> None:
        """Add to the pose graph the keyframes whose relative poses the front end no longer changes."""
        pending = self.state.pending_keyframes
        keep = 0 if final else self.graph_lag_keyframes
        ready, self.state.pending_keyframes = pending[: max(len(pending) - keep, 0)], pending[max(len(pending) - keep, 0):]
        for kf_id in ready:
            self._add_keyframe_to_graph(kf_id)
        if ready and not self.sparse:
            with self.loop_timer.stage("graph_update"):
                self.graph.update()

    def _keyframe_state(self, kf_id: int) -> KeyframeState:
        """A keyframe as the back end reads it: from the frame's copy of the newest keyframes, or for
        an older one (a pending keyframe waits for newer ones, or a key-place adds it later, and the
        mono start makes two at once) from the front end, which no longer changes it."""
        state = self._front_keyframes.get(kf_id)
        return state if state is not None else KeyframeState.of(self.front_end.keyframe(kf_id))

    def _add_keyframe_to_graph(self, kf_id: int) -> None:
        record = self._keyframe_state(kf_id)
        in_graph = self.state.keyframes_in_graph
        if not in_graph:
            if self.sparse:
                self.graph.add_anchor(kf_id, record.T_w_c)
            else:
                self.graph.add_node(kf_id, record.T_w_c)
            in_graph.append(kf_id)
            return
        previous = self._keyframe_state(in_graph[-1])
        if record.linked_by_prior:
            T_prev_cur = record.T_prev_cur
        else:
            T_prev_cur = np.linalg.inv(previous.T_w_c) @ record.T_w_c
        covariance = record.covariance
        if covariance is None:
            covariance = self.fallback_covariance
            self.fallback_links_.append(kf_id)
        if self.sparse:
            self.graph.add_odometry(in_graph[-1], kf_id, T_prev_cur, covariance)
        else:
            self.graph.add_node(kf_id, self.graph.pose(in_graph[-1]) @ T_prev_cur)
            self.graph.add_odometry(in_graph[-1], kf_id, T_prev_cur, covariance)
        in_graph.append(kf_id)

    def _add_keyplace(self, keyplace: KeyPlace) -> tuple[KeyPlaceRecord, list[LoopCandidate]]:
        """Put a selected key-place in the map: its record and the loop checks it made."""
        record = KeyPlaceRecord(keyplace, None)
        self.keyplaces_.append(record)
        appearance_id = appearance_keyframe_id(keyplace.representative_id)
        if appearance_id in self._keyframe_data:
            # no pose: no pose-graph node, but a map entry that two-view checks can link to its place
            record.note = "representative frame has no pose: linked to places by two-view geometry only"
            return record, self._query_and_store(keyplace, appearance_id)
        kf_id = self.state.frame_keyframe.get(keyplace.representative_id)
        if kf_id is None or kf_id not in self._keyframe_data:
            record.note = "representative frame has no keyframe with features"
            return record, []
        if kf_id not in self.state.keyframes_in_graph:
            self._extend_graph(final=True)
        if self.sparse:
            if kf_id not in self.pose_graph:
                try:
                    self.graph.add_keyplace(kf_id)
                except ValueError as exc:
                    record.note = str(exc)
                    return record, []
        record.node_id = kf_id
        with self.loop_timer.stage("graph_update"):
            self.graph.update()
        return record, self._query_and_store(keyplace, kf_id)

    def _query_and_store(self, keyplace: KeyPlace, kf_id: int) -> list[LoopCandidate]:
        """Match the key-place's keyframe `kf_id` against the map's earlier key-places, then store it."""
        keyframe = self._keyframe_data[kf_id]
        bag = sp.csr_matrix(self.vocabulary.bag_of_words(keyframe.descriptors), dtype=np.float64)
        entry = KeyPlaceEntry(keyplace.id, kf_id, keyplace.representative_id, keyframe, bag)
        with self.loop_timer.stage("keyplace_query_and_check"):
            return self.loop_closer.close(entry, self.graph)

    # ------------------------------------------------------------------ persistence

    @property
    def last_frame(self) -> int:
        """Index of the last frame processed (-1 before the first)."""
        return self.front_end._last_index

    # ------------------------------------------------------------------ results

    @property
    def loops(self) -> list[LoopCandidate]:
        return self.loop_closer.candidates_

    def odometry_trajectory(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(indices (N,), T_w_c (N, 4, 4), measured (N,)) before loop closure, from the front end."""
        return self.front_end.trajectory()

    def keyframe_poses(self) -> dict[int, np.ndarray]:
        """{keyframe id: optimised T_w_c} of every keyframe in the graph (sparse mode: composed
        from the key-place nodes)."""
        return self.graph.frame_poses() if self.sparse else self.graph.poses()

    def trajectory(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(indices, T_w_c, measured) of every frame: its keyframe's optimised pose composed with the
        frame's pose relative to that keyframe from the front end."""
        indices, poses, measured = self.front_end.trajectory()
        optimised = self.keyframe_poses()
        out = poses.copy()
        for row, frame_index in enumerate(indices):
            kf_id = self.state.frame_keyframe.get(int(frame_index))
            if kf_id is None or kf_id not in optimised:
                continue
            T_kf_frame = np.linalg.inv(self.front_end.keyframe(kf_id).T_w_c) @ poses[row]
            out[row] = optimised[kf_id] @ T_kf_frame
        return indices, out, measured

    def place_groups(self) -> np.ndarray:
        """(n_key_places,) place group of each key-place: the two ends of every verified same-place
        check (`LoopCandidate.same_place`: accepted loops, and checks whose pose was too loose for a
        loop factor but agreed with the graph) are the same place seen again. Along a route
        (spatial mode) only these checks join key-places: topic signatures from windows far apart
        are not comparable, as the topics drift (on the 5-area world, chaining them within Eps
        merged three areas' key-places into one group). A static camera's exemplars (temporal mode)
        also join by chained signatures: the same appearance on another day."""
        return self.discovery.place_groups(same_place=self._same_place_pairs(),
                                           chain_signatures=self._chain_signatures)

    def frame_place_labels(self, frame_ids: np.ndarray) -> np.ndarray:
        """(n,) place label of each frame: its key-place's place group (-1: noise)."""
        return self.discovery.grouped_frame_labels(frame_ids=frame_ids, same_place=self._same_place_pairs(),
                                                   chain_signatures=self._chain_signatures)

    @property
    def _chain_signatures(self) -> bool:
        return self.discovery.mode == "temporal"

    def _same_place_pairs(self) -> list[tuple[int, int]]:
        return [(c.query_keyplace, c.candidate_keyplace) for c in self.loops if c.same_place]

    def frame_words(self, n_frames: int, timestamps: np.ndarray) -> FrameWords:
        """What the map-compression evaluation needs of frames 0..n_frames-1 (keep_frame_descriptors):
        every frame's bag in the current (final) vocabulary, the loop-closure bytes each frame would
        take as a map entry, the keyframes, and the key-places in the map with their members."""
        if not self.keep_frame_descriptors:
            raise RuntimeError("frame_words() needs a system built with keep_frame_descriptors=True")
        empty = sp.csr_matrix((1, self.vocabulary.n_words))
        bags = [self.vocabulary.bag_of_words(self._kept_descriptors[i]) if i in self._kept_descriptors else empty
                for i in range(n_frames)]
        entries = {e.keyplace_id: e for e in self.loop_closer.map.entries}
        in_map = [r.keyplace for r in self.keyplaces_ if r.node_id is not None and r.keyplace.id in entries]
        return FrameWords(
            timestamps=np.asarray(timestamps, dtype=np.float64),
            counts=stack_bags(bags, self.vocabulary.n_words),
            entry_bytes=np.array([self._kept_entry_bytes.get(i, 0) for i in range(n_frames)], dtype=np.int64),
            keyframe_frames=np.array(sorted(self.state.keyframe_frame.values()), dtype=np.int64),
            keyplace_ids=np.array([k.id for k in in_map], dtype=np.int64),
            keyplace_frames=np.array([k.representative_id for k in in_map], dtype=np.int64),
            keyplace_members=[np.asarray(k.member_ids, dtype=np.int64) for k in in_map],
            keyplace_entry_bytes=np.array([entries[k.id].keyframe.nbytes for k in in_map], dtype=np.int64))

    def map_points(self) -> list[tuple[int, np.ndarray]]:
        """(key-place id, (n, 3) float64 world points) of each map entry with an optimised pose: the
        landmarks its keyframe measured (finite ones), placed by that pose."""
        poses = self.keyframe_poses()
        out = []
        for entry in self.loop_closer.map.entries:
            if entry.node_id not in poses:
                continue
            points = entry.keyframe.points_c[np.isfinite(entry.keyframe.points_c).all(axis=1)].astype(np.float64)
            T = poses[entry.node_id]
            out.append((entry.keyplace_id, points @ T[:3, :3].T + T[:3, 3]))
        return out

    def map_memory_bytes(self) -> int:
        return self.loop_closer.map.memory_bytes()

    def figures(self) -> dict:
        """Machine-readable figures for summary.json."""
        loops = self.loops
        return {
            "keyframes": len(self.front_end.keyframes),
            "keyframes_in_graph": len(self.state.keyframes_in_graph),
            "keyframe_links_without_covariance": self.fallback_links_,
            "segments": self.front_end.segments,
            "key_places": len(self.keyplaces_),
            "key_places_in_graph": sum(r.node_id is not None for r in self.keyplaces_),
            "vocabulary": {"words": self.vocabulary.n_words, "version": self.vocabulary.version,
                           "memory_bytes": self.vocabulary.memory_bytes(), "updates": self.vocabulary_updates_},
            "topic_windows": len(self.topic_model.updates_) if self.topic_model.is_fitted else 0,
            "place_windows": self.place_windows_,
            "topic_updates": [{"kind": u["kind"], "n_docs": u["n_docs"], "seconds": u["seconds"]}
                              for u in (self.topic_model.updates_ if self.topic_model.is_fitted else [])],
            "loops": {"candidates": len(loops), "accepted": sum(c.accepted for c in loops),
                      "rejected": sum(not c.accepted for c in loops)},
            "map_memory_bytes": self.map_memory_bytes(),
        }


def kmeans_training_descriptors(config: KeyplacesConfig) -> np.ndarray:
    """(N, D) descriptors the front end's feature extractor finds in the left images of another
    synthetic office world (`vocabulary.kmeans_training_*`): what the static k-means baseline learns."""
    extractor = build_feature_extractor(config.frontend.features)
    vocab = config.vocabulary
    world = SyntheticConfig(seed=vocab.kmeans_training_world_seed, frames=vocab.kmeans_training_frames,
                            width=vocab.kmeans_training_width, height=vocab.kmeans_training_height)
    blocks = [extractor.extract(frame.left).descriptors for frame in SyntheticSequence(world)]
    log.info("k-means training: %d frames of synthetic world seed %d", len(blocks), vocab.kmeans_training_world_seed)
    return np.concatenate(blocks) if blocks else np.zeros((0, extractor.descriptor_size), extractor.descriptor_dtype)


def build_mapping_system(config: KeyplacesConfig, calibration: Calibration,
                         keep_frame_descriptors: bool = False) -> MappingSystem:
    """The MappingSystem of a configuration: each stage from its own config section."""
    front_end = build_front_end(config.frontend, calibration, config.seed)
    descriptor_kind = "sift" if config.frontend.features.kind == "sift" else "orb"
    vocabulary = build_vocabulary(config.vocabulary, descriptor_kind, config.seed,
                                  lambda: kmeans_training_descriptors(config))
    topic_model = make_topic_model(config.topics, config.seed)
    discovery = make_place_discovery(config.places, config.topics.fold_in)
    loop_closer = get_loop_closer(config.loopclosure, calibration)
    graph = get_pose_graph(config.loopclosure)
    lag = config.frontend.bundle_adjustment.window
    fallback = np.diag(np.square(config.loopclosure.odometry_fallback_sigmas))
    system = MappingSystem(calibration, front_end, vocabulary, topic_model, discovery, loop_closer, graph, lag,
                           fallback, keep_frame_descriptors=keep_frame_descriptors)
    system.config = config
    return system

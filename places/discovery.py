"""Place discovery: DBSCAN over the window's p(z|d), contiguous classes, key-place selection.

Each update clusters the window's documents by their topic mixture with DBSCAN (scikit-learn,
Euclidean, Eps and MinPts), as the paper does, or with HDBSCAN (`clustering="hdbscan"`; scikit-learn's
labels, computed without the estimator's overhead by `keyplaces.places.clustering.hdbscan_labels`).

Why HDBSCAN is the default: the camera's topic mixture changes gradually from one area to the next, and
a single Eps that keeps a sparse area's frames together also chains two neighbouring areas through
the frames between them into one cluster. HDBSCAN is DBSCAN over every Eps at once, keeping each
cluster at the density where it is most stable, so a bridge of transition frames no longer merges
two areas (docs/decisions.md gives the figures).

A cluster is not yet a place: the same mixture can come back later in the window (a revisit, or
noise in between). Classes are therefore contiguous blocks:

1. runs of consecutive frames with the same DBSCAN label are formed;
2. a run of noise frames (label -1) at most `max_noise_gap` long whose neighbours on both sides
   carry the same label is joined to them;
3. runs shorter than `min_class_frames` become noise, and step 2 is repeated (so a short
   interruption by another label inside a long class does not split it).

Frames left as noise belong to no class and never become key-places. A class whose first frame
lies in the selection-candidate region - documents [window_start + offset, + region_width) of the
stream, i.e. offset by 1 from the window start and as wide as a fold-in - is selected, and its
midpoint frame is the representative. In the first window the region starts at the window start
itself (nothing came before it), and `finish()` selects the classes of the last window that begin
after the region (the end of the stream), so every class of the stream gets its turn.

No duplicates: a class whose first or midpoint frame is a member of an already selected key-place
is not selected again. A class that would be selected but runs to the window's newest frame is
deferred: where it ends is not yet seen, and selected now its members would hold off every class a
later window finds inside them. The next window selects, in its place, the class that holds that
window's first frame (the deferred class as it goes on, seen a fold-in later), if that class is
new; only one window's deferral is carried, and `finish()` defers nothing. If DBSCAN labels
everything noise, the window yields no key-place (logged).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from keyplaces.places.clustering import hdbscan_labels
from keyplaces.places.config import PlacesConfig
from keyplaces.places.errors import PlaceInputError
from keyplaces.places.keyplace import KeyPlace
from scipy.sparse.csgraph import connected_components
from sklearn.cluster import DBSCAN

logger = logging.getLogger(__name__)

NOISE = -1


@dataclass(frozen=True)
class WindowSnapshot:
    """One window for a figure: doc_ids (n,) int64, p_z_d (n, K), classes (n,) int64 (-1 noise),
    region (start, stop) window positions of the selection-candidate region, selected_ids the
    representatives this window selected."""

    window_index: int
    doc_ids: np.ndarray
    p_z_d: np.ndarray
    classes: np.ndarray
    region: tuple[int, int]
    selected_ids: list[int]


def _runs(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(run_starts, run_labels): the first position and the label of each maximal run of equal labels."""
    starts = np.flatnonzero(np.concatenate([[labels.size > 0], labels[1:] != labels[:-1]]))
    return starts, labels[starts]


def _join_short_noise(labels: np.ndarray, max_gap: int) -> np.ndarray:
    """labels with each noise run of at most max_gap frames between two runs of one same label
    given that label (the runs as they were before any joining)."""
    starts, run_labels = _runs(labels)
    lengths = np.diff(np.append(starts, labels.size))
    inner = np.arange(1, run_labels.size - 1)
    before, after = run_labels[inner - 1], run_labels[inner + 1]
    joined = inner[(run_labels[inner] == NOISE) & (lengths[inner] <= max_gap) & (before == after) & (before != NOISE)]
    if joined.size == 0:
        return labels
    run_labels = run_labels.copy()
    run_labels[joined] = run_labels[joined - 1]
    return np.repeat(run_labels, lengths)


def _class_bounds(classes: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) window positions of each class of contiguous_classes' output, in class order."""
    starts, run_labels = _runs(classes)
    stops = np.append(starts[1:], classes.size)
    keep = run_labels != NOISE
    return list(zip(starts[keep].tolist(), stops[keep].tolist()))


def _fill_short_noise(labels: np.ndarray, max_run: int) -> np.ndarray:
    """labels (n,) with each run of at most max_run NOISE labels given its neighbours' labels: the
    first half the label before it, the second half the label after it (one neighbour: its label).
    A run with no labelled neighbour stays noise."""
    if max_run <= 0 or labels.size == 0:
        return labels
    out = labels.copy()
    starts, run_labels = _runs(labels)
    stops = np.append(starts[1:], labels.size)
    for start, stop, label in zip(starts.tolist(), stops.tolist(), run_labels.tolist()):
        if label != NOISE or stop - start > max_run:
            continue
        before = labels[start - 1] if start > 0 else NOISE
        after = labels[stop] if stop < labels.size else NOISE
        if before == NOISE and after == NOISE:
            continue
        middle = start + (stop - start + 1) // 2 if before != NOISE and after != NOISE else (
            stop if before != NOISE else start)
        out[start:middle] = before
        out[middle:stop] = after
    return out


def contiguous_classes(cluster_labels: np.ndarray, max_noise_gap: int, min_class_frames: int
                       ) -> np.ndarray:
    """(n,) int64 class of each frame in temporal order (0, 1, ... by first frame; -1 = noise)
    from (n,) DBSCAN labels, by the three steps of the module docstring."""
    labels = _join_short_noise(np.asarray(cluster_labels, dtype=np.int64), max_noise_gap)
    starts, run_labels = _runs(labels)
    lengths = np.diff(np.append(starts, labels.size))
    short = (run_labels != NOISE) & (lengths < min_class_frames)
    if short.any():
        labels = _join_short_noise(np.repeat(np.where(short, NOISE, run_labels), lengths), max_noise_gap)
        starts, run_labels = _runs(labels)
        lengths = np.diff(np.append(starts, labels.size))
    is_class = run_labels != NOISE
    return np.repeat(np.where(is_class, np.cumsum(is_class) - 1, NOISE), lengths)


def _summed_rows(counts, ranges: list[tuple[int, int]]) -> list:
    """For each (start, stop) range of row positions, the (1, n_words) CSR float64 sum of those rows
    of counts (None without counts). With CSR counts the sum is a bincount over one slice of the
    stored entries, adding each word's counts in row order as counts[rows].sum(axis=0) does."""
    if counts is None:
        return [None] * len(ranges)
    sums = []
    for start, stop in ranges:
        if sp.issparse(counts) and counts.format == "csr":
            a, b = counts.indptr[start], counts.indptr[stop]
            dense = np.bincount(counts.indices[a:b], weights=counts.data[a:b], minlength=counts.shape[1])
        else:
            dense = counts[np.arange(start, stop)].sum(axis=0)
        dense = np.asarray(dense, dtype=np.float64).ravel()
        words = np.flatnonzero(dense).astype(np.int32)
        sums.append(sp.csr_matrix((dense[words], words, np.array([0, words.size], dtype=np.int32)),
                                  shape=(1, dense.size)))
    return sums


class PlaceDiscovery:
    """Place discovery (HDBSCAN or DBSCAN classes) and key-place selection over IpLSI's sliding window.

    Learned state: key_places_ (every KeyPlace selected so far, in order), n_windows_,
    cluster_labels_ (the clustering's, -1 noise) and classes_ ((n_window,) int64, of the last window),
    doc_ids_ (its frames).
    `frame_labels()` gives every frame seen its key-place id.
    """

    def __init__(self, eps: float = 0.1, min_pts: int = 5, selection_offset: int = 1,
                 region_width: int = 50, max_noise_gap: int = 3, min_class_frames: int | None = None,
                 mode: str = "spatial", clustering: str = "hdbscan", min_cluster_size: int = 10,
                 noise_fill_frames: int = 0):
        if mode not in ("spatial", "temporal"):
            raise ValueError(f"mode must be 'spatial' or 'temporal', got {mode!r}")
        if clustering not in ("dbscan", "hdbscan"):
            raise ValueError(f"clustering must be 'dbscan' or 'hdbscan', got {clustering!r}")
        if min_cluster_size < 2:
            raise ValueError(f"min_cluster_size must be at least 2, got {min_cluster_size}")
        if noise_fill_frames < 0:
            raise ValueError(f"noise_fill_frames must be at least 0, got {noise_fill_frames}")
        self.clustering = clustering
        self.min_cluster_size = min_cluster_size
        self.noise_fill_frames = noise_fill_frames
        self.eps = eps
        self.min_pts = min_pts
        self.selection_offset = selection_offset
        self.region_width = region_width
        self.max_noise_gap = max_noise_gap
        self.min_class_frames = min_pts if min_class_frames is None else min_class_frames
        self.mode = mode
        self.key_places_: list[KeyPlace] = []
        self.n_windows_ = 0
        self._selected_label: dict[int, int] = {}   # frame id -> key-place id, members at selection
        self._deferred = False                      # the last window deferred a class (see the module doc)
        self._carried_label: dict[int, int] = {}    # frame id -> key-place id, by class continuation
        self._seen: list[int] = []
        self._last = None

    def update(self, p_z_d: np.ndarray, doc_ids, window_start: int, counts=None) -> list[KeyPlace]:
        """Cluster one window and return the key-places it newly selects.

        p_z_d: (n_window, K) float64 topic mixtures, oldest document first. doc_ids: (n_window,)
        distinct frame ids. window_start: stream index of the window's first document. counts: optional
        (n_window, n_words) sparse counts of the same documents, summed into each key-place's
        bag of words.
        """
        p_z_d = np.ascontiguousarray(p_z_d, dtype=np.float64)
        doc_ids = np.asarray(doc_ids, dtype=np.int64).ravel()
        if p_z_d.ndim != 2 or p_z_d.shape[0] != doc_ids.size:
            raise PlaceInputError(f"PlaceDiscovery.update: p_z_d has shape {p_z_d.shape} for "
                                  f"{doc_ids.size} doc_ids; expected (n_docs, K)")
        if counts is not None and counts.shape[0] != doc_ids.size:
            raise PlaceInputError(f"PlaceDiscovery.update: counts has {counts.shape[0]} rows for "
                                  f"{doc_ids.size} documents")
        if doc_ids.size > 1 and not (doc_ids[1:] > doc_ids[:-1]).all():
            frames, times = np.unique(doc_ids, return_counts=True)
            if (times > 1).any():
                raise PlaceInputError(f"PlaceDiscovery.update: doc_ids hold frame {int(frames[times > 1][0])} "
                                      f"{int(times.max())} times; expected each frame once per window")
        window_index = self.n_windows_
        self.n_windows_ += 1
        self._remember(doc_ids)
        if doc_ids.size == 0:
            self._last, self._deferred = None, False
            return []
        clusters = self._cluster(p_z_d)
        classes = contiguous_classes(clusters, self.max_noise_gap, self.min_class_frames)
        self.cluster_labels_, self.classes_, self.doc_ids_ = clusters, classes, doc_ids
        self._last = (p_z_d, doc_ids, window_start, counts, window_index)
        if classes.max(initial=NOISE) == NOISE:
            logger.info("window %d: %s left all %d documents as noise; no key-place",
                        window_index, self.clustering.upper(), doc_ids.size)
            self._deferred = False  # no class went on from a deferred one
            return []
        region_start = 0 if window_start == 0 else self.selection_offset
        selected = self._select(classes, p_z_d, doc_ids, counts, window_index,
                                lambda first: region_start <= first < self.selection_offset + self.region_width)
        self._carry_labels(classes, doc_ids)
        return selected

    def _cluster(self, p_z_d: np.ndarray) -> np.ndarray:
        """(n,) int64 cluster label of each document (-1 noise) by the configured clustering."""
        n = len(p_z_d)
        if self.clustering == "hdbscan":
            if n < max(self.min_cluster_size, self.min_pts):
                return np.full(n, NOISE, dtype=np.int64)
            return hdbscan_labels(p_z_d, self.min_cluster_size, self.min_pts)
        if n < self.min_pts:
            return np.full(n, NOISE, dtype=np.int64)
        return DBSCAN(eps=self.eps, min_samples=self.min_pts, algorithm="brute").fit(p_z_d).labels_.astype(np.int64)

    def finish(self) -> list[KeyPlace]:
        """At the end of the stream: select the last window's classes that begin after the region."""
        if self._last is None:
            return []
        p_z_d, doc_ids, window_start, counts, window_index = self._last
        start = 0 if window_start == 0 else self.selection_offset
        selected = self._select(self.classes_, p_z_d, doc_ids, counts, window_index,
                                lambda first: first >= start, final=True)
        self._carry_labels(self.classes_, doc_ids)
        self._last = None
        return selected

    def window_snapshot(self) -> WindowSnapshot | None:
        """The last window's frames, mixtures, classes and selection region (for figures)."""
        if self._last is None:
            return None
        p_z_d, doc_ids, window_start, _, window_index = self._last
        start = 0 if window_start == 0 else self.selection_offset
        stop = min(self.selection_offset + self.region_width, doc_ids.size)
        return WindowSnapshot(window_index=window_index, doc_ids=doc_ids, p_z_d=p_z_d,
                              classes=self.classes_, region=(start, stop),
                              selected_ids=[k.representative_id for k in self.key_places_
                                            if k.window_index == window_index])

    def frame_labels(self, frame_ids=None) -> np.ndarray:
        """(n,) int64 key-place id of each frame (default: every frame seen, in order); -1 for a
        frame no key-place's class reached (DBSCAN noise). A frame takes the key-place whose class
        held it at selection, else the one whose class it continued in a later window. A run of
        at most `noise_fill_frames` noise frames in the stream takes its neighbours' key-places (the
        earlier half the one before it, the later half the one after it; a run at either end of
        the stream its one neighbour's): the frames between two places, where the view turns from
        one to the next."""
        def label(frame: int) -> int:
            return self._selected_label.get(frame, self._carried_label.get(frame, NOISE))

        seen = self._seen
        labels = _fill_short_noise(np.array([label(f) for f in seen], dtype=np.int64), self.noise_fill_frames)
        if frame_ids is None:
            return labels
        label_of = dict(zip(seen, labels.tolist()))
        return np.array([label_of[f] if f in label_of else label(f) for f in np.asarray(frame_ids).ravel().tolist()],
                        dtype=np.int64)

    def place_groups(self, eps: float | None = None, same_place=(), chain_signatures: bool = True) -> np.ndarray:
        """(n_key_places,) int64 group of each key-place: the same area on another lap (spatial), or
        the same appearance on another day (temporal). Key-places share a group when their topic
        signatures are chained within `eps` (default: the DBSCAN Eps; not with chain_signatures
        False), or when `same_place` - pairs of key-place ids, such as the two ends of a verified
        loop - links them, directly or through others. Groups are numbered by their first key-place."""
        n = len(self.key_places_)
        if n == 0:
            return np.zeros(0, dtype=np.int64)
        pairs = [(i, j) for i, j in same_place if 0 <= i < n and 0 <= j < n]
        if chain_signatures:
            signatures = np.vstack([k.topic_signature for k in self.key_places_])
            chained = DBSCAN(eps=eps or self.eps, min_samples=1).fit(signatures).labels_
            first_of_chain = {}
            for i, chain in enumerate(chained):
                pairs.append((first_of_chain.setdefault(int(chain), i), i))
        rows, cols = np.array(pairs, dtype=np.int64).reshape(-1, 2).T
        links = sp.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
        _, component = connected_components(links, directed=False)
        _, first = np.unique(component, return_index=True)
        renumber = np.empty(first.size, dtype=np.int64)
        renumber[np.argsort(np.argsort(first))] = np.arange(first.size)
        return renumber[component]

    def grouped_frame_labels(self, eps: float | None = None, frame_ids=None, same_place=(),
                             chain_signatures: bool = True) -> np.ndarray:
        """frame_labels() with each key-place id replaced by its place group (-1 stays -1)."""
        labels = self.frame_labels(frame_ids)
        groups = self.place_groups(eps, same_place, chain_signatures)
        out = np.full(labels.shape, NOISE, dtype=np.int64)
        out[labels != NOISE] = groups[labels[labels != NOISE]]
        return out

    @property
    def frame_ids_(self) -> np.ndarray:
        return np.asarray(self._seen, dtype=np.int64)

    # ------------------------------------------------------------------ internals

    def _remember(self, doc_ids: np.ndarray) -> None:
        """Append to _seen each frame later than every frame before it (in _seen or this window)."""
        if doc_ids.size == 0:
            return
        latest = np.maximum.accumulate(doc_ids)  # the latest frame up to each position
        if self._seen:
            np.maximum(latest, self._seen[-1], out=latest)
            later = doc_ids > np.concatenate([[self._seen[-1]], latest[:-1]])
        else:
            later = np.concatenate([[True], doc_ids[1:] > latest[:-1]])
        self._seen.extend(doc_ids[later].tolist())

    def _select(self, classes, p_z_d, doc_ids, counts, window_index, in_region, final: bool = False
                ) -> list[KeyPlace]:
        chosen = []
        deferred, self._deferred = self._deferred and not final, False
        for start, stop in _class_bounds(classes):
            continued = deferred and start == 0  # the class a deferred one went on as
            if not (in_region(start) or continued):
                continue
            representative = int(doc_ids[start + (stop - start) // 2])
            if int(doc_ids[start]) in self._selected_label or representative in self._selected_label:
                continue
            if stop == doc_ids.size and not continued and not final:
                self._deferred = True  # runs to the newest frame: where it ends is not yet seen
                continue
            chosen.append((start, stop, representative))
        bags = _summed_rows(counts, [(start, stop) for start, stop, _ in chosen])
        selected = []
        for (start, stop, representative), bag in zip(chosen, bags):
            members = doc_ids[start:stop].copy()
            key_place = KeyPlace(
                id=len(self.key_places_), member_ids=members, representative_id=representative,
                topic_signature=p_z_d[start:stop].mean(axis=0), bag_of_words=bag,
                window_index=window_index, kind="exemplar" if self.mode == "temporal" else "place")
            self.key_places_.append(key_place)
            for m in members.tolist():
                self._selected_label.setdefault(m, key_place.id)
            selected.append(key_place)
        return selected

    def _carry_labels(self, classes: np.ndarray, doc_ids: np.ndarray) -> None:
        """A class that holds frames of a key-place passes that key-place to its unlabelled frames: the
        key-place most of its labelled frames have (the lowest id on a tie)."""
        in_class = classes != NOISE
        member_ids, member_classes = doc_ids[in_class], classes[in_class]
        selected_get, carried_get = self._selected_label.get, self._carried_label.get
        labels = np.array([selected_get(m, carried_get(m, NOISE)) for m in member_ids.tolist()], dtype=np.int64)
        known = labels != NOISE
        if not known.any():
            return
        # (class, key-place) pairs counted; per class the highest count, then the lowest key-place id
        n_labels = int(labels.max()) + 1
        pairs, pair_counts = np.unique(member_classes[known] * n_labels + labels[known], return_counts=True)
        pair_classes = pairs // n_labels
        order = np.lexsort((-pair_counts, pair_classes))
        owned, first = np.unique(pair_classes[order], return_index=True)
        owner_of_class = np.full(int(member_classes.max()) + 1, NOISE, dtype=np.int64)
        owner_of_class[owned] = pairs[order[first]] % n_labels
        owners = owner_of_class[member_classes]
        carried = ~known & (owners != NOISE)
        self._carried_label.update(zip(member_ids[carried].tolist(), owners[carried].tolist()))


def make_place_discovery(config: PlacesConfig, fold_in: int) -> PlaceDiscovery:
    """The PlaceDiscovery of a PlacesConfig; the region is as wide as the topic fold-in unless set."""
    return PlaceDiscovery(eps=config.eps, min_pts=config.min_pts,
                          selection_offset=config.selection_offset,
                          region_width=config.region_width or fold_in,
                          max_noise_gap=config.max_noise_gap, min_class_frames=config.min_class_frames,
                          mode=config.mode, clustering=config.clustering,
                          min_cluster_size=config.min_cluster_size, noise_fill_frames=config.noise_fill_frames)

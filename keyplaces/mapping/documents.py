"""The frames' bags of words on their way into the topic model, with the descriptors that made them."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from keyplaces.core.timing import StageTimer
from keyplaces.topics.buffer import WindowUpdate


class DocumentQueue:
    """Feeds the topic model one frame's bag at a time and keeps each queued document's descriptors
    until the update that takes it has run.

    The documents of an update are quantised by the vocabulary current when the update starts: the
    queued documents that an older vocabulary version indexed are indexed again just before the
    update. Γ maps old word ids to new ones, but it cannot give a feature a word the vocabulary did
    not have when the feature was indexed: while the first window fills, the vocabulary grows from
    tens of words to thousands, and its early frames' bags would otherwise look unlike later views
    of the same place.

    descriptors: frame id -> (descriptors, vocabulary version that indexed them), for every
    document the topic model holds in its queue.
    """

    def __init__(self, topic_model, vocabulary, timer: StageTimer,
                 descriptors: dict[int, tuple[np.ndarray, int]] | None = None):
        self.topic_model = topic_model
        self.vocabulary = vocabulary
        self.timer = timer
        self.descriptors: dict[int, tuple[np.ndarray, int]] = {} if descriptors is None else descriptors

    def add(self, frame_index: int, bag: sp.csr_matrix, descriptors: np.ndarray, indexed_by: int) -> WindowUpdate | None:
        """Queue frame `frame_index`'s bag (indexed by vocabulary version `indexed_by`); the topic
        model's window when this document completed an update, else None."""
        model = self.topic_model
        self.descriptors[frame_index] = (descriptors, indexed_by)
        if model.documents_due == 1:
            with self.timer.stage("vocabulary"):
                self._requantise()
        with self.timer.stage("topics"):
            window = model.partial_fit(bag, [frame_index])
        if model.n_pending == 0:
            self.descriptors.clear()
        return window

    def flush(self) -> WindowUpdate | None:
        """Run the update of the documents still queued (the end of a stream)."""
        with self.timer.stage("vocabulary"):
            self._requantise()
        with self.timer.stage("topics"):
            window = self.topic_model.flush()
        self.descriptors.clear()
        return window

    def _requantise(self) -> None:
        """Index again the queued documents that an older vocabulary version indexed."""
        version = self.vocabulary.version
        queued = self.topic_model.pending_doc_ids.tolist()
        stale = [i for i, frame in enumerate(queued) if self.descriptors[frame][1] != version]
        if not stale:
            return
        bags = [self.vocabulary.bag_of_words(self.descriptors[queued[i]][0]) for i in stale]
        self.topic_model.replace_pending(stale, sp.vstack(bags, format="csr"))

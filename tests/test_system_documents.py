"""Documents enter the topic model quantised by the vocabulary current when their update starts."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from keyplaces.datasets import open_sequence
from keyplaces.mapping.config import load_config
from keyplaces.mapping.system import build_mapping_system
from keyplaces.topics import IncrementalPLSI
from keyplaces.topics.errors import TopicInputError

CONFIG = {
    "synthetic": {"width": 160, "height": 120, "frames": 60, "speed_m_s": 2.0},
    "topics": {"window": 40, "fold_in": 10, "initial_size": 30},
    "dataset": {"format": "synthetic"},
}


def test_replace_pending_swaps_only_the_given_rows():
    model = IncrementalPLSI(n_topics=2, window=10, fold_in=5, initial_size=6)
    X = sp.csr_matrix(np.arange(12, dtype=float).reshape(4, 3))
    model.partial_fit(X, [10, 11, 12, 13])
    assert model.documents_due == 2
    np.testing.assert_array_equal(model.pending_doc_ids, [10, 11, 12, 13])
    model.replace_pending([1, 3], sp.csr_matrix(np.array([[0.0, 0, 0, 7], [1.0, 0, 0, 0]])))
    model.partial_fit(sp.csr_matrix(np.ones((2, 4))), [14, 15])
    assert model.is_fitted and model.documents_due == 5
    expected = np.array([[0, 1, 2, 0], [0, 0, 0, 7], [6, 7, 8, 0], [1, 0, 0, 0], [1, 1, 1, 1], [1, 1, 1, 1]])
    np.testing.assert_array_equal(model.X_.toarray(), expected)
    np.testing.assert_array_equal(model.doc_ids_, [10, 11, 12, 13, 14, 15])


def test_replace_pending_rejects_positions_outside_the_queue():
    model = IncrementalPLSI(n_topics=2, window=10, fold_in=5, initial_size=6)
    model.partial_fit(sp.csr_matrix(np.ones((2, 3))), [0, 1])
    with pytest.raises(TopicInputError, match="outside the 2 queued"):
        model.replace_pending([2], sp.csr_matrix(np.ones((1, 3))))
    with pytest.raises(TopicInputError, match="1 documents for 2 positions"):
        model.replace_pending([0, 1], sp.csr_matrix(np.ones((1, 3))))


def test_every_update_sees_its_documents_in_the_current_vocabulary():
    """The vocabulary grows while the first window fills; each update's documents must equal their
    frames re-indexed by the vocabulary as it is when the update runs, not their bags as first indexed."""
    cfg = load_config(None, CONFIG)
    seq = open_sequence("synthetic", "synthetic", config=cfg.synthetic)
    system = build_mapping_system(cfg, seq.calibration)
    model, vocabulary = system.topic_model, system.vocabulary
    indexed = []  # per frame: (descriptors, the vocabulary version that indexed them)
    index_frame = vocabulary.index_frame

    def recording_index_frame(descriptors):
        indexed.append((descriptors, vocabulary.version))
        return index_frame(descriptors)

    vocabulary.index_frame = recording_index_frame
    checked = stale = 0
    for i in range(len(seq)):
        n_updates = len(model.updates_) if model.is_fitted else 0
        system.process(seq[i])
        if not model.is_fitted or len(model.updates_) == n_updates:
            continue
        batch = model.updates_[-1]["n_docs"]
        for row, frame in zip(model.X_[-batch:], model.doc_ids_[-batch:].tolist()):
            descriptors, version = indexed[frame]
            fresh = vocabulary.bag_of_words(descriptors)
            assert row.shape == fresh.shape and (row != fresh).nnz == 0, f"frame {frame}"
            checked += 1
            stale += version != vocabulary.version
    assert checked == 60 - 60 % 10 and stale >= 10, (checked, stale)

"""Driving IpLSI and place discovery together over a stream of bag-of-words documents."""

from __future__ import annotations

import numpy as np
from keyplaces.places.discovery import PlaceDiscovery
from keyplaces.places.keyplace import KeyPlace


def discover_over_stream(X, topic_model, discovery: PlaceDiscovery, doc_ids=None,
                         batch: int | None = None, on_window=None) -> list[KeyPlace]:
    """Feed the (n_docs, n_words) sparse counts X to `topic_model` (an IncrementalPLSI) in batches
    (default: its fold-in), run `discovery.update` after every model update and `finish` at the
    end. `on_window(discovery)`, if given, is called after each window (e.g. to keep
    `discovery.window_snapshot()` for a figure). Returns every key-place selected, in order."""
    n_docs = X.shape[0]
    doc_ids = np.arange(n_docs, dtype=np.int64) if doc_ids is None else np.asarray(doc_ids, np.int64)
    batch = batch or topic_model.fold_in
    key_places: list[KeyPlace] = []

    def after(update) -> None:
        if update is not None:
            key_places.extend(discovery.update(update.p_z_d, update.doc_ids, update.window_start,
                                               counts=update.counts))
            if on_window is not None:
                on_window(discovery)

    for start in range(0, n_docs, batch):
        after(topic_model.partial_fit(X[start:start + batch], doc_ids[start:start + batch]))
    after(topic_model.flush())
    key_places.extend(discovery.finish())
    return key_places

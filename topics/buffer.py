"""Document buffering shared by the sliding-window topic models (IpLSI and the LDA baseline)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from keyplaces.topics.counts import as_counts, with_n_words
from keyplaces.topics.errors import TopicInputError


@dataclass
class WindowUpdate:
    """The window as an update left it, what place discovery clusters.

    p_z_d: (n_window, K) float64; doc_ids: (n_window,) int64 frame ids, oldest first; window_start:
    stream index of the window's first document; counts: (n_window, n_words) CSR, the window's
    counts; record: the update's entry of `updates_` (kind, sizes, seconds)."""

    p_z_d: np.ndarray
    doc_ids: np.ndarray
    window_start: int
    counts: sp.csr_matrix
    record: dict


class BufferedWindowModel:
    """Documents queue until an update is due: `initial_size` (default: the window) for the first,
    `fold_in` for every later one, so the result does not depend on how callers batch documents.

    Subclasses set n_topics, window, fold_in and initial_size, call `_init_buffer()`, and implement
    `_run_update(n)`, which takes its documents with `_take_pending(n)` and sets `p_z_d_`.
    """

    def _init_buffer(self) -> None:
        self.n_words_ = 0
        self.n_seen_ = 0
        self._pending: list[sp.csr_matrix] = []
        self._pending_ids: list[np.ndarray] = []

    @property
    def is_fitted(self) -> bool:
        return hasattr(self, "p_z_d_")

    @property
    def n_pending(self) -> int:
        return sum(block.shape[0] for block in self._pending)

    @property
    def documents_due(self) -> int:
        """How many more documents start the next update."""
        return self._due() - self.n_pending

    @property
    def pending_doc_ids(self) -> np.ndarray:
        """(n_pending,) int64 frame ids of the documents queued for the next update, oldest first."""
        return np.concatenate(self._pending_ids) if self._pending_ids else np.zeros(0, np.int64)

    def replace_pending(self, positions, X) -> None:
        """Replace the counts of the queued documents at `positions` ((m,) int, 0 = the oldest queued)
        by the rows of X (m, n_words): the same documents re-quantised by a newer vocabulary, say."""
        positions = np.asarray(positions, dtype=np.int64).ravel()
        X = as_counts(X, f"{type(self).__name__}.replace_pending documents")
        if X.shape[0] != positions.size:
            raise TopicInputError(f"replace_pending: {X.shape[0]} documents for {positions.size} positions")
        if positions.size and (positions.min() < 0 or positions.max() >= self.n_pending):
            raise TopicInputError(f"replace_pending: positions outside the {self.n_pending} queued documents")
        if not positions.size:
            return
        self.n_words_ = max(self.n_words_, X.shape[1])
        rows = list(sp.vstack([with_n_words(block, self.n_words_) for block in self._pending], format="csr"))
        for position, row in zip(positions.tolist(), with_n_words(X, self.n_words_)):
            rows[position] = row
        self._pending = [sp.vstack(rows, format="csr")]
        self._pending_ids = [self.pending_doc_ids]

    def partial_fit(self, X_new, doc_ids=None) -> WindowUpdate | None:
        """Queue documents and run every update that is due; return the window after the last of
        them, or None when no update ran.

        X_new: (n_new, n_words) counts (scipy.sparse or dense) in the current vocabulary; n_words
        may exceed that of earlier calls (new words), or be smaller (indexed before it grew).
        doc_ids: (n_new,) frame ids; None numbers the documents by their stream position.
        """
        X_new = as_counts(X_new, f"{type(self).__name__}.partial_fit documents")
        n_new = X_new.shape[0]
        if doc_ids is None:
            doc_ids = np.arange(self.n_seen_, self.n_seen_ + n_new, dtype=np.int64)
        doc_ids = np.asarray(doc_ids, dtype=np.int64).ravel()
        if doc_ids.shape[0] != n_new:
            raise TopicInputError(f"partial_fit: {n_new} documents but {doc_ids.shape[0]} doc_ids")
        if n_new == 0:
            return None
        self.n_words_ = max(self.n_words_, X_new.shape[1])
        self.n_seen_ += n_new
        self._pending.append(X_new)
        self._pending_ids.append(doc_ids)
        update = None
        while self.n_pending >= self._due():
            self._run_update(self._due())
            update = self._window_update()
        return update

    def flush(self) -> WindowUpdate | None:
        """Process the documents still pending (the end of a stream); the window after it, or None
        when none was pending."""
        if not self.n_pending:
            return None
        self._run_update(self.n_pending)
        return self._window_update()

    def _window_update(self) -> WindowUpdate:
        return WindowUpdate(self.p_z_d_, self.doc_ids_, self.window_start_, self.X_, self.updates_[-1])

    def _run_update(self, n: int) -> None:
        raise NotImplementedError

    def _due(self) -> int:
        return self.fold_in if self.is_fitted else (self.initial_size or self.window)

    def _take_pending(self, n: int) -> tuple[sp.csr_matrix, np.ndarray]:
        X = sp.vstack([with_n_words(block, self.n_words_) for block in self._pending], format="csr")
        ids = np.concatenate(self._pending_ids)
        self._pending = [X[n:]] if X.shape[0] > n else []
        self._pending_ids = [ids[n:]] if X.shape[0] > n else []
        return X[:n], ids[:n]

    def _checked_gamma(self, update) -> sp.csr_matrix:
        """Γ of a vocabulary update (keyplaces.core.types.VocabularyUpdate), checked against this model."""
        gamma = sp.csr_matrix(update.gamma, dtype=np.float64)
        if gamma.shape != (update.n_words_new, update.n_words_old):
            raise TopicInputError(f"vocabulary update {update.version}: gamma has shape {gamma.shape}, "
                                  f"expected ({update.n_words_new}, {update.n_words_old})")
        if self.n_words_ > update.n_words_old:
            raise TopicInputError(f"vocabulary update {update.version} maps {update.n_words_old} words "
                                  f"but the topic model already holds {self.n_words_}")
        return gamma

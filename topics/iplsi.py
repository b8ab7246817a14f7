"""Incremental pLSI over a sliding window (Chou & Chen, TKDE 2008; section III-B of the paper).

Documents (bags of words of images) stream in. The first `initial_size` documents are fitted by
batch pLSI; every later batch of `fold_in` documents updates the model in the paper's four steps:

1. the documents that slide out of the window are removed, and with them the words only they
   held; p(w_old|z) is renormalised over the remaining words (p(z|d_old) rows are kept, so the
   p(d_old|z) they imply renormalise over the remaining documents);
2. the new documents are folded in: EM for p(z|d_new) with p(w_old|z) fixed;
3. the new words are added: p(d_new|z) from step 2 is held fixed and EM over equations (9) and
   (11) gives p(z|w_new);
4. p(z|w,d) is assembled from the blocks (old docs x old words, new docs x old words, new docs x
   new words; old docs x new words is zero), p(w|z) and p(z|d) follow from it, and EM runs on the
   whole window until the relative change of log-likelihood falls below `window_tol` (at most
   `window_max_iter` iterations).

Word ids are global (the vocabulary's); p_w_z_ has a row for each, zero for words not in the
window. A vocabulary update Γ is applied with `remap_words`.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import scipy.sparse as sp
from keyplaces.topics.buffer import BufferedWindowModel
from keyplaces.topics.config import TopicsConfig
from keyplaces.topics.counts import as_counts, keep_columns, with_n_words
from keyplaces.topics.em import (
    SparseCounts,
    e_step,
    fold_in_words,
    normalise_columns,
    normalise_rows,
    run_em,
)
from keyplaces.topics.plsi import random_start

logger = logging.getLogger(__name__)


class IncrementalPLSI(BufferedWindowModel):
    """IpLSI with K topics over a window of `window` documents, `fold_in` new ones per update.

    Learned state (after the first update):
      X_: (n_window, n_words_) CSR float64, the window's counts, oldest document first;
      doc_ids_: (n_window,) int64 frame ids of the window's documents;
      p_z_d_: (n_window, K) float64, rows sum to 1 (uniform for an empty document);
      p_w_z_: (n_words_, K) float64, columns sum to 1, zero rows for words absent from the window;
      window_start_: stream index of the window's first document;
      log_likelihood_: window log-likelihood at the end of each update;
      updates_: one dict per update (sizes, iterations, EM history, seconds).

    precision: "float32" (default) or "float64", the arithmetic of the E-step's products; the
    parameters above stay float64 either way (see keyplaces.topics.em).

    Documents are buffered: an update runs when `initial_size` (first) or `fold_in` (later)
    documents are pending, so the result does not depend on how the caller batches them.
    `flush()` processes what is pending at the end of a stream, even fewer than a fold-in.
    """

    def __init__(self, n_topics: int = 10, window: int = 500, fold_in: int = 50,
                 initial_size: int | None = None, init_max_iter: int = 200, init_tol: float = 1e-6,
                 fold_in_max_iter: int = 10, fold_in_tol: float = 1e-4, window_max_iter: int = 5,
                 window_tol: float = 1e-4, precision: str = "float32", seed: int = 0):
        self.n_topics = n_topics
        self.window = window
        self.fold_in = fold_in
        self.initial_size = initial_size
        self.init_max_iter = init_max_iter
        self.init_tol = init_tol
        self.fold_in_max_iter = fold_in_max_iter
        self.fold_in_tol = fold_in_tol
        self.window_max_iter = window_max_iter
        self.window_tol = window_tol
        self.precision = precision
        self.seed = seed
        self._init_buffer()

    def _counts(self, X: sp.csr_matrix) -> SparseCounts:
        """X with its E-step structure, products in `precision` (float32 or float64)."""
        return SparseCounts(X, np.dtype(self.precision))

    # ------------------------------------------------------------------ public API

    @property
    def p_d_z_(self) -> np.ndarray:
        """p(d|z) (n_window, K) of the symmetric form (8): p(z|d) n(d), columns normalised."""
        lengths = np.asarray(self.X_.sum(axis=1)).ravel()
        return normalise_columns(self.p_z_d_ * lengths[:, None])

    def remap_words(self, update) -> IncrementalPLSI:
        """Apply a vocabulary update Γ (keyplaces.types.VocabularyUpdate): window and pending counts
        become X @ gamma.T, p(w|z) becomes gamma @ p(w|z) (merged words' rows add), renormalised."""
        gamma = self._checked_gamma(update)
        remap = lambda X: as_counts(with_n_words(X, update.n_words_old) @ gamma.T)
        self._pending = [remap(X) for X in self._pending]
        if self.is_fitted:
            self.X_ = remap(self.X_)
            phi = np.zeros((update.n_words_old, self.n_topics))
            phi[: self.p_w_z_.shape[0]] = self.p_w_z_
            phi = np.asarray(gamma @ phi)
            phi[~self._window_words()] = 0.0
            self.p_w_z_ = normalise_columns(phi)
        self.n_words_ = update.n_words_new
        logger.debug("remapped words %d -> %d (vocabulary version %d)",
                     update.n_words_old, update.n_words_new, update.version)
        return self

    def transform(self, X, max_iter: int | None = None) -> np.ndarray:
        """p(z|d) (n_docs, K) of documents folded in with p(w|z) fixed, the model unchanged."""
        X = as_counts(X)
        n_model_words = self.p_w_z_.shape[0]
        X = with_n_words(X, n_model_words) if X.shape[1] <= n_model_words else X[:, :n_model_words]
        theta = normalise_rows(np.zeros((X.shape[0], self.n_topics)))
        theta, _, _, _ = run_em(self._counts(X), theta, self.p_w_z_, max_iter or self.fold_in_max_iter,
                                self.fold_in_tol, fix_phi=True)
        return theta

    # ------------------------------------------------------------------ updates

    def _window_words(self) -> np.ndarray:
        return np.asarray(self.X_.getnnz(axis=0)).ravel() > 0

    def _run_update(self, n: int) -> None:
        started = time.perf_counter()
        X_batch, ids = self._take_pending(n)
        n_empty = int(np.sum(np.diff(X_batch.indptr) == 0))
        if n_empty:
            logger.info("%d empty documents among %d: they keep a uniform p(z|d)", n_empty, n)
        if self.is_fitted:
            record = self._fold_in(X_batch, ids)
        else:
            record = self._initial_fit(X_batch, ids)
        record["seconds"] = time.perf_counter() - started
        record["n_empty_docs"] = n_empty
        self.log_likelihood_.append(record["em_history"][-1] if record["em_history"] else 0.0)
        self.updates_.append(record)

    def _initial_fit(self, X: sp.csr_matrix, ids: np.ndarray) -> dict:
        theta, phi = random_start(X, self.n_topics, np.random.default_rng(self.seed))
        theta, phi, history, _ = run_em(self._counts(X), theta, phi, self.init_max_iter, self.init_tol)
        self.X_, self.doc_ids_, self.p_z_d_, self.p_w_z_ = X, ids, theta, phi
        self.window_start_ = 0
        self.log_likelihood_: list[float] = []
        self.updates_: list[dict] = []
        return {"kind": "initial", "n_docs": X.shape[0], "n_removed": 0,
                "n_new_words": int(self._window_words().sum()), "fold_in_iterations": 0,
                "word_iterations": 0, "em_history": history}

    def _fold_in(self, X_batch: sp.csr_matrix, ids: np.ndarray) -> dict:
        K = self.n_topics
        n_words = self.n_words_
        clock = [time.process_time()]
        X_old = with_n_words(self.X_, n_words)
        phi = np.zeros((n_words, K))
        phi[: self.p_w_z_.shape[0]] = self.p_w_z_

        # Step 1: drop the documents leaving the window and the words only they held.
        n_removed = max(0, X_old.shape[0] + X_batch.shape[0] - self.window)
        X_old, theta_old = X_old[n_removed:], self.p_z_d_[n_removed:]
        old_words = np.asarray(X_old.getnnz(axis=0)).ravel() > 0
        phi[~old_words] = 0.0
        phi_old = normalise_columns(phi)
        clock.append(time.process_time())

        # Step 2: fold in the new documents over the old words, p(w_old|z) fixed.
        X_new_old_words = keep_columns(X_batch, old_words)
        theta_new = normalise_rows(np.zeros((X_batch.shape[0], K)))
        theta_new, _, fold_history, _ = run_em(
            self._counts(X_new_old_words), theta_new, phi_old, self.fold_in_max_iter, self.fold_in_tol, fix_phi=True)
        clock.append(time.process_time())

        # Step 3: add the new words with p(d_new|z) fixed (equations 9 and 11).
        new_words = (np.asarray(X_batch.getnnz(axis=0)).ravel() > 0) & ~old_words
        new_word_ids = np.flatnonzero(new_words)
        word_iterations = 0
        if new_word_ids.size:
            lengths = np.asarray(X_batch.sum(axis=1)).ravel()
            p_d_z_new = normalise_columns(theta_new * lengths[:, None])
            p_z_w = normalise_rows(np.zeros((new_word_ids.size, K)))
            p_z_w, word_history, words_block = fold_in_words(
                self._counts(X_batch[:, new_word_ids]), p_d_z_new, p_z_w, self.fold_in_max_iter, self.fold_in_tol)
            word_iterations = len(word_history)
        clock.append(time.process_time())

        # Step 4: p(z|w,d) of the blocks old docs x old words and new docs x old words in one
        # E-step over the window (the new docs x new words entries weighted 0: step 3 gave theirs),
        # M-step, then EM on the whole window, every E-step on the same cached structure.
        X_window = sp.vstack([X_old, X_batch], format="csr")
        window_counts = self._counts(X_window)
        weights = X_window.data.copy()
        first_new = X_window.indptr[X_old.shape[0]]
        weights[first_new:][new_words[X_window.indices[first_new:]]] = 0.0
        blocks = e_step(window_counts, np.vstack([theta_old, theta_new]), phi_old, weights=weights)
        n_dz, n_wz = blocks.n_dz, blocks.n_wz
        if new_word_ids.size:
            n_dz[X_old.shape[0]:] += words_block.n_dz
            n_wz[new_word_ids] += words_block.n_wz
        clock.append(time.process_time())
        theta, phi, history, _ = run_em(window_counts, normalise_rows(n_dz), normalise_columns(n_wz),
                                        self.window_max_iter, self.window_tol)
        clock.append(time.process_time())

        self.X_, self.p_z_d_, self.p_w_z_ = X_window, theta, phi
        self.doc_ids_ = np.concatenate([self.doc_ids_[n_removed:], ids])
        self.window_start_ += n_removed
        logger.debug("IpLSI update: -%d docs, +%d docs, +%d words, %d+%d+%d EM iterations",
                     n_removed, X_batch.shape[0], new_word_ids.size, len(fold_history),
                     word_iterations, len(history))
        return {"kind": "fold_in", "n_docs": X_batch.shape[0], "n_removed": n_removed,
                "n_new_words": int(new_word_ids.size), "fold_in_iterations": len(fold_history),
                "word_iterations": word_iterations, "em_history": history,
                "step_cpu_seconds": np.diff(clock).tolist()}


def make_topic_model(config: TopicsConfig, run_seed: int = 0):
    """The topic model of a TopicsConfig: an IncrementalPLSI, or for model "lda" the
    `keyplaces.topics.lda.SlidingWindowLDA` baseline; `run_seed` is used when the config leaves the seed unset."""
    if config.model == "lda":
        from keyplaces.topics.lda import make_lda_topic_model

        return make_lda_topic_model(config, run_seed)
    return IncrementalPLSI(
        n_topics=config.n_topics, window=config.window, fold_in=config.fold_in,
        initial_size=config.initial_size, init_max_iter=config.init_max_iter,
        init_tol=config.init_tol, fold_in_max_iter=config.fold_in_max_iter,
        fold_in_tol=config.fold_in_tol, window_max_iter=config.window_max_iter,
        window_tol=config.window_tol, precision=config.precision, seed=run_seed if config.seed is None else config.seed)

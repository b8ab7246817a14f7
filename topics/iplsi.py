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
   `window_max_iter` E-steps).

With `over_relaxed` (the default) the EM of steps 2 and 4 is over-relaxed
(`keyplaces.topics.em.run_em`): a step raises EM's multiplicative update to a power and is kept
only if the log-likelihood did not fall, else EM's plain step is taken, so each history stays
non-decreasing; step 2 does this per document, each stopping on its own log-likelihood (see
TopicsConfig.over_relaxed for what it buys).

The blocks are the posteriors steps 1-3 already hold, as the paper's step 4 says ("calculated in
Steps (1)-(3)"): old docs x old words are those of the previous update's last window E-step, its
word counts less the leaving documents' (`ExpectedCounts` keeps f/q per entry, so their share is
one small sparse product) and carried through vocabulary remaps by Γ; new docs x old words are
step 2's last E-step. Assembling them costs no E-step over the window (it used to cost one, as much
as an EM iteration), so every full-window E-step of an update is an EM iteration of step 4.

Word ids are global (the vocabulary's); p_w_z_ has a row for each, zero for words not in the
window. A vocabulary update Γ is applied with `remap_words`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from keyplaces.topics.buffer import BufferedWindowModel
from keyplaces.topics.config import TopicsConfig
from keyplaces.topics.counts import as_counts, keep_columns, with_n_words
from keyplaces.topics.em import (
    ExpectedCounts,
    SparseCounts,
    fold_in_words,
    normalise_columns,
    normalise_rows,
    rescale_columns,
    run_em,
    word_counts,
)
from keyplaces.topics.plsi import random_start

logger = logging.getLogger(__name__)


def _with_rows(values: np.ndarray, n_rows: int) -> np.ndarray:
    """(n_rows, K) copy of values (n <= n_rows, K), zero rows appended."""
    out = np.zeros((n_rows, values.shape[1]))
    out[: values.shape[0]] = values
    return out


def _stacked(top: sp.csr_matrix, bottom: sp.csr_matrix) -> sp.csr_matrix:
    """CSR [top; bottom] of two CSR matrices with sorted indices and as many columns (sp.vstack's
    result, without its general-case checks)."""
    indptr = np.concatenate([top.indptr - top.indptr[0], bottom.indptr[1:] - bottom.indptr[0] + top.nnz])
    return sp.csr_matrix((np.concatenate([top.data, bottom.data]), np.concatenate([top.indices, bottom.indices]),
                          indptr), shape=(top.shape[0] + bottom.shape[0], top.shape[1]))


def _used_columns(X: sp.csr_matrix) -> np.ndarray:
    """(n_words,) bool: the columns of X holding an entry."""
    used = np.zeros(X.shape[1], dtype=bool)
    used[X.indices[X.indptr[0]:X.indptr[-1]]] = True
    return used


def _rows_from(X: sp.csr_matrix, start: int) -> sp.csr_matrix:
    """CSR rows start: of X, sharing X's data and indices (no copy)."""
    first = X.indptr[start]
    return sp.csr_matrix((X.data[first:], X.indices[first:], X.indptr[start:] - first),
                         shape=(X.shape[0] - start, X.shape[1]))


@dataclass
class _KeptEStep:
    """The last window E-step of an update, kept for the next update's step 4 (its posteriors of
    the old documents x old words). expected: the E-step's counts, ratio and parameters; X: the
    (n_window, n_words) counts it ran on; gamma: (n_words_now, X.shape[1]) sparse composition of
    the vocabulary remaps applied since (word counts transform linearly: merged words add), None
    when there were none."""

    expected: ExpectedCounts
    X: sp.csr_matrix
    gamma: sp.csr_matrix | None = None

    def remapped(self, gamma: sp.csr_matrix) -> None:
        """Compose a further remap gamma (n_new, n_old) after the ones held."""
        if self.gamma is None:
            earlier = sp.eye(gamma.shape[1], self.X.shape[1], format="csr")
        else:
            earlier = sp.vstack([self.gamma, sp.csr_matrix((gamma.shape[1] - self.gamma.shape[0],
                                                            self.X.shape[1]))], format="csr")
        self.gamma = (gamma @ earlier).tocsr()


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
    parameters above stay float64 either way (see keyplaces.topics.em). over_relaxed: steps 2 and
    4 by over-relaxed EM (window_max_iter and fold_in_max_iter then count E-steps).

    Documents are buffered: an update runs when `initial_size` (first) or `fold_in` (later)
    documents are pending, so the result does not depend on how the caller batches them.
    `flush()` processes what is pending at the end of a stream, even fewer than a fold-in.
    """

    def __init__(self, n_topics: int = 10, window: int = 500, fold_in: int = 50,
                 initial_size: int | None = None, init_max_iter: int = 200, init_tol: float = 1e-6,
                 fold_in_max_iter: int = 5, fold_in_tol: float = 1e-4, window_max_iter: int = 2,
                 window_tol: float = 1e-4, precision: str = "float32", over_relaxed: bool = True, seed: int = 0):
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
        self.over_relaxed = over_relaxed
        self.seed = seed
        self._init_buffer()
        self._window_counts: SparseCounts | None = None  # X_'s, while its by-word order can be carried on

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
        """Apply a vocabulary update Γ (keyplaces.core.types.VocabularyUpdate): window and pending counts
        become X @ gamma.T, p(w|z) becomes gamma @ p(w|z) (merged words' rows add), renormalised."""
        gamma = self._checked_gamma(update)
        remap = lambda X: as_counts(with_n_words(X, update.n_words_old) @ gamma.T)
        self._pending = [remap(X) for X in self._pending]
        if self.is_fitted:
            self.X_ = remap(self.X_)
            self._window_counts = None
            phi = np.zeros((update.n_words_old, self.n_topics))
            phi[: self.p_w_z_.shape[0]] = self.p_w_z_
            phi = np.asarray(gamma @ phi)
            phi[~self._window_words()] = 0.0
            self.p_w_z_ = normalise_columns(phi)
            self._last_window_e_step.remapped(gamma)
        self.n_words_ = update.n_words_new
        logger.debug("remapped words %d -> %d (vocabulary version %d)",
                     update.n_words_old, update.n_words_new, update.version)
        return self

    def transform(self, X, max_iter: int | None = None) -> np.ndarray:
        """p(z|d) (n_docs, K) of documents folded in with p(w|z) fixed, the model unchanged (step 2's
        EM, over-relaxed when the model's is)."""
        X = as_counts(X)
        n_model_words = self.p_w_z_.shape[0]
        X = with_n_words(X, n_model_words) if X.shape[1] <= n_model_words else X[:, :n_model_words]
        theta = normalise_rows(np.zeros((X.shape[0], self.n_topics)))
        return run_em(self._counts(X), theta, self.p_w_z_, max_iter or self.fold_in_max_iter, self.fold_in_tol,
                      fix_phi=True, over_relaxed=self.over_relaxed).theta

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
        counts = self._counts(X)
        theta, phi, history, last, _ = run_em(counts, theta, phi, self.init_max_iter, self.init_tol)
        self.X_, self.doc_ids_, self.p_z_d_, self.p_w_z_ = X, ids, theta, phi
        self._window_counts = counts
        self._last_window_e_step = _KeptEStep(last, X)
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

        # Step 1: drop the documents leaving the window and the words only they held.
        n_removed = max(0, X_old.shape[0] + X_batch.shape[0] - self.window)
        X_old = _rows_from(X_old, n_removed)
        old_words = _used_columns(X_old)
        phi = _with_rows(self.p_w_z_, n_words)
        phi[~old_words] = 0.0
        phi_old = rescale_columns(phi, overwrite=True)
        clock.append(time.process_time())

        # Step 2: fold in the new documents over the old words, p(w_old|z) fixed.
        new_old_counts = self._counts(keep_columns(X_batch, old_words))
        theta_new = normalise_rows(np.zeros((X_batch.shape[0], K)))
        theta_new, _, fold_history, new_block, _ = run_em(
            new_old_counts, theta_new, phi_old, self.fold_in_max_iter, self.fold_in_tol, fix_phi=True,
            over_relaxed=self.over_relaxed)
        clock.append(time.process_time())

        # Step 3: add the new words with p(d_new|z) fixed (equations 9 and 11).
        new_words = _used_columns(X_batch) & ~old_words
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

        # Step 4: p(z|w,d) of the three blocks, none of them a new E-step. Old docs x old words: the
        # posteriors of the previous update's last window E-step (less the leaving documents' share);
        # new docs x old words: step 2's last E-step; new docs x new words: step 3's. Then the
        # M-step, and EM on the whole window.
        n_dz_old, n_wz = self._kept_old_block(self._last_window_e_step, n_removed, old_words)
        n_dz = np.vstack([n_dz_old, new_block.n_dz])
        n_wz += word_counts(new_old_counts.X, new_block)
        if new_word_ids.size:
            n_dz[X_old.shape[0]:] += words_block.n_dz
            n_wz[new_word_ids] += words_block.n_wz
        X_window = _stacked(X_old, X_batch)
        window_counts = self._next_window_counts(X_window, n_removed, X_batch)
        clock.append(time.process_time())
        theta, phi, history, last, window_e_steps = run_em(
            window_counts, normalise_rows(n_dz), normalise_columns(n_wz, overwrite=True), self.window_max_iter,
            self.window_tol, over_relaxed=self.over_relaxed)
        clock.append(time.process_time())

        self.X_, self.p_z_d_, self.p_w_z_ = X_window, theta, phi
        self._window_counts = window_counts
        self._last_window_e_step = _KeptEStep(last, X_window)
        self.doc_ids_ = np.concatenate([self.doc_ids_[n_removed:], ids])
        self.window_start_ += n_removed
        logger.debug("IpLSI update: -%d docs, +%d docs, +%d words, %d+%d+%d EM iterations",
                     n_removed, X_batch.shape[0], new_word_ids.size, len(fold_history),
                     word_iterations, len(history))
        return {"kind": "fold_in", "n_docs": X_batch.shape[0], "n_removed": n_removed,
                "n_new_words": int(new_word_ids.size), "fold_in_iterations": len(fold_history),
                "word_iterations": word_iterations, "em_history": history, "window_e_steps": window_e_steps,
                "step_cpu_seconds": np.diff(clock).tolist()}

    def _next_window_counts(self, X_window: sp.csr_matrix, n_removed: int, X_batch: sp.csr_matrix) -> SparseCounts:
        """The E-step structure of the new window [X_[n_removed:]; X_batch]: its by-word order merged
        from the last window's (`SparseCounts.stacked_by_word`), or transposed anew after a
        vocabulary remap."""
        by_word = None
        if self._window_counts is not None:
            by_word = self._window_counts.stacked_by_word(n_removed, self._counts(X_batch), X_window.shape[1])
        return SparseCounts(X_window, np.dtype(self.precision), by_word)

    def _kept_old_block(self, kept: _KeptEStep, n_removed: int, old_words: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
        """(n_dz (n_old, K), n_wz (n_words_, K)) of the old documents over the old words, from the
        previous update's last window E-step: its rows of the staying documents, its word counts
        less those of the n_removed leaving ones, carried through the vocabulary remaps since. n_wz
        is a new array."""
        expected = kept.expected
        n_wz = expected.n_wz
        if n_removed:
            n_wz = word_counts(kept.X, expected, 0, n_removed)
            np.subtract(expected.n_wz, n_wz, out=n_wz)
        if kept.gamma is not None:
            n_wz = np.asarray(kept.gamma @ _with_rows(n_wz, kept.gamma.shape[1]))
        if n_wz is kept.expected.n_wz or n_wz.shape[0] != self.n_words_:
            n_wz = _with_rows(n_wz, self.n_words_)
        n_wz[~old_words] = 0.0
        np.maximum(n_wz, 0.0, out=n_wz)  # float32 products: a difference may round below zero
        return kept.expected.n_dz[n_removed:], n_wz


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
        window_tol=config.window_tol, precision=config.precision, over_relaxed=config.over_relaxed, seed=run_seed if config.seed is None else config.seed)

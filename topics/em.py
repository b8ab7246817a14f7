"""Sparse EM kernels of pLSI, shared by the batch model and IpLSI.

Notation: X is a scipy.sparse CSR (n_docs, n_words) count matrix with f(d, w) in X.data;
theta = p(z|d) is (n_docs, K) float64 with rows summing to 1; phi = p(w|z) is (n_words, K) float64
with columns summing to 1. The posterior p(z|d,w) = theta[d,z] phi[w,z] / q(d,w) with
q(d,w) = sum_z theta[d,z] phi[w,z] is never stored: its expected counts are

    n(d,z) = sum_w f(d,w) p(z|d,w) = theta[d,z] * (R @ phi)[d,z]
    n(w,z) = sum_d f(d,w) p(z|d,w) = phi[w,z]   * (R.T @ theta)[w,z]

with R the sparse matrix f(d,w) / q(d,w) on X's nonzeros. Work and memory are O(nnz * K); no dense
documents x words (x topics) array is ever formed. The same kernel serves the symmetric form of
equations (9) and (11) of the paper by passing p(d|z) and p(z|w) in the roles of theta and phi.

The loops over X's entries are compiled (`keyplaces.topics.kernels`). An E-step walks X word by
word (`SparseCounts.by_word`, a sliding window's carried from the last window's by
`stacked_by_word` rather than transposed anew) and forms q, R and both factors in one pass. The
fold-in of new documents with phi fixed (IpLSI's step 2) runs each document's whole EM on its
gathered rows of phi (`kernels.fold_in_documents`).

Over-relaxed EM (`run_em(over_relaxed=True)`, IpLSI's default): EM's M-step sets theta[d,z]
proportional to theta[d,z] (R @ phi)[d,z] and phi[w,z] to phi[w,z] (R.T @ theta)[w,z]; raising
those factors to a power > 1 goes further along the same direction in log space (positive parameters stay positive, zeros stay zero). A step is kept
only when the next E-step finds the log-likelihood not lower, else EM's plain step is taken, so the
history never decreases and the extra cost is an E-step per turned-down step.

Precision: a SparseCounts carries the dtype its products run in (float64 by default; the models use
float32, which halves the memory traffic that bounds an E-step).
The parameters, the expected counts the E-step returns and the M-step's normalisation stay float64,
and the log-likelihood is summed in float64 (its logarithms taken in the products' precision), so
rounding in float32 products perturbs each q(d,w) by ~1e-7 relative and the window's
log-likelihood by ~0.02 nats in ~6e6 (measured), far below EM's increments.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp

from keyplaces.topics.kernels import (
    e_step_by_word,
    fold_in_documents,
    merged_by_word,
    normalise_columns_into,
    normalised_columns,
    rows_word_factor,
)

# Floor on q(d, w): a word a model gives exactly zero probability would otherwise make log(0).
_Q_FLOOR = 1e-300
# float32 products: parameters below this count as 0 (a product of two stays a normal float32),
# and q(d, w) is floored higher so that f(d, w) / q(d, w) cannot overflow.
_FLOAT32_PARAMETER_FLOOR = 1e-18
_FLOAT32_Q_FLOOR = 1e-30
# Parameters below this are 0: any product of two others stays a normal float (see _flush_tiny).
_PARAMETER_FLOOR = 1e-100
# Over-relaxed EM (see run_em): the exponents of EM's multiplicative update of theta and of phi in
# the first step of a run, and in the steps after a kept over-relaxed one (a second step as long as
# the first is mostly turned down). Measured on benchmarks/topics.py's grid (see TopicsConfig).
_FIRST_THETA_STEP, _FIRST_PHI_STEP = 5.5, 2.5
_LATER_THETA_STEP, _LATER_PHI_STEP = 2.0, 1.5
# Fixed-phi EM (see _run_em_fixed_phi): each document's first exponent, its growth after a kept
# step, its largest value.
_FOLD_IN_FIRST_STEP = 2.0
_FOLD_IN_STEP_GROWTH = 1.5
_FOLD_IN_MAX_STEP = 4.0


@dataclass
class ExpectedCounts:
    """Expected counts of one E-step. n_dz: (n_docs, K) float64; n_wz: (n_words, K) float64 ((0, K)
    when the E-step skipped the words, None until `with_word_counts` when it formed only their
    factor); log_likelihood: sum f(d,w) log q(d,w) under the parameters
    the E-step was run with. f(d,w) / q(d,w) on X's entries: ratio (nnz,) in CSR order, or (an E-step
    by word) ratio_by_word: (those values in by-word order, X's ByWord), `entry_ratios` putting them
    in CSR order when asked; theta: (n_docs, K)
    and phi: (n_words, K) those parameters (theta in the products' precision), kept so that the word
    counts of any rows can be formed later without another E-step (`word_counts`). doc_factor:
    (n_docs, K) R @ phi and word_factor: (n_words, K) R.T @ theta (None without the words), in the
    products' precision: EM's multiplicative factors, n_dz = theta * doc_factor, n_wz = phi * word_factor."""

    n_dz: np.ndarray
    n_wz: np.ndarray | None
    log_likelihood: float
    ratio: np.ndarray | None = None
    theta: np.ndarray | None = None
    phi: np.ndarray | None = None
    doc_factor: np.ndarray | None = None
    word_factor: np.ndarray | None = None
    ratio_by_word: tuple[np.ndarray, ByWord] | None = None

    def entry_ratios(self) -> np.ndarray:
        """(nnz,) f(d,w) / q(d,w) in X's CSR order."""
        if self.ratio is None:
            values, by_word = self.ratio_by_word
            self.ratio = np.empty_like(values)
            self.ratio[by_word.position] = values
        return self.ratio


class ByWord(NamedTuple):
    """A CSR matrix's entries in CSC order (word by word, documents ascending within a word):
    colptr (n_words + 1,) int64 and rows (nnz,), its CSC structure; position (nnz,) the CSR index of
    each entry (both int32 unless the matrix is too large); data (nnz,) the counts in that order, in
    the E-step's precision."""

    colptr: np.ndarray
    rows: np.ndarray
    position: np.ndarray
    data: np.ndarray


class SparseCounts:
    """A CSR count matrix with what every E-step on it needs, computed once per matrix.

    X: (n_docs, n_words) CSR float64 with sorted indices. dtype: float64 or float32, the precision
    of the E-step's products; data: (nnz,) X.data in that dtype; by_word: its entries in the
    E-step's order (formed on first use unless given).
    """

    def __init__(self, X: sp.csr_matrix, dtype=np.float64, by_word: ByWord | None = None):
        self.X = X
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.dtype(np.float64), np.dtype(np.float32)):
            raise ValueError(f"E-step precision must be float64 or float32, got {self.dtype}")
        self.data = X.data.astype(self.dtype, copy=False)
        if by_word is not None:
            self.by_word = by_word

    @cached_property
    def by_word(self) -> ByWord:
        """X's entries word by word, the order of the E-step's loop (`e_step_by_word`); given to the
        constructor when it is known (a sliding window's, `stacked_by_word`), else transposed."""
        X = self.X
        index = np.int32 if X.nnz < np.iinfo(np.int32).max // 2 else np.int64  # room for a window's growth
        T = sp.csr_matrix((np.arange(X.nnz, dtype=index), X.indices, X.indptr), shape=X.shape).tocsc()
        return ByWord(colptr=T.indptr.astype(np.int64), rows=T.indices.astype(index), position=T.data,
                      data=self.data.take(T.data))

    def stacked_by_word(self, n_removed: int, batch: SparseCounts, n_words: int) -> ByWord:
        """The by-word order of [X[n_removed:]; batch.X] (batch.X with n_words >= X's columns), from
        this matrix's (no transpose of the whole)."""
        if batch.dtype != self.dtype:
            raise ValueError(f"stacking counts of precision {self.dtype} and {batch.dtype}")
        mine, B = self.by_word, batch.X
        return ByWord(*merged_by_word(mine.colptr, mine.rows, mine.position, mine.data, self.X.shape[0], n_removed,
                                      n_words, B.indptr, B.indices, batch.data))

    def cast(self, values: np.ndarray) -> np.ndarray:
        """values in the precision of the products (no copy when they already are); cast to
        float32, entries below `_FLOAT32_PARAMETER_FLOOR` become 0 (no subnormal products)."""
        if values.dtype == self.dtype:
            return np.ascontiguousarray(values)
        out = values.astype(self.dtype)
        if self.dtype == np.float32:
            np.multiply(out, out >= _FLOAT32_PARAMETER_FLOOR, out=out)
        return out


def _q_floor(dtype: np.dtype) -> float:
    """The floor on q(d, w) of products in `dtype`."""
    return _FLOAT32_Q_FLOOR if dtype == np.float32 else _Q_FLOOR


def _log_likelihood(weights: np.ndarray, q: np.ndarray) -> float:
    """sum weights * log(q): the logarithms and products in q's precision (float32 ones are
    accurate to ~1e-7 relative, i.e. ~1e-6 nats per entry), the sum in float64."""
    terms = np.log(q)
    np.multiply(terms, weights, out=terms)
    return float(terms.sum(dtype=np.float64))


def e_step(counts: SparseCounts | sp.csr_matrix, theta: np.ndarray, phi: np.ndarray,
           need_words: bool = True, weights: np.ndarray | None = None, need_word_counts: bool = True
           ) -> ExpectedCounts:
    """Expected counts n(d,z), n(w,z) of counts.X under theta (n_docs, K), phi (n_words, K).

    weights: (nnz,) float64 counts to use in place of X.data, entry for entry (a zero leaves that
    entry out, as IpLSI's step 4 does for the block it estimates separately); None = X.data.
    need_word_counts False (with need_words): only the word factor R.T @ theta, n_wz left None
    until `with_word_counts` forms it (an over-relaxed M-step needs only the factor).
    """
    if not isinstance(counts, SparseCounts):
        counts = SparseCounts(counts)
    by_word = counts.by_word
    weights_by_word = by_word.data if weights is None else counts.cast(weights).take(by_word.position)
    theta_c = counts.cast(theta)
    q, ratio_by_word, r_phi, r_theta = e_step_by_word(by_word.colptr, by_word.rows, weights_by_word, theta_c,
                                                      counts.cast(phi), _q_floor(counts.dtype), need_words)
    log_likelihood = _log_likelihood(weights_by_word, q)
    n_dz = theta * r_phi
    if need_words:
        n_wz = phi * r_theta if need_word_counts else None
    else:
        r_theta = None
        n_wz = np.zeros((0, theta.shape[1]))
    return ExpectedCounts(n_dz=n_dz, n_wz=n_wz, log_likelihood=log_likelihood, theta=theta_c, phi=phi,
                          doc_factor=r_phi, word_factor=r_theta, ratio_by_word=(ratio_by_word, by_word))


def with_word_counts(expected: ExpectedCounts) -> ExpectedCounts:
    """`expected` with n_wz = phi * word_factor formed if the E-step left it out (in place)."""
    if expected.n_wz is None:
        expected.n_wz = expected.phi * expected.word_factor
    return expected


def word_counts(X: sp.csr_matrix, expected: ExpectedCounts, start: int = 0, stop: int | None = None) -> np.ndarray:
    """(n_words, K) float64 n(w,z) of the documents start:stop of X, from an E-step `expected` that
    ran on X (its ratio, theta and phi): phi * (R[start:stop].T @ theta[start:stop]), no new E-step."""
    stop = X.shape[0] if stop is None else stop
    if expected.ratio_by_word is not None:
        values, by_word = expected.ratio_by_word
        return expected.phi * rows_word_factor(by_word.colptr, by_word.rows, values, expected.theta, start, stop)
    first, last = X.indptr[start], X.indptr[stop]
    R = sp.csr_matrix((expected.entry_ratios()[first:last], X.indices[first:last], X.indptr[start:stop + 1] - first),
                      shape=(stop - start, X.shape[1]))
    return expected.phi * (R.T @ expected.theta[start:stop])


def _flush_tiny(probabilities: np.ndarray) -> np.ndarray:
    """Probabilities below `_PARAMETER_FLOOR` set to 0, in place, so no product of two parameters
    is subnormal (EM's multiplicative updates drive unused p(w|z) towards 0, and arithmetic on
    subnormal floats is many times slower); they contribute nothing measurable to any q(d,w)."""
    np.multiply(probabilities, probabilities >= _PARAMETER_FLOOR, out=probabilities)  # faster than a masked set
    return probabilities


def normalise_rows(counts: np.ndarray) -> np.ndarray:
    """Rows scaled to sum to 1; an all-zero row (a document without evidence) becomes uniform.
    Entries below `_PARAMETER_FLOOR` become 0."""
    totals = counts.sum(axis=1, keepdims=True)
    out = np.full_like(counts, 1.0 / counts.shape[1])
    np.divide(counts, totals, out=out, where=totals > 0)
    return _flush_tiny(out)


def normalise_columns(counts: np.ndarray, overwrite: bool = False) -> np.ndarray:
    """Columns scaled to sum to 1; an all-zero column stays zero (a topic with no mass).
    Entries below `_PARAMETER_FLOOR` become 0. overwrite: scale `counts` in place (the caller's
    own float64 array, not needed afterwards) instead of a new array."""
    counts = np.ascontiguousarray(counts, dtype=np.float64)
    out = counts if overwrite else np.empty_like(counts)
    normalise_columns_into(counts, _PARAMETER_FLOOR, out)
    return out


def rescale_columns(probabilities: np.ndarray, overwrite: bool = False) -> np.ndarray:
    """Columns of non-negative `probabilities` scaled to sum to 1 (a new array, or `probabilities`
    itself with overwrite), an all-zero column stays zero: normalise_columns without its flush,
    enough for columns already free of tiny entries that only lost entries (every scale is at
    least 1, so no entry can become subnormal)."""
    totals = probabilities.sum(axis=0)
    scale = np.zeros_like(totals)
    np.divide(1.0, totals, out=scale, where=totals > 0)
    if overwrite:
        probabilities *= scale
        return probabilities
    return probabilities * scale


def converged(history: list[float], tol: float) -> bool:
    """True when the last log-likelihood change is below tol relative to |log-likelihood|."""
    if len(history) < 2:
        return False
    previous, current = history[-2], history[-1]
    return abs(current - previous) <= tol * max(abs(current), 1.0)


class EMRun(NamedTuple):
    """The result of `run_em`. theta (n_docs, K), phi (n_words, K): the parameters after the last
    M-step (EM's plain one); history: the log-likelihood of each kept E-step, non-decreasing;
    last: the expected counts of the last kept E-step (those theta, phi follow from); n_e_steps:
    E-steps run, the kept ones and those of over-relaxed steps that were turned down."""

    theta: np.ndarray
    phi: np.ndarray
    history: list[float]
    last: ExpectedCounts
    n_e_steps: int


def _raised_rows(values: np.ndarray, factor: np.ndarray, step) -> np.ndarray:
    """values * factor**step in float64 (a new array): EM's multiplicative update of p(z|d) raised
    to `step`, up to a positive scale per row (the normalisation that follows absorbs it). The
    factor is divided by its largest value per row first, so no power overflows."""
    largest = factor.max(axis=1, keepdims=True)
    largest[largest <= 0] = 1
    out = np.divide(factor, largest, dtype=np.float64)
    np.power(out, step, out=out)
    out *= values
    return out


def _m_step(theta: np.ndarray, phi: np.ndarray, expected: ExpectedCounts, steps: tuple[float, float] | None
            ) -> tuple[np.ndarray, np.ndarray]:
    """theta, phi after EM's M-step from `expected` (the E-step at theta, phi), or with
    steps = (theta's, phi's exponent) the over-relaxed step: theta[d,z] (R @ phi)[d,z]^theta's and
    phi[w,z] (R.T @ theta)[w,z]^phi's, normalised (exponent 1 is EM's own step: the normalisation
    absorbs n(d) and n(z))."""
    if steps is None:
        return normalise_rows(expected.n_dz), normalise_columns(with_word_counts(expected).n_wz)
    theta_step, phi_step = steps
    return (normalise_rows(_raised_rows(theta, expected.doc_factor, theta_step)),
            normalised_columns(np.ascontiguousarray(phi, dtype=np.float64), expected.word_factor, float(phi_step),
                               _PARAMETER_FLOOR))


def run_em(X: sp.csr_matrix | SparseCounts, theta: np.ndarray, phi: np.ndarray, max_iter: int, tol: float,
           fix_phi: bool = False, over_relaxed: bool = False) -> EMRun:
    """EM for theta (and phi unless fix_phi) on X from the given start.

    Plain EM (over_relaxed False): the history holds the log-likelihood of each E-step, i.e. of the
    parameters before each M-step; EM makes it non-decreasing. With fix_phi the M-step updates only
    theta (the fold-in of new documents, step 2 of IpLSI).

    over_relaxed: at most max_iter E-steps; stops when the kept log-likelihood changes by less than tol relative
    (`converged`). Each step after an E-step is over-relaxed (Salakhutdinov & Roweis 2003: EM's
    multiplicative update raised to a power, see `_m_step`; the first step of a run by
    _FIRST_*_STEP, later ones by _LATER_*_STEP) and kept only if the next E-step finds the
    log-likelihood not lower; otherwise EM's plain step is taken from the last kept point, which
    EM guarantees does not lower it. A plain step found lower (float32 rounding at convergence)
    ends the run. The last M-step is always the plain one, so the returned parameters are EM's
    from the last kept E-step.

    With fix_phi only theta is updated (the fold-in of new documents, step 2 of IpLSI): the
    documents are then independent and each keeps or turns down its own step, and stops on its own
    log-likelihood (`_run_em_fixed_phi`).
    """
    counts_x = X if isinstance(X, SparseCounts) else SparseCounts(X)
    if not over_relaxed:
        return _run_plain_em(counts_x, theta, phi, max_iter, tol, fix_phi)
    if fix_phi:
        return _run_em_fixed_phi(counts_x, theta, phi, max_iter, tol)
    expected = e_step(counts_x, theta, phi, need_word_counts=False)
    history = [expected.log_likelihood]
    n_e_steps, steps = 1, (_FIRST_THETA_STEP, _FIRST_PHI_STEP)
    while n_e_steps < max_iter and not converged(history, tol):
        theta_try, phi_try = _m_step(theta, phi, expected, steps)
        trial = e_step(counts_x, theta_try, phi_try, need_word_counts=False)
        n_e_steps += 1
        if trial.log_likelihood >= history[-1]:
            theta, phi, expected = theta_try, phi_try, trial
            history.append(trial.log_likelihood)
            steps = (_LATER_THETA_STEP, _LATER_PHI_STEP)
        elif steps is not None:
            steps = None
        else:
            break
    theta, phi = _m_step(theta, phi, with_word_counts(expected), None)
    return EMRun(theta, phi, history, expected, n_e_steps)


def _run_plain_em(counts_x: SparseCounts, theta: np.ndarray, phi: np.ndarray, max_iter: int, tol: float,
                  fix_phi: bool = False) -> EMRun:
    """EM without over-relaxation: every E-step recorded, the M-step EM's own."""
    history: list[float] = []
    counts = None
    for _ in range(max_iter):
        counts = e_step(counts_x, theta, phi, need_words=not fix_phi)
        history.append(counts.log_likelihood)
        theta = normalise_rows(counts.n_dz)
        if not fix_phi:
            phi = normalise_columns(counts.n_wz)
        if converged(history, tol):
            break
    return EMRun(theta, phi, history, counts, len(history))


def _run_em_fixed_phi(counts_x: SparseCounts, theta: np.ndarray, phi: np.ndarray, max_iter: int, tol: float
                      ) -> EMRun:
    """run_em(fix_phi=True). With phi fixed each document is its own EM problem: each takes its own
    over-relaxed step theta[d] * (R @ phi)[d]^step (step from _FOLD_IN_FIRST_STEP, times
    _FOLD_IN_STEP_GROWTH after each kept step, at most _FOLD_IN_MAX_STEP) and keeps it only if its
    own log-likelihood did not decrease; a document that turns its step down stays where it was
    and takes the plain EM step next. A document stops after max_iter E-steps, when a kept step
    changed its log-likelihood by at most tol relative (`converged`), or when its plain step is
    turned down (float32 rounding at convergence). history[i]: the sum over documents of each
    one's log-likelihood after i + 1 E-steps (its last one once it stopped), non-decreasing. The
    documents run one at a time, their rows of phi gathered once for all their E-steps
    (`keyplaces.topics.kernels.fold_in_documents`)."""
    X = counts_x.X
    floor = _FLOAT32_PARAMETER_FLOOR if counts_x.dtype == np.float32 else _PARAMETER_FLOOR
    theta, theta_c, ratio, r_phi, doc_histories = fold_in_documents(
        X.indptr, X.indices, counts_x.data, counts_x.cast(phi), np.ascontiguousarray(theta, dtype=np.float64),
        max_iter, tol, _FOLD_IN_FIRST_STEP, _FOLD_IN_STEP_GROWTH, _FOLD_IN_MAX_STEP, _q_floor(counts_x.dtype), floor)
    history = doc_histories.sum(axis=1).tolist()
    expected = ExpectedCounts(n_dz=theta * r_phi, n_wz=np.zeros((0, theta.shape[1])), log_likelihood=history[-1],
                              ratio=ratio, theta=theta_c, phi=phi, doc_factor=r_phi)
    return EMRun(normalise_rows(expected.n_dz), phi, history, expected, len(history))


def fold_in_words(X: sp.csr_matrix | SparseCounts, p_d_z: np.ndarray, p_z_w: np.ndarray, max_iter: int,
                  tol: float) -> tuple[np.ndarray, list[float], ExpectedCounts]:
    """EM for p(z|w) (n_words, K) of X's (n_docs, n_words) columns with p(d|z) (n_docs, K) fixed.

    Equations (9) and (11) of the paper: q(d,w) = sum_z p(d|z) p(z|w); the M-step sets
    p(z|w) to the row-normalised n(w,z). Returns (p_z_w, history, expected counts under the
    returned p_z_w): n_dz are the counts the new words add to the documents, n_wz the words' own.
    """
    counts_x = X if isinstance(X, SparseCounts) else SparseCounts(X)
    history: list[float] = []
    for _ in range(max_iter):
        counts = e_step(counts_x, p_d_z, p_z_w)
        history.append(counts.log_likelihood)
        p_z_w = normalise_rows(counts.n_wz)
        if converged(history, tol):
            break
    return p_z_w, history, e_step(counts_x, p_d_z, p_z_w)


def log_likelihood(X: sp.csr_matrix, theta: np.ndarray, phi: np.ndarray) -> float:
    """sum f(d,w) log sum_z theta[d,z] phi[w,z] over X's nonzeros."""
    return e_step(X, theta, phi, need_words=False).log_likelihood

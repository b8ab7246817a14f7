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

The E-step walks the documents: for document d it gathers the rows of phi of d's words once,
P_d = phi[words(d)] (n_d, K), and uses that block for both q(d, .) = P_d @ theta[d] and
(R @ phi)[d] = r_d @ P_d, two BLAS matrix-vector products on a block that stays in cache. R.T @ theta
is scipy's CSC product on R's transposed view (no transpose is built). The fold-in of new
documents with phi fixed (IpLSI's step 2) runs each document's whole EM on its gathered block
(`_fold_in_document`). Where the time goes at K=50, 10,000 words, a 500-document window of ~940
distinct words each (benchmarks/topics.py, one core, loaded machine): a window E-step ~16 ms, of
which the gathers ~4.3 (numpy's take copies a 200-byte row in ~9 ns), the two products ~4.5,
R.T @ theta ~4.1 (scipy's loop, ~8.7 ns per entry, linear in K).

Over-relaxed EM (`run_em(over_relaxed=True)`, IpLSI's default): EM's M-step sets theta[d,z]
proportional to theta[d,z] (R @ phi)[d,z] and phi[w,z] to phi[w,z] (R.T @ theta)[w,z]; raising
those factors to a power > 1 goes further along the same direction in log space (positive parameters stay positive, zeros stay zero). A step is kept
only when the next E-step finds the log-likelihood not lower, else EM's plain step is taken, so the
history never decreases and the extra cost is an E-step per turned-down step.

Precision: a SparseCounts carries the dtype its products run in (float64 by default; the models use
float32, which halves the memory traffic of the gathers and sparse products that bound an E-step).
The parameters, the expected counts the E-step returns and the M-step's normalisation stay float64,
and the log-likelihood is summed in float64 (its logarithms taken in the products' precision), so
rounding in float32 products perturbs each q(d,w) by ~1e-7 relative and the window's
log-likelihood by ~0.02 nats in ~6e6 (measured), far below EM's increments.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp

# Floor on q(d, w): a word a model gives exactly zero probability would otherwise make log(0).
_Q_FLOOR = 1e-300
# float32 products: parameters below this count as 0 (a product of two stays a normal float32),
# and q(d, w) is floored higher so that f(d, w) / q(d, w) cannot overflow.
_FLOAT32_PARAMETER_FLOOR = 1e-18
_FLOAT32_Q_FLOOR = 1e-30
# Parameters below this are 0: any product of two others stays a normal float (see _flush_tiny).
_PARAMETER_FLOOR = 1e-100
# Below this many entries per row on average, the per-row loop's Python overhead outweighs the
# gathers it saves: the E-step then gathers in vectorised chunks instead.
_MIN_ROW_NNZ_FOR_LOOP = 24
# Largest phi[X.indices] (entries) a fixed-phi EM keeps gathered across its iterations (32 MB).
_MAX_CACHED_ENTRIES = 1 << 22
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
    the E-step was run with. ratio: (nnz,) f(d,w) / q(d,w) on X's entries, theta: (n_docs, K) and
    phi: (n_words, K) those parameters (theta in the products' precision), kept so that the word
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


def row_index(X: sp.csr_matrix) -> np.ndarray:
    """(nnz,) int64 document index of each stored entry of CSR X."""
    return np.repeat(np.arange(X.shape[0], dtype=np.int64), np.diff(X.indptr))


class SparseCounts:
    """A CSR count matrix with what every E-step on it needs, computed once per matrix.

    X: (n_docs, n_words) CSR float64 with sorted indices. dtype: float64 or float32, the precision
    of the E-step's products; data: (nnz,) X.data in that dtype. bounds: the row pointer as Python
    ints; row_words: one (n_d,) view of X.indices per row; rows: (nnz,) row of each entry (only for
    matrices of short rows, which take the vectorised path); the scratch buffers of the E-step.
    """

    def __init__(self, X: sp.csr_matrix, dtype=np.float64):
        self.X = X
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.dtype(np.float64), np.dtype(np.float32)):
            raise ValueError(f"E-step precision must be float64 or float32, got {self.dtype}")
        self.data = X.data.astype(self.dtype, copy=False)
        self.row_lengths = np.diff(X.indptr)
        self.use_row_loop = X.nnz >= _MIN_ROW_NNZ_FOR_LOOP * max(X.shape[0], 1)
        if self.use_row_loop:
            self.bounds = X.indptr.tolist()
            indices, bounds = X.indices, self.bounds
            self.row_words = [indices[bounds[d]:bounds[d + 1]] for d in range(X.shape[0])]  # np.split is slower
            self.nonempty_rows = np.flatnonzero(self.row_lengths).tolist()
            self.rows = None
        else:
            self.rows = row_index(X)
        self._block = np.empty((0, 0))

    def block_buffer(self, n_topics: int) -> np.ndarray:
        """(max row length, n_topics) scratch in self.dtype for the gathered rows of phi."""
        longest = int(self.row_lengths.max()) if self.row_lengths.size else 0
        if self._block.shape != (longest, n_topics) or self._block.dtype != self.dtype:
            self._block = np.empty((longest, n_topics), self.dtype)
        return self._block

    def cast(self, values: np.ndarray) -> np.ndarray:
        """values in the precision of the products (no copy when they already are); cast to
        float32, entries below `_FLOAT32_PARAMETER_FLOOR` become 0 (no subnormal products)."""
        if values.dtype == self.dtype:
            return values
        out = values.astype(self.dtype)
        if self.dtype == np.float32:
            np.multiply(out, out >= _FLOAT32_PARAMETER_FLOOR, out=out)
        return out

    def ratio_matrix(self, ratio: np.ndarray) -> sp.csr_matrix:
        """R: the (n_docs, n_words) CSR matrix of `ratio` (nnz,) on X's structure."""
        return sp.csr_matrix((ratio, self.X.indices, self.X.indptr), shape=self.X.shape)


def _q_floor(dtype: np.dtype) -> float:
    """The floor on q(d, w) of products in `dtype`."""
    return _FLOAT32_Q_FLOOR if dtype == np.float32 else _Q_FLOOR


def _log_likelihood(weights: np.ndarray, q: np.ndarray) -> float:
    """sum weights * log(q): the logarithms and products in q's precision (float32 ones are
    accurate to ~1e-7 relative, i.e. ~1e-6 nats per entry), the sum in float64."""
    terms = np.log(q)
    np.multiply(terms, weights, out=terms)
    return float(terms.sum(dtype=np.float64))


def _row_loop(counts: SparseCounts, theta: np.ndarray, phi: np.ndarray, weights: np.ndarray,
              gathered: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q (nnz,), ratio (nnz,), R @ phi (n_docs, K)) one document at a time (see the module doc).

    theta, phi, weights in counts.dtype, as are the results. gathered: (nnz, K) phi[X.indices]
    when phi is fixed across calls (cached by the caller), else None and each document's rows of
    phi are gathered into a scratch block. q is floored at `_q_floor` only in the documents that
    need it, after the fact: a check over all of q costs less than a floor per document.
    """
    X = counts.X
    q = np.empty(X.nnz, counts.dtype)
    ratio = np.empty(X.nnz, counts.dtype)
    r_phi = np.zeros((X.shape[0], theta.shape[1]), counts.dtype)
    with np.errstate(divide="ignore", invalid="ignore"):  # a q of 0 is redone below
        _documents_e_step(counts, theta, phi, weights, gathered, counts.nonempty_rows, None, q, ratio, r_phi)
    q_floor = _q_floor(counts.dtype)
    if q.size and q.min() < q_floor:  # rare: no q(d, w) of benchmarks/topics.py's streams is
        below = np.flatnonzero(q < q_floor)
        docs = np.unique(np.searchsorted(X.indptr, below, side="right") - 1).tolist()
        _documents_e_step(counts, theta, phi, weights, gathered, docs, q_floor, q, ratio, r_phi)
    return q, ratio, r_phi


def _documents_e_step(counts: SparseCounts, theta: np.ndarray, phi: np.ndarray, weights: np.ndarray,
                      gathered: np.ndarray | None, docs: list[int], q_floor: float | None,
                      q: np.ndarray, ratio: np.ndarray, r_phi: np.ndarray) -> None:
    """`_row_loop`'s loop: q, ratio and R @ phi of the documents `docs` written into the three
    arrays, q floored at q_floor unless it is None."""
    buffer = counts.block_buffer(theta.shape[1]) if gathered is None else None
    bounds, row_words = counts.bounds, counts.row_words
    take, dot, maximum, divide = phi.take, np.dot, np.maximum, np.divide
    for d in docs:
        start, stop = bounds[d], bounds[d + 1]
        if gathered is None:
            block = buffer[: stop - start]
            take(row_words[d], axis=0, out=block, mode="clip")  # "raise" would buffer `out`
        else:
            block = gathered[start:stop]
        q_d = q[start:stop]
        r_d = ratio[start:stop]
        dot(block, theta[d], out=q_d)
        if q_floor is not None:
            maximum(q_d, q_floor, out=q_d)
        divide(weights[start:stop], q_d, out=r_d)
        dot(r_d, block, out=r_phi[d])


def _pairwise_dot(theta: np.ndarray, phi: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """(nnz,) q = sum_z theta[rows, z] phi[cols, z], in chunks that stay in cache."""
    q = np.empty(rows.size, theta.dtype)
    chunk = max(512, 65536 // max(theta.shape[1], 1))
    for start in range(0, rows.size, chunk):
        stop = start + chunk
        np.einsum("ij,ij->i", theta[rows[start:stop]], phi[cols[start:stop]], out=q[start:stop])
    return q


def _vectorised(counts: SparseCounts, theta: np.ndarray, phi: np.ndarray, weights: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The same triple as `_row_loop` for matrices of many short rows."""
    q = _pairwise_dot(theta, phi, counts.rows, counts.X.indices)
    np.maximum(q, _q_floor(q.dtype), out=q)
    ratio = weights / q
    return q, ratio, counts.ratio_matrix(ratio) @ phi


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
    weights_c = counts.data if weights is None else counts.cast(weights)
    kernel = _row_loop if counts.use_row_loop else _vectorised
    theta_c = counts.cast(theta)
    q, ratio, r_phi = kernel(counts, theta_c, counts.cast(phi), weights_c)
    log_likelihood = _log_likelihood(weights_c, q)
    n_dz = theta * r_phi
    if need_words:
        r_theta = counts.ratio_matrix(ratio).T @ theta_c
        n_wz = phi * r_theta if need_word_counts else None
    else:
        r_theta = None
        n_wz = np.zeros((0, theta.shape[1]))
    return ExpectedCounts(n_dz=n_dz, n_wz=n_wz, log_likelihood=log_likelihood, ratio=ratio, theta=theta_c, phi=phi,
                          doc_factor=r_phi, word_factor=r_theta)


def with_word_counts(expected: ExpectedCounts) -> ExpectedCounts:
    """`expected` with n_wz = phi * word_factor formed if the E-step left it out (in place)."""
    if expected.n_wz is None:
        expected.n_wz = expected.phi * expected.word_factor
    return expected


def word_counts(X: sp.csr_matrix, expected: ExpectedCounts, start: int = 0, stop: int | None = None) -> np.ndarray:
    """(n_words, K) float64 n(w,z) of the documents start:stop of X, from an E-step `expected` that
    ran on X (its ratio, theta and phi): phi * (R[start:stop].T @ theta[start:stop]), no new E-step."""
    stop = X.shape[0] if stop is None else stop
    first, last = X.indptr[start], X.indptr[stop]
    R = sp.csr_matrix((expected.ratio[first:last], X.indices[first:last], X.indptr[start:stop + 1] - first),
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
    return _flush_tiny(rescale_columns(counts, overwrite))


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


def _raised(values: np.ndarray, factor: np.ndarray, step, axis: int) -> np.ndarray:
    """values * factor**step in float64 (a new array): EM's multiplicative update raised to `step`,
    up to a positive scale per slice along `axis` (the normalisation that follows absorbs it). The
    factor is divided by its largest value per slice first, so no power overflows."""
    largest = factor.max(axis=axis, keepdims=True)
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
    return (normalise_rows(_raised(theta, expected.doc_factor, theta_step, 1)),
            normalise_columns(_raised(phi, expected.word_factor, phi_step, 0), overwrite=True))


def run_em(X: sp.csr_matrix | SparseCounts, theta: np.ndarray, phi: np.ndarray, max_iter: int, tol: float,
           fix_phi: bool = False, over_relaxed: bool = False) -> EMRun:
    """EM for theta (and phi unless fix_phi) on X from the given start.

    Plain EM (over_relaxed False): the history holds the log-likelihood of each E-step, i.e. of the
    parameters before each M-step; EM makes it non-decreasing. With fix_phi the M-step updates only
    theta (the fold-in of new documents, step 2 of IpLSI); phi's rows of X's words are then
    gathered once for all iterations when they fit in `_MAX_CACHED_ENTRIES`.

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
    if fix_phi and counts_x.use_row_loop and counts_x.X.nnz * phi.shape[1] <= _MAX_CACHED_ENTRIES:
        return _run_em_cached_phi(counts_x, theta, phi, max_iter, tol)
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


def _run_em_cached_phi(counts_x: SparseCounts, theta: np.ndarray, phi: np.ndarray, max_iter: int, tol: float
                       ) -> EMRun:
    """run_em(fix_phi=True) with phi[X.indices] gathered once: the same iterates, fewer gathers."""
    X = counts_x.X
    phi_c = counts_x.cast(phi)
    gathered = phi_c.take(X.indices, axis=0)
    history: list[float] = []
    counts = None
    for _ in range(max_iter):
        theta_c = counts_x.cast(theta)
        q, ratio, r_phi = _row_loop(counts_x, theta_c, phi_c, counts_x.data, gathered)
        counts = ExpectedCounts(n_dz=theta * r_phi, n_wz=np.zeros((0, theta.shape[1])),
                                log_likelihood=_log_likelihood(counts_x.data, q), ratio=ratio, theta=theta_c, phi=phi)
        history.append(counts.log_likelihood)
        theta = normalise_rows(counts.n_dz)
        if converged(history, tol):
            break
    return EMRun(theta, phi, history, counts, len(history))


def _doc_log_likelihoods(counts: SparseCounts, weights: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(n_docs,) float64 sum_w f(d,w) log q(d,w) of each document (0 for an empty one); weights
    and q in one precision, the logarithms and products in it as in `_log_likelihood`."""
    terms = np.log(q)
    np.multiply(terms, weights, out=terms)
    out = np.zeros(counts.X.shape[0])
    nonempty = counts.row_lengths > 0
    if terms.size:
        out[nonempty] = np.add.reduceat(terms, counts.X.indptr[:-1][nonempty], dtype=np.float64)
    return out


def _document_converged(previous, current, tol: float):
    """A document's stopping rule: its log-likelihood changed by at most tol relative (`converged`);
    previous, current: floats, or (n_docs,) arrays for one answer per document."""
    return np.abs(current - previous) <= tol * np.maximum(np.abs(current), 1.0)


def _run_em_fixed_phi(counts_x: SparseCounts, theta: np.ndarray, phi: np.ndarray, max_iter: int, tol: float
                      ) -> EMRun:
    """run_em(fix_phi=True). With phi fixed each document is its own EM problem: each takes its own
    over-relaxed step theta[d] * (R @ phi)[d]^step (step from _FOLD_IN_FIRST_STEP, times
    _FOLD_IN_STEP_GROWTH after each kept step, at most _FOLD_IN_MAX_STEP) and keeps it only if its
    own log-likelihood did not decrease; a document that turns its step down stays where it was
    and takes the plain EM step next. A document stops after max_iter E-steps, when a kept step
    changed its log-likelihood by at most tol relative, or when its plain step is turned down
    (float32 rounding at convergence). history[i]: the sum over documents of each one's
    log-likelihood after i + 1 E-steps (its last one once it stopped), non-decreasing.

    Long documents (the row loop's path) are run one at a time, their rows of phi gathered once
    and in cache for all their E-steps (`_fold_in_document`); short ones all together."""
    if counts_x.use_row_loop:
        theta, theta_c, ratio, r_phi, doc_histories = _fold_in_documents(counts_x, theta, counts_x.cast(phi),
                                                                          max_iter, tol)
    else:
        theta, theta_c, ratio, r_phi, doc_histories = _fold_in_short_documents(counts_x, theta, phi, max_iter, tol)
    history = doc_histories.sum(axis=1).tolist()
    expected = ExpectedCounts(n_dz=theta * r_phi, n_wz=np.zeros((0, theta.shape[1])), log_likelihood=history[-1],
                              ratio=ratio, theta=theta_c, phi=phi, doc_factor=r_phi)
    return EMRun(normalise_rows(expected.n_dz), phi, history, expected, len(history))


def _fold_in_documents(counts_x: SparseCounts, theta: np.ndarray, phi_c: np.ndarray, max_iter: int, tol: float):
    """`_run_em_fixed_phi` one document at a time. theta: (n_docs, K) float64 start; phi_c:
    (n_words, K) in counts_x.dtype. Returns (theta (n_docs, K) float64, theta_c (n_docs, K), ratio
    (nnz,), R @ phi (n_docs, K)) of each document's last kept E-step (the last three in
    counts_x.dtype) and (E-steps, n_docs) float64 log-likelihoods, each document's after each
    E-step (its last one repeated once it stopped; 0 for an empty document)."""
    X = counts_x.X
    n_docs = X.shape[0]
    theta = theta.copy()
    theta_c = counts_x.cast(theta)
    ratio = np.empty(X.nnz, counts_x.dtype)
    r_phi = np.zeros(theta.shape, counts_x.dtype)
    block_buffer = counts_x.block_buffer(theta.shape[1])
    histories = np.zeros((max_iter, n_docs))
    n_e_steps = 1
    for d in counts_x.nonempty_rows:
        start, stop = counts_x.bounds[d], counts_x.bounds[d + 1]
        block = block_buffer[: stop - start]
        phi_c.take(counts_x.row_words[d], axis=0, out=block, mode="clip")
        kept_state, doc_history = _fold_in_document(block, counts_x.data[start:stop], theta[d], max_iter, tol)
        theta[d], theta_c[d], ratio[start:stop], r_phi[d] = kept_state
        histories[: len(doc_history), d] = doc_history
        histories[len(doc_history):, d] = doc_history[-1]
        n_e_steps = max(n_e_steps, len(doc_history))
    return theta, theta_c, ratio, r_phi, histories[:n_e_steps]


def _document_e_step(block: np.ndarray, weights: np.ndarray, theta: np.ndarray, q_floor: float):
    """One document's E-step with its rows of phi gathered: block (n_d, K), weights (n_d,) and
    theta (K,) float64. Returns ((theta, theta_c (K,), ratio (n_d,), R @ phi (K,)), log-likelihood);
    theta_c, ratio and R @ phi in block's precision."""
    theta_c = _cast_vector(theta, block.dtype)
    q = block @ theta_c
    np.maximum(q, q_floor, out=q)
    ratio = weights / q
    log_likelihood = float(np.dot(weights, np.log(q)))  # a float32 sum over one document: ~1e-3 nats
    return (theta, theta_c, ratio, ratio @ block), log_likelihood


def _fold_in_document(block: np.ndarray, weights: np.ndarray, theta: np.ndarray, max_iter: int, tol: float):
    """Over-relaxed EM for one document's p(z|d) with phi fixed (see `_run_em_fixed_phi`). block:
    (n_d, K) its rows of phi; weights: (n_d,) its counts, both in the E-step's precision; theta:
    (K,) float64 start. Returns (the kept E-step's (theta, theta_c, ratio, R @ phi), log-likelihood
    after each E-step)."""
    q_floor = _q_floor(block.dtype)
    kept, log_likelihood = _document_e_step(block, weights, theta, q_floor)
    history = [log_likelihood]
    step = _FOLD_IN_FIRST_STEP
    while len(history) < max_iter:
        trial, trial_log_likelihood = _document_e_step(block, weights, _relaxed_theta(kept[0], kept[3], step),
                                                       q_floor)
        if trial_log_likelihood >= log_likelihood:
            done = _document_converged(log_likelihood, trial_log_likelihood, tol)
            kept, log_likelihood = trial, trial_log_likelihood
            step = min(step * _FOLD_IN_STEP_GROWTH, _FOLD_IN_MAX_STEP)
        else:
            done, step = step == 1.0, 1.0
        history.append(log_likelihood)
        if done:
            break
    return kept, history


def _cast_vector(values: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """A (K,) float64 vector of parameters for one document's products: a copy in dtype, entries
    below `_FLOAT32_PARAMETER_FLOOR` (float32) or `_PARAMETER_FLOOR` (float64) set to 0, so that
    no product is subnormal."""
    out = values.astype(dtype)
    out[out < (_FLOAT32_PARAMETER_FLOOR if dtype == np.float32 else _PARAMETER_FLOOR)] = 0.0
    return out


def _relaxed_theta(theta: np.ndarray, factor: np.ndarray, step: float) -> np.ndarray:
    """One document's over-relaxed update: (K,) float64 theta * factor^step normalised, the
    arithmetic of `_raised` and `normalise_rows` on one row without the flush of tiny entries
    (the E-step's float32 cast drops them, and the returned p(z|d) is flushed)."""
    largest = factor.max()
    out = np.divide(factor, largest if largest > 0 else 1.0, dtype=np.float64)
    np.power(out, step, out=out)
    out *= theta
    total = out.sum()
    if total > 0:
        out /= total
    else:
        out[:] = 1.0 / out.size
    return out


def _fold_in_short_documents(counts_x: SparseCounts, theta: np.ndarray, phi: np.ndarray, max_iter: int,
                             tol: float):
    """`_fold_in_documents` for a matrix of short rows: every E-step over all documents at once
    (vectorised), a document that stopped keeping its state."""
    X = counts_x.X
    phi_c = counts_x.cast(phi)

    def kernel(theta_now: np.ndarray):
        theta_c = counts_x.cast(theta_now)
        q, ratio, r_phi = _vectorised(counts_x, theta_c, phi_c, counts_x.data)
        return theta_c, q, ratio, r_phi, _doc_log_likelihoods(counts_x, counts_x.data, q)

    theta = theta.copy()
    theta_c, q, ratio, r_phi, doc_ll = kernel(theta)
    histories = [doc_ll.copy()]
    steps = np.full(X.shape[0], _FOLD_IN_FIRST_STEP)
    active = counts_x.row_lengths > 0
    while len(histories) < max_iter and active.any():
        theta_try = normalise_rows(_raised(theta, r_phi, steps[:, None], 1))
        theta_c_try, _, ratio_try, r_phi_try, doc_ll_try = kernel(theta_try)
        kept = active & (doc_ll_try >= doc_ll)
        active &= ~((kept & _document_converged(doc_ll, doc_ll_try, tol)) | (~kept & (steps == 1.0)))
        theta[kept], theta_c[kept], r_phi[kept], doc_ll[kept] = (
            theta_try[kept], theta_c_try[kept], r_phi_try[kept], doc_ll_try[kept])
        kept_entries = np.repeat(kept, counts_x.row_lengths)
        ratio[kept_entries] = ratio_try[kept_entries]
        steps = np.where(kept, np.minimum(steps * _FOLD_IN_STEP_GROWTH, _FOLD_IN_MAX_STEP), 1.0)
        histories.append(doc_ll.copy())
    return theta, theta_c, ratio, r_phi, np.array(histories)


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

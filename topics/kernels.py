"""Compiled loops of sparse pLSI (numba), for `keyplaces.topics.em`: the E-step, step 2's per-document
EM, the p(w|z) M-step's normalisation and a sliding window's by-word order.

numpy can only run an E-step as separate passes over all of X's entries (gather the rows of
p(w|z), the products, the sparse transpose product), each one streaming nnz x K values through
memory. These loops make one pass: for each entry they form q(d,w), f(d,w) / q(d,w) and both
expected-count factors while the two rows involved are in registers.

`e_step_by_word` walks X word by word (CSC order): the word's row of phi and of R.T @ theta stay
in cache for all the documents holding it, and the rows of theta and R @ phi it touches (a
window's documents: 500 x K) fit in the core's cache. Walked document by document, every entry
would instead fetch a row of phi and of R.T @ theta from a 10,000 x K array.

Arithmetic is in the arrays' precision (float32 or float64); sums over topics may be reordered
(SIMD lanes, fused multiply-adds).
"""

from __future__ import annotations

import numba
import numpy as np

_COMPILE = dict(cache=True, nogil=True, boundscheck=False, error_model="numpy", fastmath=True)


def e_step_by_word(colptr, rows, weights, theta, phi, q_floor, need_words):
    """One E-step over X's entries in CSC order: colptr (n_words + 1,), rows (nnz,) the document of
    each entry, weights (nnz,) its count; theta (n_docs, K) and phi (n_words, K) in one precision,
    q_floor a float. Returns (q (nnz,), ratio (nnz,) weights / q, R @ phi (n_docs, K),
    R.T @ theta (n_words, K), or (0, K) without need_words), q floored at q_floor, all in CSC
    order and in the parameters' precision."""
    q = np.empty(rows.size, phi.dtype)
    ratio = np.empty(rows.size, phi.dtype)
    r_phi = np.zeros((theta.shape[0], phi.shape[1]), phi.dtype)
    floor = phi.dtype.type(q_floor)
    if need_words:
        r_theta = np.zeros(phi.shape, phi.dtype)
        _e_step_with_words(colptr, rows, weights, theta, phi, floor, q, ratio, r_phi, r_theta)
    else:
        r_theta = np.zeros((0, phi.shape[1]), phi.dtype)
        _e_step_documents(colptr, rows, weights, theta, phi, floor, q, ratio, r_phi)
    return q, ratio, r_phi, r_theta


@numba.njit(**_COMPILE)
def _e_step_with_words(colptr, rows, weights, theta, phi, q_floor, q, ratio, r_phi, r_theta):
    # Two documents of a word at a time: their dot products overlap, and the word's row of
    # R.T @ theta is read and written once for both (17 % faster than one at a time at K=50).
    n_words, n_topics = phi.shape
    for w in range(n_words):
        e, end = colptr[w], colptr[w + 1]
        while e + 1 < end:
            d0, d1 = rows[e], rows[e + 1]
            s0 = theta[d0, 0] * phi[w, 0]
            s1 = theta[d1, 0] * phi[w, 0]
            for z in range(1, n_topics):
                s0 += theta[d0, z] * phi[w, z]
                s1 += theta[d1, z] * phi[w, z]
            s0, s1 = max(s0, q_floor), max(s1, q_floor)
            r0, r1 = weights[e] / s0, weights[e + 1] / s1
            q[e], q[e + 1], ratio[e], ratio[e + 1] = s0, s1, r0, r1
            for z in range(n_topics):
                r_phi[d0, z] += r0 * phi[w, z]
                r_phi[d1, z] += r1 * phi[w, z]
                r_theta[w, z] += r0 * theta[d0, z] + r1 * theta[d1, z]
            e += 2
        if e < end:
            d = rows[e]
            q[e], ratio[e] = _q_and_ratio(theta, phi, d, w, weights[e], q_floor)
            for z in range(n_topics):
                r_phi[d, z] += ratio[e] * phi[w, z]
                r_theta[w, z] += ratio[e] * theta[d, z]


@numba.njit(**_COMPILE)
def _e_step_documents(colptr, rows, weights, theta, phi, q_floor, q, ratio, r_phi):
    n_words, n_topics = phi.shape
    for w in range(n_words):
        for e in range(colptr[w], colptr[w + 1]):
            d = rows[e]
            q[e], ratio[e] = _q_and_ratio(theta, phi, d, w, weights[e], q_floor)
            for z in range(n_topics):
                r_phi[d, z] += ratio[e] * phi[w, z]


@numba.njit(**_COMPILE)
def _q_and_ratio(theta, phi, d, w, weight, q_floor):
    """(q(d,w) floored at q_floor, weight / q(d,w)) of one entry."""
    s = theta[d, 0] * phi[w, 0]
    for z in range(1, theta.shape[1]):
        s += theta[d, z] * phi[w, z]
    s = max(s, q_floor)
    return s, weight / s


@numba.njit(**_COMPILE)
def merged_by_word(colptr, rows, position, data, n_rows, n_removed, n_words, batch_indptr, batch_indices,
                   batch_data):
    """The CSC order of [X[n_removed:]; B] from X's (CSC structure colptr, rows; position: the CSR
    index of each entry; data: its count), X having n_rows rows, and B's CSR arrays (its columns
    X's first and new ones, n_words in all). Returns (colptr, rows, position, data) of the stacked
    matrix, as `SparseCounts.by_word` lists them (rows ascending within a column)."""
    n_old_words = colptr.size - 1
    kept_start = np.empty(n_old_words, np.int64)
    new_colptr = np.zeros(n_words + 1, np.int64)
    n_removed_entries = 0
    for w in range(n_old_words):
        e = colptr[w]
        while e < colptr[w + 1] and rows[e] < n_removed:
            e += 1
        kept_start[w] = e
        n_removed_entries += e - colptr[w]
        new_colptr[w + 1] = colptr[w + 1] - e
    for e in range(batch_indices.size):
        new_colptr[batch_indices[e] + 1] += 1
    for w in range(n_words):
        new_colptr[w + 1] += new_colptr[w]
    nnz = new_colptr[n_words]
    new_rows = np.empty(nnz, rows.dtype)
    new_position = np.empty(nnz, position.dtype)
    new_data = np.empty(nnz, data.dtype)
    fill = new_colptr[:n_words].copy()
    for w in range(n_old_words):
        k = fill[w]
        for e in range(kept_start[w], colptr[w + 1]):
            new_rows[k] = rows[e] - n_removed
            new_position[k] = position[e] - n_removed_entries
            new_data[k] = data[e]
            k += 1
        fill[w] = k
    n_kept_entries = rows.size - n_removed_entries
    first_batch_row = n_rows - n_removed
    for r in range(batch_indptr.size - 1):
        for e in range(batch_indptr[r], batch_indptr[r + 1]):
            w = batch_indices[e]
            k = fill[w]
            fill[w] = k + 1
            new_rows[k] = first_batch_row + r
            new_position[k] = n_kept_entries + e - batch_indptr[0]
            new_data[k] = batch_data[e]
    return new_colptr, new_rows, new_position, new_data


@numba.njit(**_COMPILE)
def fold_in_documents(indptr, indices, weights, phi, theta, max_iter, tol, first_step, step_growth, max_step,
                      q_floor, parameter_floor):
    """Over-relaxed EM for each document's p(z|d) with phi fixed (IpLSI's step 2; see
    `keyplaces.topics.em._run_em_fixed_phi` for the rule). X in CSR (indptr, indices, weights in
    phi's precision); phi (n_words, K); theta (n_docs, K) float64 start; q_floor and
    parameter_floor floats (a parameter below the latter is 0 in the products). Each document's
    rows of phi are gathered once for all its E-steps. Returns (theta (n_docs, K) float64,
    theta_c (n_docs, K), ratio (nnz,), R @ phi (n_docs, K)) of each document's last kept E-step
    (the last three in phi's precision; an empty document keeps its start and zero factors),
    and (E-steps, n_docs) float64 log-likelihoods, each document's after each E-step (its last
    one repeated once it stopped; 0 for an empty document)."""
    n_docs, n_topics = theta.shape
    dtype = phi.dtype
    floor = dtype.type(q_floor)
    theta_out = theta.copy()
    theta_c = np.zeros((n_docs, n_topics), dtype)
    ratio = np.zeros(indices.size, dtype)
    r_phi = np.zeros((n_docs, n_topics), dtype)
    histories = np.zeros((max(max_iter, 1), n_docs))
    longest = 0
    for d in range(n_docs):
        longest = max(longest, indptr[d + 1] - indptr[d])
    block = np.empty((n_topics, longest), dtype)  # topic-major: both products run along the words
    q = np.empty(longest, dtype)
    trial_theta = np.empty(n_topics)
    trial_theta_c = np.empty(n_topics, dtype)
    trial_ratio = np.empty(longest, dtype)
    trial_r_phi = np.empty(n_topics, dtype)
    n_e_steps = 1
    for d in range(n_docs):
        start, stop = indptr[d], indptr[d + 1]
        n = stop - start
        _cast(theta_out[d], parameter_floor, theta_c[d])
        if n == 0:
            continue
        for i in range(n):
            w = indices[start + i]
            for z in range(n_topics):
                block[z, i] = phi[w, z]
        w_d = weights[start:stop]
        log_likelihood = _document_e_step(block, n, w_d, theta_c[d], floor, q, ratio[start:stop], r_phi[d])
        histories[0, d] = log_likelihood
        n_history = 1
        step = first_step
        while n_history < max_iter:
            _relaxed(theta_out[d], r_phi[d], step, trial_theta)
            _cast(trial_theta, parameter_floor, trial_theta_c)
            trial = _document_e_step(block, n, w_d, trial_theta_c, floor, q, trial_ratio, trial_r_phi)
            if trial >= log_likelihood:
                done = abs(trial - log_likelihood) <= tol * max(abs(trial), 1.0)
                theta_out[d] = trial_theta
                theta_c[d] = trial_theta_c
                ratio[start:stop] = trial_ratio[:n]
                r_phi[d] = trial_r_phi
                log_likelihood = trial
                step = min(step * step_growth, max_step)
            else:
                done = step == 1.0
                step = 1.0
            histories[n_history, d] = log_likelihood
            n_history += 1
            if done:
                break
        histories[n_history:, d] = log_likelihood
        n_e_steps = max(n_e_steps, n_history)
    return theta_out, theta_c, ratio, r_phi, histories[:n_e_steps]


@numba.njit(**_COMPILE)
def _cast(theta, parameter_floor, out):
    """theta (K,) float64 into out in the products' precision, entries below parameter_floor 0."""
    for z in range(theta.size):
        out[z] = theta[z] if theta[z] >= parameter_floor else 0.0


@numba.njit(**_COMPILE)
def _document_e_step(block, n, weights, theta_c, q_floor, q, ratio, r_phi):
    """One document's E-step on its gathered rows of phi, topic-major (block[:, :n]): ratio (n,)
    and R @ phi (K,) written, q (n,) scratch; returns its log-likelihood sum f log q (float64)."""
    n_topics = theta_c.size
    q[:n] = 0.0
    for z in range(n_topics):
        t = theta_c[z]
        if t != 0.0:
            for i in range(n):
                q[i] += block[z, i] * t
    log_likelihood = 0.0
    for i in range(n):
        s = max(q[i], q_floor)
        ratio[i] = weights[i] / s
        log_likelihood += weights[i] * np.log(np.float64(s))
    for z in range(n_topics):
        total = block[z, 0] * ratio[0]
        for i in range(1, n):
            total += block[z, i] * ratio[i]
        r_phi[z] = total
    return log_likelihood


@numba.njit(**_COMPILE)
def _relaxed(theta, factor, step, out):
    """One document's over-relaxed update into out: theta * (factor / max factor)^step, normalised
    (uniform if nothing is left)."""
    largest = 0.0
    for z in range(factor.size):
        largest = max(largest, np.float64(factor[z]))
    if largest <= 0.0:
        largest = 1.0
    total = 0.0
    for z in range(factor.size):
        out[z] = theta[z] * (np.float64(factor[z]) / largest) ** step
        total += out[z]
    if total > 0.0:
        for z in range(factor.size):
            out[z] /= total
    else:
        for z in range(factor.size):
            out[z] = 1.0 / factor.size



@numba.njit(**_COMPILE)
def rows_word_factor(colptr, rows, ratio, theta, start, stop):
    """(R[start:stop].T @ theta[start:stop]) (n_words, K) from an E-step's ratio (nnz,) in CSC
    order (colptr, rows, documents ascending within a word), in theta's precision."""
    n_words = colptr.size - 1
    out = np.zeros((n_words, theta.shape[1]), theta.dtype)
    for w in range(n_words):
        for e in range(colptr[w], colptr[w + 1]):
            d = rows[e]
            if d >= stop:
                break
            if d >= start:
                r = ratio[e]
                for z in range(theta.shape[1]):
                    out[w, z] += r * theta[d, z]
    return out


@numba.njit(**_COMPILE)
def normalised_columns(phi, factor, step, parameter_floor):
    """The over-relaxed M-step for p(w|z): phi * factor^step per entry (factor divided by its
    column's largest value first, so no power overflows), columns scaled to sum to 1 (an all-zero
    column stays zero), entries below parameter_floor 0. phi (n_words, K) float64, factor
    (n_words, K) R.T @ theta; returns a new (n_words, K) float64 array. Half-integer steps are
    formed by products and a square root (no general power)."""
    n_words, n_topics = phi.shape
    largest = np.zeros(n_topics)
    for w in range(n_words):
        for z in range(n_topics):
            largest[z] = max(largest[z], np.float64(factor[w, z]))
    for z in range(n_topics):
        largest[z] = 1.0 / largest[z] if largest[z] > 0.0 else 1.0
    whole = int(step)
    half = step - whole == 0.5
    general = not (half or step == whole) or whole > 8
    out = np.empty((n_words, n_topics))
    for w in range(n_words):
        for z in range(n_topics):
            y = np.float64(factor[w, z]) * largest[z]
            if general:
                p = y ** step
            else:
                p = np.sqrt(y) if half else 1.0
                for _ in range(whole):
                    p *= y
            out[w, z] = phi[w, z] * p
    normalise_columns_into(out, parameter_floor, out)
    return out


@numba.njit(**_COMPILE)
def normalise_columns_into(values, parameter_floor, out):
    """out = values with each column scaled to sum to 1 (an all-zero column stays zero), entries
    below parameter_floor 0; values (n, K) non-negative float64, out may be values itself."""
    n_rows, n_columns = values.shape
    scale = np.zeros(n_columns)
    for i in range(n_rows):
        for z in range(n_columns):
            scale[z] += values[i, z]
    for z in range(n_columns):
        scale[z] = 1.0 / scale[z] if scale[z] > 0.0 else 0.0
    for i in range(n_rows):
        for z in range(n_columns):
            v = values[i, z] * scale[z]
            out[i, z] = v if v >= parameter_floor else 0.0

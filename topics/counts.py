"""Validation and reshaping of sparse documents x words count matrices."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from keyplaces.topics.errors import TopicInputError


def as_counts(X, what: str = "documents") -> sp.csr_matrix:
    """X (n_docs, n_words), sparse or dense, as canonical CSR float64 with non-negative finite counts.

    Raises TopicInputError naming `what` when X is not 2-D, holds negative or non-finite values.
    """
    if sp.issparse(X):
        out = sp.csr_matrix(X, dtype=np.float64, copy=True)
    else:
        array = np.asarray(X, dtype=np.float64)
        if array.ndim != 2:
            raise TopicInputError(f"{what}: expected a 2-D documents x words count matrix, got shape {array.shape}")
        out = sp.csr_matrix(array)
    if out.ndim != 2:
        raise TopicInputError(f"{what}: expected a 2-D documents x words count matrix, got shape {out.shape}")
    if out.nnz and (not np.all(np.isfinite(out.data)) or out.data.min() < 0):
        raise TopicInputError(f"{what}: counts must be finite and non-negative "
                              f"(min {out.data.min()!r}, finite: {bool(np.all(np.isfinite(out.data)))})")
    out.sum_duplicates()
    out.eliminate_zeros()
    out.sort_indices()
    return out


def with_n_words(X: sp.csr_matrix, n_words: int) -> sp.csr_matrix:
    """X with its word axis widened to n_words columns (a vocabulary that grew since X was indexed)."""
    if X.shape[1] == n_words:
        return X
    if X.shape[1] > n_words:
        raise ValueError(f"cannot narrow {X.shape[1]} words to {n_words}")
    return sp.csr_matrix((X.data, X.indices, X.indptr), shape=(X.shape[0], n_words))


def keep_columns(X: sp.csr_matrix, keep: np.ndarray) -> sp.csr_matrix:
    """X without the entries of the columns where the (n_words,) bool mask `keep` is False (CSR X;
    the kept entries in their order, no product)."""
    entry_kept = keep[X.indices]
    kept_before = np.zeros(entry_kept.size + 1, X.indptr.dtype)
    np.cumsum(entry_kept, out=kept_before[1:])
    return sp.csr_matrix((X.data[entry_kept], X.indices[entry_kept], kept_before[X.indptr]), shape=X.shape)

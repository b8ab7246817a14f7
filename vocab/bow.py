"""Bags of words: counts, tf-idf weighting, normalisation, similarity scores and mapping through Γ.

Bags are scipy.sparse CSR rows (1, n_words); a collection is a documents x words CSR matrix.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import scipy.sparse as sp

from keyplaces.core.types import VocabularyUpdate


def counts_vector(word_ids: np.ndarray, n_words: int) -> sp.csr_matrix:
    """(1, n_words) float64 CSR counts of word_ids (N,) int64; ids < 0 (no word) are ignored."""
    word_ids = np.asarray(word_ids, dtype=np.int64)
    word_ids = word_ids[word_ids >= 0]
    counts = np.bincount(word_ids, minlength=n_words).astype(np.float64)
    cols = np.flatnonzero(counts)
    return sp.csr_matrix((counts[cols], cols, np.array([0, len(cols)])), shape=(1, n_words))


def stack_bags(bags: Iterable[sp.spmatrix], n_words: int | None = None) -> sp.csr_matrix:
    """Rows (1, W) -> (n_docs, W) CSR; narrower rows (older versions after growth) must be mapped first."""
    bags = list(bags)
    if n_words is None:
        n_words = max((b.shape[1] for b in bags), default=0)
    if not bags:
        return sp.csr_matrix((0, n_words))
    return sp.vstack([sp.csr_matrix(b) for b in bags], format="csr")


def map_bag(bag: sp.spmatrix, update: VocabularyUpdate) -> sp.csr_matrix:
    """A bag (1, n_words_old) or count matrix (n_docs, n_words_old) of version p-1 in version p's words."""
    if bag.shape[1] != update.n_words_old:
        raise ValueError(
            f"bag has {bag.shape[1]} words but update {update.version} maps from {update.n_words_old} words"
        )
    return sp.csr_matrix(bag @ update.gamma.T)


def map_through(bag: sp.spmatrix, updates: Iterable[VocabularyUpdate]) -> sp.csr_matrix:
    """Apply several consecutive updates (in version order)."""
    out = sp.csr_matrix(bag)
    for update in updates:
        out = map_bag(out, update)
    return out


def document_frequencies(counts: sp.spmatrix) -> np.ndarray:
    """(n_words,) int64: number of documents (rows) in which each word occurs."""
    counts = sp.csr_matrix(counts)
    return np.bincount(counts.indices[counts.data > 0], minlength=counts.shape[1]).astype(np.int64)


def idf_weights(document_frequency: np.ndarray, n_documents: int) -> np.ndarray:
    """(n_words,) float64 idf = log(n_documents / df) (DBoW's), 0 for words in no document."""
    df = np.asarray(document_frequency, dtype=np.float64)
    out = np.zeros_like(df)
    seen = df > 0
    out[seen] = np.log(n_documents / df[seen])
    return out


def normalize_rows(matrix: sp.spmatrix, norm: str = "l2") -> sp.csr_matrix:
    """Rows scaled to unit L2 (or L1) norm; empty rows stay empty."""
    matrix = sp.csr_matrix(matrix, dtype=np.float64)
    if norm == "l2":
        size = np.sqrt(np.asarray(matrix.multiply(matrix).sum(axis=1)).ravel())
    elif norm == "l1":
        size = np.asarray(abs(matrix).sum(axis=1)).ravel()
    else:
        raise ValueError(f"norm {norm!r}: expected 'l2' or 'l1'")
    scale = np.divide(1.0, size, out=np.zeros_like(size), where=size > 0)
    return sp.csr_matrix(sp.diags(scale) @ matrix)


def tfidf(counts: sp.spmatrix, idf: np.ndarray, norm: str = "l2") -> sp.csr_matrix:
    """(n_docs, W) counts -> tf-idf (term frequency = count / words in the document), rows normalised."""
    tf = normalize_rows(counts, "l1")
    return normalize_rows(tf @ sp.diags(np.asarray(idf, dtype=np.float64)), norm)


def cosine_similarity(a: sp.spmatrix, b: sp.spmatrix) -> np.ndarray:
    """(n_a, n_b) float64 cosine similarities of the rows of a and b (any non-negative weighting)."""
    return np.asarray((normalize_rows(a, "l2") @ normalize_rows(b, "l2").T).todense())


def l1_score(a: sp.spmatrix, b: sp.spmatrix) -> np.ndarray:
    """(n_a, n_b) DBoW L1 score 1 - 0.5 |a/|a|_1 - b/|b|_1|_1, in [0, 1], of non-negative rows.

    For non-negative L1-normalised vectors it equals sum_i min(a_i, b_i), computed row by row.
    """
    a1 = normalize_rows(a, "l1")
    b1 = normalize_rows(b, "l1").tocsc()
    out = np.zeros((a1.shape[0], b1.shape[0]))
    b_csr = b1.tocsr()
    for i in range(a1.shape[0]):
        row = a1.getrow(i)
        if row.nnz == 0:
            continue
        sub = b_csr[:, row.indices]
        values = sub.minimum(sp.csr_matrix(np.broadcast_to(row.data, sub.shape)))
        out[i] = np.asarray(values.sum(axis=1)).ravel()
    return out

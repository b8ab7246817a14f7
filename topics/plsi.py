"""Batch pLSI (Hofmann 1999) by EM on sparse counts: the initial window of IpLSI and its reference."""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp
from keyplaces.topics.counts import as_counts
from keyplaces.topics.em import (
    SparseCounts,
    log_likelihood,
    normalise_columns,
    normalise_rows,
    run_em,
)

logger = logging.getLogger(__name__)


def random_start(X: sp.csr_matrix, n_topics: int, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray]:
    """A seeded EM start: theta (n_docs, K) from Dirichlet(1) rows; phi (n_words, K) positive on the
    words X holds (zero on the others), columns summing to 1."""
    n_docs, n_words = X.shape
    theta = rng.dirichlet(np.ones(n_topics), size=n_docs)
    present = np.asarray(X.sum(axis=0)).ravel() > 0
    phi = np.zeros((n_words, n_topics))
    phi[present] = rng.uniform(0.5, 1.5, size=(int(present.sum()), n_topics))
    return theta, normalise_columns(phi)


class PLSI:
    """pLSI with K topics fitted by EM on all documents at once.

    After fit: p_z_d_ (n_docs, K) float64, p_w_z_ (n_words, K) float64, log_likelihood_ (the EM
    history, one value per iteration, non-decreasing), n_iter_. precision: the E-step's products
    in "float32" or "float64" (keyplaces.topics.em).
    """

    def __init__(self, n_topics: int, max_iter: int = 200, tol: float = 1e-6, precision: str = "float32",
                 seed: int = 0):
        self.n_topics = n_topics
        self.max_iter = max_iter
        self.tol = tol
        self.precision = precision
        self.seed = seed

    def fit(self, X, y=None) -> PLSI:
        """X: (n_docs, n_words) counts, sparse or dense."""
        X = as_counts(X)
        theta, phi = random_start(X, self.n_topics, np.random.default_rng(self.seed))
        self.p_z_d_, self.p_w_z_, self.log_likelihood_, _, self.n_e_steps_ = run_em(
            SparseCounts(X, np.dtype(self.precision)), theta, phi, self.max_iter, self.tol)
        self.n_iter_ = len(self.log_likelihood_)
        logger.debug("pLSI: %d docs, %d iterations, log-likelihood %.6g",
                     X.shape[0], self.n_iter_, self.log_likelihood_[-1] if self.log_likelihood_ else 0.0)
        return self

    def transform(self, X, max_iter: int = 50, tol: float = 1e-5) -> np.ndarray:
        """p(z|d) (n_docs, K) of new documents folded in with p(w|z) held fixed; words the model
        has never seen carry no evidence. X may have fewer columns than the model's vocabulary."""
        X = as_counts(X)
        n_words = self.p_w_z_.shape[0]
        X = X[:, :n_words] if X.shape[1] > n_words else sp.csr_matrix(
            (X.data, X.indices, X.indptr), shape=(X.shape[0], n_words))
        theta = normalise_rows(np.zeros((X.shape[0], self.n_topics)))
        return run_em(SparseCounts(X, np.dtype(self.precision)), theta, self.p_w_z_, max_iter, tol, fix_phi=True).theta

    def score(self, X) -> float:
        """Log-likelihood of the training documents X under the fitted model."""
        return log_likelihood(as_counts(X), self.p_z_d_, self.p_w_z_)

"""Configuration of the topic stage (IpLSI, section III-B of the paper)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from keyplaces.core.config_base import StrictModel


class TopicsConfig(StrictModel):
    """IpLSI over a sliding window of documents (the paper: window 500, fold-in 50).

    model "lda" is the benchmark baseline: scikit-learn's online LatentDirichletAllocation over the
    same window (`keyplaces.topics.lda.SlidingWindowLDA`); the EM options are then unused.
    """

    model: Literal["iplsi", "lda"] = Field("iplsi", description="incremental pLSI (the paper) or scikit-learn's "
                                           "online LDA baseline")
    lda_initial_passes: int = Field(10, ge=1, description="lda: partial_fit passes over the initial window")

    n_topics: int = Field(10, ge=1, description="K, the number of latent topics")
    window: int = Field(500, ge=1, description="documents held in the sliding window")
    fold_in: int = Field(50, ge=1, description="new documents folded in per update")
    initial_size: int | None = Field(
        None, ge=1, description="documents of the initial batch pLSI; None = the window size")
    init_max_iter: int = Field(200, ge=1, description="EM iterations of the initial batch pLSI")
    init_tol: float = Field(1e-6, gt=0, description="relative log-likelihood change ending the initial EM")
    fold_in_max_iter: int = Field(5, ge=1, description="EM E-steps of steps 2 and 3 (new documents, new words)")
    fold_in_tol: float = Field(1e-4, gt=0, description="relative log-likelihood change ending steps 2 and 3")
    window_max_iter: int = Field(2, ge=1, description="EM E-steps on the window in step 4 (the paper: 5-15 "
                                 "iterations; see docs/decisions.md)")
    window_tol: float = Field(1e-4, gt=0, description="relative log-likelihood change ending step 4")
    precision: Literal["float32", "float64"] = Field(
        "float32", description="arithmetic of the E-step's products (parameters, normalisation and "
        "log-likelihood sums stay float64); float32 halves their memory traffic")
    over_relaxed: bool = Field(
        True, description="steps 2 and 4 by over-relaxed EM (Salakhutdinov & Roweis 2003; each step kept only if the "
        "log-likelihood does not fall, else EM's plain step)")
    seed: int | None = Field(None, description="seed of the initial pLSI; None = the run's seed")

    @model_validator(mode="after")
    def _fold_in_fits_window(self) -> TopicsConfig:
        if self.fold_in > self.window:
            raise ValueError(f"fold_in={self.fold_in} must not exceed window={self.window}")
        if self.initial_size is not None and self.initial_size > self.window:
            raise ValueError(f"initial_size={self.initial_size} must not exceed window={self.window}")
        return self

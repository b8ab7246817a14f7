"""Settings of the evaluation (the `evaluation` stage's config model)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from keyplaces.core.config_base import StrictModel


class EvaluationConfig(StrictModel):
    """How estimates are associated, aligned and scored against ground truth."""

    alignment: Literal["auto", "se3", "sim3", "origin", "none"] = Field(
        "auto", description="trajectory alignment; auto: sim3 for mono runs, se3 otherwise")
    max_time_diff_s: float = Field(0.01, ge=0, description="timestamp association tolerance, seconds")
    rpe_delta: float = Field(1, gt=0, description="RPE pose-pair spacing")
    rpe_delta_unit: Literal["frames", "m"] = Field("frames", description="unit of rpe_delta")
    rpe_all_pairs: bool = Field(True, description="RPE over every pair at the delta, not only consecutive ones")
    revisit_max_distance_m: float = Field(5.0, ge=0, description="revisit ground truth: camera distance, metres")
    revisit_max_angle_deg: float = Field(45.0, ge=0, le=180,
                                         description="revisit ground truth: angle between optical axes, degrees")
    revisit_min_gap_frames: int = Field(50, ge=1, description="revisit ground truth: frames this recent are excluded")
    min_coverage: float = Field(0.9, ge=0, le=1, description="refuse an estimate that pairs with ground truth at "
                                "fewer than this share of the run's frames that have an estimate (a cut file)")
    allow_partial: bool = Field(False, description="score an estimate below min_coverage anyway, with a warning")

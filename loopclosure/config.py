"""Configuration of loop closure, and the factories that turn it into stage objects."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from keyplaces.core.config_base import StrictModel
from keyplaces.loopclosure.posegraph import CHI2_6DOF_99, PoseGraph, SparsePoseGraph
from keyplaces.loopclosure.verification import LoopVerifier, TwoViewVerifier


class LoopClosureConfig(StrictModel):
    """Candidate retrieval, geometric verification, loop factors and the pose graph."""

    # retrieval
    top_k_candidates: int = Field(3, ge=1, description="earlier key-places checked geometrically per query")
    similarity_threshold: float = Field(0.1, ge=0.0, le=1.0,
                                        description="minimum bag-of-words cosine similarity of a candidate")
    excluded_recent_keyplaces: int = Field(3, ge=0, description="most recent key-places never taken as candidates")

    # geometric verification
    min_inliers: int = Field(30, ge=4, description="PnP inliers needed to accept a loop")
    ratio: float = Field(0.8, gt=0.0, le=1.0, description="Lowe's ratio test on descriptor distances")
    mutual_check: bool = Field(True, description="keep only cross-checked descriptor matches")
    ransac_reprojection_px: float = Field(2.0, gt=0.0, description="PnP RANSAC inlier threshold, pixels")
    ransac_confidence: float = Field(0.999, gt=0.0, lt=1.0)
    ransac_iterations: int = Field(300, ge=1)
    pixel_sigma_px: float = Field(1.0, gt=0.0, description="keypoint noise behind the loop covariance")
    disparity_sigma_px: float = Field(0.5, gt=0.0, description="stereo disparity noise of the stored 3D points")
    depth_sigma_rel: float = Field(0.01, gt=0.0, description="relative depth noise of RGB-D 3D points")
    covariance_inflation: float = Field(1.0, gt=0.0, description="multiplies the modelled loop covariance")
    floor_sigma_rad: float = Field(0.002, ge=0.0, description="rotation noise added to every loop covariance")
    floor_sigma_m: float = Field(0.01, ge=0.0, description="translation noise added to every loop covariance")
    max_translation_sigma_m: float | None = Field(
        0.1, gt=0.0,
        description="reject a verified pose whose inliers fix its translation only to a larger standard deviation "
                    "(metres, worst direction, from the PnP information with any one inlier left out); None: no "
                    "bound. A loop is meant to give the relative pose to within 0.5 m (the run's test of a true "
                    "loop, keyplaces.app.pipeline.LOOP_TRUE_TRANSLATION_M), and the accepted loops' errors reach 5 "
                    "times this sigma (5.1 on the synthetic worlds: systematic depth errors of far points are not "
                    "in the model), so 5 sigma must fit in it. Weak poses come from a far, narrow patch of inliers "
                    "(sideways translation traded against rotation), or rest on a single near inlier that the "
                    "loose geometry absorbed; leaving each inlier out in turn exposes the latter")

    # two-view check of key-places without 3D points (a same-place link, no loop factor)
    two_view: bool = Field(True, description="check a candidate pair where either key-place has no pose or no 3D "
                                             "points by an essential matrix (RANSAC) between their keypoints")
    two_view_min_inliers: int = Field(100, ge=8, description="epipolar inliers a two-view same-place link needs")
    two_view_min_inlier_ratio: float = Field(0.5, gt=0.0, le=1.0,
                                             description="two-view inliers over the descriptor matches, at least")
    two_view_min_cells: int = Field(5, ge=1, le=16, description="cells of a 4 x 4 image grid the two-view inliers "
                                                                "must reach in both views")
    two_view_threshold_px: float = Field(1.5, gt=0.0, description="two-view RANSAC inlier distance, pixels")

    # loop factors and consistency
    robust_kernel: Literal["huber", "cauchy"] = Field(
        "huber", description="robust noise model of loop factors (huber converges from far; cauchy rejects harder)")
    robust_k: float = Field(1.345, gt=0.0, description="kernel parameter on the whitened error norm")
    innovation_chi2_threshold: float = Field(
        400.0, gt=0.0,
        description="reject a verified loop whose innovation chi2 against the current estimate exceeds this "
                    "before adding it. Far above chi2(6) quantiles on purpose: bundle-adjustment covariances are "
                    "overconfident, so a true loop after long drift scores tens to hundreds, while a look-alike "
                    "place far away scores thousands")
    residual_chi2_threshold: float = Field(
        CHI2_6DOF_99, gt=0.0, description="remove a loop whose chi2 after optimisation exceeds this")
    max_extra_iterations: int = Field(50, ge=0, description="extra iSAM2 iterations after a loop closure")

    # pose graph
    odometry_fallback_sigmas: tuple[float, float, float, float, float, float] = Field(
        (0.02, 0.02, 0.02, 0.1, 0.1, 0.1),
        description="rotation (rad) then translation (m) sigmas of a keyframe link whose covariance the front "
                    "end could not compute (ill-conditioned bundle adjustment); counted in summary.json")
    sparse_map: bool = Field(False, description="keep only key-places as pose-graph nodes")
    relinearize_threshold: float = Field(1e-3, gt=0.0, description="iSAM2 relinearisation threshold")
    relinearize_skip: int = Field(1, ge=1, description="iSAM2 relinearises every this many updates")


def get_verifier(config: LoopClosureConfig) -> LoopVerifier:
    return LoopVerifier(
        min_inliers=config.min_inliers, ratio=config.ratio, mutual_check=config.mutual_check,
        ransac_reprojection_px=config.ransac_reprojection_px, ransac_confidence=config.ransac_confidence,
        ransac_iterations=config.ransac_iterations, pixel_sigma_px=config.pixel_sigma_px,
        disparity_sigma_px=config.disparity_sigma_px, depth_sigma_rel=config.depth_sigma_rel,
        covariance_inflation=config.covariance_inflation, floor_sigma_rad=config.floor_sigma_rad,
        floor_sigma_m=config.floor_sigma_m, max_translation_sigma_m=config.max_translation_sigma_m,
    )


def get_two_view_verifier(config: LoopClosureConfig) -> TwoViewVerifier | None:
    if not config.two_view:
        return None
    return TwoViewVerifier(min_inliers=config.two_view_min_inliers, min_inlier_ratio=config.two_view_min_inlier_ratio,
                           min_cells=config.two_view_min_cells, ratio=config.ratio, mutual_check=config.mutual_check,
                           threshold_px=config.two_view_threshold_px, confidence=config.ransac_confidence)


def get_pose_graph(config: LoopClosureConfig) -> PoseGraph | SparsePoseGraph:
    """A PoseGraph, or a SparsePoseGraph around one when `sparse_map` is set."""
    graph = PoseGraph(relinearize_threshold=config.relinearize_threshold, relinearize_skip=config.relinearize_skip)
    return SparsePoseGraph(graph) if config.sparse_map else graph

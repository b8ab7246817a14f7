"""Evaluation numerics: alignment, association, ATE/RPE (as evo computes them), the KITTI odometry
metric, revisit ground truth and precision-recall, place segmentation scores, sparsity.

Everything here takes arrays and does no file I/O, except `results_folder`, which reads a
results folder through keyplaces.core.trajectory_io and writes `eval.json`, `frame_words` (the file a
run keeps for the map-compression evaluation) and `compression_folder`, which writes
`compression.json` and `compression.png`.
"""

from keyplaces.evaluation.alignment import Alignment, AlignmentKind, align_trajectory, umeyama
from keyplaces.evaluation.association import associate_by_index, associate_by_timestamp
from keyplaces.evaluation.ate import AteResult, absolute_trajectory_error
from keyplaces.evaluation.errors import AlignmentError, EvaluationError
from keyplaces.evaluation.kitti_odometry import KittiOdometryResult, kitti_odometry_error
from keyplaces.evaluation.precision_recall import (PrecisionRecall, precision_recall, pr_from_candidates,
                                                   pr_from_similarity)
from keyplaces.evaluation.revisits import RevisitGroundTruth, revisit_ground_truth
from keyplaces.evaluation.rpe import DeltaUnit, RpeResult, relative_pose_error
from keyplaces.evaluation.segmentation import kept_percent, segmentation_scores, visits_with_selection
from keyplaces.evaluation.statistics import ErrorStatistics

__all__ = [
    "Alignment", "AlignmentError", "AlignmentKind", "AteResult", "DeltaUnit", "ErrorStatistics",
    "EvaluationError", "KittiOdometryResult", "PrecisionRecall", "RevisitGroundTruth", "RpeResult",
    "absolute_trajectory_error", "align_trajectory", "associate_by_index", "associate_by_timestamp",
    "kept_percent", "kitti_odometry_error", "pr_from_candidates", "pr_from_similarity", "precision_recall",
    "relative_pose_error", "revisit_ground_truth", "segmentation_scores", "umeyama", "visits_with_selection",
]

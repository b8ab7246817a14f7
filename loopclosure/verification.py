"""Geometric verification of a loop candidate: descriptor matching, then PnP + RANSAC.

The candidate (an earlier key-place's representative keyframe) brings 3D points in its camera
frame; the query brings keypoints. A pose that explains at least `min_inliers` matches within the
RANSAC threshold, and that its inliers determine well enough (the translation's standard deviation,
with any one inlier left out, at most `max_translation_sigma_m`), is a loop; its relative pose and
covariance become the loop factor.

Where a keyframe has no 3D points (mono before its initialisation, a frame without a pose),
`TwoViewVerifier` checks the pair by two-view geometry alone: an essential matrix (calibrated
cameras) or a fundamental matrix (without a calibration) by RANSAC, with enough inliers, a large
enough share of the matches, spread over enough of both images. It gives no metric pose: a pair
it accepts is the same place seen again, not a loop factor.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np

from keyplaces.core.types import Calibration

logger = logging.getLogger(__name__)

# Why a candidate was rejected (Verification.reason), a fixed category; "accepted" otherwise.
ACCEPTED = "accepted"
TOO_FEW_FEATURES = "too_few_features"
TOO_FEW_MATCHES = "too_few_matches"
PNP_FAILED = "pnp_failed"
TOO_FEW_INLIERS = "too_few_inliers"
ILL_CONDITIONED = "ill_conditioned"
WEAK_GEOMETRY = "weak_geometry"
LOW_INLIER_RATIO = "low_inlier_ratio"
NARROW_INLIERS = "narrow_inliers"
SAME_PLACE_TWO_VIEW = "same_place_two_view"
# ... and why the loop closer turned away a verified pose (LoopCandidate.reason; the figure is its own field)
NOT_A_GRAPH_NODE = "not_a_graph_node"
INCONSISTENT_WITH_GRAPH = "inconsistent_with_graph"        # LoopCandidate.chi2 over the innovation gate
REMOVED_AFTER_OPTIMISATION = "removed_after_optimisation"  # LoopCandidate.residual_chi2 over its gate


@dataclass
class KeyframeData:
    """What loop closure keeps of a keyframe.

    keypoints: (N, 2) float32, pixels in the left image. descriptors: (N, D) uint8 for binary
    descriptors (ORB: D = 32, matched by Hamming distance) or float32 (L2). points_c: (N, 3)
    float32, the keypoints' 3D points in this camera's frame (metres), NaN where unknown.
    frame_id: the keyframe's frame index (-1 when unknown).
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    points_c: np.ndarray
    frame_id: int = -1

    def __post_init__(self) -> None:
        self.keypoints = np.ascontiguousarray(self.keypoints, dtype=np.float32)
        self.points_c = np.ascontiguousarray(self.points_c, dtype=np.float32)
        descriptors = np.asarray(self.descriptors)
        if descriptors.dtype != np.uint8:
            if not np.issubdtype(descriptors.dtype, np.floating):
                raise ValueError(f"keyframe {self.frame_id}: descriptors must be uint8 (binary) or float, "
                                 f"got {descriptors.dtype}")
            descriptors = descriptors.astype(np.float32, copy=False)
        self.descriptors = np.ascontiguousarray(descriptors)
        n = len(self.keypoints)
        if self.keypoints.shape != (n, 2):
            raise ValueError(f"keyframe {self.frame_id}: keypoints shape {self.keypoints.shape}, expected (N, 2)")
        if self.descriptors.ndim != 2 or len(self.descriptors) != n:
            raise ValueError(f"keyframe {self.frame_id}: descriptors shape {self.descriptors.shape}, "
                             f"expected ({n}, D)")
        if self.points_c.shape != (n, 3):
            raise ValueError(f"keyframe {self.frame_id}: points_c shape {self.points_c.shape}, expected ({n}, 3)")

    def __len__(self) -> int:
        return len(self.keypoints)

    @property
    def nbytes(self) -> int:
        """Memory of the arrays, in bytes (for map-size figures)."""
        return self.keypoints.nbytes + self.descriptors.nbytes + self.points_c.nbytes


@dataclass(frozen=True)
class Verification:
    """The outcome of one geometric check.

    T_candidate_query: (4, 4) float64 pose of the query camera in the candidate camera's frame
    (None when no pose was found; given with WEAK_GEOMETRY too, with its covariance: a pose found
    whose translation its inliers fix too loosely for a loop factor). covariance: (6, 6) float64
    of T_candidate_query in GTSAM's convention (right perturbation, rotation first), ready for
    `PoseGraph.add_loop(candidate, query, ...)`. reprojection_rms_px: over the inliers.
    query_inliers, candidate_inliers: (M,) int64 indices of the inlier matches into the two
    keyframes' arrays.
    """

    accepted: bool
    reason: str
    n_matches: int
    n_inliers: int
    T_candidate_query: np.ndarray | None = None
    covariance: np.ndarray | None = None
    reprojection_rms_px: float = float("nan")
    query_inliers: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    candidate_inliers: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    translation_sigma_m: float = float("nan")


def match_descriptors(query: np.ndarray, candidate: np.ndarray, ratio: float = 0.8,
                      mutual: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour matches passing Lowe's ratio test (and, if `mutual`, the cross check).

    query: (Nq, D), candidate: (Nc, D), both uint8 (Hamming) or both float32 (L2).
    Returns (query_idx, candidate_idx), each (M,) int64.
    """
    empty = np.zeros(0, np.int64), np.zeros(0, np.int64)
    if query.dtype != candidate.dtype or query.shape[1] != candidate.shape[1]:
        raise ValueError(f"descriptors differ: query {query.dtype} {query.shape}, "
                         f"candidate {candidate.dtype} {candidate.shape}")
    if len(query) == 0 or len(candidate) < 2:
        return empty
    norm = cv2.NORM_HAMMING if query.dtype == np.uint8 else cv2.NORM_L2
    matcher = cv2.BFMatcher(norm, crossCheck=False)
    pairs = matcher.knnMatch(query, candidate, k=2)
    query_idx, candidate_idx = [], []
    for pair in pairs:
        if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance:
            query_idx.append(pair[0].queryIdx)
            candidate_idx.append(pair[0].trainIdx)
    query_idx = np.asarray(query_idx, np.int64)
    candidate_idx = np.asarray(candidate_idx, np.int64)
    if mutual and len(query_idx):
        # Only the candidates that were matched need their own nearest query feature.
        matched = np.unique(candidate_idx)
        backward = np.full(len(candidate), -1, np.int64)
        for m in matcher.match(candidate[matched], query):
            backward[matched[m.queryIdx]] = m.trainIdx
        keep = backward[candidate_idx] == query_idx
        query_idx, candidate_idx = query_idx[keep], candidate_idx[keep]
    return query_idx, candidate_idx


def pnp_information_terms(points_q: np.ndarray, K: np.ndarray, sigma_px: float,
                           point_covariances_q: np.ndarray | None = None) -> np.ndarray:
    """(M, 6, 6) each inlier's share J_i^T S_i^-1 J_i of the information of T_candidate_query.

    points_q: (M, 3) float64 inlier 3D points in the query camera frame. With T_c_q -> T_c_q Exp(xi)
    (xi = [w, v], rotation first), a point moves as x -> Exp(-xi) x ~ x + [x]x w - v, so each
    pixel's Jacobian is J_i = d(pi)/dx @ [[x]x, -I]. Each residual's covariance is
    S_i = sigma_px^2 I + d(pi)/dx C_i d(pi)/dx^T, C_i the point's (3, 3) covariance in the query
    frame (point_covariances_q: (M, 3, 3), None for exact points).
    """
    x, y, z = points_q[:, 0], points_q[:, 1], points_q[:, 2]
    fx, fy = K[0, 0], K[1, 1]
    m = len(points_q)
    d_pi = np.zeros((m, 2, 3))
    d_pi[:, 0, 0] = fx / z
    d_pi[:, 0, 2] = -fx * x / z**2
    d_pi[:, 1, 1] = fy / z
    d_pi[:, 1, 2] = -fy * y / z**2
    d_x = np.zeros((m, 3, 6))
    skew = np.zeros((m, 3, 3))
    skew[:, 0, 1], skew[:, 0, 2] = -z, y
    skew[:, 1, 0], skew[:, 1, 2] = z, -x
    skew[:, 2, 0], skew[:, 2, 1] = -y, x
    d_x[:, :, :3] = skew
    d_x[:, :, 3:] = -np.eye(3)
    J = d_pi @ d_x  # (M, 2, 6)
    S = np.broadcast_to(sigma_px**2 * np.eye(2), (m, 2, 2)).copy()
    if point_covariances_q is not None:
        S += d_pi @ point_covariances_q @ d_pi.transpose(0, 2, 1)
    return np.einsum("mai,mab,mbj->mij", J, np.linalg.inv(S), J)


def pnp_covariance(points_q: np.ndarray, K: np.ndarray, sigma_px: float,
                   point_covariances_q: np.ndarray | None = None) -> np.ndarray:
    """(6, 6) covariance of T_candidate_query from the reprojection Jacobian: the inverse of the
    summed `pnp_information_terms` (same arguments)."""
    return np.linalg.inv(pnp_information_terms(points_q, K, sigma_px, point_covariances_q).sum(axis=0))


def leave_one_out_covariances(information_terms: np.ndarray) -> np.ndarray:
    """(M, 6, 6) covariance of the pose with inlier i left out, for each i; inf where the others
    alone leave the pose undetermined (inlier i carries information no other inlier has).

    information_terms: (M, 6, 6) from `pnp_information_terms`.
    """
    information = information_terms.sum(axis=0)
    held_out = information[None] - information_terms
    # A pose the remaining inliers do not determine has a (numerically) singular information.
    eigenvalues = np.linalg.eigvalsh(held_out)
    determined = eigenvalues[:, 0] > 1e-12 * np.maximum(eigenvalues[:, -1], 1e-300)
    out = np.full(information_terms.shape, np.inf)
    if determined.any():
        out[determined] = np.linalg.inv(held_out[determined])
    return out


def translation_sigma(covariance: np.ndarray) -> np.ndarray:
    """Largest standard deviation (metres) of the translation block of (..., 6, 6) covariances
    (rotation first), inf for an infinite covariance."""
    block = covariance[..., 3:, 3:]
    finite = np.all(np.isfinite(block), axis=(-2, -1))
    out = np.full(block.shape[:-2], np.inf)
    out[finite] = np.sqrt(np.maximum(np.linalg.eigvalsh(block[finite])[..., -1], 0.0))
    return out


def depth_ray_covariances(points: np.ndarray, depth_sigma_m: np.ndarray) -> np.ndarray:
    """(M, 3, 3) covariances of points whose error lies along their viewing ray.

    points: (M, 3) in the camera that measured them; depth_sigma_m: (M,) standard deviation of
    their depth. A depth error dz moves the point by (p / z) dz.
    """
    ray = points / points[:, 2:3]
    return (depth_sigma_m**2)[:, None, None] * ray[:, :, None] * ray[:, None, :]


class LoopVerifier:
    """Descriptor matching + PnP RANSAC + LM refinement between a query and a candidate keyframe.

    min_inliers: PnP inliers needed to accept. ratio: Lowe's ratio test. mutual_check: keep only
    cross-checked matches. ransac_reprojection_px, ransac_confidence, ransac_iterations: for
    cv2.solvePnPRansac.

    The loop's covariance (`pnp_covariance`) models keypoint noise `pixel_sigma_px` and the
    candidate's 3D points' depth error: for stereo (calibration.baseline_m set) a disparity error
    `disparity_sigma_px`, sigma_z = z^2 sigma_d / (fx b); otherwise (RGB-D) sigma_z =
    `depth_sigma_rel` * z. covariance_inflation multiplies the result, and a floor
    diag(floor_sigma_rad^2 (x3), floor_sigma_m^2 (x3)) is added, for the errors the model leaves
    out (calibration, matching bias, a keypoint's detection scale). max_condition: reject a pose whose covariance is
    this ill-conditioned (points on a line).

    max_translation_sigma_m: reject a pose (WEAK_GEOMETRY) whose translation its inliers do not
    determine to this standard deviation (metres, worst direction), judged by the covariance of
    the pose with any one inlier left out. The inliers of a far, narrow patch (a wall at 14 m seen
    with a 12 cm stereo baseline: disparities of 2 px) trade sideways translation against rotation,
    so the pose is honestly uncertain by most of a metre; and the one near point among them that
    RANSAC took in (a mismatch the loose geometry can absorb) then decides the pose alone while
    making the covariance look small. Leaving each inlier out in turn exposes that: a pose must
    rest on at least two inliers that agree. None: no bound. The default 0.1 m is five standard
    deviations inside the 0.5 m a true loop may be off (keyplaces.app.pipeline.LOOP_TRUE_TRANSLATION_M):
    on the synthetic worlds the worst accepted loop of each run was 2.2-5.1 times this sigma off
    (the model leaves out systematic depth errors of far points), and under the former 0.25 m two
    loops 0.53 and 0.54 m off (sigma 0.22 and 0.11 m) were accepted.
    """

    def __init__(self, min_inliers: int = 30, ratio: float = 0.8, mutual_check: bool = True,
                 ransac_reprojection_px: float = 2.0, ransac_confidence: float = 0.999,
                 ransac_iterations: int = 300, pixel_sigma_px: float = 1.0,
                 disparity_sigma_px: float = 0.5, depth_sigma_rel: float = 0.01,
                 covariance_inflation: float = 1.0, floor_sigma_rad: float = 0.002,
                 floor_sigma_m: float = 0.01, max_condition: float = 1e12,
                 max_translation_sigma_m: float | None = 0.1):
        if min_inliers < 4:
            raise ValueError(f"min_inliers={min_inliers}: PnP needs at least 4")
        if not 0 < ratio <= 1:
            raise ValueError(f"ratio={ratio}: expected 0 < ratio <= 1")
        if ransac_reprojection_px <= 0 or not 0 < ransac_confidence < 1 or ransac_iterations < 1:
            raise ValueError("RANSAC: expected threshold > 0, 0 < confidence < 1, iterations >= 1, got "
                             f"{ransac_reprojection_px}, {ransac_confidence}, {ransac_iterations}")
        for name, value in (("pixel_sigma_px", pixel_sigma_px), ("disparity_sigma_px", disparity_sigma_px),
                            ("depth_sigma_rel", depth_sigma_rel), ("covariance_inflation", covariance_inflation)):
            if not value > 0:
                raise ValueError(f"{name}={value!r}: expected a positive number")
        self.min_inliers = min_inliers
        self.ratio = ratio
        self.mutual_check = mutual_check
        self.ransac_reprojection_px = ransac_reprojection_px
        self.ransac_confidence = ransac_confidence
        self.ransac_iterations = ransac_iterations
        self.pixel_sigma_px = pixel_sigma_px
        self.disparity_sigma_px = disparity_sigma_px
        self.depth_sigma_rel = depth_sigma_rel
        self.covariance_inflation = covariance_inflation
        if floor_sigma_rad < 0 or floor_sigma_m < 0:
            raise ValueError(f"floor sigmas {floor_sigma_rad}, {floor_sigma_m}: expected >= 0")
        self.floor = np.diag([floor_sigma_rad**2] * 3 + [floor_sigma_m**2] * 3)
        self.max_condition = max_condition
        if max_translation_sigma_m is not None and not max_translation_sigma_m > 0:
            raise ValueError(f"max_translation_sigma_m={max_translation_sigma_m!r}: expected a positive number or None")
        self.max_translation_sigma_m = max_translation_sigma_m

    def verify(self, query: KeyframeData, candidate: KeyframeData, calibration: Calibration) -> Verification:
        usable = np.flatnonzero(np.all(np.isfinite(candidate.points_c), axis=1) & (candidate.points_c[:, 2] > 0))
        if len(usable) < self.min_inliers or len(query) < self.min_inliers:
            return Verification(False, TOO_FEW_FEATURES, 0, 0)

        query_idx, usable_idx = match_descriptors(query.descriptors, candidate.descriptors[usable],
                                                  self.ratio, self.mutual_check)
        candidate_idx = usable[usable_idx]
        n_matches = len(query_idx)
        if n_matches < self.min_inliers:
            return Verification(False, TOO_FEW_MATCHES, n_matches, 0)

        object_points = candidate.points_c[candidate_idx].astype(np.float64)
        image_points = query.keypoints[query_idx].astype(np.float64)
        K = calibration.K
        distortion = np.asarray(calibration.distortion, np.float64) if calibration.distortion else None
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            object_points, image_points, K, distortion, iterationsCount=self.ransac_iterations,
            reprojectionError=self.ransac_reprojection_px, confidence=self.ransac_confidence,
            flags=cv2.SOLVEPNP_EPNP,
        )
        if not ok or inliers is None or len(inliers) < 4:
            return Verification(False, PNP_FAILED, n_matches, 0)
        inliers = inliers.ravel()
        if len(inliers) < self.min_inliers:
            return Verification(False, TOO_FEW_INLIERS, n_matches, len(inliers))

        rvec, tvec = cv2.solvePnPRefineLM(object_points[inliers], image_points[inliers], K, distortion, rvec, tvec)
        # Re-score every match with the refined pose, then refine once more on that inlier set.
        residuals = _reprojection_errors(object_points, image_points, K, distortion, rvec, tvec)
        inliers = np.flatnonzero(residuals < self.ransac_reprojection_px)
        if len(inliers) < self.min_inliers:
            return Verification(False, TOO_FEW_INLIERS, n_matches, len(inliers))
        rvec, tvec = cv2.solvePnPRefineLM(object_points[inliers], image_points[inliers], K, distortion, rvec, tvec)
        residuals = _reprojection_errors(object_points[inliers], image_points[inliers], K, distortion, rvec, tvec)

        T_q_c = np.eye(4)
        T_q_c[:3, :3] = cv2.Rodrigues(rvec)[0]
        T_q_c[:3, 3] = tvec.ravel()
        rms = float(np.sqrt(np.mean(residuals**2)))
        try:
            terms = self._information_terms(object_points[inliers], T_q_c, calibration)
            covariance = np.linalg.inv(terms.sum(axis=0)) * self.covariance_inflation + self.floor
        except np.linalg.LinAlgError:
            covariance = None
        if covariance is None or not np.all(np.isfinite(covariance)) or np.linalg.cond(covariance) > self.max_condition:
            return Verification(False, ILL_CONDITIONED, n_matches, len(inliers), reprojection_rms_px=rms)
        held_out = leave_one_out_covariances(terms) * self.covariance_inflation + self.floor
        sigma_m = float(translation_sigma(held_out).max())
        if self.max_translation_sigma_m is not None and not sigma_m <= self.max_translation_sigma_m:
            logger.debug("weak geometry: translation sigma %.3f m with one of %d inliers left out", sigma_m,
                         len(inliers))
            return Verification(False, WEAK_GEOMETRY, n_matches, len(inliers),
                                T_candidate_query=np.linalg.inv(T_q_c), covariance=0.5 * (covariance + covariance.T),
                                reprojection_rms_px=rms, translation_sigma_m=sigma_m)

        return Verification(
            accepted=True, reason=ACCEPTED, n_matches=n_matches, n_inliers=len(inliers),
            T_candidate_query=np.linalg.inv(T_q_c), covariance=0.5 * (covariance + covariance.T),
            reprojection_rms_px=rms, query_inliers=query_idx[inliers], candidate_inliers=candidate_idx[inliers],
            translation_sigma_m=sigma_m,
        )


    def _information_terms(self, points_c: np.ndarray, T_q_c: np.ndarray, calibration: Calibration) -> np.ndarray:
        """(M', 6, 6) information of each inlier in front of the query camera (`pnp_information_terms`)."""
        in_front = points_c @ T_q_c[2, :3] + T_q_c[2, 3] > 0
        points_c = points_c[in_front]
        z = points_c[:, 2]
        if calibration.baseline_m is not None:
            depth_sigma = z**2 * self.disparity_sigma_px / (calibration.fx * calibration.baseline_m)
        else:
            depth_sigma = self.depth_sigma_rel * z
        R = T_q_c[:3, :3]
        point_covariances_q = R @ depth_ray_covariances(points_c, depth_sigma) @ R.T
        points_q = points_c @ R.T + T_q_c[:3, 3]
        return pnp_information_terms(points_q, calibration.K, self.pixel_sigma_px, point_covariances_q)


def _reprojection_errors(object_points, image_points, K, distortion, rvec, tvec) -> np.ndarray:
    projected, _ = cv2.projectPoints(object_points, rvec, tvec, K, distortion)
    return np.linalg.norm(projected.reshape(-1, 2) - image_points, axis=1)


def verify_loop(query: KeyframeData, candidate: KeyframeData, calibration: Calibration,
                min_inliers: int = 30, **kwargs) -> Verification:
    """Check a loop candidate; see `LoopVerifier` for the parameters."""
    return LoopVerifier(min_inliers=min_inliers, **kwargs).verify(query, candidate, calibration)


def _occupied_cells(points: np.ndarray, width: float, height: float, grid: int) -> int:
    """How many cells of a grid x grid division of the image hold at least one of points (M, 2)."""
    col = np.clip((points[:, 0] * grid / width).astype(np.int64), 0, grid - 1)
    row = np.clip((points[:, 1] * grid / height).astype(np.int64), 0, grid - 1)
    return int(np.unique(row * grid + col).size)


class TwoViewVerifier:
    """Descriptor matching + an essential (or fundamental) matrix by RANSAC between two keyframes'
    keypoints: a same-place check that needs no 3D points.

    min_inliers: epipolar inliers needed; min_inlier_ratio: inliers over the (ratio-tested, mutual)
    matches, which random matches between two different places do not reach; min_cells: the
    inliers must fall in at least this many cells of a 4 x 4 grid in both images (a single shared
    poster, matched on itself, does not make two rooms one place). threshold_px: RANSAC's inlier
    distance (Sampson, pixels).
    """

    GRID = 4

    def __init__(self, min_inliers: int = 100, min_inlier_ratio: float = 0.5, min_cells: int = 5,
                 ratio: float = 0.8, mutual_check: bool = True, threshold_px: float = 1.5,
                 confidence: float = 0.999, max_iterations: int = 2000):
        if min_inliers < 8:
            raise ValueError(f"min_inliers={min_inliers}: an epipolar model needs at least 8")
        if not 0 < min_inlier_ratio <= 1:
            raise ValueError(f"min_inlier_ratio={min_inlier_ratio}: expected 0 < ratio <= 1")
        if not 1 <= min_cells <= self.GRID ** 2:
            raise ValueError(f"min_cells={min_cells}: expected 1..{self.GRID ** 2}")
        if not 0 < ratio <= 1 or threshold_px <= 0 or not 0 < confidence < 1 or max_iterations < 1:
            raise ValueError("two-view RANSAC: expected 0 < ratio <= 1, threshold > 0, 0 < confidence < 1, "
                             f"iterations >= 1, got {ratio}, {threshold_px}, {confidence}, {max_iterations}")
        self.min_inliers = min_inliers
        self.min_inlier_ratio = min_inlier_ratio
        self.min_cells = min_cells
        self.ratio = ratio
        self.mutual_check = mutual_check
        self.threshold_px = threshold_px
        self.confidence = confidence
        self.max_iterations = max_iterations

    def verify(self, query: KeyframeData, candidate: KeyframeData, calibration: Calibration | None) -> Verification:
        """Accepted (reason SAME_PLACE_TWO_VIEW) when the views share enough epipolar geometry; no pose.
        calibration: the camera of both keyframes (essential matrix), or None (fundamental matrix;
        its image size is then taken from the keypoints' extent)."""
        if len(query) < self.min_inliers or len(candidate) < self.min_inliers:
            return Verification(False, TOO_FEW_FEATURES, 0, 0)
        query_idx, candidate_idx = match_descriptors(query.descriptors, candidate.descriptors, self.ratio,
                                                     self.mutual_check)
        n_matches = len(query_idx)
        if n_matches < self.min_inliers:
            return Verification(False, TOO_FEW_MATCHES, n_matches, 0)
        pq = query.keypoints[query_idx].astype(np.float64)
        pc = candidate.keypoints[candidate_idx].astype(np.float64)
        if calibration is not None and calibration.distortion:
            distortion = np.asarray(calibration.distortion, np.float64)
            pq = cv2.undistortPoints(pq.reshape(-1, 1, 2), calibration.K, distortion, P=calibration.K).reshape(-1, 2)
            pc = cv2.undistortPoints(pc.reshape(-1, 1, 2), calibration.K, distortion, P=calibration.K).reshape(-1, 2)
        if calibration is not None:
            model, mask = cv2.findEssentialMat(pc, pq, calibration.K, cv2.USAC_MAGSAC, self.confidence,
                                               self.threshold_px, self.max_iterations)
            model_ok = model is not None and model.shape == (3, 3)
            width, height = calibration.width, calibration.height
        else:
            model, mask = cv2.findFundamentalMat(pc, pq, cv2.USAC_MAGSAC, self.threshold_px, self.confidence,
                                                 self.max_iterations)
            model_ok = model is not None and model.shape == (3, 3)
            both = np.vstack([query.keypoints, candidate.keypoints])
            width, height = float(both[:, 0].max()) + 1, float(both[:, 1].max()) + 1
        if not model_ok or mask is None:
            return Verification(False, TOO_FEW_INLIERS, n_matches, 0)
        inliers = np.flatnonzero(mask.ravel())
        n_inliers = len(inliers)
        if n_inliers < self.min_inliers:
            return Verification(False, TOO_FEW_INLIERS, n_matches, n_inliers)
        if n_inliers < self.min_inlier_ratio * n_matches:
            return Verification(False, LOW_INLIER_RATIO, n_matches, n_inliers)
        cells = min(_occupied_cells(pq[inliers], width, height, self.GRID),
                    _occupied_cells(pc[inliers], width, height, self.GRID))
        if cells < self.min_cells:
            return Verification(False, NARROW_INLIERS, n_matches, n_inliers)
        return Verification(True, SAME_PLACE_TWO_VIEW, n_matches, n_inliers, query_inliers=query_idx[inliers],
                            candidate_inliers=candidate_idx[inliers])

"""Geometric verification on synthetic views with known relative pose."""

import cv2
import gtsam
import numpy as np
import pytest

from keyplaces.core.types import Calibration
from keyplaces.loopclosure.verification import (
    ACCEPTED,
    PNP_FAILED,
    TOO_FEW_FEATURES,
    TOO_FEW_INLIERS,
    TOO_FEW_MATCHES,
    WEAK_GEOMETRY,
    KeyframeData,
    LoopVerifier,
    leave_one_out_covariances,
    match_descriptors,
    pnp_covariance,
    pnp_information_terms,
    translation_sigma,
    verify_loop,
)

CALIB = Calibration(fx=500.0, fy=500.0, cx=320.0, cy=240.0, width=640, height=480)


def pose(rotvec, translation):
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rotvec, np.float64))[0]
    T[:3, 3] = translation
    return T


def project(points_c, calib=CALIB):
    uv = points_c[:, :2] / points_c[:, 2:3] * [calib.fx, calib.fy] + [calib.cx, calib.cy]
    inside = (points_c[:, 2] > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < calib.width) & (uv[:, 1] >= 0) \
        & (uv[:, 1] < calib.height)
    return uv, inside


def flip_bits(descriptors, n_bits, rng):
    out = descriptors.copy()
    for row in out:
        for bit in rng.choice(256, n_bits, replace=False):
            row[bit // 8] ^= np.uint8(1 << (bit % 8))
    return out


def synthetic_pair(T_c_q, n_points=600, outlier_fraction=0.0, pixel_noise=0.5, seed=0):
    """A candidate keyframe with 3D points and a query keyframe seeing the same landmarks from T_c_q.

    Returns (query, candidate, outlier mask over the query's keypoints).
    """
    rng = np.random.default_rng(seed)
    points_c = np.column_stack([rng.uniform(-15, 15, n_points), rng.uniform(-4, 4, n_points),
                                rng.uniform(4, 40, n_points)])
    T_q_c = np.linalg.inv(T_c_q)
    points_q = points_c @ T_q_c[:3, :3].T + T_q_c[:3, 3]
    uv_c, in_c = project(points_c)
    uv_q, in_q = project(points_q)
    keep = in_c & in_q
    points_c, uv_c, uv_q = points_c[keep], uv_c[keep], uv_q[keep]
    n = len(points_c)
    descriptors = rng.integers(0, 256, (n, 32), dtype=np.uint8)

    uv_q = uv_q + rng.normal(0, pixel_noise, uv_q.shape)
    outliers = rng.random(n) < outlier_fraction
    uv_q[outliers] = rng.uniform([0, 0], [CALIB.width, CALIB.height], (outliers.sum(), 2))
    order = rng.permutation(n)  # the query lists its features in another order
    query = KeyframeData(uv_q[order], flip_bits(descriptors, 10, rng)[order], np.full((n, 3), np.nan), frame_id=1)
    candidate = KeyframeData(uv_c + rng.normal(0, pixel_noise, uv_c.shape), descriptors, points_c, frame_id=0)
    return query, candidate, outliers[order]


def rotation_error_deg(T_a, T_b):
    R = T_a[:3, :3].T @ T_b[:3, :3]
    return np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


T_TRUE = pose([0.02, 0.15, -0.01], [0.8, -0.1, 2.0])


def test_recovers_known_relative_pose():
    query, candidate, _ = synthetic_pair(T_TRUE)
    result = verify_loop(query, candidate, CALIB, min_inliers=30)
    assert result.accepted and result.reason == ACCEPTED
    assert result.n_inliers > 0.9 * len(query)
    assert np.linalg.norm(result.T_candidate_query[:3, 3] - T_TRUE[:3, 3]) < 0.05
    assert rotation_error_deg(result.T_candidate_query, T_TRUE) < 0.1
    assert result.reprojection_rms_px < 1.5
    assert result.covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(result.covariance) > 0)


def test_outliers_are_rejected_by_ransac():
    query, candidate, outliers = synthetic_pair(T_TRUE, outlier_fraction=0.4, seed=1)
    result = verify_loop(query, candidate, CALIB, min_inliers=30)
    assert result.accepted
    inlier_set = set(result.query_inliers.tolist())
    true_outliers = set(np.flatnonzero(outliers).tolist())
    # Almost no outlier survives (a random pixel may land within 2 px of the truth by chance).
    assert len(inlier_set & true_outliers) <= 0.02 * len(true_outliers)
    assert len(inlier_set) >= 0.9 * (len(query) - len(true_outliers))
    assert np.linalg.norm(result.T_candidate_query[:3, 3] - T_TRUE[:3, 3]) < 0.05
    assert rotation_error_deg(result.T_candidate_query, T_TRUE) < 0.1


def test_non_matching_pair_is_rejected():
    query, _, _ = synthetic_pair(T_TRUE, seed=2)
    _, other, _ = synthetic_pair(T_TRUE, seed=3)
    result = verify_loop(query, other, CALIB, min_inliers=30)
    assert not result.accepted
    assert result.reason in (TOO_FEW_MATCHES, TOO_FEW_INLIERS)
    assert result.T_candidate_query is None


def test_same_descriptors_wrong_geometry_is_rejected():
    """Matching descriptors but shuffled 3D points: matching passes, geometry must not."""
    query, candidate, _ = synthetic_pair(T_TRUE, seed=4)
    rng = np.random.default_rng(0)
    shuffled = KeyframeData(candidate.keypoints, candidate.descriptors, candidate.points_c[rng.permutation(len(candidate))])
    result = verify_loop(query, shuffled, CALIB, min_inliers=30)
    assert not result.accepted and result.reason in (TOO_FEW_INLIERS, PNP_FAILED)
    assert result.n_matches > 0.9 * len(query)


def test_unknown_depths_are_skipped():
    query, candidate, _ = synthetic_pair(T_TRUE, seed=5)
    points = candidate.points_c.copy()
    points[: len(points) - 20] = np.nan
    sparse = KeyframeData(candidate.keypoints, candidate.descriptors, points)
    assert verify_loop(query, sparse, CALIB, min_inliers=30).reason == TOO_FEW_FEATURES
    points = candidate.points_c.copy()
    points[::2] = np.nan
    half = KeyframeData(candidate.keypoints, candidate.descriptors, points)
    result = verify_loop(query, half, CALIB, min_inliers=30)
    assert result.accepted
    assert np.all(np.isfinite(half.points_c[result.candidate_inliers]))


def test_float_descriptors_use_l2():
    rng = np.random.default_rng(6)
    a = rng.normal(size=(200, 64)).astype(np.float32)
    b = a + rng.normal(0, 0.05, a.shape).astype(np.float32)
    order = rng.permutation(200)
    qi, ci = match_descriptors(b[order], a, ratio=0.8)
    assert len(qi) == 200
    np.testing.assert_array_equal(order[qi], ci)
    with pytest.raises(ValueError, match="descriptors differ"):
        match_descriptors(a, (a > 0).astype(np.uint8))


def test_covariance_matches_monte_carlo_of_refinement():
    """The Jacobian covariance predicts the spread of the refined pose under pixel noise."""
    rng = np.random.default_rng(7)
    points_c = np.column_stack([rng.uniform(-10, 10, 150), rng.uniform(-3, 3, 150), rng.uniform(5, 30, 150)])
    T_q_c = np.linalg.inv(T_TRUE)
    points_q = points_c @ T_q_c[:3, :3].T + T_q_c[:3, 3]
    uv, _ = project(points_q)
    sigma = 1.0
    predicted = pnp_covariance(points_q, CALIB.K, sigma)
    rvec0 = cv2.Rodrigues(T_q_c[:3, :3])[0]
    tvec0 = T_q_c[:3, 3].reshape(3, 1).copy()
    nominal = gtsam.Pose3(T_TRUE)
    samples = []
    for _ in range(400):
        noisy = uv + rng.normal(0, sigma, uv.shape)
        rvec, tvec = cv2.solvePnPRefineLM(points_c, noisy, CALIB.K, None, rvec0.copy(), tvec0.copy())
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = tvec.ravel()
        samples.append(nominal.localCoordinates(gtsam.Pose3(np.linalg.inv(T))))
    sampled = np.cov(np.array(samples).T)
    np.testing.assert_allclose(np.diag(sampled), np.diag(predicted), rtol=0.25)


def test_verifier_is_deterministic_and_validates_parameters():
    query, candidate, _ = synthetic_pair(T_TRUE, outlier_fraction=0.3, seed=8)
    verifier = LoopVerifier(min_inliers=30)
    a = verifier.verify(query, candidate, CALIB)
    b = verifier.verify(query, candidate, CALIB)
    np.testing.assert_array_equal(a.T_candidate_query, b.T_candidate_query)
    assert a.n_inliers == b.n_inliers
    with pytest.raises(ValueError, match="ratio"):
        LoopVerifier(ratio=1.5)
    with pytest.raises(ValueError, match="min_inliers"):
        LoopVerifier(min_inliers=2)
    with pytest.raises(ValueError, match="points_c shape"):
        KeyframeData(np.zeros((3, 2)), np.zeros((3, 32), np.uint8), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="uint8"):
        KeyframeData(np.zeros((3, 2)), np.zeros((3, 32), np.int32), np.zeros((3, 3)))


def test_config_factory_builds_a_working_verifier():
    from pydantic import ValidationError

    from keyplaces.loopclosure.config import LoopClosureConfig, get_pose_graph, get_verifier
    from keyplaces.loopclosure.posegraph import PoseGraph, SparsePoseGraph

    config = LoopClosureConfig(min_inliers=500)
    query, candidate, _ = synthetic_pair(T_TRUE, seed=9)
    assert len(query) < 500
    assert not get_verifier(config).verify(query, candidate, CALIB).accepted
    assert get_verifier(LoopClosureConfig(min_inliers=30)).verify(query, candidate, CALIB).accepted
    assert isinstance(get_pose_graph(config), PoseGraph)
    assert isinstance(get_pose_graph(LoopClosureConfig(sparse_map=True)), SparsePoseGraph)
    with pytest.raises(ValidationError):
        LoopClosureConfig(robust_kernel="tukey")
    with pytest.raises(ValidationError):
        LoopClosureConfig(unknown_key=1)


# The synthetic world's stereo camera: 320x240, a 12 cm baseline, so a wall 14 m away has 2 px of disparity.
STEREO = Calibration(fx=228.5, fy=228.5, cx=159.5, cy=119.5, width=320, height=240, baseline_m=0.12)
T_BEHIND = pose([0, 0, 0], [0, 0, -5.0])  # the query 5 m behind the candidate, looking the same way


def project_stereo(points_c):
    return points_c[:, :2] / points_c[:, 2:3] * [STEREO.fx, STEREO.fy] + [STEREO.cx, STEREO.cy]


def far_wall_pair(T_c_q, n=45, extra=None, n_outliers=0, seed=0):
    """A wall patch 13-15 m from the candidate, seen in a 60x30 px window (weak geometry), plus
    `extra` = ((K, 3) candidate points, (K, 2) query pixels) and random outlier matches.
    Returns (query, candidate)."""
    rng = np.random.default_rng(seed)
    uv_c = np.column_stack([rng.uniform(130, 190, n), rng.uniform(100, 130, n)])
    z = rng.uniform(13, 15, n)
    points_c = np.column_stack([(uv_c[:, 0] - STEREO.cx) * z / STEREO.fx, (uv_c[:, 1] - STEREO.cy) * z / STEREO.fy, z])
    T_q_c = np.linalg.inv(T_c_q)
    uv_q = project_stereo(points_c @ T_q_c[:3, :3].T + T_q_c[:3, 3]) + rng.normal(0, 0.5, (n, 2))
    if extra is not None:
        points_c = np.vstack([points_c, extra[0]])
        uv_c = np.vstack([uv_c, project_stereo(extra[0])])
        uv_q = np.vstack([uv_q, extra[1]])
    points_c = np.vstack([points_c, np.column_stack([rng.uniform(-3, 3, (n_outliers, 2)), rng.uniform(3, 15, n_outliers)])])
    uv_c = np.vstack([uv_c, rng.uniform([0, 0], [STEREO.width, STEREO.height], (n_outliers, 2))])
    uv_q = np.vstack([uv_q, rng.uniform([0, 0], [STEREO.width, STEREO.height], (n_outliers, 2))])
    descriptors = rng.integers(0, 256, (len(points_c), 32), dtype=np.uint8)
    query = KeyframeData(uv_q, flip_bits(descriptors, 10, rng), np.full(points_c.shape, np.nan), frame_id=1)
    return query, KeyframeData(uv_c, descriptors, points_c, frame_id=0)


def sideways_along_the_wall(query, candidate, dx):
    """T_c_q moved dx metres sideways from T_BEHIND and turned so the wall stays in place: the pose
    the wall's points barely tell from the true one."""
    from scipy.optimize import least_squares

    def residuals(p):
        T_q_c = np.linalg.inv(pose(p[:3], [dx, p[3], p[4]]))
        return (project_stereo(candidate.points_c @ T_q_c[:3, :3].T + T_q_c[:3, 3]) - query.keypoints).ravel()

    p = least_squares(residuals, np.array([0, 0, 0, 0, -5.0])).x
    return pose(p[:3], [dx, p[3], p[4]])


def test_a_far_narrow_patch_is_weak_geometry():
    """Every point within the RANSAC threshold, the pose within 0.15 m, yet its own covariance
    says it is uncertain by more than the bound: rejected, with the figure reported."""
    query, candidate = far_wall_pair(T_BEHIND)
    unbounded = LoopVerifier(max_translation_sigma_m=None).verify(query, candidate, STEREO)
    assert unbounded.accepted and unbounded.n_inliers == 45
    assert unbounded.translation_sigma_m > 0.4
    result = LoopVerifier().verify(query, candidate, STEREO)
    assert not result.accepted and result.reason == WEAK_GEOMETRY
    # the loose pose is still given (a same-place link for the place groups, not a loop factor)
    np.testing.assert_allclose(result.T_candidate_query, unbounded.T_candidate_query)
    np.testing.assert_allclose(result.covariance, unbounded.covariance)
    assert result.translation_sigma_m == pytest.approx(unbounded.translation_sigma_m)
    assert LoopVerifier(max_translation_sigma_m=0.6).verify(query, candidate, STEREO).accepted


def test_a_near_mismatch_absorbed_by_weak_geometry_is_rejected():
    """The synthetic world's failure: one wrong near point fits a pose 0.7 m sideways that the far
    wall cannot rule out; RANSAC takes it in and the pose follows it."""
    query, candidate = far_wall_pair(T_BEHIND)
    near_point = np.array([[2.0, 1.5, 4.0]])
    T_wrong_q_c = np.linalg.inv(sideways_along_the_wall(query, candidate, 0.7))
    near_pixel = project_stereo(near_point @ T_wrong_q_c[:3, :3].T + T_wrong_q_c[:3, 3])
    query, candidate = far_wall_pair(T_BEHIND, extra=(near_point, near_pixel), n_outliers=25, seed=0)
    unbounded = LoopVerifier(max_translation_sigma_m=None).verify(query, candidate, STEREO)
    assert unbounded.accepted and unbounded.n_inliers == 46  # the wall and the mismatch
    assert np.linalg.norm(unbounded.T_candidate_query[:3, 3] - T_BEHIND[:3, 3]) > 0.5
    result = LoopVerifier().verify(query, candidate, STEREO)
    assert not result.accepted and result.reason == WEAK_GEOMETRY


def test_the_bound_keeps_well_spread_loops():
    query, candidate, _ = synthetic_pair(T_TRUE, outlier_fraction=0.3, seed=10)
    result = LoopVerifier().verify(query, candidate, CALIB)
    assert result.accepted and result.translation_sigma_m < 0.05


def test_leave_one_out_covariances_match_refitting_without_each_point():
    rng = np.random.default_rng(11)
    points_q = np.column_stack([rng.uniform(-5, 5, 12), rng.uniform(-2, 2, 12), rng.uniform(4, 20, 12)])
    terms = pnp_information_terms(points_q, CALIB.K, 1.0)
    held_out = leave_one_out_covariances(terms)
    for i in range(len(points_q)):
        expected = pnp_covariance(np.delete(points_q, i, axis=0), CALIB.K, 1.0)
        np.testing.assert_allclose(held_out[i], expected, rtol=1e-6, atol=1e-12)
    assert np.all(translation_sigma(held_out) >= translation_sigma(np.linalg.inv(terms.sum(axis=0))))
    # Three points (six equations) determine a pose, two do not: each one left out, unbounded.
    three = pnp_information_terms(points_q[:3], CALIB.K, 1.0)
    assert np.isfinite(translation_sigma(np.linalg.inv(three.sum(axis=0))))
    assert np.all(np.isinf(translation_sigma(leave_one_out_covariances(three))))
    with pytest.raises(ValueError, match="max_translation_sigma_m"):
        LoopVerifier(max_translation_sigma_m=0.0)

"""Unit tests of keyplaces.evaluation with known answers."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from keyplaces.evaluation import (EvaluationError, absolute_trajectory_error, align_trajectory,
                                  associate_by_index, associate_by_timestamp, kept_percent,
                                  kitti_odometry_error, pr_from_candidates, pr_from_similarity,
                                  precision_recall, relative_pose_error, revisit_ground_truth,
                                  segmentation_scores, umeyama, visits_with_selection)
from keyplaces.evaluation.alignment import Alignment, AlignmentKind


def random_walk(n: int, seed: int = 0, step_m: float = 1.0) -> np.ndarray:
    """(n, 4, 4) poses of a wandering camera, about `step_m` apart."""
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    for i in range(1, n):
        delta = np.eye(4)
        delta[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.05, 3)).as_matrix()
        delta[:3, 3] = [rng.normal(0, 0.1), rng.normal(0, 0.05), step_m]
        poses[i] = poses[i - 1] @ delta
    return poses


def similarity_transform(seed: int = 1, scale: float = 2.5) -> Alignment:
    rng = np.random.default_rng(seed)
    return Alignment(AlignmentKind.SIM3, Rotation.random(random_state=seed).as_matrix(), rng.normal(0, 10, 3), scale)


def test_sim3_alignment_recovers_a_known_similarity_and_gives_zero_ate():
    reference = random_walk(200)
    known = similarity_transform(scale=2.5)
    inverse = Alignment(AlignmentKind.SIM3, known.rotation.T, -known.rotation.T @ known.translation / known.scale,
                        1 / known.scale)
    estimate = inverse.apply(reference)  # the reference seen in another frame at another scale
    ate = absolute_trajectory_error(estimate, reference, "sim3")
    assert ate.stats.rmse < 1e-9 and ate.stats.max < 1e-9
    assert ate.alignment.scale == pytest.approx(2.5, rel=1e-12)
    np.testing.assert_allclose(ate.alignment.rotation, known.rotation, atol=1e-12)
    np.testing.assert_allclose(ate.alignment.translation, known.translation, atol=1e-9)
    # SE(3) alignment cannot undo the scale, so it leaves a large error.
    assert absolute_trajectory_error(estimate, reference, "se3").stats.rmse > 10


def test_se3_alignment_of_rigidly_moved_trajectory_is_exact_and_rpe_is_zero():
    reference = random_walk(100, seed=3)
    moved = Alignment(AlignmentKind.SE3, Rotation.random(random_state=4).as_matrix(), np.array([5.0, -3.0, 1.0]))
    estimate = moved.apply(reference)
    ate = absolute_trajectory_error(estimate, reference, "se3")
    assert ate.stats.rmse < 1e-9 and ate.alignment.scale == 1.0
    rpe = relative_pose_error(estimate, reference)
    assert rpe.translation.max < 1e-9 and rpe.rotation.max < 1e-5
    assert rpe.translation.count == 99


def test_ate_statistics_of_a_known_offset():
    reference = random_walk(50, seed=5)
    estimate = reference.copy()
    estimate[::2, 0, 3] += 0.3  # half the poses off by 0.3 m, no alignment
    ate = absolute_trajectory_error(estimate, reference, "none")
    assert ate.stats.rmse == pytest.approx(0.3 / np.sqrt(2))
    assert ate.stats.mean == pytest.approx(0.15)
    assert ate.stats.std == pytest.approx(0.15)
    assert ate.stats.max == pytest.approx(0.3)


def test_origin_alignment_puts_first_poses_together():
    reference = random_walk(30, seed=6)
    moved = similarity_transform(seed=7, scale=1.0).apply(reference)
    alignment = align_trajectory(moved, reference, "origin")
    np.testing.assert_allclose(alignment.apply(moved)[0], reference[0], atol=1e-12)
    assert absolute_trajectory_error(moved, reference, "origin").stats.max < 1e-9


def test_umeyama_rejects_collinear_points():
    line = np.column_stack([np.arange(10.0), np.zeros(10), np.zeros(10)])
    with pytest.raises(EvaluationError, match="collinear"):
        umeyama(line, line, with_scale=True)


def test_rpe_of_a_constant_step_error_and_pairs_by_metres():
    reference = np.tile(np.eye(4), (11, 1, 1))
    reference[:, 2, 3] = np.arange(11.0)  # 1 m steps forward
    estimate = reference.copy()
    estimate[:, 2, 3] = 1.1 * np.arange(11.0)  # 10% long
    rpe = relative_pose_error(estimate, reference)
    np.testing.assert_allclose(rpe.translation_m, 0.1)
    every_two = relative_pose_error(estimate, reference, delta=2, all_pairs=False)
    np.testing.assert_array_equal(every_two.pairs[:, 0], [0, 2, 4, 6, 8])
    np.testing.assert_allclose(every_two.translation_m, 0.2)
    by_metres = relative_pose_error(estimate, reference, delta=2, delta_unit="m", pairs_from_reference=True)
    np.testing.assert_array_equal(by_metres.pairs[:, 1] - by_metres.pairs[:, 0], 2)
    np.testing.assert_allclose(by_metres.translation_m, 0.2)


def devkit_translation_error(estimate: np.ndarray, reference: np.ndarray, lengths) -> float:
    """The devkit's loops, written out literally: mean |t(inv(dP) dQ)| / L over all segments, in %."""
    dist = [0.0]
    for a, b in zip(reference[:-1], reference[1:]):
        dist.append(dist[-1] + float(np.linalg.norm(b[:3, 3] - a[:3, 3])))
    errors = []
    for first in range(0, len(reference), 10):
        for length in lengths:
            last = next((i for i in range(first, len(dist)) if dist[i] > dist[first] + length), None)
            if last is None:
                continue
            d_est = np.linalg.inv(estimate[first]) @ estimate[last]
            d_ref = np.linalg.inv(reference[first]) @ reference[last]
            errors.append(np.linalg.norm((np.linalg.inv(d_est) @ d_ref)[:3, 3]) / length)
    return 100 * float(np.mean(errors))


def straight_line(n: int, step_m: float) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = step_m * np.arange(n)
    return poses


def test_kitti_metric_of_a_constant_scale_error():
    reference = straight_line(9000, 0.125)  # 1.1 km in 12.5 cm steps
    estimate = reference.copy()
    estimate[:, :3, 3] *= 1.02  # every displacement 2% too long, rotations exact
    result = kitti_odometry_error(estimate, reference)
    assert result.standard_lengths and result.note == ""
    # A segment ends at the first frame past L, so it overshoots L by one step: 2% * (L + 0.125) / L.
    assert result.t_err_percent == pytest.approx(2.0, rel=2e-3)
    assert result.r_err_deg_per_100m == pytest.approx(0.0, abs=1e-6)
    for length, figures in result.per_length.items():
        assert figures["t_err_percent"] == pytest.approx(2.0 * (length + 0.125) / length, rel=1e-9)
    assert set(result.per_length) == {100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0}
    assert np.all(result.segments[:, 0] % 10 == 0)


def test_kitti_metric_follows_the_devkit_on_a_wandering_path():
    reference = random_walk(1000, seed=8, step_m=1.0)
    estimate = reference.copy()
    estimate[:, :3, 3] *= 1.02
    result = kitti_odometry_error(estimate, reference)
    expected = devkit_translation_error(estimate, reference, result.segment_lengths_m)
    assert result.t_err_percent == pytest.approx(expected, rel=1e-9)
    # The error of a scaled path is 2% of each segment's displacement, less than its path length.
    assert 0.5 < result.t_err_percent < 2.0


def test_kitti_metric_on_a_short_sequence_uses_shorter_segments_and_says_so():
    reference = straight_line(801, 0.0625)  # 50 m
    estimate = reference.copy()
    estimate[:, :3, 3] *= 0.95
    result = kitti_odometry_error(estimate, reference)
    assert not result.standard_lengths
    assert "shorter than the standard 100 m" in result.note
    np.testing.assert_allclose(result.segment_lengths_m, np.arange(1, 9) * 5.0)
    assert result.t_err_percent == pytest.approx(5.0, rel=2e-2)
    assert result.t_err_percent == pytest.approx(
        devkit_translation_error(estimate, reference, result.segment_lengths_m), rel=1e-9)


def test_kitti_metric_of_a_known_heading_drift():
    # Straight 1 m steps; the estimate turns 0.01 deg per metre of travel about the vertical axis.
    n = 1001
    reference = np.tile(np.eye(4), (n, 1, 1))
    reference[:, 2, 3] = np.arange(n)
    step = np.eye(4)
    step[:3, :3] = Rotation.from_euler("y", 0.01, degrees=True).as_matrix()
    step[2, 3] = 1.0
    estimate = np.tile(np.eye(4), (n, 1, 1))
    for i in range(1, n):
        estimate[i] = estimate[i - 1] @ step
    result = kitti_odometry_error(estimate, reference)
    # A segment of L metres spans L + 1 frames (the first one past L), so its angle is (L + 1) * 0.01 deg.
    expected = np.mean([(length + 1) * 0.01 / length * 100 for length in result.segments[:, 1]])
    assert result.r_err_deg_per_100m == pytest.approx(expected, rel=1e-6)


def test_associate_by_timestamp_nearest_within_tolerance():
    estimate_t = np.array([0.0, 0.1, 0.205, 0.5, 0.6])
    reference_t = np.array([0.001, 0.099, 0.2, 0.3, 0.609])
    est_idx, ref_idx = associate_by_timestamp(estimate_t, reference_t, max_diff_s=0.01)
    np.testing.assert_array_equal(est_idx, [0, 1, 2, 4])
    np.testing.assert_array_equal(ref_idx, [0, 1, 2, 4])
    # Unsorted reference stamps give the same pairs, by their own indices.
    perm = np.array([3, 0, 4, 2, 1])
    est2, ref2 = associate_by_timestamp(estimate_t, reference_t[perm], max_diff_s=0.01)
    np.testing.assert_array_equal(est2, est_idx)
    np.testing.assert_array_equal(perm[ref2], ref_idx)
    with pytest.raises(EvaluationError, match="within"):
        associate_by_timestamp(estimate_t + 100, reference_t)


def test_associate_by_timestamp_uses_each_reference_once():
    est_idx, ref_idx = associate_by_timestamp(np.array([1.0, 1.004, 1.009]), np.array([1.005]), max_diff_s=0.01)
    np.testing.assert_array_equal(est_idx, [1])
    np.testing.assert_array_equal(ref_idx, [0])


def test_associate_by_index():
    est, ref = associate_by_index(3, 5)
    np.testing.assert_array_equal(est, [0, 1, 2])
    with pytest.raises(EvaluationError, match="line by line"):
        associate_by_index(6, 5)


def loop_trajectory() -> np.ndarray:
    """Frames 0..9 drive 10 m forward; 10..19 come back along the same road facing forward again."""
    poses = np.tile(np.eye(4), (20, 1, 1))
    poses[:10, 2, 3] = np.arange(10)
    poses[10:, 2, 3] = np.arange(10)
    poses[10:, 0, 3] = 0.5
    return poses


def test_revisit_ground_truth_by_distance_angle_and_gap():
    poses = loop_trajectory()
    gt = revisit_ground_truth(poses, max_distance_m=0.6, max_angle_deg=30, min_gap_frames=5)
    np.testing.assert_array_equal(gt.pairs, np.column_stack([np.arange(10, 20), np.arange(10)]))
    facing_back = poses.copy()
    facing_back[10:, :3, :3] = Rotation.from_euler("y", 180, degrees=True).as_matrix()
    assert len(revisit_ground_truth(facing_back, 0.6, 30, 5).pairs) == 0
    assert len(revisit_ground_truth(facing_back, 0.6, 180, 5).pairs) == 10
    # A huge radius with the gap: every pair at least 5 frames apart.
    gt_all = revisit_ground_truth(poses, 100.0, 180, 5)
    assert len(gt_all.pairs) == sum(max(0, i - 4) for i in range(20))


def test_precision_recall_on_a_toy_similarity_matrix_by_hand():
    # Four frames; with min_gap 2, frame 2 may match 0, frame 3 may match 0 or 1.
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, 2, 3] = [0.0, 10.0, 0.0, 10.2]  # frame 2 revisits 0, frame 3 revisits 1
    gt = revisit_ground_truth(poses, 1.0, 30, min_gap_frames=2)
    np.testing.assert_array_equal(gt.pairs, [[2, 0], [3, 1]])
    similarity = np.full((4, 4), np.nan)
    similarity[2, 0] = 0.6         # frame 2: best claim 0 (correct), score 0.6
    similarity[3, 0] = 0.9         # frame 3: best claim 0 (wrong), score 0.9
    similarity[3, 1] = 0.5
    pr = pr_from_similarity(similarity, gt)
    # Sorted claims: 0.9 wrong, 0.6 right. Thresholds 0.9: P=0, R=0; 0.6: P=1/2, R=1/2.
    np.testing.assert_allclose(pr.thresholds, [0.9, 0.6])
    np.testing.assert_allclose(pr.precision, [0.0, 0.5])
    np.testing.assert_allclose(pr.recall, [0.0, 0.5])
    assert pr.average_precision == pytest.approx(0.25)
    assert pr.max_recall_at_full_precision == 0.0
    similarity[3, 1] = 0.95        # now frame 3 claims 1, correctly, with the top score
    pr = pr_from_similarity(similarity, gt)
    np.testing.assert_allclose(pr.precision, [1.0, 1.0])
    np.testing.assert_allclose(pr.recall, [0.5, 1.0])
    assert pr.average_precision == pytest.approx(1.0)
    assert pr.max_recall_at_full_precision == 1.0


def test_precision_recall_of_scored_candidates_with_ties_and_several_per_query():
    poses = loop_trajectory()
    gt = revisit_ground_truth(poses, 0.6, 30, 5)
    query = np.array([10, 10, 11, 12, 13])
    match = np.array([0, 3, 1, 9, 8])
    score = np.array([0.8, 0.9, 0.7, 0.7, 0.2])  # query 10's best claim is the wrong 3
    pr = pr_from_candidates(query, match, score, gt)
    # Claims: 0.9 wrong; 0.7 x2 (11->1 right, 12->9 wrong) tied; 0.2 wrong. 10 revisiting queries.
    np.testing.assert_allclose(pr.thresholds, [0.9, 0.7, 0.2])
    np.testing.assert_allclose(pr.precision, [0.0, 1 / 3, 1 / 4])
    np.testing.assert_allclose(pr.recall, [0.0, 0.1, 0.1])
    assert pr.average_precision == pytest.approx(0.1 / 3)
    # Against scikit-learn when the recall denominator is the number of correct claims.
    from sklearn.metrics import average_precision_score
    rng = np.random.default_rng(0)
    scores, correct = rng.random(200), rng.random(200) < 0.3
    ours = precision_recall(scores, correct, int(correct.sum()))
    assert ours.average_precision == pytest.approx(average_precision_score(correct, scores), abs=1e-12)


def test_segmentation_scores_and_sparsity():
    truth = np.array([0, 0, 0, 1, 1, 1, 2, 2, -1])
    relabelled = np.array([5, 5, 5, 7, 7, 7, 9, 9, 3])
    scores = segmentation_scores(relabelled, truth)
    assert scores["ari"] == pytest.approx(1.0) and scores["nmi"] == pytest.approx(1.0) and scores["frames"] == 8
    merged = segmentation_scores(np.array([0, 0, 0, 0, 0, 0, 1, 1, 1]), truth)
    assert merged["ari"] < 1.0
    # places 0 and 1 in one class: completeness stays 1, homogeneity falls
    assert merged["completeness"] == pytest.approx(1.0) and merged["homogeneity"] < 0.7
    # each place split in two, plus a noise frame: homogeneity stays 1, completeness falls
    split = segmentation_scores(np.array([0, 0, 1, 2, 2, 3, 4, -1, 9]), truth)
    assert split["homogeneity"] == pytest.approx(1.0) and split["completeness"] < 0.7
    assert (split["classes"], split["true_classes"], split["noise_fraction"]) == (5, 3, pytest.approx(1 / 8))
    for result in (scores, merged, split):
        h, c = result["homogeneity"], result["completeness"]
        assert result["nmi"] == pytest.approx(2 * h * c / (h + c))
    assert kept_percent(9, 1250) == pytest.approx(0.72)
    with pytest.raises(EvaluationError):
        kept_percent(3, 2)


def test_visits_with_a_selected_frame_count_each_lap_of_a_place():
    # place 0 visited twice, place 1 twice (an unlabelled gap between), frames 2 and 25 selected
    truth = np.array([0] * 10 + [1] * 10 + [0] * 10 + [-1] * 3 + [1] * 5)
    got = visits_with_selection(truth, np.array([25, 2]))
    assert got == {"visits": 4, "with_selected": 2, "missed": [[1, 10, 19], [1, 33, 37]]}
    assert visits_with_selection(truth, np.array([], dtype=int))["with_selected"] == 0
    with pytest.raises(EvaluationError, match="outside the 38 labelled frames"):
        visits_with_selection(truth, np.array([38]))


def test_bad_inputs_raise_clear_errors():
    poses = random_walk(10)
    with pytest.raises(EvaluationError, match="associate"):
        absolute_trajectory_error(poses[:5], poses)
    broken = poses.copy()
    broken[3, 0, 3] = np.nan
    with pytest.raises(EvaluationError, match="not finite"):
        absolute_trajectory_error(broken, poses)
    with pytest.raises(EvaluationError, match="no pose pairs"):
        relative_pose_error(poses, poses, delta=50)

"""The synthetic world: ground truth consistent with what is rendered, determinism, loader registration."""

import numpy as np
import pytest
from conftest import sampson_errors

from keyplaces.core.errors import ConfigError
from keyplaces.core.types import SensorKind
from keyplaces.datasets import open_sequence
from keyplaces.datasets.synthetic import SyntheticConfig, SyntheticSequence


def small(**options) -> SyntheticSequence:
    return SyntheticSequence(SyntheticConfig(width=160, height=120, **options))


def test_open_sequence_by_format_gives_lazy_stereo_frames_with_depth():
    seq = open_sequence("synthetic", format="synthetic", frames=20, width=160, height=120)
    assert len(seq) == 20 and seq.calibration.sensor is SensorKind.STEREO
    frame = seq[5]
    assert frame.left.shape == (120, 160) and frame.left.dtype == np.uint8
    assert frame.right.shape == (120, 160) and frame.depth_m.dtype == np.float32
    assert np.all(frame.depth_m > 0.5) and np.all(frame.depth_m < 40)
    np.testing.assert_allclose(frame.T_w_c, seq.gt_poses[5])
    np.testing.assert_allclose(seq.gt_poses[0], np.eye(4), atol=1e-12)


def test_bad_option_is_a_config_error_naming_it():
    with pytest.raises(ConfigError, match="frames"):
        open_sequence("synthetic", format="synthetic", frames=0)


def test_same_seed_same_bytes_other_seed_other_images():
    a, b, c = small(frames=30, seed=3), small(frames=30, seed=3), small(frames=30, seed=4)
    for i in (0, 17):
        fa, fb = a[i], b[i]
        assert fa.left.tobytes() == fb.left.tobytes() and fa.right.tobytes() == fb.right.tobytes()
        assert fa.depth_m.tobytes() == fb.depth_m.tobytes()
    np.testing.assert_array_equal(a.gt_poses, b.gt_poses)
    assert np.mean(np.abs(a[0].left.astype(int) - c[0].left.astype(int))) > 10


def test_block_matching_disparity_agrees_with_ground_truth_depth():
    import cv2

    seq = SyntheticSequence(SyntheticConfig(width=320, height=240, frames=60, speed_m_s=1.0))
    cal = seq.calibration
    errors = []
    for i in (10, 45):
        frame = seq[i]
        matcher = cv2.StereoSGBM_create(minDisparity=0, numDisparities=32, blockSize=7, P1=8 * 49, P2=32 * 49,
                                        uniquenessRatio=10, mode=cv2.STEREO_SGBM_MODE_HH)
        disparity = matcher.compute(frame.left, frame.right).astype(np.float32) / 16.0
        depth_bm = np.where(disparity > 1.0, cal.fx * cal.baseline_m / np.maximum(disparity, 1e-6), 0)
        both = (depth_bm > 0) & (frame.depth_m > 0)
        assert both.mean() > 0.3
        errors.append(np.abs(depth_bm[both] - frame.depth_m[both]) / frame.depth_m[both])
    assert np.median(np.concatenate(errors)) < 0.02


def test_feature_matches_obey_epipolar_geometry_of_ground_truth_motion():
    import cv2

    seq = SyntheticSequence(SyntheticConfig(width=640, height=480, frames=40, speed_m_s=1.0))
    a, b = seq[5], seq[12]
    # SIFT localises to a tenth of a pixel, so the residual measures the renderer, not the detector
    # (ORB's unrefined pyramid keypoints give a median near 0.4 px on the same pair).
    sift = cv2.SIFT_create(nfeatures=1500)
    ka, da = sift.detectAndCompute(a.left, None)
    kb, db = sift.detectAndCompute(b.left, None)
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
    matches = [m for m, n in knn if m.distance < 0.75 * n.distance]
    pa = np.array([ka[m.queryIdx].pt for m in matches])
    pb = np.array([kb[m.trainIdx].pt for m in matches])
    T_b_a = np.linalg.inv(seq.gt_poses[12]) @ seq.gt_poses[5]
    t = T_b_a[:3, 3]
    assert np.linalg.norm(t) > 0.4
    sampson = sampson_errors(pa, pb, T_b_a, seq.calibration.K)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    K_inv = np.linalg.inv(seq.calibration.K)
    xa = np.column_stack([pa, np.ones(len(pa))])
    xb = np.column_stack([pb, np.ones(len(pb))])
    assert len(matches) > 300
    assert np.median(sampson) < 0.5
    # a wrong motion (here: no rotation) must be visibly worse: the check can fail
    F_wrong = K_inv.T @ tx @ K_inv
    wrong = np.abs(np.einsum("ij,ij->i", xb, xa @ F_wrong.T))
    assert np.median(wrong / np.linalg.norm((xa @ F_wrong.T)[:, :2], axis=1)) > 2 * np.median(sampson)


def test_depth_back_projects_onto_the_floor_and_walls():
    seq = small(frames=5)
    frame = seq[0]
    cal = seq.calibration
    v = np.arange(cal.height)[:, None].astype(float)
    height_above_floor = seq.track[0, 3] - frame.depth_m * (v - cal.cy) / cal.fy
    bottom = frame.depth_m[-1] > 0
    np.testing.assert_allclose(height_above_floor[-1][bottom], 0.0, atol=1e-3)
    assert np.all((height_above_floor > -1e-3) & (height_above_floor < seq.world.wall_height_m + 1e-3))


def test_place_labels_follow_the_loop_and_switch_at_area_boundaries():
    seq = SyntheticSequence(SyntheticConfig(width=64, height=48, laps=2))
    loop = seq.world.loop
    labels = seq.gt_place_labels
    changes = np.flatnonzero(np.diff(labels)) + 1
    order = labels[np.concatenate([[0], changes])]
    n = seq.world.n_areas
    np.testing.assert_array_equal(order, np.arange(len(order)) % n)
    cells = seq.world.area_map
    for i in changes:
        # consecutive camera centres lie on either side of one cell edge
        (x0, z0), (x1, z1) = seq.track[i - 1, :2], seq.track[i, :2]
        assert seq.world.area_at(np.array([x0]), np.array([z0]))[0] == labels[i - 1]
        assert seq.world.area_at(np.array([x1]), np.array([z1]))[0] == labels[i]
        crossed_x = np.floor(x0 - seq.world.origin[0]) != np.floor(x1 - seq.world.origin[0])
        crossed_z = np.floor(z0 - seq.world.origin[1]) != np.floor(z1 - seq.world.origin[1])
        assert crossed_x or crossed_z
        s, _ = loop.locate(np.array([[x1, z1]]))
        assert np.min(np.abs(np.mod(s[0] - loop.boundaries + loop.length / 2, loop.length) - loop.length / 2)) < 1.5
    assert cells.max() == n - 1


def test_synth_output_reads_back_through_the_kitti_loader(tmp_path):
    import cv2

    from keyplaces.datasets.synthetic import contact_sheet, write_kitti_layout

    seq = small(frames=12, seed=5)
    write_kitti_layout(seq, tmp_path)
    back = open_sequence(tmp_path)
    assert back.format_name == "kitti" and len(back) == 12
    np.testing.assert_allclose(back.gt_poses, seq.gt_poses, atol=1e-8)
    np.testing.assert_array_equal(back.gt_place_labels, seq.gt_place_labels)
    np.testing.assert_allclose(back.timestamps, seq.timestamps, atol=1e-6)
    assert back.calibration.baseline_m == pytest.approx(seq.calibration.baseline_m)
    assert back.calibration.fx == pytest.approx(seq.calibration.fx)
    for i in (0, 11):
        a, b = seq[i], back[i]
        assert a.left.tobytes() == b.left.tobytes() and a.right.tobytes() == b.right.tobytes()
    depth_mm = cv2.imread(str(tmp_path / "sequences/00/depth/000011.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(depth_mm / 1000.0, seq[11].depth_m, atol=6e-4)
    sheet = cv2.imread(str(contact_sheet(seq, tmp_path / "sheet.png", per_area=2)))
    assert sheet.shape[0] >= 2 * 60


def test_static_mode_labels_time_of_day_over_a_week_and_lighting_changes():
    seq = SyntheticSequence(SyntheticConfig(route="static", width=80, height=60))
    assert len(seq) == 1008
    np.testing.assert_allclose(np.diff(seq.timestamps), 600.0)
    np.testing.assert_allclose(seq.gt_poses, np.eye(4)[None].repeat(1008, 0), atol=1e-12)
    hours = np.mod(9.0 + seq.timestamps / 3600.0, 24.0)
    expected = np.select([(hours >= 6) & (hours < 12), (hours >= 12) & (hours < 17), (hours >= 17) & (hours < 22)],
                         [1, 2, 3], 0)
    np.testing.assert_array_equal(seq.gt_place_labels, expected)
    noon, midnight = seq[int(np.argmin(np.abs(hours - 12)))].left, seq[int(np.argmin(np.abs(hours - 0)))].left
    assert noon.mean() > 2 * midnight.mean()


def test_sensor_noise_and_exposure_change_images_but_not_geometry():
    clean, noisy = small(frames=20), small(frames=20, noise_sigma=4.0, exposure_jitter=0.2, motion_blur_samples=3)
    a, b = clean[10], noisy[10]
    np.testing.assert_array_equal(a.depth_m, b.depth_m)
    diff = b.left.astype(float) - a.left.astype(float)
    assert 2.0 < diff.std() < 40.0
    assert noisy[10].left.tobytes() == b.left.tobytes()


def test_view_labels_name_the_area_ahead_just_before_the_camera_enters_it():
    seq = SyntheticSequence(SyntheticConfig(width=160, height=120, laps=2))
    place, view = seq.gt_place_labels, seq.gt_view_labels
    assert view.shape == place.shape and view.dtype == np.int64
    assert 0.6 <= np.mean(view == place) < 1.0
    for i in np.flatnonzero(view != place):
        ahead = place[i : i + 16]
        # the camera is looking into the area it enters within 15 frames (~3 m), or the route ends first
        assert view[i] in ahead or i + 16 > len(place), i
    middle = np.flatnonzero((place == np.roll(place, 20)) & (place == np.roll(place, -20)))
    for i in middle[:: max(1, len(middle) // 10)]:
        pixels = seq.renderer.area_in_view(*seq.track[i])
        assert pixels[place[i]] > 0.5 * pixels.sum()
    static = SyntheticSequence(SyntheticConfig(route="static", frames=5, width=64, height=48))
    assert static.gt_view_labels is None

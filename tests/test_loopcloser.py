"""LoopCloser on a planted world: a true revisit closes the loop, a look-alike place does not."""

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.spatial.transform import Rotation

from keyplaces.core.types import Calibration
from keyplaces.loopclosure.closer import KeyPlaceEntry, get_loop_closer
from keyplaces.loopclosure.config import LoopClosureConfig
from keyplaces.loopclosure.persistence import _candidate_fields
from keyplaces.loopclosure.posegraph import PoseGraph
from keyplaces.loopclosure.verification import WEAK_GEOMETRY, KeyframeData

CAL = Calibration(fx=400.0, fy=400.0, cx=320.0, cy=240.0, width=640, height=480, baseline_m=0.12)
N_WORDS = 400


def pose(x, z, yaw_deg):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("y", yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = [x, 0.0, z]
    return T


def square_route(n_per_side=20, side_m=20.0):
    """Ground-truth poses going round a square once, each camera facing the outer wall beside it."""
    poses = []
    for side, yaw in enumerate((180, 90, 0, -90)):
        for i in range(n_per_side):
            s = side_m * i / n_per_side
            x, z = [(s, 0), (side_m, s), (side_m - s, side_m), (0, side_m - s)][side]
            poses.append(pose(x, z, yaw))
    poses.append(poses[0].copy())
    return np.array(poses)


class PlantedWorld:
    """Landmarks on the walls 3 m outside the square, with fixed descriptors and word ids; a camera
    sees only the few metres of wall in front of it. `view(T_w_c)` is what a keyframe there keeps."""

    def __init__(self, seed=0, side_m=20.0, per_metre=60):
        rng = np.random.default_rng(seed)
        along = rng.uniform(-4, side_m + 4, size=(4, int(per_metre * (side_m + 8))))
        height = rng.uniform(-1.5, 1.5, size=along.shape)
        walls = [np.stack([a, h, np.full_like(a, -3.0)], 1) for a, h in zip(along[:1], height[:1])]
        walls.append(np.stack([np.full_like(along[1], side_m + 3), height[1], along[1]], 1))
        walls.append(np.stack([along[2], height[2], np.full_like(along[2], side_m + 3)], 1))
        walls.append(np.stack([np.full_like(along[3], -3.0), height[3], along[3]], 1))
        self.points_w = np.vstack(walls)
        n = len(self.points_w)
        self.descriptors = rng.integers(0, 256, size=(n, 32), dtype=np.uint8)
        self.words = rng.integers(0, N_WORDS, size=n)
        self.rng = rng

    def view(self, T_w_c, frame_id):
        T_c_w = np.linalg.inv(T_w_c)
        points_c = self.points_w @ T_c_w[:3, :3].T + T_c_w[:3, 3]
        z = points_c[:, 2]
        uv = points_c[:, :2] / np.maximum(z[:, None], 1e-9) * CAL.fx + [CAL.cx, CAL.cy]
        visible = (z > 0.5) & (z < 8) & (uv[:, 0] >= 0) & (uv[:, 0] < CAL.width) & (uv[:, 1] >= 0) \
            & (uv[:, 1] < CAL.height)
        idx = np.flatnonzero(visible)
        keypoints = uv[idx] + self.rng.normal(scale=0.3, size=(len(idx), 2))
        noisy = points_c[idx] * (1 + self.rng.normal(scale=0.003, size=(len(idx), 1)))
        data = KeyframeData(keypoints.astype(np.float32), self.descriptors[idx], noisy.astype(np.float32),
                            frame_id=frame_id)
        counts = np.bincount(self.words[idx] // 4, minlength=N_WORDS).astype(float)
        return data, sp.csr_matrix(counts[None, :])


def drifting_graph(gt):
    """A dense pose graph of the route with odometry that drifts (a small yaw bias per step)."""
    graph = PoseGraph()
    bias = pose(0.0, 0.0, 0.4)
    covariance = np.diag([1e-4] * 3 + [1e-3] * 3)
    estimate = gt[0].copy()
    graph.add_node(0, estimate)
    for k in range(1, len(gt)):
        step = np.linalg.inv(gt[k - 1]) @ gt[k] @ bias
        estimate = estimate @ step
        graph.add_node(k, estimate)
        graph.add_odometry(k - 1, k, step, covariance)
    graph.update()
    return graph


def closer(**options):
    config = LoopClosureConfig(similarity_threshold=0.2, excluded_recent_keyplaces=2, **options)
    return get_loop_closer(config, CAL)


def position_error(graph, gt):
    poses = graph.poses()
    return np.array([np.linalg.norm(poses[k][:3, 3] - gt[k][:3, 3]) for k in range(len(gt))])


def test_true_revisit_closes_the_loop_and_reduces_drift():
    gt = square_route()
    world = PlantedWorld()
    graph = drifting_graph(gt)
    before = position_error(graph, gt)
    lc = closer()
    for keyplace_id, node in enumerate((0, 20, 40, 60)):
        data, bag = world.view(gt[node], node)
        assert not any(c.accepted for c in lc.close(KeyPlaceEntry(keyplace_id, node, node, data, bag), graph))
    last = len(gt) - 1
    data, bag = world.view(gt[last], last)
    results = lc.close(KeyPlaceEntry(4, last, last, data, bag), graph)
    accepted = [c for c in results if c.accepted]
    assert [c.candidate_keyplace for c in accepted] == [0]
    assert accepted[0].n_inliers >= 30
    assert 0 < accepted[0].translation_sigma_m <= lc.verifier.max_translation_sigma_m
    assert accepted[0].to_json()["translation_sigma_m"] == accepted[0].translation_sigma_m
    assert accepted[0].same_place and accepted[0].to_json()["same_place"]
    after = position_error(graph, gt)
    assert after[last] < 0.1 * before[last]
    assert after.mean() < 0.5 * before.mean()


def test_a_revisit_too_loose_for_a_factor_still_makes_one_place():
    """The same revisit under a translation bound it cannot meet: no factor, the graph untouched,
    but the two key-places are linked as one place (their pose agrees with the graph)."""
    gt = square_route()
    world = PlantedWorld()
    graph = drifting_graph(gt)
    lc = closer(max_translation_sigma_m=0.001)
    for keyplace_id, node in enumerate((0, 20, 40, 60)):
        data, bag = world.view(gt[node], node)
        lc.close(KeyPlaceEntry(keyplace_id, node, node, data, bag), graph)
    before = graph.poses()
    last = len(gt) - 1
    data, bag = world.view(gt[last], last)
    results = lc.close(KeyPlaceEntry(4, last, last, data, bag), graph)
    assert not any(c.accepted for c in results)
    (weak,) = [c for c in results if c.same_place]
    assert (weak.candidate_keyplace, weak.reason) == (0, WEAK_GEOMETRY) and weak.n_inliers >= 30
    assert weak.T_candidate_query is not None and weak.chi2 <= lc.innovation_chi2
    after = graph.poses()
    assert max(np.linalg.norm(after[k][:3, 3] - before[k][:3, 3]) for k in before) < 1e-6
    # a map saved before same_place existed: its accepted loops are its same-place links
    row = {k: v for k, v in weak.to_json().items() if k != "same_place"}
    assert not _candidate_fields(row)["same_place"]
    assert _candidate_fields({**row, "accepted": True})["same_place"]


@pytest.mark.parametrize("max_translation_sigma_m", [0.1, 0.001])
def test_a_look_alike_place_is_rejected_by_the_graph(max_translation_sigma_m):
    """The same landmarks 25 m away verify geometrically, but contradict the odometry: rejected,
    as a loop factor and, when too loose for one, as a same-place link."""
    gt = square_route()
    world = PlantedWorld()
    graph = drifting_graph(gt)
    lc = closer(max_translation_sigma_m=max_translation_sigma_m)
    data, bag = world.view(gt[0], 0)
    lc.close(KeyPlaceEntry(0, 0, 0, data, bag), graph)
    for keyplace_id, node in enumerate((15, 25), start=1):
        data, bag = world.view(gt[node], node)
        lc.close(KeyPlaceEntry(keyplace_id, node, node, data, bag), graph)
    # At node 40 (opposite corner of the square) the camera sees a copy of node 0's surroundings.
    offset = gt[40][:3, 3] - gt[0][:3, 3]
    look_alike = world.view(gt[0], 40)[0]
    look_alike = KeyframeData(look_alike.keypoints, look_alike.descriptors, look_alike.points_c, frame_id=40)
    bag = world.view(gt[0], 0)[1]
    before = graph.poses()
    results = lc.close(KeyPlaceEntry(3, 40, 40, look_alike, bag), graph)
    verified = [c for c in results if c.n_inliers >= 30]
    assert verified, "the look-alike must pass the geometric check, or this test checks nothing"
    assert not any(c.accepted or c.same_place for c in results)
    assert all(c.chi2 > lc.innovation_chi2 for c in verified)
    after = graph.poses()
    assert max(np.linalg.norm(after[k][:3, 3] - before[k][:3, 3]) for k in before) < 1e-6
    assert np.linalg.norm(offset) > 20


def test_stored_bags_are_requantised_by_the_new_vocabulary():
    lc = closer()
    world = PlantedWorld()
    data, bag = world.view(pose(0, 0, 0), 0)
    lc.map.add(KeyPlaceEntry(0, 0, 0, data, bag))
    n_new_words = 7

    def new_vocabulary(descriptors):  # a different quantiser: the first descriptor byte mod 7
        words = descriptors[:, 0].astype(np.int64) % n_new_words
        return sp.csr_matrix(np.bincount(words, minlength=n_new_words)[None, :].astype(np.float64))

    lc.map.requantise(new_vocabulary)
    stored = lc.map.entries[0].bag
    assert stored.shape == (1, n_new_words)
    np.testing.assert_array_equal(stored.toarray(), new_vocabulary(data.descriptors).toarray())
    assert stored.sum() == len(data.descriptors)
    assert lc.map.similarities(new_vocabulary(data.descriptors))[0] > 0.999

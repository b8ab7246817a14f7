"""A tracking loss splits the odometry into segments; loop closure re-joins them on the revisit.

Ten frames in the middle of a turn of the first lap are blanked (a covered lens), so the front
end loses track, predicts through the gap with a constant-velocity model that misses the turn,
and starts a second segment linked to the first only by the loose motion prior. The second lap
revisits the places of the first segment: loops between key-places of the two segments must
pull the second one back onto the first.

What the loops can fix is the offset between the segments (metres: the missed turn), not each
segment's own drift where the route is never revisited (the end of the first lap). So the join
is judged against that drift: each segment aligned to the ground truth on its own gives the
drift; the whole trajectory aligned at once is within a few drifts of it after loop closure, and
far outside it before. Two worlds, because one trajectory is chaotic: a library patch release or
the gap four frames earlier moves it, and the gap's offset and the drift with it.
"""

from dataclasses import replace

import numpy as np
import pytest

from keyplaces.datasets import open_sequence
from keyplaces.evaluation import absolute_trajectory_error
from keyplaces.mapping.config import load_config
from keyplaces.mapping.system import build_mapping_system

pytestmark = pytest.mark.slow

GAP = range(194, 204)  # the third turn of the first lap (a lap is 307 frames)


def world(seed: int) -> dict:
    return {
        "synthetic": {"width": 320, "height": 240, "areas": 4, "laps": 2, "speed_m_s": 2.5, "frames": 400,
                      "seed": seed},
        "topics": {"window": 100, "fold_in": 20},
        "places": {"eps": 0.1},
        "dataset": {"format": "synthetic"},
    }


@pytest.fixture(scope="module", params=[0, 1], ids=lambda s: f"world{s}")
def run(request):
    config = load_config(None, world(request.param))
    sequence = open_sequence("synthetic", "synthetic", config=config.synthetic)
    system = build_mapping_system(config, sequence.calibration)
    for i in range(len(sequence)):
        frame = sequence[i]
        if i in GAP:
            frame = replace(frame, left=np.zeros_like(frame.left), right=np.zeros_like(frame.right))
        system.process(frame)
    system.finish()
    return sequence, system


def test_the_gap_starts_a_new_segment_linked_by_the_prior(run):
    _, system = run
    segments = system.front_end.segments
    assert len(segments) == 2
    assert segments[1]["linked_by_prior"] and GAP.stop <= segments[1]["start_frame"] <= GAP.stop + 5


def test_every_accepted_loop_is_true_and_one_joins_the_segments(run):
    sequence, system = run
    start = system.front_end.segments[1]["start_frame"]
    accepted = [c for c in system.loops if c.accepted]
    across = [c for c in accepted if (c.query_frame >= start) != (c.candidate_frame >= start)]
    assert across, "the second lap revisits the first segment: a loop must join the two segments"
    for c in accepted:
        T_true = np.linalg.inv(sequence.gt_poses[c.candidate_frame]) @ sequence.gt_poses[c.query_frame]
        assert np.linalg.norm(c.T_candidate_query[:3, 3] - T_true[:3, 3]) < 0.5, c.to_json()


def _joint_and_segment_ate(frames, poses, gt, start):
    """RMSE ATE of all frames aligned at once, and the largest of the two segments' aligned alone."""
    joint = absolute_trajectory_error(poses, gt).stats.rmse
    first = frames < start
    apart = max(absolute_trajectory_error(poses[m], gt[m]).stats.rmse for m in (first, ~first))
    return joint, apart


def test_loops_between_the_segments_rejoin_them(run):
    sequence, system = run
    start = system.front_end.segments[1]["start_frame"]
    indices, odometry, measured = system.odometry_trajectory()
    _, optimised, _ = system.trajectory()
    kept = measured.astype(bool)
    frames, gt = indices[kept], sequence.gt_poses[indices[kept]]
    joint_before, drift = _joint_and_segment_ate(frames, odometry[kept], gt, start)
    joint_after, _ = _joint_and_segment_ate(frames, optimised[kept], gt, start)
    # Measured in four runs (worlds 0, 1 and 3, the gap at frame 190 or 194, OpenCV 5.0 or 5.1):
    # before, 7.9-11.2 m, 10-87 drifts; after, 0.16-1.84 m, 0.8-1.6 drifts (drift 0.12-1.14 m).
    assert joint_before > 5.0 * drift + 2.0
    assert joint_after < 2.0 * drift + 0.25

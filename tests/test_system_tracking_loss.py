"""A tracking loss splits the odometry into segments; loop closure re-joins them on the revisit.

Ten frames in the middle of a turn of the first lap are blanked (a covered lens), so the front
end loses track, predicts through the gap with a constant-velocity model that misses the turn,
and starts a second segment linked to the first only by the loose motion prior. The second lap
revisits the places of the first segment: loops between key-places of the two segments must
pull the second one back onto the ground truth.
"""

from dataclasses import replace

import numpy as np
import pytest

from keyplaces.config import load_config
from keyplaces.datasets import open_sequence
from keyplaces.evaluation import absolute_trajectory_error
from keyplaces.system import build_mapping_system

WORLD = {
    "synthetic": {"width": 320, "height": 240, "areas": 4, "laps": 2, "speed_m_s": 2.5, "frames": 400},
    "topics": {"window": 100, "fold_in": 20},
    "places": {"eps": 0.1},
    "dataset": {"format": "synthetic"},
}
GAP = range(194, 204)  # the third turn of the first lap (a lap is 307 frames)


@pytest.fixture(scope="module")
def run():
    config = load_config(None, WORLD)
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


def test_loops_between_the_segments_rejoin_them(run):
    sequence, system = run
    start = system.front_end.segments[1]["start_frame"]
    accepted = [c for c in system.loops if c.accepted]
    across = [c for c in accepted if (c.query_frame >= start) != (c.candidate_frame >= start)]
    assert across, "the second lap revisits the first segment: a loop must join the two segments"
    for c in accepted:
        T_true = np.linalg.inv(sequence.gt_poses[c.candidate_frame]) @ sequence.gt_poses[c.query_frame]
        assert np.linalg.norm(c.T_candidate_query[:3, 3] - T_true[:3, 3]) < 0.5, c.to_json()

    indices, odometry, measured = system.odometry_trajectory()
    _, optimised, _ = system.trajectory()
    kept = measured.astype(bool)
    gt = sequence.gt_poses[indices[kept]]
    odometry_error = absolute_trajectory_error(odometry[kept], gt).stats.rmse
    optimised_error = absolute_trajectory_error(optimised[kept], gt).stats.rmse
    # One alignment for the whole run: the missed turn leaves the second segment metres off the
    # first (10.4 m), and the loops bring it back by an order of magnitude (0.64 m with HDBSCAN's
    # places, whose short second lap closes five loops; 0.49 m with DBSCAN's eight).
    assert odometry_error > 2.0
    assert optimised_error < 0.1 * odometry_error

"""Places and their revisits where metric odometry is weak or absent: the synthetic office at one
frame per second (mono and stereo, shorter than one topic window), and the real KITTI 00 mono clip."""

import dataclasses

import numpy as np
import pytest

from conftest import link_distances_m, revisit_linking, shared_path
from keyplaces.core.types import Frame
from keyplaces.datasets.registry import open_sequence
from keyplaces.datasets.synthetic.config import SyntheticConfig
from keyplaces.datasets.synthetic.sequence import SyntheticSequence
from keyplaces.mapping.config import load_config
from keyplaces.mapping.system import MappingSystem, build_mapping_system


def run(sequence, mono: bool) -> MappingSystem:
    """The whole online system over every frame of `sequence`, its left camera alone when mono."""
    calibration = sequence.calibration
    if mono:
        calibration = dataclasses.replace(calibration, baseline_m=None)
    system = build_mapping_system(load_config(), calibration)
    for i in range(len(sequence)):
        frame = sequence[i]
        if mono:
            frame = Frame(index=frame.index, timestamp=frame.timestamp, left=frame.left)
        system.process(frame)
    system.finish()
    return system


def synthetic_figures(world: dict, mono: bool) -> dict:
    sequence = SyntheticSequence(SyntheticConfig(**world))
    system = run(sequence, mono)
    n = len(sequence)
    groups = system.frame_place_labels(np.arange(n))
    first_lap = n // world["laps"]
    return {"system": system, "linking": revisit_linking(groups, sequence.area_labels, first_lap),
            "distances": link_distances_m([c.to_json() for c in system.loops], sequence.gt_poses),
            "pose_errors": link_pose_errors_m(system.loops, sequence.gt_poses),
            "two_view_distances": link_distances_m([c.to_json() for c in system.loops
                                                    if c.T_candidate_query is None], sequence.gt_poses),
            "first_lap_groups": len(set(groups[:first_lap].tolist()) - {-1}), "frames": n}


def link_pose_errors_m(loops, gt_poses) -> dict[tuple[int, int], float]:
    """{(query frame, candidate frame): translation error (m) of the verified relative pose} of every
    loop or same-place link that has one (two-view links have none)."""
    errors = {}
    for c in loops:
        if (c.accepted or c.same_place) and c.T_candidate_query is not None:
            T_true = np.linalg.inv(gt_poses[c.candidate_frame]) @ gt_poses[c.query_frame]
            errors[(c.query_frame, c.candidate_frame)] = float(np.linalg.norm(c.T_candidate_query[:3, 3] - T_true[:3, 3]))
    return errors


@pytest.mark.slow
def test_a_mono_camera_at_one_frame_per_second_links_its_second_lap_to_its_first():
    """4 areas, 2 laps at 1 m/s, 1 frame/s (153 frames, less than one topic window): the metric front
    end rarely holds (a third of the frames tracked: mono start, losses), so words, places and links
    come from appearance. (Before appearance tracks: 3 words, no key-place.) Measured: 55 % of the
    second lap linked; the rest are a 13-frame stretch of noise at the start of each lap and a
    verified revisit the mono graph's innovation gate turned away."""
    figures = synthetic_figures({"areas": 4, "laps": 2, "speed_m_s": 1.0, "rate_hz": 1.0}, mono=True)
    system = figures["system"]
    assert system.figures()["topic_windows"] == 1  # the short sequence is clustered once, at its end
    assert system.vocabulary.n_words >= 100
    assert figures["first_lap_groups"] >= 4  # the first lap's areas are places of their own
    assert figures["linking"]["share"] >= 0.4, figures["linking"]
    assert len(figures["distances"]) >= 2 and max(figures["distances"]) <= 5.0, figures["distances"]


@pytest.mark.slow
@pytest.mark.parametrize("mono", [True, False], ids=["mono", "stereo"])
def test_the_five_area_office_at_one_frame_per_second(mono):
    """Issue 22's figure: the 5-area world (configs/office-5areas.yaml) at 1 frame/s, 230 frames."""
    figures = synthetic_figures({"areas": 5, "laps": 3, "speed_m_s": 1.0, "rate_hz": 1.0}, mono=mono)
    assert figures["first_lap_groups"] >= 5
    assert figures["linking"]["share"] >= 0.9, figures["linking"]
    # A link with a verified pose is true when the pose is (stereo: one link joins frames 6.1 m apart,
    # the same area seen from farther, its pose 0.6 m or less off like every other); one without a pose
    # (two-view) is judged by the distance between its frames.
    errors = figures["pose_errors"]
    assert figures["distances"] and all(e < 1.0 for e in errors.values()), errors
    assert all(d <= 5.0 for d in figures["two_view_distances"]), figures["two_view_distances"]


@pytest.mark.slow
def test_the_kitti_00_mono_clip_forms_places_and_links_nothing_far_apart():
    sequence = open_sequence(shared_path("kitti", "sequences", "00"))
    assert sequence.calibration.baseline_m is None and sequence.gt_poses is not None
    system = run(sequence, mono=False)
    assert len(system.keyplaces_) >= 2
    distances = link_distances_m([c.to_json() for c in system.loops], sequence.gt_poses)
    assert all(d <= 10.0 for d in distances), distances

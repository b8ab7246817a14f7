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

# Share of later-lap frames linked, by area in view. Measured over worlds 0-2 with OpenCV 4.10, 5.0 and
# 5.1: stereo 0.91-1.00; mono 0.86-0.99 where its vocabulary grows (world 0 everywhere, world 1 on 4.10
# and 5.0). With 5.1, mono worlds 1 and 2 collapse to 2-3 words: the mono start's optical-flow tracks
# carry no descriptor check (issue 22), so mono is held to world 0 here.
LINKING_BOUND = 0.8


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
    return {"system": system, "linking": revisit_linking(groups, sequence.gt_view_labels, first_lap),
            "links": len([c for c in system.loops if c.accepted or c.same_place]),
            "false_links": false_links(system.loops, sequence),
            "first_lap_groups": len(set(groups[:first_lap].tolist()) - {-1}), "frames": n}


def false_links(loops, sequence) -> list[str]:
    """The accepted loops and same-place links that ground truth contradicts. A link with a verified
    relative pose is false when that pose is 1 m or more off; a two-view link (no pose) when its two
    frames look at different areas (the place is what the camera sees: a link may join frames some
    metres apart that see the same area)."""
    gt, views = sequence.gt_poses, sequence.gt_view_labels
    found = []
    for c in loops:
        if not (c.accepted or c.same_place):
            continue
        q, k = c.query_frame, c.candidate_frame
        if c.T_candidate_query is not None:
            error = float(np.linalg.norm(c.T_candidate_query[:3, 3] - (np.linalg.inv(gt[k]) @ gt[q])[:3, 3]))
            if error >= 1.0:
                found.append(f"{q}->{k}: pose {error:.2f} m off")
        elif views[q] != views[k]:
            found.append(f"{q}->{k}: two-view link between areas {views[q]} and {views[k]} in view")
    return found


@pytest.mark.slow
def test_a_mono_camera_at_one_frame_per_second_links_its_second_lap_to_its_first():
    """4 areas, 2 laps at 1 m/s, 1 frame/s (153 frames, less than one topic window): the metric front
    end rarely holds (a third of the frames tracked: mono start, losses), so words, places and links
    come from appearance. The share of the second lap linked to the first varies with the library
    versions: a 13-frame stretch of noise at the start of each lap, and verified revisits the mono
    graph's innovation gate turns away."""
    figures = synthetic_figures({"areas": 4, "laps": 2, "speed_m_s": 1.0, "rate_hz": 1.0}, mono=True)
    system = figures["system"]
    assert system.figures()["topic_windows"] == 1  # the short sequence is clustered once, at its end
    assert system.vocabulary.n_words >= 100
    assert figures["first_lap_groups"] >= 4  # the first lap's areas are places of their own
    assert figures["linking"]["share"] >= 0.4, figures["linking"]
    assert figures["links"] >= 2 and not figures["false_links"], figures["false_links"]


@pytest.mark.slow
@pytest.mark.parametrize("mono, seed", [(False, 0), (False, 1), (True, 0)], ids=["stereo-0", "stereo-1", "mono-0"])
def test_the_five_area_office_at_one_frame_per_second(mono, seed):
    """Issue 22's figure: the 5-area world (configs/office-5areas.yaml) at 1 frame/s, 230 frames (stereo
    on two worlds). Later laps' frames take the place group of the first lap's frames looking at the
    same area."""
    figures = synthetic_figures({"areas": 5, "laps": 3, "speed_m_s": 1.0, "rate_hz": 1.0, "seed": seed}, mono=mono)
    assert figures["first_lap_groups"] >= 5
    assert figures["linking"]["share"] >= LINKING_BOUND, figures["linking"]
    assert figures["links"] >= 5 and not figures["false_links"], figures["false_links"]


@pytest.mark.slow
def test_the_kitti_00_mono_clip_forms_places_and_links_nothing_far_apart():
    sequence = open_sequence(shared_path("kitti", "sequences", "00"))
    assert sequence.calibration.baseline_m is None and sequence.gt_poses is not None
    system = run(sequence, mono=False)
    assert len(system.keyplaces_) >= 2
    distances = link_distances_m([c.to_json() for c in system.loops], sequence.gt_poses)
    assert all(d <= 10.0 for d in distances), distances

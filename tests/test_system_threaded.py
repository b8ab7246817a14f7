"""The back end on its own thread behind the front end: the same results as one thread, every frame
mapped once and in order, the queue bounded, and the back end's errors raised in the caller's thread."""

from __future__ import annotations

import dataclasses
import threading
import time
import traceback

import numpy as np
import pytest

from keyplaces.app.pipeline import Pipeline
from keyplaces.core.errors import ConfigError
from keyplaces.core.types import Frame
from keyplaces.datasets import open_sequence
from keyplaces.mapping.config import load_config
from keyplaces.mapping.map_state import load_mapping_system, save_mapping_system
from keyplaces.mapping.system import MappingSystem, build_mapping_system
from keyplaces.mapping.worker import QueuedWorker

# test_map_state's short stereo world: key-places and loop checks within 80 frames
CONFIG = {
    "synthetic": {"width": 160, "height": 120, "frames": 80, "speed_m_s": 2.0},
    "topics": {"window": 40, "fold_in": 10, "initial_size": 20},
    "loopclosure": {"excluded_recent_keyplaces": 0, "similarity_threshold": 0.0},
    "dataset": {"format": "synthetic"},
}


def _outcome(system: MappingSystem, mapped: list) -> dict:
    indices, poses, _ = system.trajectory()
    return {"keyplaces": [(r.keyplace.id, r.keyplace.representative_id, r.node_id, r.note,
                           r.keyplace.member_ids.tolist()) for r in system.keyplaces_],
            "loops": [c.to_json() for c in system.loops], "indices": indices.tolist(), "poses": poses.tolist(),
            "figures": {k: v for k, v in system.figures().items() if k != "topic_updates"},
            "p_z_d": system.topic_model.p_z_d_.tolist(), "words": system.vocabulary.n_words,
            "mapped_frames": [m.index for m in mapped[:-1]],
            "mapped_keyplaces": [r.keyplace.id for m in mapped for r in m.keyplaces],
            "mapped_loops": [c.to_json() for m in mapped for c in m.loops],
            "mapped_updates": [m.vocabulary_update.version for m in mapped if m.vocabulary_update is not None]}


def _run(seq, cfg, queue_frames: int | None, mono: bool = False, save_at: int | None = None, tmp_path=None) -> dict:
    calibration = dataclasses.replace(seq.calibration, baseline_m=None) if mono else seq.calibration
    system = build_mapping_system(cfg, calibration)
    if queue_frames:
        system.start_back_end_thread(queue_frames)
    mapped = []
    for i in range(len(seq)):
        frame = seq[i]
        if mono:
            frame = Frame(index=frame.index, timestamp=frame.timestamp, left=frame.left)
        mapped += system.process(frame).mapped
        if save_at == i + 1:
            save_mapping_system(system, tmp_path / "mid.kpmap")
    mapped += system.finish()
    queue = system.back_end_queue_
    return {"outcome": _outcome(system, mapped), "queue": queue}


@pytest.fixture(scope="module")
def world():
    cfg = load_config(None, CONFIG)
    return cfg, open_sequence("synthetic", "synthetic", config=cfg.synthetic)


@pytest.fixture(scope="module")
def one_thread(world):
    cfg, seq = world
    return _run(seq, cfg, None)["outcome"]


@pytest.mark.slow
@pytest.mark.parametrize("queue_frames", [1, 3, 32])
def test_a_back_end_thread_gives_the_one_thread_results(world, one_thread, queue_frames):
    cfg, seq = world
    threaded = _run(seq, cfg, queue_frames)
    assert one_thread["keyplaces"] and one_thread["loops"]  # the world exercises places and loop closure
    assert threaded["outcome"] == one_thread
    # every frame was mapped once, in order, and handed back once
    assert threaded["outcome"]["mapped_frames"] == list(range(len(seq)))
    assert 1 <= threaded["queue"]["max_length"] <= queue_frames


def test_frame_results_hand_back_what_the_system_holds(one_thread):
    assert one_thread["mapped_keyplaces"] == [k[0] for k in one_thread["keyplaces"]]
    assert one_thread["mapped_loops"] == one_thread["loops"]
    updates = one_thread["figures"]["vocabulary"]["updates"]
    assert one_thread["mapped_updates"] == [u["version"] for u in updates] and updates


@pytest.mark.slow
def test_a_back_end_thread_beside_the_front_ends_adjustment_process_gives_the_one_thread_results():
    """The front end's local bundle adjustment in its worker process (bundle_adjustment.local_mapping
    process) changes keyframe poses when the next frame arrives; the back end takes them as they
    stand after each frame either way."""
    cfg = load_config(None, {**CONFIG, "frontend": {"bundle_adjustment": {"local_mapping": "process"}}})
    seq = open_sequence("synthetic", "synthetic", config=cfg.synthetic)
    reference = _run(seq, cfg, None)["outcome"]
    assert reference["keyplaces"]
    assert _run(seq, cfg, 3)["outcome"] == reference


@pytest.mark.slow
def test_a_monocular_back_end_thread_gives_the_one_thread_results():
    """Mono: the front end triangulates more points of its window's keyframes as later keyframes
    arrive, while the back end works on earlier frames."""
    cfg = load_config(None, {**CONFIG, "synthetic": {"width": 320, "height": 240, "frames": 120, "speed_m_s": 1.5}})
    seq = open_sequence("synthetic", "synthetic", config=cfg.synthetic)
    reference = _run(seq, cfg, None, mono=True)["outcome"]
    assert reference["figures"]["keyframes"] > 5
    assert _run(seq, cfg, 4, mono=True)["outcome"] == reference


@pytest.mark.slow
def test_a_map_saved_while_the_back_end_runs_holds_every_frame_so_far(world, one_thread, tmp_path):
    cfg, seq = world
    _run(seq, cfg, 8, save_at=35, tmp_path=tmp_path)
    system = load_mapping_system(tmp_path / "mid.kpmap")
    assert system.last_frame == 34 and len(system.state.frame_keyframe) == 35
    system.start_back_end_thread(8)
    mapped = []
    for i in range(35, len(seq)):
        mapped += system.process(seq[i]).mapped
    mapped += system.finish()
    resumed = _outcome(system, mapped)
    for key in ("keyplaces", "loops", "indices", "poses", "p_z_d", "words"):
        assert resumed[key] == one_thread[key], key


def test_an_error_in_the_back_end_reaches_the_caller_with_its_traceback(world):
    cfg, seq = world
    system = build_mapping_system(cfg, seq.calibration)
    system.start_back_end_thread(2)

    def failing_index_frame(descriptors):
        raise ConfigError("vocabulary: a planted failure")

    system.vocabulary.index_frame = failing_index_frame
    with pytest.raises(ConfigError, match="a planted failure") as caught:
        for i in range(len(seq)):
            system.process(seq[i])
        system.finish()
    assert "failing_index_frame" in [f.name for f in traceback.extract_tb(caught.value.__traceback__)]
    system.close()
    assert not any(t.name == "keyplaces back end" for t in threading.enumerate())
    for go_on in (lambda: system.process(seq[len(seq) - 1]), system.finish, system.wait):
        with pytest.raises(RuntimeError, match="cannot go on"):
            go_on()


def test_the_queue_blocks_when_full_and_drops_nothing():
    done = []

    def slow(item):
        time.sleep(0.01)
        done.append(item)
        return item * 2

    worker = QueuedWorker(slow, 2, "test worker")
    returned = []
    for i in range(12):
        worker.put(i)
        returned += worker.take()
    worker.wait()
    returned += worker.take()
    worker.close()
    assert done == list(range(12)) and returned == [2 * i for i in range(12)]
    assert worker.max_length <= 2 and worker.blocked_puts > 0 and not worker.alive


@pytest.mark.slow
def test_an_interrupted_threaded_run_stops_its_back_end_and_keeps_its_checkpoint(tmp_path, monkeypatch):
    cfg = load_config(None, CONFIG)
    frames = Pipeline._frames

    def interrupted(self, seq, first=0):
        for frame in frames(self, seq, first):
            if frame.index == 45:
                raise KeyboardInterrupt
            yield frame

    monkeypatch.setattr(Pipeline, "_frames", interrupted)
    with pytest.raises(KeyboardInterrupt):
        Pipeline("synthetic", tmp_path / "run", cfg, progress=False, checkpoint_every=20).run()
    assert not any(t.name == "keyplaces back end" for t in threading.enumerate())
    saved = load_mapping_system(tmp_path / "run" / "map.kpmap")
    assert saved.last_frame == 39 and len(saved.state.frame_keyframe) == 40
    np.testing.assert_array_equal(saved.odometry_trajectory()[0], np.arange(40))


@pytest.mark.slow
def test_sigterm_ends_a_threaded_run_promptly_and_its_checkpoint_resumes(tmp_path):
    import os
    import signal
    import subprocess
    import sys

    import yaml

    config = tmp_path / "world.yaml"
    config.write_text(yaml.safe_dump({**CONFIG, "synthetic": {**CONFIG["synthetic"], "frames": 400}}))
    out = tmp_path / "run"
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
    process = subprocess.Popen([sys.executable, "-m", "keyplaces", "run", "--config", str(config), "--out", str(out),
                                "--checkpoint-every", "10", "--no-progress"], env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 600
        while not (out / "map.kpmap").exists() and process.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert process.poll() is None, process.communicate()
        process.send_signal(signal.SIGTERM)
        process.wait(timeout=60)  # the back end's thread does not keep the process alive
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 128 + signal.SIGTERM
    saved = load_mapping_system(out / "map.kpmap")
    assert (saved.last_frame + 1) % 10 == 0 and len(saved.state.frame_keyframe) == saved.last_frame + 1

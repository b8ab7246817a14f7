"""The live view: a no-op without rerun or when disabled; with rerun-sdk, a recording of frames,
poses, key-places and loops written to an .rrd file."""

import sys

import numpy as np
import pytest

from keyplaces.app.liveview import LiveView
from keyplaces.core.errors import ConfigError


def test_a_disabled_live_view_does_nothing_and_needs_no_rerun(monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)  # importing rerun would fail
    view = LiveView()
    assert not view.enabled
    view.log_frame(0, 0.0, np.zeros((4, 4), np.uint8), np.zeros((2, 2), np.float32))
    view.log_pose(0, 0.0, np.eye(4))
    view.log_keyplace(0, 0, np.eye(4))
    view.log_loop(1, 0, np.eye(4), np.eye(4))
    view.close()
    with pytest.raises(ConfigError, match=r"keyplaces\[viz\]"):
        LiveView(enabled=True, sink="x.rrd")


def test_a_recording_of_a_short_run_is_written(tmp_path):
    pytest.importorskip("rerun", reason="rerun-sdk is not installed (pip install 'keyplaces[viz]')")
    with pytest.raises(ConfigError, match="sink"):
        LiveView(enabled=True, sink="nowhere")
    path = tmp_path / "run.rrd"
    view = LiveView(enabled=True, sink=str(path), image_every=2, trajectory_every=3)
    rng = np.random.default_rng(0)
    K = np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])
    for i in range(10):
        T = np.eye(4)
        T[2, 3] = 0.5 * i
        view.log_frame(i, 0.1 * i, rng.integers(0, 255, (120, 160, 3), dtype=np.uint8),
                       rng.uniform(0, 120, (50, 2)).astype(np.float32))
        view.log_pose(i, 0.1 * i, T, K, (160, 120))
        if i in (2, 8):
            view.log_keyplace(i // 6, i, T)
    view.log_loop(1, 0, np.eye(4), np.eye(4), accepted=True)
    view.log_loop(1, 0, np.eye(4), np.eye(4), accepted=False)
    view.close()
    assert not view.enabled
    view.log_pose(11, 1.1, np.eye(4))  # after close: a no-op
    size = path.stat().st_size
    assert size > 5 * 120 * 160 * 3 * 0.5  # five images, even compressed noise stays large


def test_the_pipeline_hook_logs_the_frame_results_keyplaces_and_loops(tmp_path):
    pytest.importorskip("rerun", reason="rerun-sdk is not installed (pip install 'keyplaces[viz]')")
    from types import SimpleNamespace as NS

    from keyplaces.loopclosure.closer import LoopCandidate
    from keyplaces.core.types import Calibration, Frame
    from keyplaces.mapping.system import FrameResult, MappedFrame

    view = LiveView(enabled=True, sink=str(tmp_path / "hook.rrd"))
    logged = {"keyplaces": [], "loops": []}
    original_keyplace, original_loop = view.log_keyplace, view.log_loop
    view.log_keyplace = lambda *a: (logged["keyplaces"].append(a[0]), original_keyplace(*a))
    view.log_loop = lambda *a: (logged["loops"].append((a[0], a[1], a[4])), original_loop(*a))
    calibration = Calibration(fx=100.0, fy=100.0, cx=80.0, cy=60.0, width=160, height=120)
    for i in range(6):
        T = np.eye(4)
        T[0, 3] = i
        frame = Frame(index=i, timestamp=0.1 * i, left=np.zeros((120, 160), np.uint8))
        mapped = MappedFrame(i)
        if i == 3:
            mapped.keyplaces += [NS(keyplace=NS(id=0, representative_id=1)), NS(keyplace=NS(id=1, representative_id=2))]
        if i == 5:
            mapped.loops.append(LoopCandidate(1, 0, 2, 1, 0.8, accepted=True))
        view.after_frame(frame, FrameResult(NS(T_w_c=T, keypoints=np.zeros((3, 2), np.float32)), [mapped]), calibration)
    final = MappedFrame(5, keyplaces=[NS(keyplace=NS(id=2, representative_id=4))],
                        loops=[LoopCandidate(2, 1, 4, 2, 0.7, accepted=False)])
    view.log_mapped([final])
    view.close()
    assert logged == {"keyplaces": [0, 1, 2], "loops": [(1, 0, True), (2, 1, False)]}

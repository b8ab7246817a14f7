import numpy as np
import pytest
from hypothesis import given, strategies as st

from keyplaces.core.errors import CalibrationError, DatasetError
from keyplaces.core.sequence import Sequence, SequenceView, check_timestamps
from keyplaces.core.types import Calibration, Frame, SensorKind


def test_calibration_kinds_and_matrix():
    mono = Calibration(fx=500, fy=501, cx=320, cy=240, width=640, height=480)
    assert mono.sensor is SensorKind.MONO
    assert np.allclose(mono.K, [[500, 0, 320], [0, 501, 240], [0, 0, 1]])
    assert Calibration(fx=1, fy=1, cx=0, cy=0, width=2, height=2, baseline_m=0.1).sensor is SensorKind.STEREO
    assert Calibration(fx=1, fy=1, cx=0, cy=0, width=2, height=2, depth_scale=5000).sensor is SensorKind.RGBD


@pytest.mark.parametrize("field,value", [("fx", 0.0), ("fy", -3.0), ("fx", float("nan")), ("baseline_m", -0.5),
                                         ("depth_scale", 0.0), ("width", 0)])
def test_calibration_rejects_bad_values(field, value):
    args = dict(fx=500.0, fy=500.0, cx=320.0, cy=240.0, width=640, height=480)
    args[field] = value
    with pytest.raises(CalibrationError, match=field.split("_")[0] if field != "width" else "image size"):
        Calibration(**args)


def test_calibration_scaled_keeps_pixel_centres():
    cal = Calibration(fx=400, fy=400, cx=319.5, cy=239.5, width=640, height=480)
    half = cal.scaled(0.5)
    assert (half.width, half.height) == (320, 240)
    assert half.cx == pytest.approx(159.5) and half.fx == 200


@given(st.lists(st.floats(min_value=-1e6, max_value=1e6, allow_nan=False), min_size=1, max_size=50))
def test_check_timestamps_accepts_exactly_strictly_increasing(values):
    increasing = all(b > a for a, b in zip(values, values[1:]))
    if increasing:
        assert np.array_equal(check_timestamps(values, "t.txt"), np.asarray(values))
    else:
        with pytest.raises(DatasetError, match=r"t\.txt: timestamp of frame \d+ .*(repeats|goes backwards)"):
            check_timestamps(values, "t.txt")


def test_check_timestamps_rejects_empty_and_nan():
    with pytest.raises(DatasetError, match="no frames"):
        check_timestamps([], "x")
    with pytest.raises(DatasetError, match="frame 1 is not a finite"):
        check_timestamps([0.0, float("nan")], "x")


class _Counting(Sequence):
    format_name = "test"

    def __init__(self, n):
        self.name = "counting"
        self.calibration = Calibration(fx=1, fy=1, cx=0, cy=0, width=4, height=3)
        self.timestamps = np.arange(n, dtype=float) * 0.1
        self.gt_poses = np.tile(np.eye(4), (n, 1, 1))
        self.gt_poses[:, 0, 3] = np.arange(n)
        self.loads = []

    def _load(self, i):
        self.loads.append(i)
        return Frame(index=i, timestamp=float(self.timestamps[i]), left=np.full((3, 4), i, np.uint8))


def test_sequence_view_is_lazy_and_renumbers():
    base = _Counting(20)
    view = SequenceView(base, start=3, stride=4, limit=3)
    assert len(view) == 3 and base.loads == []
    frames = list(view)
    assert [f.extras["source_index"] for f in frames] == [3, 7, 11]
    assert [f.index for f in frames] == [0, 1, 2]
    assert frames[2].T_w_c[0, 3] == 11 and view.gt_poses[1, 0, 3] == 7
    assert np.allclose(view.timestamps, [0.3, 0.7, 1.1])


def test_sequence_index_errors():
    seq = _Counting(2)
    assert seq[-1].index == 1
    with pytest.raises(IndexError, match="frame 5 is outside"):
        seq[5]
    with pytest.raises(DatasetError, match="stride=0"):
        SequenceView(seq, stride=0)

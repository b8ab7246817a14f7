import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from keyplaces.core.errors import CalibrationError, DatasetError
from keyplaces.datasets.calibration_file import parse_calibration_yaml, read_calibration_yaml

finite = st.floats(-1e4, 1e4, allow_nan=False)
positive = st.floats(1e-3, 1e4, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(positive, positive, finite, finite, st.sampled_from([0, 4, 5, 8]), st.data())
def test_round_trip_of_valid_files(fx, fy, cx, cy, ndist, data):
    dist = data.draw(st.lists(st.floats(-2, 2, allow_nan=False), min_size=ndist, max_size=ndist))
    doc = {"fx": fx, "fy": fy, "cx": cx, "cy": cy}
    if ndist:
        doc["distortion"] = dist
    calib = parse_calibration_yaml(yaml.safe_dump(doc), "cal.yaml")
    assert (calib.fx, calib.fy, calib.cx, calib.cy) == (fx, fy, cx, cy)
    assert calib.distortion == tuple(dist)
    np.testing.assert_array_equal(calib.K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.sampled_from(["fx", "fy", "cx", "cy", "width", "rate_hz", "distortion", "fz", "k1"]),
                       st.one_of(finite, st.text(max_size=5), st.lists(finite, max_size=6), st.none()), max_size=6))
def test_any_mapping_parses_or_fails_naming_the_file(doc):
    try:
        calib = parse_calibration_yaml(yaml.safe_dump(doc), "dir/cal.yaml")
    except CalibrationError as exc:
        assert str(exc).startswith("dir/cal.yaml: ")
    else:
        assert calib.fx > 0 and calib.fy > 0 and len(calib.distortion) in (0, 4, 5, 8)


@pytest.mark.parametrize("text,message", [
    ("fx: 1\nfy: 1\ncx: 0\n", "missing key 'cy'"),
    ("fx: 1\nfy: 1\ncx: 0\ncy: 0\nfz: 3\n", "unknown key 'fz'"),
    ("fx: -1\nfy: 1\ncx: 0\ncy: 0\n", "key 'fx'"),
    ("fx: abc\nfy: 1\ncx: 0\ncy: 0\n", "key 'fx'"),
    ("fx: 1\nfy: 1\ncx: 0\ncy: 0\ndistortion: [0.1, 0.2]\n", "key 'distortion'.*got 2"),
    ("fx: [1\n", "cal.yaml:2: not valid YAML"),
    ("- 1\n- 2\n", "expected a mapping"),
])
def test_bad_files(text, message):
    with pytest.raises(CalibrationError, match=message) as info:
        parse_calibration_yaml(text, "cal.yaml")
    assert str(info.value).startswith("cal.yaml")


def test_timestamps_file_resolved_beside_yaml(tmp_path):
    (tmp_path / "times.txt").write_text("0.0\n0.5\n0.75\n")
    (tmp_path / "c.yaml").write_text("fx: 1\nfy: 1\ncx: 0\ncy: 0\ntimestamps: times.txt\n")
    calib = read_calibration_yaml(tmp_path / "c.yaml")
    np.testing.assert_array_equal(calib.frame_times(3, tmp_path / "c.yaml"), [0, 0.5, 0.75])
    with pytest.raises(DatasetError, match="times.txt: 3 timestamps for 4 frames"):
        calib.frame_times(4, tmp_path / "c.yaml")
    with pytest.raises(CalibrationError, match="nope.yaml: calibration file not found"):
        read_calibration_yaml(tmp_path / "nope.yaml")

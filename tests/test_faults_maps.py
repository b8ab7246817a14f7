"""Fault injection, map files: foreign, forged and inflating files, and resuming on the wrong data.

A map is saved by `keyplaces run --checkpoint-every` on a small generated KITTI-layout sequence;
copies of that sequence with the frames reversed, another focal length or other timestamps must be
refused by `--resume` (exit 2, one line naming what differs), the same data moved elsewhere must
not. Crafted files (pickle, a zip bomb, a forged array header) are refused before anything is
inflated.
"""

from __future__ import annotations

import io
import json
import shutil
import tempfile
import zipfile

import numpy as np
import pytest
from test_faults import assert_user_error, cli
from test_kitti import make_kitti

from keyplaces.core.errors import StateFileError
from keyplaces.core.state import FORMAT_NAME, read_state, write_state
from keyplaces.mapping.map_state import load_mapping_system, save_mapping_system

N = 6
P0, P1 = "P0: 100 0 20 0 0 100 15 0 0 0 1 0", "P1: 100 0 20 -50 0 100 15 0 0 0 1 0"


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A sequence of N frames and the map of its first 3 (saved by the pipeline)."""
    folder = tmp_path_factory.mktemp("saved")
    seq = make_kitti(folder / "seq", n=N, size=(80, 60))
    result = cli("run", seq, "--out", folder / "first", "--no-progress", "--limit", "3", "--checkpoint-every", "3")
    assert result.exit_code == 0, result.output
    return {"seq": seq, "map": folder / "first" / "map.kpmap"}


def resume(saved, data, out):
    return cli("run", data, "--out", out, "--no-progress", "--resume", saved["map"], "--limit", str(N))


def copy_of(saved, target, reverse=False, calib=None, times=None):
    shutil.copytree(saved["seq"], target)
    if reverse:
        for camera in ("image_0", "image_1"):
            files = sorted((target / camera).glob("*.png"))
            data = [f.read_bytes() for f in files]
            for f, d in zip(files, reversed(data)):
                f.write_bytes(d)
    if calib is not None:
        (target / "calib.txt").write_text(calib)
    if times is not None:
        (target / "times.txt").write_text(times)
    return target


def test_the_map_records_its_data(saved):
    header, _ = read_state(saved["map"], header_only=True)
    source = header["source"]
    assert (source["format"], source["path"], source["frames"], source["last_frame"]) == ("kitti", str(saved["seq"]),
                                                                                          3, 2)
    assert source["selection"] == {"start": 0, "stride": 1, "limit": 3}
    assert header["calibration"]["fx"] == 100.0


def test_resume_on_the_same_data_even_moved(saved, tmp_path):
    result = resume(saved, saved["seq"], tmp_path / "same")
    assert result.exit_code == 0, result.output
    moved = copy_of(saved, tmp_path / "elsewhere")
    result = resume(saved, moved, tmp_path / "moved")
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "moved" / "summary.json").read_text())
    assert summary["frames"] == N and summary["sequence"]["fx"] == 100.0


def test_resume_refuses_reversed_frames(saved, tmp_path):
    data = copy_of(saved, tmp_path / "reversed", reverse=True)
    assert_user_error(resume(saved, data, tmp_path / "r"), "map.kpmap", "the image of frame 0 here is not the map's")
    assert not (tmp_path / "r").exists()  # refused before anything is written


def test_resume_refuses_another_calibration(saved, tmp_path):
    data = copy_of(saved, tmp_path / "fx", calib=f"{P0.replace('100 0 20', '600 0 20', 1)}\n{P1}\n")
    assert_user_error(resume(saved, data, tmp_path / "r"), "map.kpmap", "calibration fx 600 differs from the map's 100")


def test_resume_refuses_other_timestamps(saved, tmp_path):
    data = copy_of(saved, tmp_path / "times", times="".join(f"{0.2 * i}\n" for i in range(N)))
    assert_user_error(resume(saved, data, tmp_path / "r"), "the timestamps of frames 0-2 here are not the map's")


def test_a_map_without_a_data_source_still_resumes_with_a_warning(saved, tmp_path, caplog):
    from keyplaces.datasets import open_sequence
    from keyplaces.mapping.map_state import check_resume_data

    header, arrays = read_state(saved["map"])
    header = {k: v for k, v in header.items() if k not in ("source", "format", "format_version")}
    old = write_state(tmp_path / "old.kpmap", header, arrays.arrays)
    with caplog.at_level("WARNING", logger="keyplaces.mapping.map_state"):
        check_resume_data(header, open_sequence(saved["seq"]), old)
    assert "records no data source" in caplog.text and "only its calibration was checked" in caplog.text
    other = copy_of(saved, tmp_path / "fx", calib=f"{P0.replace('100 0 20', '120 0 20', 1)}\n{P1}\n")
    with pytest.raises(StateFileError, match="calibration fx 120 differs"):
        check_resume_data(header, open_sequence(other), old)
    result = cli("run", saved["seq"], "--out", tmp_path / "r", "--no-progress", "--resume", old, "--limit", str(N))
    assert result.exit_code == 0, result.output


# ---- crafted files ------------------------------------------------------------------------------

def _header_member() -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.frombuffer(json.dumps({"format": FORMAT_NAME, "format_version": 1}).encode(), np.uint8))
    return buffer.getvalue()


@pytest.fixture
def no_array_read(monkeypatch):
    """Fail the test if any array is read (inflated): the checks must refuse first."""
    def refuse(*args, **kwargs):
        raise AssertionError("an array was read")

    monkeypatch.setattr(np.lib.format, "read_array", refuse)


def test_a_zip_bomb_is_refused_before_inflating(tmp_path, no_array_read):
    path = tmp_path / "bomb.kpmap"
    n = 2**25  # float64 zeros: 256 MiB inflated, about 1.2 MB deflated
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as archive:
        archive.writestr("header.npy", _header_member())
        with archive.open("frontend/kf_T_w_c.npy", "w", force_zip64=True) as member:
            np.lib.format.write_array_header_1_0(member, {"descr": "<f8", "fortran_order": False, "shape": (n,)})
            chunk = bytes(2**22)
            for _ in range(8 * n // len(chunk)):
                member.write(chunk)
    assert path.stat().st_size < 2**21
    line = assert_user_error(cli("run", tmp_path, "--resume", path, "--out", tmp_path / "r"), "bomb.kpmap",
                             "would take 256.0 MiB once read", "refused before reading")
    assert "MemoryError" not in line
    with pytest.raises(StateFileError, match="bomb.kpmap: its arrays would take"):
        load_mapping_system(path)


def test_a_forged_array_header_is_refused_without_allocating(tmp_path, no_array_read):
    path = tmp_path / "forged.kpmap"
    buffer = io.BytesIO()
    np.lib.format.write_array_header_1_0(buffer, {"descr": "<f8", "fortran_order": False, "shape": (2**40,)})
    buffer.write(bytes(80))
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("header.npy", _header_member())
        archive.writestr("frontend/kf_T_w_c.npy", buffer.getvalue())
    assert_user_error(cli("run", tmp_path, "--resume", path, "--out", tmp_path / "r"), "forged.kpmap",
                      "'frontend/kf_T_w_c' declares shape (1099511627776,)", "truncated or forged")


def test_pickle_is_refused_without_numpy_advice(tmp_path):
    path = tmp_path / "pickled.kpmap"
    with path.open("wb") as handle:
        np.savez(handle, header=np.frombuffer(json.dumps({"format": FORMAT_NAME, "format_version": 1}).encode(),
                                              np.uint8), payload=np.array([{"run": "code"}], dtype=object))
    line = assert_user_error(cli("run", tmp_path, "--resume", path, "--out", tmp_path / "r"), "pickled.kpmap",
                             "'payload' holds Python objects (pickle)", "refused")
    assert "allow_pickle" not in line


def test_truncated_map(saved, tmp_path):
    path = tmp_path / "cut.kpmap"
    path.write_bytes(saved["map"].read_bytes()[:5000])
    assert_user_error(cli("run", saved["seq"], "--resume", path, "--out", tmp_path / "r"), "cut.kpmap",
                      "truncated or foreign")


def test_a_bad_embedded_vocabulary_names_the_map_file(saved, tmp_path):
    header, arrays = read_state(saved["map"])
    values = dict(arrays.arrays)
    values["vocabulary/npz"] = values["vocabulary/npz"][: len(values["vocabulary/npz"]) // 2]
    header = {k: v for k, v in header.items() if k not in ("format", "format_version")}
    path = write_state(tmp_path / "vocab.kpmap", header, values)
    with pytest.raises(StateFileError) as info:
        load_mapping_system(path)
    message = str(info.value)
    assert message.startswith(f"{path} (its embedded vocabulary): ")
    assert tempfile.gettempdir() + "/tmp" not in message.replace(str(tmp_path), "")


def test_saving_and_loading_a_map_makes_no_temporary_folder(saved, tmp_path, monkeypatch):
    """A signal between making and removing a temporary folder would leave it behind: there is none."""
    def refuse(*args, **kwargs):
        raise AssertionError("a temporary folder was made")

    monkeypatch.setattr(tempfile, "mkdtemp", refuse)
    system = load_mapping_system(saved["map"])
    save_mapping_system(system, tmp_path / "again.kpmap")
    assert load_mapping_system(tmp_path / "again.kpmap").last_frame == 2

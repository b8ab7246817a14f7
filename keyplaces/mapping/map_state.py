"""Saving a MappingSystem mid-run to one map file and loading it to continue (`keyplaces.core.state` format).

The header holds the resolved config and the calibration, so `load_mapping_system` rebuilds the
stages with `build_mapping_system` and puts each stage's saved state into them (each stage's
persistence module: slam/, topics/, places/, loopclosure/; the vocabulary keeps its own format,
stored whole as the bytes of its `.npz`). Continuing a loaded system gives what the system that
never stopped would have given (tests/test_map_state.py checks key-places, loops and poses).
The stage timer is not state.

A map the pipeline saves also records the data it came from (`data_source`: format, path, frames,
selection, a fingerprint of the frames processed); `check_resume_data` refuses to continue it on
other data or another calibration. Maps saved before that record still load, checked on their
calibration only, with a warning: refusing them would throw away a user's own checkpoints.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
from pathlib import Path

import numpy as np

import keyplaces
from keyplaces.core.errors import ConfigError, KeyplacesError, StateFileError
from keyplaces.core.state import StateArrays, prefixed, read_state, write_state
from keyplaces.core.types import Calibration
from keyplaces.loopclosure.persistence import (DESCRIPTOR_DTYPES, keyframe_data_from_state, keyframe_data_state_arrays,
                                               loop_closer_state_arrays, pack_descriptors, pose_graph_state_arrays,
                                               restore_loop_closer, restore_pose_graph, restore_sparse_graph,
                                               sparse_graph_state_arrays)
from keyplaces.loopclosure.verification import KeyframeData
from keyplaces.mapping.config import config_from_dict
from keyplaces.mapping.documents import DocumentQueue
from keyplaces.mapping.system import KeyPlaceRecord, MappingSystem, build_mapping_system
from keyplaces.places.discovery import WindowSnapshot
from keyplaces.places.persistence import discovery_state_arrays, restore_discovery
from keyplaces.slam.persistence import front_end_state_arrays, restore_front_end
from keyplaces.slam.types import STATUSES
from keyplaces.topics.persistence import restore_topic_model, topic_model_state_arrays
from keyplaces.vocab.persistence import load_vocabulary, vocabulary_npz_bytes

log = logging.getLogger(__name__)


def _vocabulary_bytes(vocabulary) -> np.ndarray:
    return np.frombuffer(vocabulary_npz_bytes(vocabulary), dtype=np.uint8)


def _vocabulary_from_bytes(data: np.ndarray, where: Path):
    return load_vocabulary(data.tobytes(), where=f"{where} (its embedded vocabulary)")


def _keyframe_table(system) -> dict[int, KeyframeData]:
    """Every KeyframeData the system holds (in its window and in the loop closer's map), by keyframe id."""
    table = dict(system._keyframe_data)
    for entry in system.loop_closer.map.entries:
        table.setdefault(entry.node_id, entry.keyframe)
    return table


def mapping_system_state(system, source: dict | None = None) -> tuple[dict, dict[str, np.ndarray]]:
    """(header, arrays) of a whole MappingSystem; `source`: the data it was built from (`data_source`)."""
    if system.config is None:
        raise ValueError("this MappingSystem was not built by build_mapping_system(config, ...): no config to save")
    baselines = [f"{name} {value!r}" for name, value, paper in (
        ("vocabulary.kind", system.config.vocabulary.kind, "ovv"), ("topics.model", system.config.topics.model, "iplsi"))
        if value != paper]
    if baselines:
        raise ConfigError(f"a map file holds the paper's stages only; this system runs the benchmark baseline(s) "
                          f"{', '.join(baselines)}, which cannot be saved (expected vocabulary.kind 'ovv', "
                          f"topics.model 'iplsi')")
    arrays: dict[str, np.ndarray] = {}
    stages: dict = {}
    for prefix, (stage_arrays, meta) in {
        "frontend/": front_end_state_arrays(system.front_end),
        "topics/": topic_model_state_arrays(system.topic_model),
        "places/": discovery_state_arrays(system.discovery),
        "loopclosure/": loop_closer_state_arrays(system.loop_closer),
        "posegraph/": pose_graph_state_arrays(system.pose_graph),
    }.items():
        arrays.update(prefixed(prefix, stage_arrays))
        stages[prefix.rstrip("/")] = meta
    if system.sparse:
        sparse_arrays, stages["sparse_graph"] = sparse_graph_state_arrays(system.graph)
        arrays.update(prefixed("sparse_graph/", sparse_arrays))
    arrays["vocabulary/npz"] = _vocabulary_bytes(system.vocabulary)
    stages["vocabulary"] = {"update_pending": system.vocabulary.update_pending_}

    table = _keyframe_table(system)
    arrays.update(prefixed("keyframe_data/", keyframe_data_state_arrays(table)))
    records = system.front_end.keyframes
    aliases = [kf for kf, data in table.items()
               if kf in records and data.points_c is records[kf].points_c
               and data.keypoints is records[kf].keypoints and data.descriptors is records[kf].descriptors]
    state = system.state
    frames = sorted(state.frame_keyframe)
    arrays.update(prefixed("system/", {
        "frame": np.array(frames, np.int64),
        "frame_keyframe": np.array([state.frame_keyframe[f] for f in frames], np.int64),
        "frame_status": np.array([STATUSES.index(state.frame_status[f]) for f in frames], np.int64),
        "keyframes_in_graph": np.array(state.keyframes_in_graph, np.int64),
        "pending_keyframes": np.array(state.pending_keyframes, np.int64),
        "keyframe_frame": np.array(list(state.keyframe_frame.items()), np.int64).reshape(-1, 2),
        "window_keyframes": np.array(list(system._keyframe_data), np.int64),
        "keyframe_data_aliases": np.array(aliases, np.int64),
    }))
    arrays.update(prefixed("system/", _queued_descriptor_arrays(system.documents.descriptors)))
    for i, snap in enumerate(system.snapshots_):
        arrays.update(prefixed(f"system/snapshot{i}_", {"doc_ids": snap.doc_ids, "p_z_d": snap.p_z_d,
                                                        "classes": snap.classes}))
    stages["system"] = {
        "fallback_links": system.fallback_links_,
        "keyplaces": [{"keyplace": r.keyplace.id, "node_id": r.node_id, "note": r.note} for r in system.keyplaces_],
        "snapshots": [{"window_index": s.window_index, "region": list(s.region), "selected_ids": s.selected_ids}
                      for s in system.snapshots_],
        "vocabulary_updates": system.vocabulary_updates_,
        "place_windows": system.place_windows_,
        "n_topic_updates": len(system.topic_model.updates_) if system.topic_model.is_fitted else 0,
        "finished": system.finished,
        "graph_lag_keyframes": system.graph_lag_keyframes,
        "snapshot_windows": system.snapshot_windows,
    }
    header = {
        "keyplaces_version": keyplaces.__version__,
        "config": system.config.model_dump(mode="json"),
        "calibration": dataclasses.asdict(system.calibration),
        "last_frame": system.front_end._last_index,
        "frames_processed": len(state.frame_keyframe),
        "stages": stages,
    }
    if source is not None:
        header["source"] = source
    return header, arrays


def save_mapping_system(system, path: str | Path, source: dict | None = None) -> Path:
    """Write the whole system to `path` (one .npz, atomically: an interrupted save keeps the old file);
    `source`, the data the system was built from (`data_source`), lets a resume check it is given the same.
    A back end on its own thread is waited for first: the file holds every frame tracked so far."""
    system.wait()
    header, arrays = mapping_system_state(system, source)
    return write_state(path, header, arrays)


def read_map_header(path: str | Path) -> dict:
    """The header of a map file (config, calibration, last frame, data source); every array's
    declared size is checked, none is read."""
    header, _ = read_state(path, header_only=True)
    return header


# ---- where a map came from ---------------------------------------------------------------------------

def _digest(*parts: bytes) -> str:
    h = hashlib.sha256()
    for part in parts:
        h.update(part)
    return h.hexdigest()


def image_digest(frame) -> str:
    """sha256 of a frame's left image (its shape and pixels)."""
    image = np.ascontiguousarray(frame.left)
    return _digest(str(image.shape).encode(), image.tobytes())


def timestamps_digest(timestamps: np.ndarray) -> str:
    return _digest(np.ascontiguousarray(timestamps, dtype="<f8").tobytes())


def data_source(sequence, data_path, selection: dict, last_frame: int, first_image: str, last_image: str) -> dict:
    """What a map records of the data it was built from: format, path, frame count, the frame selection
    (start, stride, limit) and a fingerprint of frames 0..last_frame: their timestamps and the images
    of the first and last (`image_digest`). The calibration is in the header already."""
    return {"format": sequence.format_name, "path": sequence.source or str(data_path), "name": sequence.name,
            "frames": len(sequence), "selection": dict(selection), "last_frame": int(last_frame),
            "timestamps_sha256": timestamps_digest(sequence.timestamps[:last_frame + 1]),
            "first_image_sha256": first_image, "last_image_sha256": last_image}


def _number(value) -> str:
    return f"{value:.10g}" if isinstance(value, float) else str(value)


def calibration_differences(saved: dict, calibration: Calibration) -> list[str]:
    """'fx 600 differs from the map's 707.0912' for every field of `calibration` unlike the saved one."""
    current = dataclasses.asdict(calibration)
    out = []
    for name, value in current.items():
        before = saved.get(name)
        if name == "distortion":
            value, before = list(value), list(before or [])
            same = len(value) == len(before) and np.allclose(value, before, rtol=1e-9, atol=1e-12)
        elif value is None or before is None:
            same = value is None and before is None
        else:
            same = bool(np.isclose(float(value), float(before), rtol=1e-9, atol=0.0))
        if not same:
            shown = "none" if value is None else _number(value)
            out.append(f"{name} {shown} differs from the map's {'none' if before is None else _number(before)}")
    return out


def check_resume_data(header: dict, sequence, map_path: Path) -> None:
    """Raise StateFileError, naming what differs, when `sequence` is not the data the map's frames came
    from: another calibration, other timestamps or images for frames 0..last_frame, or too few frames.
    A map saved before maps recorded their data is checked on its calibration only (with a warning)."""
    differences = calibration_differences(header.get("calibration") or {}, sequence.calibration)
    if differences:
        raise StateFileError(f"--resume {map_path}: the sequence's calibration {'; '.join(differences)}; "
                             "a map continues only on the data it was built from")
    last = int(header.get("last_frame", -1))
    if len(sequence) <= last:
        raise StateFileError(f"--resume {map_path}: the map holds frames 0-{last} but the sequence selected "
                             f"has {len(sequence)}; it must hold the map's {last + 1} at least")
    source = header.get("source")
    if source is None:
        log.warning("%s records no data source (saved by an older keyplaces, or not by `keyplaces run`): only "
                    "its calibration was checked; make sure this is the sequence it was built from", map_path)
        return
    if last < 0:
        return
    where = f"--resume {map_path}: the map was built from {source.get('path')!r} ({source.get('format')})"
    if source.get("format") != sequence.format_name:
        raise StateFileError(f"{where}; this sequence is {sequence.format_name}")
    if timestamps_digest(sequence.timestamps[:last + 1]) != source.get("timestamps_sha256"):
        raise StateFileError(f"{where}; the timestamps of frames 0-{last} here are not the map's (another "
                             "sequence, or another --start/--stride)")
    for frame_index, key in ((0, "first_image_sha256"), (last, "last_image_sha256")):
        if image_digest(sequence[frame_index]) != source.get(key):
            raise StateFileError(f"{where}; the image of frame {frame_index} here is not the map's (frames "
                                 "reordered or replaced, or another sequence)")
    here = sequence.source
    if here and source.get("path") and here != source["path"]:
        log.info("%s: the data moved from %s to %s (same timestamps and images)", map_path, source["path"], here)


def load_mapping_system(path: str | Path):
    """The MappingSystem saved at `path`, ready to `process` the frames after its last one."""

    path = Path(path)
    header, arrays = read_state(path)
    try:
        config = config_from_dict(header["config"], f"{path} (saved config)")
        calibration_fields = dict(header["calibration"])
        calibration_fields["distortion"] = tuple(calibration_fields.get("distortion", ()))
        calibration = Calibration(**calibration_fields)
        stages = header["stages"]
        system: MappingSystem = build_mapping_system(config, calibration)
        _restore(system, arrays, stages, path)
    except ConfigError as exc:
        raise StateFileError(f"{path}: its config does not fit this keyplaces ({exc})") from None
    except StateFileError:
        raise
    except KeyplacesError as exc:
        raise StateFileError(f"{path}: {exc}") from None
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise StateFileError(f"{path}: inconsistent map state ({exc.__class__.__name__}: {exc})") from None
    return system


def _restore(system, arrays: StateArrays, stages: dict, path: Path) -> None:
    restore_front_end(system.front_end, arrays.scoped("frontend/"), stages["frontend"])
    system.vocabulary = _vocabulary_from_bytes(arrays.get("vocabulary/npz", np.uint8, (None,)), path)
    system.vocabulary.update_pending_ = bool(stages["vocabulary"]["update_pending"])
    restore_topic_model(system.topic_model, arrays.scoped("topics/"), stages["topics"])
    restore_discovery(system.discovery, arrays.scoped("places/"), stages["places"])
    restore_pose_graph(system.pose_graph, arrays.scoped("posegraph/"), stages["posegraph"])
    if system.sparse:
        restore_sparse_graph(system.graph, arrays.scoped("sparse_graph/"), stages["sparse_graph"])

    sys_arrays = arrays.scoped("system/")
    table = keyframe_data_from_state(arrays.scoped("keyframe_data/"))
    records = system.front_end.keyframes
    for kf in sys_arrays.get("keyframe_data_aliases", np.int64, (None,)).tolist():
        if kf not in records or kf not in table:
            raise arrays.error(f"keyframe data {kf} is said to share the front end's keyframe, which is missing")
        record = records[kf]
        # the points are the system's own copy: the front end changes its own in place (monocular)
        table[kf] = KeyframeData(record.keypoints, record.descriptors, record.points_c.copy(),
                                 frame_id=table[kf].frame_id)
    restore_loop_closer(system.loop_closer, arrays.scoped("loopclosure/"), stages["loopclosure"], table)
    window = sys_arrays.get("window_keyframes", np.int64, (None,)).tolist()
    if not set(window) <= table.keys():
        raise arrays.error("keyframe data of the topic window is missing")
    system._keyframe_data = {kf: table[kf] for kf in window}

    system.documents = DocumentQueue(system.topic_model, system.vocabulary, system.timer,
                                     _queued_descriptors_from_state(sys_arrays))
    if set(system.documents.descriptors) != set(system.topic_model.pending_doc_ids.tolist()):
        raise arrays.error("the descriptors of the topic model's queued documents do not match its queue")

    frames = sys_arrays.get("frame", np.int64, (None,))
    keyframes = sys_arrays.get("frame_keyframe", np.int64, (len(frames),))
    statuses = sys_arrays.get("frame_status", np.int64, (len(frames),))
    if len(statuses) and (statuses.min() < 0 or statuses.max() >= len(STATUSES)):
        raise arrays.error("frame statuses out of range")
    state = system.state
    state.frame_keyframe = {int(f): int(k) for f, k in zip(frames, keyframes)}
    state.frame_status = {int(f): STATUSES[int(s)] for f, s in zip(frames, statuses)}
    state.keyframes_in_graph = sys_arrays.get("keyframes_in_graph", np.int64, (None,)).tolist()
    state.pending_keyframes = sys_arrays.get("pending_keyframes", np.int64, (None,)).tolist()
    state.keyframe_frame = {a: b for a, b in sys_arrays.get("keyframe_frame", np.int64, (None, 2)).tolist()}


    meta = stages["system"]
    keyplaces_by_id = {k.id: k for k in system.discovery.key_places_}
    system.keyplaces_ = []
    for r in meta["keyplaces"]:
        if r["keyplace"] not in keyplaces_by_id:
            raise arrays.error(f"key-place record {r['keyplace']} has no saved key-place")
        system.keyplaces_.append(KeyPlaceRecord(keyplaces_by_id[r["keyplace"]], r["node_id"], r["note"]))
    system.snapshots_ = []
    for i, s in enumerate(meta["snapshots"]):
        doc_ids = sys_arrays.get(f"snapshot{i}_doc_ids", np.int64, (None,))
        system.snapshots_.append(WindowSnapshot(
            window_index=int(s["window_index"]), doc_ids=doc_ids,
            p_z_d=sys_arrays.get(f"snapshot{i}_p_z_d", np.float64, (len(doc_ids), None)),
            classes=sys_arrays.get(f"snapshot{i}_classes", np.int64, (len(doc_ids),)),
            region=tuple(s["region"]), selected_ids=list(s["selected_ids"])))
    system.fallback_links_ = list(meta["fallback_links"])
    system.vocabulary_updates_ = [dict(u) for u in meta["vocabulary_updates"]]
    system.place_windows_ = [dict(w) for w in meta.get("place_windows", [])]
    system._finished = bool(meta["finished"])
    system.graph_lag_keyframes = int(meta["graph_lag_keyframes"])
    system.snapshot_windows = int(meta["snapshot_windows"])


def _queued_descriptor_arrays(queued: dict[int, tuple[np.ndarray, int]]) -> dict[str, np.ndarray]:
    """Arrays of DocumentQueue.descriptors: frame id -> (descriptors, vocabulary version)."""
    arrays = {"queued_frame": np.array(list(queued), np.int64),
              "queued_version": np.array([v for _, v in queued.values()], np.int64)}
    arrays.update(pack_descriptors("queued_descriptors", [d for d, _ in queued.values()], "queued documents"))
    return arrays


def _queued_descriptors_from_state(arrays: StateArrays) -> dict[int, tuple[np.ndarray, int]]:
    frames = arrays.get("queued_frame", np.int64, (None,))
    versions = arrays.get("queued_version", np.int64, (len(frames),))
    descriptors = arrays.ragged("queued_descriptors", DESCRIPTOR_DTYPES, (None,))
    if len(descriptors) != len(frames):
        raise arrays.error(f"{len(descriptors)} queued descriptor arrays for {len(frames)} queued frames")
    return {int(f): (d.copy(), int(v)) for f, d, v in zip(frames.tolist(), descriptors, versions.tolist())}

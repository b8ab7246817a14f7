"""Loop closure's state as plain arrays and JSON metadata (for `keyplaces.core.state`), and back.

PoseGraph: the nodes' initial poses, every factor record (odometry and loops with their robust
kernel and parameter, including loops removed after they entered iSAM2), the prior, and the
history of update batches. iSAM2's state is not an array one can save; on load it is rebuilt by
handing it the same factors and values in the same batches, with the same removals and extra
iterations, so that the rebuilt iSAM2 is the one that never stopped (its factor indices are
checked against the saved ones). SparsePoseGraph: the frames' references and the odometry since
the last node. LoopCloser: the key-place map (entries and bags; their keyframe data is saved once
by `keyframe_data_state_arrays`, shared with the caller), every candidate and which loop factor
each accepted one is.
"""

from __future__ import annotations

import gtsam
import numpy as np

from keyplaces.core.state import StateArrays, int_or_none, optional_int, pack_csr, pack_ragged
from keyplaces.loopclosure.closer import KeyPlaceEntry, LoopCandidate, LoopCloser
from keyplaces.loopclosure.posegraph import PoseGraph, SparsePoseGraph, _FactorRecord, _pose3, _robust_estimator
from keyplaces.loopclosure.verification import KeyframeData

DESCRIPTOR_DTYPES = (np.uint8, np.float32)


# ---- pose graph --------------------------------------------------------------------------------

def pose_graph_state_arrays(graph: PoseGraph) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays, metadata) of a PoseGraph: nodes, factors (live and removed), buffers and update history."""
    nodes = list(graph.initial_)
    records = sorted({**graph.factors_, **graph.removed_factors_}.items())
    arrays = {
        "node_id": np.array(nodes, np.int64),
        "node_initial": np.array([graph.initial_[n] for n in nodes], np.float64).reshape(-1, 4, 4),
        "factor_id": np.array([fid for fid, _ in records], np.int64),
        "factor_ab": np.array([(r.a, r.b) for _, r in records], np.int64).reshape(-1, 2),
        "factor_T_a_b": np.array([r.T_a_b for _, r in records], np.float64).reshape(-1, 4, 4),
        "factor_covariance": np.array([r.covariance for _, r in records], np.float64).reshape(-1, 6, 6),
        "factor_isam_index": np.array([optional_int(r.isam_index) for _, r in records], np.int64),
        "factor_live": np.array([fid in graph.factors_ for fid, _ in records], bool),
        "prior_sigmas": graph.prior_sigmas,
    }
    meta = {
        "factor_kind": [r.kind for _, r in records],
        "factor_robust": [r.robust for _, r in records],
        "factor_k": [r.k for _, r in records],
        "first_node": graph.first_node_, "next_factor_id": graph._next_factor_id,
        "history": graph.history_,
        "buffer": {"factors": list(graph._new_factor_ids), "values": [int(k) for k in graph._new_values.keys()],
                   "removals": list(graph._pending_removals)},
        "relinearize_threshold": graph.relinearize_threshold, "relinearize_skip": graph.relinearize_skip,
    }
    return arrays, meta


def _factor_record(kind, a, b, T_a_b, covariance, robust, k) -> _FactorRecord:
    """The factor objects PoseGraph._add_between makes, from the saved measurement."""
    gaussian = gtsam.noiseModel.Gaussian.Covariance(covariance)
    gaussian_factor = gtsam.BetweenFactorPose3(a, b, _pose3(T_a_b), gaussian)
    estimator, factor = None, gaussian_factor
    if robust is not None:
        estimator = _robust_estimator(robust, k)
        factor = gtsam.BetweenFactorPose3(a, b, _pose3(T_a_b), gtsam.noiseModel.Robust.Create(estimator, gaussian))
    return _FactorRecord(kind, a, b, T_a_b, covariance, factor, gaussian_factor, estimator, robust, k)


def restore_pose_graph(graph: PoseGraph, arrays: StateArrays, meta: dict) -> PoseGraph:
    """Fill a fresh PoseGraph (same parameters) with the saved graph and rebuild its iSAM2 by replay."""
    if graph.n_nodes or graph.history_:
        raise ValueError("restore_pose_graph needs a fresh PoseGraph")
    nodes = arrays.get("node_id", np.int64, (None,))
    initial = arrays.get("node_initial", np.float64, (len(nodes), 4, 4))
    ids = arrays.get("factor_id", np.int64, (None,))
    n = len(ids)
    ab = arrays.get("factor_ab", np.int64, (n, 2))
    T_a_b = arrays.get("factor_T_a_b", np.float64, (n, 4, 4))
    covariance = arrays.get("factor_covariance", np.float64, (n, 6, 6))
    isam_index = arrays.get("factor_isam_index", np.int64, (n,))
    live = arrays.get("factor_live", bool, (n,))
    graph.prior_sigmas = arrays.get("prior_sigmas", np.float64, (6,)).copy()
    if not (len(meta["factor_kind"]) == len(meta["factor_robust"]) == len(meta["factor_k"]) == n):
        raise arrays.error("pose graph factor metadata and arrays differ in number")
    graph.initial_ = {int(i): T.copy() for i, T in zip(nodes, initial)}
    records: dict[int, _FactorRecord] = {}
    for i in range(n):
        a, b = int(ab[i, 0]), int(ab[i, 1])
        if a not in graph.initial_ or b not in graph.initial_:
            raise arrays.error(f"pose graph factor {int(ids[i])} joins a node that is not in the graph ({a}-{b})")
        k = meta["factor_k"][i]
        record = _factor_record(meta["factor_kind"][i], a, b, T_a_b[i].copy(), covariance[i].copy(),
                                meta["factor_robust"][i], None if k is None else float(k))
        record.isam_index = int_or_none(isam_index[i])
        records[int(ids[i])] = record
    graph.factors_ = {fid: r for (fid, r), is_live in zip(records.items(), live) if is_live}
    graph.removed_factors_ = {fid: r for fid, r in records.items() if fid not in graph.factors_}
    graph._next_factor_id = int(meta["next_factor_id"])
    graph.first_node_ = meta["first_node"]
    if graph.first_node_ is not None:
        noise = gtsam.noiseModel.Diagonal.Sigmas(graph.prior_sigmas)
        graph.prior_factor_ = gtsam.PriorFactorPose3(graph.first_node_, _pose3(graph.initial_[graph.first_node_]),
                                                     noise)

    def batch_graph(factor_ids) -> gtsam.NonlinearFactorGraph:
        out = gtsam.NonlinearFactorGraph()
        for fid in factor_ids:
            if fid is None:
                if graph.prior_factor_ is None:
                    raise arrays.error("pose graph history holds a prior but the graph has no first node")
                out.add(graph.prior_factor_)
            elif fid not in records:
                raise arrays.error(f"pose graph history refers to factor {fid}, which was not saved")
            else:
                out.add(records[fid].factor)
        return out

    def batch_values(keys) -> gtsam.Values:
        values = gtsam.Values()
        for key in keys:
            if key not in graph.initial_:
                raise arrays.error(f"pose graph history refers to node {key}, which was not saved")
            values.insert(key, _pose3(graph.initial_[key]))
        return values

    for batch in meta["history"]:
        result = graph.isam_.update(batch_graph(batch["factors"]), batch_values(batch["values"]),
                                    [int(i) for i in batch["removals"]])
        for fid, index in zip(batch["factors"], result.getNewFactorsIndices(), strict=True):
            if fid is not None and records[fid].isam_index != int(index):
                raise arrays.error(f"pose graph replay put factor {fid} at iSAM2 index {int(index)}, "
                                   f"the saved graph had it at {records[fid].isam_index}")
        for _ in range(int(batch["extra_iterations"])):
            graph.isam_.update()
    graph.history_ = [dict(b) for b in meta["history"]]
    buffer = meta["buffer"]
    graph._new_factors = batch_graph(buffer["factors"])
    graph._new_factor_ids = list(buffer["factors"])
    graph._new_values = batch_values(buffer["values"])
    graph._pending_removals = [int(i) for i in buffer["removals"]]
    graph._estimate_cache = None if graph.history_ else gtsam.Values()
    return graph


def sparse_graph_state_arrays(graph: SparsePoseGraph) -> tuple[dict[str, np.ndarray], dict]:
    refs = list(graph.references_.items())
    arrays = {
        "ref_frame": np.array([f for f, _ in refs], np.int64),
        "ref_node": np.array([r.node_id for _, r in refs], np.int64),
        "ref_T": np.array([r.T_node_frame for _, r in refs], np.float64).reshape(-1, 4, 4),
        "step_frame": np.array([s[0] for s in graph._steps], np.int64),
        "step_T": np.array([s[1] for s in graph._steps], np.float64).reshape(-1, 4, 4),
        "step_covariance": np.array([s[2] for s in graph._steps], np.float64).reshape(-1, 6, 6),
    }
    meta = {"keyplaces": graph.keyplaces_, "anchor": graph.anchor_, "last_node": graph.last_node_,
            "last_frame": graph.last_frame_}
    return arrays, meta


def restore_sparse_graph(graph: SparsePoseGraph, arrays: StateArrays, meta: dict) -> SparsePoseGraph:
    from keyplaces.loopclosure.posegraph import FrameReference

    frames = arrays.get("ref_frame", np.int64, (None,))
    nodes = arrays.get("ref_node", np.int64, (len(frames),))
    T = arrays.get("ref_T", np.float64, (len(frames), 4, 4))
    graph.references_ = {int(f): FrameReference(int(n), t.copy()) for f, n, t in zip(frames, nodes, T)}
    step_frames = arrays.get("step_frame", np.int64, (None,))
    step_T = arrays.get("step_T", np.float64, (len(step_frames), 4, 4))
    step_cov = arrays.get("step_covariance", np.float64, (len(step_frames), 6, 6))
    graph._steps = [(int(f), t.copy(), c.copy()) for f, t, c in zip(step_frames, step_T, step_cov)]
    graph.keyplaces_ = [int(k) for k in meta["keyplaces"]]
    graph.anchor_, graph.last_node_, graph.last_frame_ = meta["anchor"], meta["last_node"], meta["last_frame"]
    return graph


# ---- keyframe data and the loop closer -----------------------------------------------------------

def pack_descriptors(name: str, descriptors: list[np.ndarray], owner: str) -> dict[str, np.ndarray]:
    """pack_ragged arrays of per-item (n_i, D) descriptors, all of one dtype (an empty list: uint8, D = 32,
    ORB's); `owner` names the items in the error for mixed dtypes. Read back with
    `arrays.ragged(name, DESCRIPTOR_DTYPES, (None,))`."""
    dtypes = {d.dtype for d in descriptors}
    if len(dtypes) > 1:
        raise ValueError(f"{owner} with mixed descriptor dtypes cannot be saved")
    dtype = dtypes.pop() if dtypes else np.uint8
    dim = descriptors[0].shape[1] if descriptors else 32
    return pack_ragged(name, descriptors, dtype, (dim,))


def keyframe_data_state_arrays(table: dict[int, KeyframeData]) -> dict[str, np.ndarray]:
    """Arrays of {keyframe id: KeyframeData} (descriptors all of one dtype)."""
    items = list(table.items())
    arrays = {"id": np.array([k for k, _ in items], np.int64),
              "frame_id": np.array([d.frame_id for _, d in items], np.int64)}
    arrays.update(pack_ragged("keypoints", [d.keypoints for _, d in items], np.float32, (2,)))
    arrays.update(pack_descriptors("descriptors", [d.descriptors for _, d in items], "keyframe data"))
    arrays.update(pack_ragged("points_c", [d.points_c for _, d in items], np.float32, (3,)))
    return arrays


def keyframe_data_from_state(arrays: StateArrays) -> dict[int, KeyframeData]:
    ids = arrays.get("id", np.int64, (None,))
    frame_ids = arrays.get("frame_id", np.int64, (len(ids),))
    keypoints = arrays.ragged("keypoints", np.float32, (2,))
    descriptors = arrays.ragged("descriptors", DESCRIPTOR_DTYPES, (None,))
    points = arrays.ragged("points_c", np.float32, (3,))
    if not (len(keypoints) == len(descriptors) == len(points) == len(ids)):
        raise arrays.error("keyframe data arrays differ in the number of keyframes")
    out = {}
    for i, kf_id in enumerate(ids.tolist()):
        try:
            out[kf_id] = KeyframeData(keypoints[i].copy(), descriptors[i].copy(), points[i].copy(),
                                      frame_id=int(frame_ids[i]))
        except ValueError as exc:
            raise arrays.error(f"keyframe data {kf_id}: {exc}") from None
    return out


def loop_closer_state_arrays(closer: LoopCloser) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays, metadata) of a LoopCloser; entries refer to their keyframe data by node id."""
    arrays: dict[str, np.ndarray] = {}
    entries = []
    for i, entry in enumerate(closer.map.entries):
        arrays.update(pack_csr(f"bag{i}", entry.bag))
        entries.append({"keyplace_id": entry.keyplace_id, "node_id": entry.node_id, "frame_id": entry.frame_id})
    position = {id(c): i for i, c in enumerate(closer.candidates_)}
    meta = {"entries": entries, "candidates": [c.to_json() for c in closer.candidates_],
            "loop_factors": [[fid, position[id(c)]] for fid, c in closer._loop_factors.items()]}
    return arrays, meta


def _candidate_fields(row: dict) -> dict:
    """A loops.json row back to LoopCandidate's fields (poses as (4, 4) float64 arrays). Rows saved
    before `same_place` existed link the ends of accepted loops only."""
    fields = {k: np.asarray(v, np.float64) if k.startswith("T_") and v is not None else v for k, v in row.items()}
    fields.setdefault("same_place", bool(fields.get("accepted", False)))
    return fields


def restore_loop_closer(closer: LoopCloser, arrays: StateArrays, meta: dict,
                        keyframe_data: dict[int, KeyframeData]) -> LoopCloser:
    """Put the saved state into a LoopCloser freshly built from the same config."""
    closer.map.entries = []
    for i, e in enumerate(meta["entries"]):
        node = int(e["node_id"])
        if node not in keyframe_data:
            raise arrays.error(f"key-place map entry {e['keyplace_id']}: no keyframe data for node {node}")
        closer.map.add(KeyPlaceEntry(int(e["keyplace_id"]), node, int(e["frame_id"]), keyframe_data[node],
                                     arrays.csr(f"bag{i}")))
    closer.candidates_ = [LoopCandidate(**_candidate_fields(c)) for c in meta["candidates"]]
    closer._loop_factors = {}
    for fid, index in meta["loop_factors"]:
        if not 0 <= index < len(closer.candidates_):
            raise arrays.error(f"loop factor {fid} refers to candidate {index}, which was not saved")
        closer._loop_factors[int(fid)] = closer.candidates_[index]
    return closer

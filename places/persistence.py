"""PlaceDiscovery's state as plain arrays and JSON metadata (for `keyplaces.core.state`), and back.

The selected key-places (members, representative, topic signature, bag of words), the selection
bookkeeping (members already taken, frame labels at selection and carried by class continuation),
the frames seen, and the last window (needed by `finish()` and `window_snapshot()`).
"""

from __future__ import annotations

import numpy as np

from keyplaces.core.state import StateArrays, pack_csr, pack_ragged
from keyplaces.places.discovery import PlaceDiscovery
from keyplaces.places.keyplace import KeyPlace


def keyplaces_state_arrays(keyplaces: list[KeyPlace], name: str = "kp") -> tuple[dict[str, np.ndarray], list]:
    """Arrays and per-key-place metadata of a list of KeyPlace records."""
    arrays = pack_ragged(f"{name}_members", [k.member_ids for k in keyplaces], np.int64)
    arrays[f"{name}_signature"] = (np.array([k.topic_signature for k in keyplaces], np.float64) if keyplaces
                                   else np.zeros((0, 0)))
    meta = []
    for i, k in enumerate(keyplaces):
        if k.bag_of_words is not None:
            arrays.update(pack_csr(f"{name}_bag{i}", k.bag_of_words))
        meta.append({"id": k.id, "representative_id": k.representative_id, "window_index": k.window_index,
                     "kind": k.kind, "has_bag": k.bag_of_words is not None})
    return arrays, meta


def keyplaces_from_state(arrays: StateArrays, meta: list, name: str = "kp") -> list[KeyPlace]:
    members = arrays.ragged(f"{name}_members", np.int64)
    signatures = arrays.get(f"{name}_signature", np.float64, (len(meta), None))
    if len(members) != len(meta):
        raise arrays.error(f"{len(meta)} key-places but {len(members)} member lists")
    return [KeyPlace(id=int(m["id"]), member_ids=members[i].copy(), representative_id=int(m["representative_id"]),
                     topic_signature=signatures[i].copy(),
                     bag_of_words=arrays.csr(f"{name}_bag{i}") if m["has_bag"] else None,
                     window_index=int(m["window_index"]), kind=str(m["kind"])) for i, m in enumerate(meta)]


def discovery_state_arrays(discovery: PlaceDiscovery) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays, metadata) of a PlaceDiscovery's learned state."""
    d = discovery
    arrays, keyplace_meta = keyplaces_state_arrays(d.key_places_)
    arrays.update({
        "selected_label": np.array(list(d._selected_label.items()), np.int64).reshape(-1, 2),
        "carried_label": np.array(list(d._carried_label.items()), np.int64).reshape(-1, 2),
        "seen": np.array(d._seen, np.int64),
    })
    meta = {"key_places": keyplace_meta, "n_windows": d.n_windows_, "last": None,
            "has_labels": hasattr(d, "classes_"), "deferred": d._deferred}
    if hasattr(d, "classes_"):
        # "dbscan_labels": the array's name from before HDBSCAN, so that older maps still load
        arrays.update({"dbscan_labels": np.asarray(d.cluster_labels_, np.int64),
                       "classes": np.asarray(d.classes_, np.int64), "doc_ids": np.asarray(d.doc_ids_, np.int64)})
    if d._last is not None:
        p_z_d, doc_ids, window_start, counts, window_index = d._last
        arrays.update({"last_p_z_d": np.asarray(p_z_d, np.float64), "last_doc_ids": np.asarray(doc_ids, np.int64)})
        if counts is not None:
            arrays.update(pack_csr("last_counts", counts))
        meta["last"] = {"window_start": int(window_start), "window_index": int(window_index),
                        "has_counts": counts is not None}
    return arrays, meta


def restore_discovery(discovery: PlaceDiscovery, arrays: StateArrays, meta: dict) -> PlaceDiscovery:
    """Put the saved state into a PlaceDiscovery freshly built from the same config."""
    d = discovery
    d.key_places_ = keyplaces_from_state(arrays, meta["key_places"])
    d.n_windows_ = int(meta["n_windows"])
    d._selected_label = {a: b for a, b in arrays.get("selected_label", np.int64, (None, 2)).tolist()}
    d._deferred = bool(meta.get("deferred", False))  # maps from before deferral: none
    d._carried_label = {a: b for a, b in arrays.get("carried_label", np.int64, (None, 2)).tolist()}
    d._seen = arrays.get("seen", np.int64, (None,)).tolist()
    if meta["has_labels"]:
        d.doc_ids_ = arrays.get("doc_ids", np.int64, (None,))
        d.classes_ = arrays.get("classes", np.int64, (len(d.doc_ids_),))
        d.cluster_labels_ = arrays.get("dbscan_labels", np.int64, (len(d.doc_ids_),))
    d._last = None
    last = meta["last"]
    if last is not None:
        doc_ids = arrays.get("last_doc_ids", np.int64, (None,))
        p_z_d = arrays.get("last_p_z_d", np.float64, (len(doc_ids), None))
        counts = arrays.csr("last_counts") if last["has_counts"] else None
        d._last = (p_z_d, doc_ids, int(last["window_start"]), counts, int(last["window_index"]))
    return d

"""IncrementalPLSI's state as plain arrays and JSON metadata (for `keyplaces.core.state`), and back.

The window's counts X_, its documents' frame ids, p(z|d), p(w|z), the documents still pending (as
the blocks they were queued in, so the next update stacks exactly the same matrix), the stream
counters, the update history, and the last window E-step that the next update's step 4 takes its
old-document posteriors from: its counts, f/q per entry, parameters, the matrix it ran on (unless it
is X_ itself, as it is until a vocabulary remap) and the vocabulary remap composed since (the
metadata says whether there is one: a CSR matrix is saved as several arrays, none under its own
name). A state saved without the kept E-step gets one E-step under the saved parameters, so it
continues, though not bit for bit. The only random choice, the initial fit's start, is drawn from
the model's seed when the first window fills, so there is no RNG state to keep.
"""

from __future__ import annotations

import numpy as np

from keyplaces.core.state import StateArrays, pack_csr, pack_csr_list
from keyplaces.topics.em import ExpectedCounts, SparseCounts, e_step
from keyplaces.topics.iplsi import IncrementalPLSI, _KeptEStep


def topic_model_state_arrays(model: IncrementalPLSI) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays, metadata) of an IncrementalPLSI's learned state."""
    arrays = pack_csr_list("pending", model._pending)
    arrays["pending_ids_lengths"] = np.array([len(ids) for ids in model._pending_ids], np.int64)
    arrays["pending_ids"] = (np.concatenate(model._pending_ids).astype(np.int64) if model._pending_ids
                             else np.zeros(0, np.int64))
    meta = {"n_words": model.n_words_, "n_seen": model.n_seen_, "n_pending_blocks": len(model._pending),
            "fitted": model.is_fitted}
    if model.is_fitted:
        arrays.update(pack_csr("X", model.X_))
        arrays.update({"doc_ids": np.asarray(model.doc_ids_, np.int64), "p_z_d": model.p_z_d_,
                       "p_w_z": model.p_w_z_})
        meta.update({"window_start": model.window_start_, "log_likelihood": list(model.log_likelihood_),
                     "updates": model.updates_})
        kept = model._last_window_e_step
        # Until a vocabulary remap, the E-step ran on the window's own counts: X_ is not saved twice.
        counts_are_window = kept.X is model.X_
        arrays.update(_kept_e_step_arrays(kept, save_counts=not counts_are_window))
        meta["kept_e_step"] = {"remapped": kept.gamma is not None, "counts_are_window": counts_are_window}
    return arrays, meta


def _kept_e_step_arrays(kept: _KeptEStep, save_counts: bool) -> dict[str, np.ndarray]:
    expected = kept.expected
    arrays = {"kept_n_dz": expected.n_dz, "kept_n_wz": expected.n_wz, "kept_ratio": expected.entry_ratios(),
              "kept_theta": expected.theta, "kept_phi": expected.phi, "kept_log_likelihood":
              np.array([expected.log_likelihood])}
    if save_counts:
        arrays.update(pack_csr("kept_X", kept.X))
    if kept.gamma is not None:
        arrays.update(pack_csr("kept_gamma", kept.gamma))
    return arrays


def _restore_kept_e_step(model: IncrementalPLSI, arrays: StateArrays, meta: dict) -> _KeptEStep:
    if "kept_e_step" not in meta:  # a state saved before the E-step was kept
        return _KeptEStep(e_step(model._counts(model.X_), model.p_z_d_, model.p_w_z_), model.X_)
    K = model.n_topics
    X = model.X_ if meta["kept_e_step"].get("counts_are_window") else arrays.csr("kept_X")
    dtype = np.dtype(model.precision)
    ratio = arrays.get("kept_ratio", dtype, (X.nnz,))
    by_word = model._counts(X).by_word  # as the E-step held its ratios, so that word counts add up the same
    expected = ExpectedCounts(
        n_dz=arrays.get("kept_n_dz", np.float64, (X.shape[0], K)),
        n_wz=arrays.get("kept_n_wz", np.float64, (X.shape[1], K)),
        log_likelihood=float(arrays.get("kept_log_likelihood", np.float64, (1,))[0]),
        ratio=ratio, theta=arrays.get("kept_theta", dtype, (X.shape[0], K)),
        phi=arrays.get("kept_phi", np.float64, (X.shape[1], K)), ratio_by_word=(ratio.take(by_word.position), by_word))
    gamma = arrays.csr("kept_gamma") if meta["kept_e_step"]["remapped"] else None
    if gamma is not None and (gamma.shape[0] != model.n_words_ or gamma.shape[1] != X.shape[1]):
        raise arrays.error(f"topic model: the kept E-step's vocabulary remap has shape {gamma.shape}, "
                           f"expected ({model.n_words_}, {X.shape[1]})")
    return _KeptEStep(expected, X, gamma)


def restore_topic_model(model: IncrementalPLSI, arrays: StateArrays, meta: dict) -> IncrementalPLSI:
    """Put the saved state into an IncrementalPLSI freshly built from the same config."""
    model.n_words_ = int(meta["n_words"])
    model.n_seen_ = int(meta["n_seen"])
    model._pending = arrays.csr_list("pending", int(meta["n_pending_blocks"]))
    lengths = arrays.get("pending_ids_lengths", np.int64, (len(model._pending),))
    ids = arrays.get("pending_ids", np.int64, (int(lengths.sum()),))
    model._pending_ids = list(np.split(ids, np.cumsum(lengths)[:-1])) if len(lengths) else []
    if any(len(i) != block.shape[0] for i, block in zip(model._pending_ids, model._pending)):
        raise arrays.error("topic model: pending documents and their ids differ in number")
    for name in ("X_", "doc_ids_", "p_z_d_", "p_w_z_", "window_start_", "log_likelihood_", "updates_",
                 "_last_window_e_step"):
        if hasattr(model, name):
            delattr(model, name)
    model._window_counts = None
    if meta["fitted"]:
        K = model.n_topics
        model.X_ = arrays.csr("X")
        n = model.X_.shape[0]
        model.doc_ids_ = arrays.get("doc_ids", np.int64, (n,))
        model.p_z_d_ = arrays.get("p_z_d", np.float64, (n, K))
        model.p_w_z_ = arrays.get("p_w_z", np.float64, (None, K))
        model.window_start_ = int(meta["window_start"])
        model.log_likelihood_ = [float(v) for v in meta["log_likelihood"]]
        model.updates_ = [dict(u) for u in meta["updates"]]
        kept = model._last_window_e_step = _restore_kept_e_step(model, arrays, meta)
        if kept.X is model.X_:  # no remap since: the kept E-step's by-word order is the window's
            model._window_counts = SparseCounts(model.X_, np.dtype(model.precision), kept.expected.ratio_by_word[1])
    return model

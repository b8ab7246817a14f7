"""Place segmentation against ground-truth labels (ARI, NMI, homogeneity, completeness) and map sparsity."""

from __future__ import annotations

import numpy as np
from sklearn.metrics import adjusted_rand_score, homogeneity_completeness_v_measure

from keyplaces.evaluation.errors import EvaluationError


def segmentation_scores(predicted: np.ndarray, truth: np.ndarray, ignore_truth_label: int | None = -1) -> dict:
    """ARI, NMI and NMI's two halves of per-frame place labels.

    predicted, truth: (N,) int labels; frames whose truth is `ignore_truth_label` (unlabelled)
    are left out. A predicted noise label (-1) counts as one more cluster.

    NMI (arithmetic normalisation, scikit-learn's default) is the harmonic mean of homogeneity
    (each predicted class lies within one true place: 1 when no class mixes places) and
    completeness (each true place lies within one predicted class: 1 when no place is split), so
    the two say whether a low score comes from mixing places or from splitting them. `classes` and
    `true_classes` count the labels of each side (noise not counted), `noise_fraction` is the share
    of frames labelled -1.
    """
    predicted = np.asarray(predicted).reshape(-1)
    truth = np.asarray(truth).reshape(-1)
    if predicted.shape != truth.shape:
        raise EvaluationError(f"{len(predicted)} predicted place labels but {len(truth)} ground-truth labels")
    keep = np.ones(len(truth), dtype=bool) if ignore_truth_label is None else truth != ignore_truth_label
    if not np.any(keep):
        raise EvaluationError("no frame has a ground-truth place label")
    predicted, truth = predicted[keep], truth[keep]
    homogeneity, completeness, nmi = homogeneity_completeness_v_measure(truth, predicted)
    return {"ari": float(adjusted_rand_score(truth, predicted)), "nmi": float(nmi),
            "homogeneity": float(homogeneity), "completeness": float(completeness),
            "classes": int(np.unique(predicted[predicted != -1]).size), "true_classes": int(np.unique(truth).size),
            "noise_fraction": float(np.mean(predicted == -1)), "frames": int(keep.sum())}


def visits_with_selection(truth: np.ndarray, selected: np.ndarray, ignore_truth_label: int | None = -1) -> dict:
    """How many visits of the ground-truth places hold a selected frame. A visit is a maximal run of
    consecutive frames with one label (frames labelled `ignore_truth_label` belong to none), so a
    place seen on three laps has three. Returns {"visits", "with_selected", "missed": [[label,
    first frame, last frame], ...]}."""
    truth = np.asarray(truth).reshape(-1)
    starts = np.flatnonzero(np.concatenate([[True], truth[1:] != truth[:-1]]))
    stops = np.concatenate([starts[1:], [truth.size]])
    selected = np.sort(np.asarray(selected, dtype=np.int64).reshape(-1))
    if selected.size and (selected[0] < 0 or selected[-1] >= truth.size):
        raise EvaluationError(f"selected frames span {selected[0]}..{selected[-1]}, outside the "
                              f"{truth.size} labelled frames")
    visits, covered, missed = 0, 0, []
    for start, stop in zip(starts.tolist(), stops.tolist()):
        if ignore_truth_label is not None and truth[start] == ignore_truth_label:
            continue
        visits += 1
        if np.searchsorted(selected, stop) > np.searchsorted(selected, start):
            covered += 1
        else:
            missed.append([int(truth[start]), start, stop - 1])
    return {"visits": visits, "with_selected": covered, "missed": missed}


def kept_percent(n_kept: int, n_frames: int) -> float:
    """Sparsity as the paper's Table I gives it: kept images as a percentage of the stream."""
    if n_frames <= 0 or not 0 <= n_kept <= n_frames:
        raise EvaluationError(f"kept {n_kept} of {n_frames} frames: expected 0 <= kept <= frames, frames > 0")
    return 100.0 * n_kept / n_frames

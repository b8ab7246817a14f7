"""`keyplaces eval`'s I/O: read a results folder and its ground truth, score it, write `eval.json`.

The one module of keyplaces.evaluation that touches files; the scoring itself is in
`keyplaces.evaluation.evaluate`. Reads `trajectory.{tum,kitti}`, `trajectory_odometry.{tum,kitti}`
when present, `summary.json` and `config.yaml`; the ground truth from `--gt`, else the folder's
`groundtruth.{tum,kitti}`, else the sequence the summary names. With `loops.json` and
`keyplaces.json` it scores place recognition (the loop candidates against revisits found in the
ground-truth poses), and it copies the run's sparsity, segmentation, memory and stage times. The
sequence is opened as the run opened it (`config.yaml`'s dataset section: format, selection,
calibration file, loader options); a sequence without ground truth gives the run's own figures
alone, with `ground_truth` None and `ground_truth_note` saying what is missing.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import yaml

from keyplaces.core.atomic_io import write_json
from keyplaces.core.errors import DatasetError
from keyplaces.core.trajectory_io import read_kitti_poses, read_trajectory, read_tum_trajectory
from keyplaces.evaluation.association import associate_by_timestamp
from keyplaces.evaluation.config import EvaluationConfig
from keyplaces.evaluation.errors import EvaluationError
from keyplaces.evaluation.evaluate import evaluate_place_recognition, evaluate_sparsity, evaluate_trajectory, resolve_alignment
from keyplaces.evaluation.revisits import revisit_ground_truth

log = logging.getLogger(__name__)

TRAJECTORY_STEMS = {"trajectory": "trajectory", "odometry": "trajectory_odometry"}


def read_json_file(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise EvaluationError(f"{path}: not a readable JSON file ({exc})") from None
    if not isinstance(data, dict):
        raise EvaluationError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


def read_yaml_file(path: Path) -> dict:
    try:
        data = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        return {}
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise EvaluationError(f"{path}: not a readable YAML file ({exc.__class__.__name__})") from None
    return data if isinstance(data, dict) else {}


def ground_truth_of_run(summary: dict, config: dict, results_dir: Path, calibration: str | Path | None = None
                        ) -> tuple[np.ndarray, np.ndarray, str] | None:
    """(timestamps (M,), poses (M, 4, 4), description) of the sequence the run names, opened with the
    run's dataset settings (`calibration`, when given, in place of the recorded calibration file);
    None when that sequence has no ground-truth poses."""
    from keyplaces.datasets import open_sequence

    sequence = summary.get("sequence") or {}
    source = sequence.get("source")
    if not source:
        raise EvaluationError(f"{results_dir / 'summary.json'}: names no sequence (sequence.source); "
                              "pass the ground truth with --gt FILE")
    dataset = config.get("dataset") or {}
    options = dict(dataset.get("options") or {})
    if calibration is not None or dataset.get("calibration"):
        options["calibration"] = str(calibration if calibration is not None else dataset["calibration"])
    seq = open_sequence(source, sequence.get("format") or dataset.get("format"), int(dataset.get("start") or 0),
                        int(dataset.get("stride") or 1), dataset.get("limit"), **options)
    if seq.gt_poses is None:
        return None
    return np.asarray(seq.timestamps, dtype=np.float64), np.asarray(seq.gt_poses, dtype=np.float64), f"{source}"


def read_estimate(results_dir: Path, stem: str, want_timestamps: bool) -> tuple[np.ndarray | None, np.ndarray, Path] | None:
    """The estimate `<stem>.tum` (timestamped) or `<stem>.kitti`; None when neither exists."""
    tum, kitti = results_dir / f"{stem}.tum", results_dir / f"{stem}.kitti"
    if want_timestamps and tum.exists():
        times, poses = read_tum_trajectory(tum)
        return times, poses, tum
    if kitti.exists():
        return None, read_kitti_poses(kitti), kitti
    if tum.exists():
        raise EvaluationError(f"{tum} has timestamps but the ground truth has none: "
                              f"write {kitti.name} or give a timestamped ground truth (TUM, EuRoC)")
    return None


def ground_truth_in_folder(results_dir: Path) -> tuple[np.ndarray | None, np.ndarray, Path] | None:
    """The run's own `groundtruth.tum` (timestamped, preferred) or `groundtruth.kitti`; None when absent."""
    tum, kitti = results_dir / "groundtruth.tum", results_dir / "groundtruth.kitti"
    if tum.exists():
        times, poses = read_tum_trajectory(tum)
        return times, poses, tum
    if kitti.exists():
        return None, read_kitti_poses(kitti), kitti
    return None


def _json_rows(path: Path, key: str) -> list[dict] | None:
    """The list under `key` in the JSON file at `path` (None when there is no such file)."""
    if not path.exists():
        return None
    rows = read_json_file(path).get(key)
    if not isinstance(rows, list):
        raise EvaluationError(f"{path}: expected {{\"{key}\": [...]}}")
    return rows


def read_loop_candidates(results_dir: Path) -> list[dict] | None:
    """The rows of `loops.json` (None when the folder has none)."""
    return _json_rows(results_dir / "loops.json", "candidates")


def read_keyplaces(results_dir: Path) -> list[dict] | None:
    """The rows of `keyplaces.json` (None when the folder has none)."""
    return _json_rows(results_dir / "keyplaces.json", "key_places")


def frames_to_ground_truth(frames: np.ndarray, frame_times: dict[int, float], gt_times: np.ndarray | None,
                           n_gt: int, max_time_diff_s: float) -> np.ndarray:
    """(K,) int64 ground-truth index of each frame index in `frames` (-1: no ground-truth pose).

    Without gt_times the ground truth is line-per-frame (a KITTI file); with them each frame's
    timestamp (from keyplaces.json) is matched to the nearest ground-truth stamp.
    """
    frames = np.asarray(frames, dtype=np.int64).reshape(-1)
    if gt_times is None:
        return np.where((frames >= 0) & (frames < n_gt), frames, -1)
    known = np.array(sorted(frame_times), dtype=np.int64)
    gt_index = np.full(len(known), -1, dtype=np.int64)
    if len(known):
        try:
            est_idx, gt_idx = associate_by_timestamp(np.array([frame_times[int(f)] for f in known]), gt_times,
                                                     max_time_diff_s)
            gt_index[est_idx] = gt_idx
        except EvaluationError:
            pass
    lookup = dict(zip(known.tolist(), gt_index.tolist()))
    return np.array([lookup.get(int(f), -1) for f in frames], dtype=np.int64)


def poses_without_gaps(poses: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses whose non-finite entries became poses far from every other (never a revisit)."""
    poses = np.asarray(poses, dtype=np.float64)
    missing = ~np.isfinite(poses).all(axis=(1, 2))
    if not missing.any():
        return poses
    out = poses.copy()
    out[missing] = np.eye(4)
    out[missing, 0, 3] = 1e9 * (1 + np.arange(int(missing.sum())))
    return out


def evaluate_loops(candidates: list[dict], keyplaces: list[dict], gt_poses: np.ndarray, gt_times: np.ndarray | None,
                   config: EvaluationConfig) -> dict:
    """Place recognition of a run: its loop candidates against revisits in the ground-truth poses.

    Every key-place with a pose-graph node was a query. A candidate is a true revisit when its two
    frames are within the revisit thresholds and at least `revisit_min_gap_frames` apart. Gives
    the precision and recall of the accepted loops and the precision-recall curve of all candidates
    by their bag-of-words similarity (each query's best candidate, as
    `keyplaces.evaluation.precision_recall` defines it).
    """
    frame_times = {int(k["representative_frame"]): float(k["timestamp"]) for k in keyplaces if "timestamp" in k}
    asked_frames = np.array([int(k["representative_frame"]) for k in keyplaces if k.get("node_id") is not None],
                            dtype=np.int64)
    gt_poses = poses_without_gaps(gt_poses)
    revisits = revisit_ground_truth(gt_poses, config.revisit_max_distance_m, config.revisit_max_angle_deg,
                                    config.revisit_min_gap_frames)
    has_revisit = revisits.has_revisit()
    out: dict = {"revisits": revisits.to_dict(), "queries": int(len(asked_frames)), "candidates": len(candidates)}
    asked_gt = frames_to_ground_truth(asked_frames, frame_times, gt_times, len(gt_poses), config.max_time_diff_s)
    asked_gt = asked_gt[asked_gt >= 0]
    out["queries_with_revisit"] = int(has_revisit[asked_gt].sum()) if len(asked_gt) else 0
    if not candidates:
        out.update(accepted=0, accepted_true=0, accepted_precision=None, accepted_recall=None,
                   curve={"note": "no loop candidates in loops.json"})
        return out
    query = frames_to_ground_truth(np.array([c["query_frame"] for c in candidates]), frame_times, gt_times,
                                   len(gt_poses), config.max_time_diff_s)
    match = frames_to_ground_truth(np.array([c["candidate_frame"] for c in candidates]), frame_times, gt_times,
                                   len(gt_poses), config.max_time_diff_s)
    score = np.array([float(c.get("similarity", 0.0)) for c in candidates])
    accepted = np.array([bool(c.get("accepted")) for c in candidates])
    usable = (query >= 0) & (match >= 0)
    later, earlier = np.maximum(query, match), np.minimum(query, match)
    correct = np.zeros(len(candidates), dtype=bool)
    correct[usable] = revisits.is_revisit(later[usable], earlier[usable])
    true_accepted = accepted & correct
    n_accepted = int((accepted & usable).sum())
    found = np.unique(later[true_accepted])
    out.update(
        without_ground_truth=int((~usable).sum()),
        accepted=n_accepted, accepted_true=int(true_accepted.sum()),
        accepted_precision=float(true_accepted.sum() / n_accepted) if n_accepted else None,
        accepted_recall=(float(len(found) / out["queries_with_revisit"]) if out["queries_with_revisit"] else None),
        per_candidate=[{"query_frame": int(c["query_frame"]), "candidate_frame": int(c["candidate_frame"]),
                        "accepted": bool(a), "true_revisit": bool(t), "has_ground_truth": bool(u)}
                       for c, a, t, u in zip(candidates, accepted, correct, usable)],
    )
    queries_asked = np.union1d(asked_gt, later[usable])
    try:
        curve = evaluate_place_recognition(gt_poses, later[usable], earlier[usable], score[usable], queries_asked,
                                           config)
        curve.pop("revisits", None)
        out["curve"] = curve
    except EvaluationError as exc:
        out["curve"] = {"note": str(exc)}
    return out


def run_figures(summary: dict, keyplaces: list[dict] | None) -> dict:
    """Sparsity, segmentation, memory and time per stage of a run, from its summary and key-places."""
    frames = int(summary.get("frames") or 0)
    out: dict = {}
    if keyplaces is not None and frames > 0:
        out["sparsity"] = {**evaluate_sparsity(len(keyplaces), frames),
                           "key_places_in_graph": sum(k.get("node_id") is not None for k in keyplaces),
                           "topic_windows": summary.get("topic_windows")}
    segmentation = (summary.get("ground_truth") or {}).get("segmentation")
    if segmentation:
        out["segmentation"] = segmentation
    vocabulary = summary.get("vocabulary") or {}
    out["memory"] = {"map_bytes": summary.get("map_memory_bytes"), "vocabulary_bytes": vocabulary.get("memory_bytes"),
                     "vocabulary_words": vocabulary.get("words")}
    stages = summary.get("time_per_stage") or {}
    out["time_per_stage"] = {name: {**stats, "ms_per_frame": (1e3 * stats["total_s"] / frames if frames else None)}
                             for name, stats in stages.items()}
    return out


def check_coverage(association: dict, summary: dict, estimate: Path, gt_source: str, config: EvaluationConfig) -> None:
    """Add to `association` the run's frames with an estimate (from summary.json) and the share of them
    that paired with ground truth; EvaluationError when that share is below `config.min_coverage` (a
    cut estimate or ground truth scores only the part that is left), a warning with `allow_partial`."""
    frames = summary.get("frames")
    if not isinstance(frames, int) or frames <= 0:
        return
    with_estimate = frames - len(summary.get("frames_without_estimate") or [])
    expected = min(with_estimate, association["reference_poses"])
    if expected <= 0:
        return
    coverage = association["pairs"] / expected
    association.update(run_frames=frames, run_frames_with_estimate=with_estimate, coverage=coverage)
    if coverage >= config.min_coverage:
        return
    message = (f"{estimate}: {association['pairs']} of its {association['estimated_poses']} poses pair with the "
               f"{association['reference_poses']} of {gt_source}, {100 * coverage:.0f} % of the "
               f"{expected} the run's frames should give (below {100 * config.min_coverage:.0f} %: a cut estimate or "
               "ground truth would be scored on the part that is left)")
    if not config.allow_partial:
        raise EvaluationError(message + "; `keyplaces eval --allow-partial` scores it anyway")
    log.warning("%s; scored anyway (--allow-partial)", message)


def ground_truth_for_run(results_dir: Path, gt_path: str | Path | None, summary: dict, run_config: dict,
                         calibration: str | Path | None = None) -> tuple[np.ndarray | None, np.ndarray, str] | None:
    """(timestamps (M,) or None for a KITTI file, poses (M, 4, 4), source) of a run's ground truth:
    `gt_path` when given, else the folder's own groundtruth file, else the run's sequence; None when
    there is none."""
    if gt_path is not None:
        try:
            gt_times, gt_poses = read_trajectory(gt_path)
        except DatasetError as exc:
            raise EvaluationError(f"ground truth: {exc}") from None
        return gt_times, gt_poses, str(gt_path)
    if (in_folder := ground_truth_in_folder(results_dir)) is not None:
        gt_times, gt_poses, gt_file = in_folder
        return gt_times, gt_poses, str(gt_file)
    return ground_truth_of_run(summary, run_config, results_dir, calibration)


def evaluate_results_folder(results_dir: str | Path, gt_path: str | Path | None = None,
                            config: EvaluationConfig | None = None, write: bool = True,
                            calibration: str | Path | None = None) -> dict:
    """Score the trajectories of a results folder against ground truth; write `eval.json` when `write`.

    calibration: the run's calibration file where it has moved (default: the one config.yaml records),
    needed to open a sequence without calibration of its own for its ground truth."""
    results_dir = Path(results_dir)
    config = config or EvaluationConfig()
    if not results_dir.is_dir():
        raise EvaluationError(f"{results_dir}: not a results folder")
    summary = read_json_file(results_dir / "summary.json")
    run_config = read_yaml_file(results_dir / "config.yaml")
    resolved = ground_truth_for_run(results_dir, gt_path, summary, run_config, calibration)
    if resolved is None:
        source = (summary.get("sequence") or {}).get("source")
        return _without_ground_truth(results_dir, summary, config, write,
                                     f"the sequence {source} has no ground-truth poses; pass them with --gt FILE")
    gt_times, gt_poses, gt_source = resolved
    sensor = (summary.get("sequence") or {}).get("sensor")
    alignment = resolve_alignment(config.alignment, sensor)
    out = {"results": str(results_dir), "ground_truth": gt_source, "sensor": sensor,
           "alignment_setting": config.alignment, "settings": config.model_dump(), "trajectories": {}}
    for name, stem in TRAJECTORY_STEMS.items():
        estimate = read_estimate(results_dir, stem, want_timestamps=gt_times is not None)
        if estimate is None:
            if name == "trajectory":
                raise EvaluationError(f"{results_dir}: no trajectory.tum or trajectory.kitti to evaluate")
            continue
        times, poses, path = estimate
        log.info("evaluating %s against %s", path, gt_source)
        result = evaluate_trajectory(poses, gt_poses, times, gt_times if times is not None else None,
                                     alignment, config)
        check_coverage(result["association"], summary, path, gt_source, config)
        out["trajectories"][name] = {"file": path.name, **result}
    keyplaces = read_keyplaces(results_dir)
    candidates = read_loop_candidates(results_dir)
    if keyplaces is not None and candidates is not None:
        loops_gt_times, loops_gt_poses = gt_times, gt_poses
        if gt_path is None and (results_dir / "groundtruth.kitti").exists():
            loops_gt_times, loops_gt_poses = None, read_kitti_poses(results_dir / "groundtruth.kitti")
        out["place_recognition"] = evaluate_loops(candidates, keyplaces, loops_gt_poses, loops_gt_times, config)
    out.update(run_figures(summary, keyplaces))
    if write:
        write_json(results_dir / "eval.json", out)
    return out


def _without_ground_truth(results_dir: Path, summary: dict, config: EvaluationConfig, write: bool, note: str) -> dict:
    """The evaluation of a run whose sequence has no ground truth: its own figures and the note."""
    if not (results_dir / "trajectory.tum").exists() and not (results_dir / "trajectory.kitti").exists():
        raise EvaluationError(f"{results_dir}: no trajectory.tum or trajectory.kitti to evaluate")
    out = {"results": str(results_dir), "ground_truth": None, "ground_truth_note": note,
           "sensor": (summary.get("sequence") or {}).get("sensor"), "alignment_setting": config.alignment,
           "settings": config.model_dump(), "trajectories": {}}
    candidates, keyplaces = read_loop_candidates(results_dir), read_keyplaces(results_dir)
    if candidates is not None:
        out["loops"] = {"candidates": len(candidates), "accepted": sum(bool(c.get("accepted")) for c in candidates)}
    out.update(run_figures(summary, keyplaces))
    if write:
        write_json(results_dir / "eval.json", out)
    return out

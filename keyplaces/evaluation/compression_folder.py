"""`keyplaces compression`'s I/O: read what a run kept and its ground truth, compare the maps
(`keyplaces.evaluation.compression`), write `compression.json` and `compression.png`.

Input: `frame_words.npz` (written by `keyplaces run --keep-descriptors`) and a ground truth of
the same places: poses (`--gt FILE`, else the folder's `groundtruth.{tum,kitti}`, else the
sequence the run names), or labelled loops (`--loops-gt FILE`, `read_loop_ground_truth`).
"""

from __future__ import annotations

import io
import logging
from pathlib import Path

import numpy as np

from keyplaces.core.atomic_io import atomic_write_bytes, write_json
from keyplaces.evaluation.association import associate_by_timestamp
from keyplaces.evaluation.compression import PairTruth, PoseTruth, compare_maps, run_maps
from keyplaces.evaluation.config import EvaluationConfig
from keyplaces.evaluation.errors import EvaluationError
from keyplaces.evaluation.frame_words import FILE_NAME as FRAME_WORDS_FILE, FrameWords, read_frame_words
from keyplaces.evaluation.results_folder import ground_truth_for_run, read_json_file, read_yaml_file

log = logging.getLogger(__name__)

JSON_NAME = "compression.json"
FIGURE_NAME = "compression.png"
DEFAULT_MIN_GAP_FRAMES = 100


def read_loop_ground_truth(path: str | Path, n_frames: int) -> PairTruth:
    """Labelled loops of a run's frames 0..n_frames-1 (numbered as the run numbers them, after
    --start/--stride/--limit), in one of two formats:

    - `.npy`: an (n_frames, n_frames) matrix, nonzero at [i, j] when frames i and j show the same
      place (row: the query, column: an earlier frame; either triangle, or both, may be filled),
      or an (M, 2) integer array of such pairs;
    - any other file: text, one pair `i j` per line (spaces or a comma between), `#` comments.
    """
    path = Path(path)
    if not path.is_file():
        raise EvaluationError(f"--loops-gt {path}: no such file")
    if path.suffix == ".npy":
        try:
            array = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise EvaluationError(f"--loops-gt {path}: not a readable .npy array ({exc})") from None
        if array.ndim == 2 and array.shape == (n_frames, n_frames) and n_frames != 2:
            pairs = np.argwhere(array != 0)
        elif array.ndim == 2 and array.shape[1] == 2 and np.issubdtype(array.dtype, np.integer):
            pairs = array
        else:
            raise EvaluationError(f"--loops-gt {path}: array of shape {array.shape} and dtype {array.dtype}; "
                                  f"expected a ({n_frames}, {n_frames}) matrix for the run's {n_frames} frames "
                                  "or (M, 2) integer frame pairs")
        return PairTruth(n_frames, pairs)
    pairs = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        text = line.split("#", 1)[0].replace(",", " ").split()
        if not text:
            continue
        try:
            if len(text) != 2:
                raise ValueError
            pairs.append((int(text[0]), int(text[1])))
        except ValueError:
            raise EvaluationError(f"--loops-gt {path}, line {number}: {line.strip()!r}; expected two frame "
                                  "numbers `i j`") from None
    if not pairs:
        raise EvaluationError(f"--loops-gt {path}: no frame pairs")
    return PairTruth(n_frames, np.array(pairs, dtype=np.int64))


def frame_ground_truth_poses(results_dir: Path, words: FrameWords, gt_path: Path | None,
                             max_time_diff_s: float) -> tuple[np.ndarray, str]:
    """((N, 4, 4) float64 ground-truth T_w_c of each frame, NaN where none; its source)."""
    summary = read_json_file(results_dir / "summary.json")
    resolved = ground_truth_for_run(results_dir, gt_path, summary, read_yaml_file(results_dir / "config.yaml"))
    if resolved is None:
        raise EvaluationError(f"{results_dir}: the run's sequence has no ground-truth poses; "
                              "pass them with --gt FILE, or loop pairs with --loops-gt FILE")
    gt_times, gt_poses, source = resolved
    n = words.n_frames
    poses = np.full((n, 4, 4), np.nan)
    if gt_times is None:  # a KITTI file: one line per frame
        m = min(n, len(gt_poses))
        poses[:m] = gt_poses[:m]
    else:
        frame_idx, gt_idx = associate_by_timestamp(words.timestamps, gt_times, max_time_diff_s)
        poses[frame_idx] = gt_poses[gt_idx]
    return poses, source


def evaluate_compression(results_dir: str | Path, gt_path: str | Path | None = None,
                         loops_gt_path: str | Path | None = None, max_distance_m: float | None = None,
                         max_angle_deg: float | None = None, min_gap_frames: int = DEFAULT_MIN_GAP_FRAMES,
                         write: bool = True) -> dict:
    """Compare the maps of a results folder; write compression.json and compression.png when `write`."""
    results_dir = Path(results_dir)
    defaults = EvaluationConfig()
    if not results_dir.is_dir():
        raise EvaluationError(f"{results_dir}: not a results folder")
    if gt_path is not None and loops_gt_path is not None:
        raise EvaluationError("give --gt (poses) or --loops-gt (labelled loops), not both")
    if loops_gt_path is not None and (max_distance_m is not None or max_angle_deg is not None):
        raise EvaluationError("--distance-m and --angle-deg define revisits from poses; --loops-gt labels them")
    if min_gap_frames < 1:
        raise EvaluationError(f"--min-gap {min_gap_frames}: expected at least 1 frame")
    words_path = results_dir / FRAME_WORDS_FILE
    if not words_path.exists():
        raise EvaluationError(f"{results_dir}: no {FRAME_WORDS_FILE}; the map-compression evaluation needs every "
                              "frame's bag of words, which a run keeps only when asked: run the sequence again "
                              "with `keyplaces run ... --keep-descriptors`")
    words = read_frame_words(words_path)
    if loops_gt_path is not None:
        truth, source = read_loop_ground_truth(loops_gt_path, words.n_frames), str(loops_gt_path)
    else:
        poses, source = frame_ground_truth_poses(results_dir, words, None if gt_path is None else Path(gt_path),
                                                 defaults.max_time_diff_s)
        truth = PoseTruth(poses, defaults.revisit_max_distance_m if max_distance_m is None else max_distance_m,
                          defaults.revisit_max_angle_deg if max_angle_deg is None else max_angle_deg)
    maps, notes = run_maps(words)
    log.info("comparing %d maps on %s against %s", len(maps), results_dir, source)
    report = {"results": str(results_dir), "ground_truth": source, "map_notes": notes,
              "vocabulary_words": int(words.counts.shape[1]),
              **compare_maps(maps, words.counts, truth, min_gap_frames)}
    if write:
        write_json(results_dir / JSON_NAME, report)
        figure = compression_figure(report)
        if figure is not None:
            atomic_write_bytes(results_dir / FIGURE_NAME, figure)
        else:
            (results_dir / FIGURE_NAME).unlink(missing_ok=True)  # an older run's figure would contradict the json
    return report


def compression_figure(report: dict) -> bytes | None:
    """PNG of every map's precision-recall curve (the paper's Fig. 3); None when there are no curves."""
    curves = {name: row for name, row in report.get("maps", {}).items() if "precision" in row}
    if not curves:
        return None
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(6.5, 5))
    FigureCanvasAgg(figure)
    ax = figure.add_subplot()
    colours = {}  # a map judged at its entry frames is drawn dashed, in the colour of the same map judged by members
    for name, row in curves.items():
        recall, precision = np.r_[0.0, row["recall"]], np.r_[1.0, row["precision"]]
        style = "--" if row.get("judged_at") == "entry frame" else "-"
        colour = colours.setdefault(name.split("@")[0], f"C{len(colours)}")
        ax.step(recall, precision, style, color=colour, where="post",
                label=f"{name}: {row['entries']} entries, {row['bytes']['total'] / 1e6:.2f} MB, "
                      f"AP {row['average_precision']:.3f}, R@100P {row['max_recall_at_100_precision']:.3f}")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left", fontsize=7)
    ax.set_title(f"place recognition by map: {report['queries']} queries, {report['positives']} revisiting")
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    return buffer.getvalue()

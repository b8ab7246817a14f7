"""`keyplaces report`: one self-contained HTML page of a results folder.

Figures are drawn with matplotlib (Agg) and embedded as base64 PNGs beside the run's own
`topics.png` and `keyplaces.png`: the trajectory (ground truth, odometry, optimised, key-places,
accepted loop edges), place recognition precision-recall, map compression (`compression.json`,
when `keyplaces compression` has run on the folder), time per stage, and the paper's
Tables I (sparsity) and II (computation times) with this run's numbers beside the paper's.
"""

from __future__ import annotations

import base64
import html
import io
import logging
from pathlib import Path

import numpy as np

from keyplaces.core.atomic_io import atomic_write_text
from keyplaces.core.trajectory_io import read_kitti_poses, read_tum_trajectory
from keyplaces.evaluation.errors import EvaluationError
from keyplaces.evaluation.report import kitti_figure, segmentation_rows
from keyplaces.evaluation.results_folder import (evaluate_results_folder, ground_truth_in_folder, read_json_file,
                                                 read_keyplaces, read_loop_candidates, read_yaml_file)

log = logging.getLogger(__name__)

# Murphy & Sibley, Tables I and II: (original frames, selective map, window frames), (initial s, window update s)
PAPER_SPARSITY = {"Level 7": (7030, 51, 131), "New College": (3300, 35, 56)}
PAPER_TIMES_S = {"Level 7": (6.74, 11.65), "New College": (8.58, 11.22)}
PAPER_TIMES_SETUP = "MATLAB IpLSI + DBSCAN, window 500, fold-in 50, 2.2 GHz Core i7"


# ---------------------------------------------------------------------------- data


def read_positions(results_dir: Path, stem: str) -> np.ndarray | None:
    """(N, 4, 4) poses of `<stem>.tum` (or `.kitti`), None when absent."""
    tum, kitti = results_dir / f"{stem}.tum", results_dir / f"{stem}.kitti"
    if tum.exists():
        return read_tum_trajectory(tum)[1]
    if kitti.exists():
        return read_kitti_poses(kitti)
    return None


def apply_alignment(poses: np.ndarray, alignment: dict | None) -> np.ndarray:
    """(N, 4, 4) poses moved by an evaluation alignment dict (rotation, translation, scale) onto the ground truth."""
    if not alignment or len(poses) == 0:
        return poses
    rotation = np.asarray(alignment["rotation"], dtype=np.float64)
    out = np.array(poses, dtype=np.float64, copy=True)
    out[:, :3, :3] = rotation @ out[:, :3, :3]
    out[:, :3, 3] = alignment["scale"] * poses[:, :3, 3] @ rotation.T + np.asarray(alignment["translation"])
    return out


def topic_update_times(summary: dict, config: dict) -> dict:
    """Our Table II row: {initial_s, window_update_s, source, window, fold_in}.

    From summary["topic_updates"] ([{kind, seconds, ...}] per IpLSI update, plus places_seconds
    when given) when the run wrote it; otherwise estimated from time_per_stage: the longest topics
    call is the initial fit, the rest of the topics and places time is spread over the other windows.
    """
    topics_config = config.get("topics") or {}
    out = {"window": topics_config.get("window"), "fold_in": topics_config.get("fold_in")}
    updates = summary.get("topic_updates")
    if updates:
        seconds = [u.get("seconds", 0.0) + u.get("places_seconds", 0.0) for u in updates]
        kinds = [u.get("kind") for u in updates]
        initial = [s for s, k in zip(seconds, kinds) if k == "initial"]
        later = [s for s, k in zip(seconds, kinds) if k != "initial"]
        return {**out, "initial_s": sum(initial) if initial else None,
                "window_update_s": float(np.mean(later)) if later else None, "source": "summary.json topic_updates"}
    stages = summary.get("time_per_stage") or {}
    topics, places = stages.get("topics"), stages.get("places") or {"total_s": 0.0, "calls": 0}
    windows = int(summary.get("topic_windows") or 0)
    if not topics or windows == 0:
        return {**out, "initial_s": None, "window_update_s": None, "source": "no topic windows in this run"}
    initial = topics["max_ms"] / 1e3
    per_window_places = places["total_s"] / max(places["calls"], 1)
    rest = (topics["total_s"] - initial) / (windows - 1) if windows > 1 else None
    return {**out, "initial_s": initial + per_window_places,
            "window_update_s": None if rest is None else rest + per_window_places,
            "source": "estimated from time_per_stage (summary.json has no topic_updates)"}


# ---------------------------------------------------------------------------- figures


def _png(fig) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buffer.getvalue()


def plan_axes(positions: np.ndarray) -> tuple[int, int]:
    """The two world axes to draw a top view on: all but the one the positions (M, 3) vary least along
    (y for a camera-frame world with y down such as KITTI's, z for a z-up world such as EuRoC's)."""
    if len(positions) < 2:
        return 0, 2
    flattest = int(np.argmin(np.ptp(positions, axis=0)))
    first, second = [a for a in range(3) if a != flattest]
    return first, second


def trajectory_figure(gt: np.ndarray | None, odometry: np.ndarray | None, optimised: np.ndarray | None,
                      keyplaces: list[dict], loops: list[dict]) -> bytes:
    """Top view of the trajectories, key-places and loops, on the plane the path spans (`plan_axes`).

    Poses: (N, 4, 4) float64, already in the ground truth's frame. Key-places are drawn at their
    T_w_c (aligned by the caller); accepted loops join their two key-places.
    """
    import matplotlib.pyplot as plt

    reference = next((p for p in (gt, optimised, odometry) if p is not None and len(p)), np.zeros((0, 4, 4)))
    u, v = plan_axes(reference[:, :3, 3])

    fig, ax = plt.subplots(figsize=(7, 6))
    for poses, label, style in ((gt, "ground truth", dict(color="black", lw=2, alpha=0.5)),
                                (odometry, "odometry", dict(color="tab:orange", lw=1, ls="--")),
                                (optimised, "optimised", dict(color="tab:blue", lw=1.5))):
        if poses is not None and len(poses):
            ax.plot(poses[:, u, 3], poses[:, v, 3], label=label, **style)
    by_id = {k["id"]: np.asarray(k["T_w_c"], dtype=np.float64) for k in keyplaces if k.get("T_w_c") is not None}
    if by_id:
        centres = np.array([T[:3, 3] for T in by_id.values()])
        ax.scatter(centres[:, u], centres[:, v], s=40, color="tab:red", zorder=3, label="key-places")
        for kid, T in by_id.items():
            ax.annotate(str(kid), (T[u, 3], T[v, 3]), fontsize=7, xytext=(3, 3), textcoords="offset points")
    accepted = [c for c in loops if c.get("accepted") and c.get("query_keyplace") in by_id
                and c.get("candidate_keyplace") in by_id]
    for n, c in enumerate(accepted):
        a, b = by_id[c["query_keyplace"]][:3, 3], by_id[c["candidate_keyplace"]][:3, 3]
        ax.plot([a[u], b[u]], [a[v], b[v]], color="tab:green", lw=1.5, label="accepted loop" if n == 0 else None)
    ax.set_xlabel(f"{'xyz'[u]} (m)")
    ax.set_ylabel(f"{'xyz'[v]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title("trajectory, key-places and accepted loops (top view)")
    return _png(fig)


def precision_recall_figure(place_recognition: dict) -> bytes | None:
    """The PR curve of the loop candidates with the accepted loops' operating point; None without a curve."""
    curve = (place_recognition or {}).get("curve") or {}
    if "precision" not in curve:
        return None
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4))
    recall, precision = np.r_[0.0, curve["recall"]], np.r_[1.0, curve["precision"]]
    ax.step(recall, precision, where="post", label=f"candidates by similarity (AP {curve['average_precision']:.2f})")
    if place_recognition.get("accepted_precision") is not None and place_recognition.get("accepted_recall") is not None:
        ax.scatter([place_recognition["accepted_recall"]], [place_recognition["accepted_precision"]], color="tab:red",
                   zorder=3, label="accepted (geometric check)")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left", fontsize=8)
    ax.set_title("place recognition over key-places")
    return _png(fig)


def stage_time_figure(time_per_stage: dict, frames: int) -> bytes | None:
    """Horizontal bars of milliseconds per frame by stage; None without stage times."""
    if not time_per_stage or frames <= 0:
        return None
    import matplotlib.pyplot as plt

    names = list(time_per_stage)
    per_frame = [1e3 * time_per_stage[n]["total_s"] / frames for n in names]
    fig, ax = plt.subplots(figsize=(6, 0.45 * len(names) + 1))
    bars = ax.barh(names, per_frame, color="tab:blue")
    for bar, value, name in zip(bars, per_frame, names):
        ax.text(bar.get_width(), bar.get_y() + bar.get_height() / 2, f" {value:.3g} ms ({time_per_stage[name]['total_s']:.2f} s)",
                va="center", fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("milliseconds per frame (stage total / frames)")
    ax.set_xlim(0, max(per_frame) * 1.4 if max(per_frame) > 0 else 1)
    ax.set_title("time per stage")
    return _png(fig)


# ---------------------------------------------------------------------------- HTML

STYLE = """
body { font-family: sans-serif; margin: 2em auto; max-width: 1100px; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
tr.ours td { font-weight: bold; background: #eef5ff; }
img { max-width: 100%; border: 1px solid #ddd; }
.note { color: #666; font-size: 0.9em; }
"""


def _fmt(value, digits: int = 4) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}g}"
    return str(value)


def html_table(header: list[str], rows: list[list], highlight: set[int] = frozenset()) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join(
        ('<tr class="ours">' if i in highlight else "<tr>") + "".join(f"<td>{html.escape(_fmt(v))}</td>" for v in row)
        + "</tr>" for i, row in enumerate(rows))
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def html_image(png: bytes | None, alt: str, missing: str) -> str:
    if png is None:
        return f'<p class="note">{html.escape(missing)}</p>'
    data = base64.b64encode(png).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def sparsity_table(summary: dict, name: str) -> str:
    rows = [[f"{k} (paper)", *v, f"{100 * v[1] / v[0]:.2f}", f"{v[1] / v[2]:.2f}"] for k, v in PAPER_SPARSITY.items()]
    frames, kept, windows = summary.get("frames"), summary.get("key_places"), summary.get("topic_windows")
    rows.append([f"{name} (ours)", frames, kept, windows,
                 f"{100 * kept / frames:.2f}" if frames and kept is not None else None,
                 f"{kept / windows:.2f}" if windows and kept is not None else None])
    return html_table(["", "original frames", "selective map", "window frames", "kept %", "selected / windows"],
                      rows, {len(rows) - 1})


def times_table(summary: dict, config: dict, name: str) -> str:
    ours = topic_update_times(summary, config)
    rows = [[f"{k} (paper)", *v] for k, v in PAPER_TIMES_S.items()]
    rows.append([f"{name} (ours, window {ours['window']}, fold-in {ours['fold_in']})", ours["initial_s"],
                 ours["window_update_s"]])
    note = (f'<p class="note">paper: {html.escape(PAPER_TIMES_SETUP)}. Ours: Python IpLSI + HDBSCAN, '
            f'{html.escape(ours["source"])}; measured on the machine that ran it.</p>')
    return html_table(["", "initial (s)", "window update (s)"], rows, {len(rows) - 1}) + note


def compression_section(results_dir: Path) -> str:
    """The map-compression figure and table of `keyplaces compression` (compression.json), or what to run."""
    from keyplaces.evaluation.compression_folder import FIGURE_NAME, JSON_NAME

    report = read_json_file(results_dir / JSON_NAME)
    if not report:
        return ('<p class="note">no compression.json: run `keyplaces compression` on this folder (it needs a run '
                'with `--keep-descriptors`)</p>')
    rows = [[name, row["entries"], row["member_frames"], row.get("average_precision"),
             row.get("max_recall_at_100_precision"), row["bytes"]["total"] / 1e6, row.get("bytes_vs_all_frames"),
             row.get("query_ms")] for name, row in report.get("maps", {}).items()]
    figure = results_dir / FIGURE_NAME
    parts = [f'<p class="note">{html.escape(report["note"])}</p>' if report.get("note") else "",
             html_image(figure.read_bytes(), "map compression", "") if figure.exists() and report.get("positives")
             else "",
             html_table(["map", "entries", "member frames", "AP", "recall at 100 % precision", "MB", "x all frames",
                         "ms / query"], rows, {i for i, r in enumerate(rows) if r[0] == "key-places"}),
             f'<p class="note">{report.get("queries")} queries, {report.get("positives")} revisit a place; '
             "segments: as many runs of consecutive frames as key-places, as long as they are on average, "
             "with the same summed bags.</p>"]
    return "".join(parts)


def summary_rows(summary: dict, evaluation: dict | None) -> list[list]:
    truth = summary.get("ground_truth") or {}
    loops = summary.get("loops") or {}
    rows = [["frames", summary.get("frames")], ["keyframes", summary.get("keyframes")],
            ["key-places", summary.get("key_places")], ["kept %", summary.get("kept_percent")],
            ["loop candidates / accepted / rejected",
             f"{_fmt(loops.get('candidates'))} / {_fmt(loops.get('accepted'))} / {_fmt(loops.get('rejected'))}"],
            ["vocabulary words", (summary.get("vocabulary") or {}).get("words")],
            ["map memory (MB)", None if summary.get("map_memory_bytes") is None else summary["map_memory_bytes"] / 2**20],
            ["wall time (s)", summary.get("wall_time_s")]]
    rows += [list(row) for row in segmentation_rows(truth)]
    for name, result in ((evaluation or {}).get("trajectories") or {}).items():
        rows.append([f"ATE rmse {name} (m)", result["ate_m"]["rmse"]])
        rows.append([f"RPE trans rmse {name} (m)", result["rpe"]["translation_m"]["rmse"]])
        if "t_err_percent" in result.get("kitti", {}):
            rows.append([f"KITTI t_err {name} (%)", kitti_figure(result["kitti"], "t_err_percent")])
    if truth.get("loop_precision") is not None:
        recall = (truth.get("loop_recall") or {}).get("recall")
        rows.append(["loop precision / recall (measured pose vs ground truth)",
                     f"{_fmt(truth['loop_precision'])} / {_fmt(recall)}"])
    pr = (evaluation or {}).get("place_recognition") or {}
    if pr:
        rows.append(["loop precision / recall (cameras within the revisit thresholds)",
                     f"{_fmt(pr.get('accepted_precision'))} / {_fmt(pr.get('accepted_recall'))}"])
    return rows


def build_report(results_dir: str | Path, out_path: str | Path | None = None, gt_path: str | Path | None = None,
                 calibration: str | Path | None = None) -> Path:
    """Write the HTML report of a results folder (default `<results>/report.html`); returns its path.
    calibration: the run's calibration file where it has moved (see evaluate_results_folder)."""
    import matplotlib

    matplotlib.use("Agg")
    results_dir = Path(results_dir)
    if not (results_dir / "summary.json").exists():
        raise EvaluationError(f"{results_dir}: no summary.json; expected a folder written by `keyplaces run`")
    out_path = Path(out_path) if out_path is not None else results_dir / "report.html"
    summary = read_json_file(results_dir / "summary.json")
    config = read_yaml_file(results_dir / "config.yaml")
    keyplaces = read_keyplaces(results_dir) or []
    loops = read_loop_candidates(results_dir) or []
    try:
        evaluation = evaluate_results_folder(results_dir, gt_path, write=False, calibration=calibration)
        evaluation_note = (f"not evaluated against ground truth: {evaluation['ground_truth_note']}"
                           if evaluation.get("ground_truth_note") else "")
    except EvaluationError as exc:
        if gt_path is not None:  # asked for by name: a page without it would hide the mistake
            raise
        evaluation, evaluation_note = None, f"not evaluated against ground truth: {exc}"
    name = (summary.get("sequence") or {}).get("name", results_dir.name)

    gt_found = ground_truth_in_folder(results_dir)
    gt = gt_found[1] if gt_found is not None else None
    trajectories = (evaluation or {}).get("trajectories", {})
    alignment = trajectories.get("trajectory", {}).get("alignment")
    optimised = read_positions(results_dir, "trajectory")
    odometry = read_positions(results_dir, "trajectory_odometry")
    if optimised is not None:
        optimised = apply_alignment(optimised, alignment)
    if odometry is not None:
        odometry = apply_alignment(odometry, trajectories.get("odometry", {}).get("alignment"))
    aligned_keyplaces = [{**k, "T_w_c": apply_alignment(np.asarray([k["T_w_c"]], dtype=np.float64), alignment)[0]}
                         for k in keyplaces if k.get("T_w_c") is not None and np.isfinite(k["T_w_c"]).all()]
    place_recognition = (evaluation or {}).get("place_recognition") or {}
    frames = int(summary.get("frames") or 0)

    def embedded(file: str, missing: str) -> str:
        path = results_dir / file
        return html_image(path.read_bytes() if path.exists() else None, file, missing)

    pr_note = ((place_recognition.get("curve") or {}).get("note")
               or evaluation_note or "no precision-recall curve for this run")
    parts = [
        f"<h1>keyplaces report: {html.escape(name)}</h1>",
        f'<p class="note">{html.escape(str(results_dir.resolve()))} &middot; keyplaces '
        f'{html.escape(str(summary.get("keyplaces_version", "?")))}</p>',
        "<h2>Summary</h2>", html_table(["figure", "value"], summary_rows(summary, evaluation)),
        f'<p class="note">{html.escape(evaluation_note)}</p>' if evaluation_note else "",
        "<h2>Trajectory</h2>",
        html_image(trajectory_figure(gt, odometry, optimised, aligned_keyplaces, loops), "trajectory",
                   "no trajectory"),
        '<p class="note">estimates aligned onto the ground truth as `keyplaces eval` aligns them.</p>'
        if alignment else "",
        "<h2>Place recognition</h2>",
        html_image(precision_recall_figure(place_recognition), "precision-recall", pr_note),
        "<h2>Map compression (the paper's Fig. 3)</h2>", compression_section(results_dir),
        "<h2>Topic evolution over sliding windows (the paper's Fig. 2)</h2>",
        embedded("topics.png", "no topics.png: the run completed no full topic window"),
        "<h2>Key-places (the paper's Figs. 4-6)</h2>",
        embedded("keyplaces.png", "no keyplaces.png: the run selected no key-places"),
        "<h2>Time per stage</h2>",
        html_image(stage_time_figure(summary.get("time_per_stage") or {}, frames), "time per stage",
                   "no stage times in summary.json"),
        "<h2>Table I: selective mapping, sparsity</h2>", sparsity_table(summary, name),
        "<h2>Table II: computation times, initial window and window updates</h2>", times_table(summary, config, name),
    ]
    page = (f"<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>keyplaces report: {html.escape(name)}</title>"
            f"<style>{STYLE}</style></head><body>\n" + "\n".join(p for p in parts if p) + "\n</body></html>\n")
    atomic_write_text(out_path, page)
    return out_path

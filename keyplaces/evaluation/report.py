"""The rich table `keyplaces eval` prints, built from an evaluation dict (the CLI prints it)."""

from __future__ import annotations

from rich.table import Table
from rich.text import Text

KITTI_SHORTEST_SEGMENT_M = 100.0  # the KITTI odometry metric's shortest segment


def _fmt(value, digits: int = 4) -> str:
    return "-" if value is None else f"{value:.{digits}g}" if isinstance(value, float) else str(value)


def evaluation_table(report: dict) -> Table:
    """One column per evaluated trajectory (optimised, odometry), one row per figure."""
    trajectories = report["trajectories"]
    table = Table(title=f"{report['results']} vs {report['ground_truth']}")
    table.add_column("metric")
    for name, result in trajectories.items():
        table.add_column(f"{name} ({result['file']})", justify="right")

    def row(label: str, pick) -> None:
        values = []
        for result in trajectories.values():
            try:
                values.append(_fmt(pick(result)))
            except (KeyError, TypeError):
                values.append("-")
        table.add_row(label, *values)

    row("associated poses", lambda r: f"{r['association']['pairs']} by {r['association']['method']}")
    row("poses: estimate / gt", lambda r: f"{r['association']['estimated_poses']} / "
        f"{r['association']['reference_poses']}")
    row("run frames paired", lambda r: f"{100 * r['association']['coverage']:.0f} % of "
        f"{r['association']['run_frames_with_estimate']}")
    row("alignment", lambda r: r["alignment"]["kind"])
    row("alignment scale", lambda r: r["alignment"]["scale"])
    for stat in ("rmse", "mean", "median", "std", "max"):
        row(f"ATE {stat} (m)", lambda r, s=stat: r["ate_m"][s])
    rpe_label = lambda r: f"{r['rpe']['delta']:g} {r['rpe']['delta_unit']}"  # noqa: E731
    row("RPE delta", rpe_label)
    row("RPE trans rmse (m)", lambda r: r["rpe"]["translation_m"]["rmse"])
    row("RPE rot rmse (deg)", lambda r: r["rpe"]["rotation_deg"]["rmse"])
    row("KITTI t_err (%)", lambda r: kitti_figure(r["kitti"], "t_err_percent"))
    row("KITTI r_err (deg/100 m)", lambda r: kitti_figure(r["kitti"], "r_err_deg_per_100m"))
    notes = {r["kitti"].get("note") for r in trajectories.values()
             if r["kitti"].get("note") and kitti_applies(r["kitti"])}
    if notes:
        table.caption = "KITTI metric: " + "; ".join(sorted(notes))
    return table


def kitti_applies(kitti: dict) -> bool:
    """Whether the KITTI odometry metric means anything here: a ground-truth path at least as long as
    its shortest segment (100 m). On a shorter path its scaled-down segments measure noise."""
    length = kitti.get("path_length_m")
    return length is None or length >= KITTI_SHORTEST_SEGMENT_M


def kitti_figure(kitti: dict, key: str):
    """A KITTI figure of an evaluation, or why it does not apply."""
    if not kitti_applies(kitti):
        return f"n/a: path {kitti['path_length_m']:.3g} m < {KITTI_SHORTEST_SEGMENT_M:g} m"
    return kitti[key]


def _megabytes(n_bytes) -> str:
    return "-" if n_bytes is None else f"{n_bytes / 2**20:.2f} MB"


def _percent(value) -> str:
    return "-" if value is None else f"{100 * value:.1f} %"


def run_figures_table(report: dict) -> Table:
    """Place recognition, sparsity, segmentation, memory and time per stage of an evaluation dict."""
    table = Table(title="place recognition, sparsity, memory, time", show_header=False)
    table.add_column("figure")
    table.add_column("value", justify="right")
    loops = report.get("loops")
    if loops is not None:
        table.add_row("loop candidates (accepted)", f"{loops['candidates']} ({loops['accepted']})")
    pr = report.get("place_recognition")
    if pr is not None:
        table.add_row("loop queries (key-places)", f"{pr['queries']} ({pr['queries_with_revisit']} revisit a place)")
        table.add_row("loop candidates", str(pr["candidates"]))
        table.add_row("accepted loops (true revisits)", f"{pr['accepted']} ({pr['accepted_true']})")
        table.add_row("accepted precision", _percent(pr["accepted_precision"]))
        table.add_row("accepted recall", _percent(pr["accepted_recall"]))
        curve = pr.get("curve") or {}
        if "average_precision" in curve:
            table.add_row("average precision (all candidates)", _fmt(curve["average_precision"]))
            table.add_row("recall at 100 % precision", _percent(curve["max_recall_at_100_precision"]))
        elif curve.get("note"):
            table.add_row("precision-recall", curve["note"])
    sparsity = report.get("sparsity")
    if sparsity:
        table.add_row("key-places / frames", f"{sparsity['kept']} / {sparsity['frames']} "
                      f"({sparsity['kept_percent']:.2f} % kept)")
        table.add_row("topic windows", _fmt(sparsity.get("topic_windows")))
    segmentation = report.get("segmentation")
    if segmentation:
        table.add_row("segmentation ARI / NMI", f"{segmentation['ari']:.3f} / {segmentation['nmi']:.3f}")
        if segmentation.get("homogeneity") is not None:
            for row in homogeneity_rows(segmentation):
                table.add_row(*row)
    memory = report.get("memory") or {}
    table.add_row("map memory", _megabytes(memory.get("map_bytes")))
    table.add_row("vocabulary memory (words)", f"{_megabytes(memory.get('vocabulary_bytes'))} "
                  f"({_fmt(memory.get('vocabulary_words'))})")
    for stage, stats in (report.get("time_per_stage") or {}).items():
        table.add_row(f"time {stage}", f"{_fmt(stats.get('ms_per_frame'), 3)} ms/frame, {stats['total_s']:.2f} s")
    return table


def run_summary_table(summary: dict) -> Table:
    """The table `keyplaces run` prints at its end, from a summary.json dict."""
    table = Table(title=f"{(summary.get('sequence') or {}).get('name', 'run')}", show_header=False)
    table.add_column("figure")
    table.add_column("value", justify="right")
    frames = int(summary.get("frames") or 0)
    table.add_row("frames", str(frames))
    table.add_row("keyframes", _fmt(summary.get("keyframes")))
    table.add_row("key-places", _fmt(summary.get("key_places")))
    if summary.get("no_key_place_reason"):
        table.add_row("  why none", Text(summary["no_key_place_reason"], justify="left"))
    if summary.get("kept_percent") is not None:
        table.add_row("kept", f"{summary['kept_percent']:.2f} %")
    loops = summary.get("loops") or {}
    table.add_row("loops accepted / rejected", f"{_fmt(loops.get('accepted'))} / {_fmt(loops.get('rejected'))}")
    truth = summary.get("ground_truth") or {}
    for name, label in (("odometry", "ATE odometry"), ("optimised", "ATE optimised"),
                        ("keyplaces", "ATE at key-places")):
        if f"ate_{name}_m" in truth:
            value = truth[f"ate_{name}_m"]
            table.add_row(label, "-" if value is None else f"{value:.3f} m")
    if truth.get("loop_precision") is not None:
        table.add_row("loop precision", _percent(truth["loop_precision"]))
    recall = truth.get("loop_recall") or {}
    if recall.get("recall") is not None:
        table.add_row("loop recall (revisiting key-places)",
                      f"{_percent(recall['recall'])} ({recall['closed']} / {recall['revisiting_key_places']})")
    for name, value in segmentation_rows(truth):
        table.add_row(name, value)
    for stage, stats in (summary.get("time_per_stage") or {}).items():
        per_frame = 1e3 * stats["total_s"] / frames if frames else None
        table.add_row(f"{stage}", f"{_fmt(per_frame, 3)} ms/frame")
    for part, label in (("keyplace_query_and_check", "loop query + check"), ("graph_update", "pose-graph update")):
        stats = (summary.get("loop_closure_time") or {}).get(part)
        if stats:
            table.add_row(f"  {label}", f"{stats['median_ms']:.2f} ms median, {stats['max_ms']:.1f} max "
                                        f"({stats['calls']} calls)")
    if summary.get("warm_up_s") is not None:
        table.add_row("kernel compile (once, not in the stages)", f"{summary['warm_up_s']:.2f} s")
    if summary.get("wall_time_s") is not None:
        table.add_row("wall time", f"{summary['wall_time_s']:.1f} s")
    return table


def homogeneity_rows(scores: dict) -> list[tuple[str, str]]:
    """NMI's halves, and the class counts and noise share behind them (segmentation_scores' dict)."""
    return [("  homogeneity / completeness", f"{scores['homogeneity']:.3f} / {scores['completeness']:.3f}"),
            ("  classes / true places", f"{scores['classes']} / {scores['true_classes']} "
                                        f"({100 * scores['noise_fraction']:.1f} % noise)")]


def segmentation_rows(truth: dict) -> list[tuple[str, str]]:
    """(label, "ARI / NMI") rows of a summary's ground-truth segmentation scores: against the place
    the camera is in, and where the sequence has view labels, against the area in view and the
    view labels' own score against the camera's area (what a segmentation that follows the view exactly gets);
    then how many visits of the places hold a key-place."""
    rows = []
    for key, name in (("segmentation", "segmentation ARI / NMI"), ("segmentation_in_view", "  against the area in view"),
                      ("segmentation_view_bound", "  the view labels themselves")):
        if truth.get(key):
            rows.append((name, f"{truth[key]['ari']:.3f} / {truth[key]['nmi']:.3f}"))
        if key == "segmentation" and truth.get(key, {}).get("homogeneity") is not None:
            rows += homogeneity_rows(truth[key])
    visits = truth.get("place_visits")
    if visits:
        rows.append(("place visits with a key-place", f"{visits['with_selected']} / {visits['visits']}"))
    return rows

"""Figures like the paper's Fig. 2: topic mixtures and classes across sliding windows."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from keyplaces.core.atomic_io import atomic_write_bytes
from keyplaces.places.discovery import WindowSnapshot

NOISE_COLOUR = (0.8, 0.8, 0.8, 1.0)
REGION_STYLE = dict(facecolor="none", edgecolor="black", hatch="///", linewidth=1.2)


def evenly_chosen(snapshots: list[WindowSnapshot], at_most: int) -> list[WindowSnapshot]:
    """At most `at_most` of the snapshots, evenly spaced, the first and the last among them."""
    if len(snapshots) <= at_most:
        return list(snapshots)
    picks = np.unique(np.round(np.linspace(0, len(snapshots) - 1, at_most)).astype(int))
    return [snapshots[i] for i in picks]


def plot_windows(snapshots: list[WindowSnapshot], path: str | Path, title: str | None = None,
                 total_windows: int | None = None, columns: int = 4, at_most: int = 12) -> Path:
    """PNG at `path` (written atomically): per window, p(z|d) of each frame as stacked areas (one
    colour per topic, top) and the contiguous classes as coloured bars (bottom, grey = noise), the
    selection region hatched and the key-places the window selected marked, with a legend.
    At most `at_most` windows, evenly chosen, `columns` to a row; `total_windows` (the run's count)
    is named in the title when it is more than the windows drawn. Returns the path."""
    shown = evenly_chosen(snapshots, at_most)
    n = max(len(shown), 1)
    cols = min(columns, n)
    rows = -(-n // cols)
    fig = plt.figure(figsize=(4.2 * cols, 2.9 * rows + 0.9))
    grid = fig.add_gridspec(rows, cols, hspace=0.45)
    topic_colours = plt.get_cmap("tab20b")
    class_colours = plt.get_cmap("Dark2")
    n_topics = 0
    for i, snap in enumerate(shown):
        row, column = divmod(i, cols)
        pair = grid[row, column].subgridspec(2, 1, height_ratios=[3, 1], hspace=0.08)
        top, bottom = fig.add_subplot(pair[0]), fig.add_subplot(pair[1])
        frames = snap.doc_ids
        n_topics = max(n_topics, snap.p_z_d.shape[1])
        top.stackplot(frames, snap.p_z_d.T, colors=[topic_colours(k % 20) for k in range(snap.p_z_d.shape[1])],
                      linewidth=0)
        top.set_ylim(0, 1)
        top.set_xticklabels([])
        top.set_title(f"window {snap.window_index}: frames {frames[0]}-{frames[-1]}", fontsize=9)
        top.set_ylabel("p(z|d)" if column == 0 else "")
        colours = [class_colours(c % 8) if c >= 0 else NOISE_COLOUR for c in snap.classes]
        bottom.bar(frames, np.ones(frames.size), width=1.0, color=colours, linewidth=0)
        bottom.set_yticks([])
        bottom.set_xlabel("frame", fontsize=8)
        start, stop = snap.region
        if stop > start:
            for ax in (top, bottom):
                ax.axvspan(frames[start] - 0.5, frames[stop - 1] + 0.5, **REGION_STYLE)
        for frame in snap.selected_ids:
            bottom.axvline(frame, color="red", linewidth=2.0)
        for ax in (top, bottom):
            ax.set_xlim(frames[0] - 0.5, frames[-1] + 0.5)
    legend = [Patch(color=topic_colours(0), label=f"p(z|d): one colour per topic ({n_topics} topics)"),
              Patch(color=class_colours(0), label="a class (one colour each)"),
              Patch(color=NOISE_COLOUR, label="noise"),
              Patch(**REGION_STYLE, label="selection region"),
              Line2D([], [], color="red", linewidth=2.0, label="selected key-place")]
    fig.legend(handles=legend, loc="lower center", ncol=len(legend), fontsize=8, frameon=False)
    total = max(total_windows or 0, len(snapshots))
    heading = [title] if title else []
    if len(shown) < total:
        heading.append(f"{len(shown)} of {total} windows, evenly spaced")
    if heading:
        fig.suptitle(" - ".join(heading), fontsize=10)
    height = 2.9 * rows + 0.9
    fig.subplots_adjust(left=0.05, right=0.99, top=1 - 0.75 / height, bottom=0.9 / height + 0.03)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    return atomic_write_bytes(path, buffer.getvalue())

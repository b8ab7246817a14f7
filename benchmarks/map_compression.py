"""Map compression, as the paper's Fig. 3: place recognition with a map of key-places, of all
frames, and of as many keyframes as key-places picked at fixed intervals; each map's memory.

    python3 benchmarks/map_compression.py --out results/map_compression      # default synthetic world
    python3 benchmarks/map_compression.py --areas 4 --laps 2 --out /tmp/mc   # a smaller world

One Pipeline run on the synthetic world (its results folder goes to OUT/run, with summary.json's
loop-closure figures). Every frame's descriptors are kept during the run and re-quantised at the
end with the final vocabulary, so all bags are in one vocabulary version; a key-place's bag is the
sum of its member frames' bags (cross-checked against the bags the loop closer kept, which were
mapped through every update's Γ). Queries: every frame of laps 2.. against the entries whose
frames are all at least --min-gap frames older; idf over each map's entries (offline: the whole
final map). Correct: an entry frame within 5 m and 45 deg of the query's ground-truth pose (for
key-places any member frame; the row "key-places@rep" judges the same entries at their
representative frame only). The
recall of every map is over the same queries: those with a correct frame in the all-frames map.
Memory: the bags (CSR data+indices+indptr) plus the loop closer's per-entry keyframe data
(KeyframeData.nbytes: keypoints, descriptors, 3D points) of each entry's keyframe.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from keyplaces.config import load_config
from keyplaces.evaluation.compression import (PlaceMap, aggregated_map, evenly_spaced, recognise, recognition_pr,
                                              single_frame_map)
from keyplaces.liveview import LiveView
from keyplaces.loopclosure.verification import KeyframeData
from keyplaces.pipeline import Pipeline
from keyplaces.vocab.bow import stack_bags


class DescriptorRecorder(LiveView):
    """A disabled live view (the Pipeline's per-frame hook) that keeps every frame's descriptors and
    the bytes each keyframe's loop-closure data would take in a map (the front end keeps features
    only inside its adjustment window)."""

    def __init__(self) -> None:
        super().__init__(enabled=False)
        self.descriptors: dict[int, np.ndarray] = {}
        self.keyframe_bytes: dict[int, int] = {}

    def after_frame(self, frame, odometry, system) -> None:
        self.descriptors[int(odometry.index)] = np.array(odometry.descriptors, copy=True)
        if odometry.is_keyframe:
            data = KeyframeData(odometry.keypoints, odometry.descriptors, odometry.points_c, frame_id=odometry.index)
            self.keyframe_bytes[int(odometry.keyframe_id)] = data.nbytes


def run_system(args) -> tuple[Pipeline, DescriptorRecorder, dict]:
    overrides = {"dataset": {"format": "synthetic"}}
    world = {k: v for k, v in (("areas", args.areas), ("laps", args.laps)) if v is not None}
    if world:
        overrides["synthetic"] = world
    config = load_config(overrides=overrides)
    recorder = DescriptorRecorder()
    pipeline = Pipeline("synthetic", args.out / "run", config, progress=False, live_view=recorder)
    t0 = time.perf_counter()
    summary = pipeline.run().summary
    print(f"run: {summary['frames']} frames, {summary['keyframes']} keyframes, {summary['key_places']} key-places "
          f"in {time.perf_counter() - t0:.0f} s (machine shared with other jobs)")
    return pipeline, recorder, summary


def build_maps(pipeline: Pipeline, recorder: DescriptorRecorder):
    system, n = pipeline.system, len(pipeline.sequence)
    vocabulary = system.vocabulary
    empty = np.zeros((0, 32), np.uint8)
    frame_counts = stack_bags([vocabulary.bag_of_words(recorder.descriptors.get(i, empty)) for i in range(n)],
                              vocabulary.n_words)
    records = [r for r in system.keyplaces_ if r.node_id is not None]
    rep_frames = np.array([r.keyplace.representative_id for r in records], dtype=np.int64)
    keyplace_map = aggregated_map("key-places", frame_counts, rep_frames, [r.keyplace.member_ids for r in records])
    # The same entries judged only at their representative frame (stricter than "any member frame").
    keyplace_at_rep = PlaceMap("key-places@rep", keyplace_map.counts, rep_frames, keyplace_map.members,
                               judge_members=False)
    all_map = single_frame_map("all frames", frame_counts, np.arange(n))
    keyframe_frames = {kf: f for kf, f in system.state.keyframe_frame.items()}
    interval_frames = evenly_spaced(np.array(sorted(keyframe_frames.values())), len(records))
    interval_map = single_frame_map("fixed interval", frame_counts, interval_frames)

    frame_to_kf = {f: kf for kf, f in keyframe_frames.items()}
    kf_bytes = recorder.keyframe_bytes
    memory = {
        "key-places": {"bags": keyplace_map.bag_bytes(),
                       "keyframes": sum(kf_bytes[r.node_id] for r in records),
                       "system_map_bytes": system.map_memory_bytes()},
        "all frames": {"bags": all_map.bag_bytes(), "keyframes": sum(kf_bytes.values())},
        "fixed interval": {"bags": interval_map.bag_bytes(),
                           "keyframes": sum(kf_bytes[frame_to_kf[int(f)]] for f in interval_frames)},
    }
    for m in memory.values():
        m["total"] = m["bags"] + m["keyframes"]
    memory["key-places@rep"] = memory["key-places"]
    return frame_counts, (keyplace_map, keyplace_at_rep, all_map, interval_map), memory


def plot(curves: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    for name, (pr, n_entries, total_bytes) in curves.items():
        ax.plot(pr.recall, pr.precision, label=f"{name} ({n_entries} entries, {total_bytes / 1e6:.2f} MB), "
                                               f"AP {pr.average_precision:.2f}")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_title("place recognition by map")
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("results/map_compression"))
    parser.add_argument("--areas", type=int, default=None, help="synthetic world areas (default: the config's)")
    parser.add_argument("--laps", type=int, default=None, help="synthetic world laps (default: the config's)")
    parser.add_argument("--min-gap", type=int, default=100, help="entries at least this many frames older")
    parser.add_argument("--max-distance", type=float, default=5.0)
    parser.add_argument("--max-angle", type=float, default=45.0)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    pipeline, recorder, summary = run_system(args)
    seq = pipeline.sequence
    laps = pipeline.config.synthetic.laps
    frame_counts, maps, memory = build_maps(pipeline, recorder)
    query = np.arange(len(seq) // laps, len(seq))
    query_counts = sp.csr_matrix(frame_counts[query])
    recognitions = {m.name: recognise(m, query_counts, query, seq.gt_poses, args.min_gap, args.max_distance,
                                      args.max_angle) for m in maps}
    n_positives = int(recognitions["all frames"].reachable.sum())

    figures, curves = {}, {}
    print(f"\nqueries: frames {query[0]}..{query[-1]} ({len(query)}), with a true match in the all-frames map: "
          f"{n_positives}; vocabulary {frame_counts.shape[1]} words")
    header = f"{'map':<15} {'entries':>7} {'members':>7} {'reach.':>6} {'AP':>6} {'R@P100':>7} {'bags B':>10} {'keyframes B':>12} {'total B':>11} {'x all':>7}"
    print(header)
    print("-" * len(header))
    total_all = memory["all frames"]["total"]
    for m in maps:
        pr = recognition_pr(recognitions[m.name], n_positives)
        mem = memory[m.name]
        curves[m.name] = (pr, len(m), mem["total"])
        figures[m.name] = {"entries": len(m), "reachable_queries": int(recognitions[m.name].reachable.sum()),
                           "memory_bytes": mem, "memory_vs_all_frames": mem["total"] / total_all,
                           "entry_frames": m.frames.tolist(), "member_frames": int(sum(len(x) for x in m.members)),
                           **pr.to_dict()}
        print(f"{m.name:<15} {len(m):>7} {figures[m.name]['member_frames']:>7} {figures[m.name]['reachable_queries']:>6} {pr.average_precision:>6.3f} "
              f"{pr.max_recall_at_full_precision:>7.3f} {mem['bags']:>10,} {mem['keyframes']:>12,} "
              f"{mem['total']:>11,} {mem['total'] / total_all:>7.4f}")
    gt = summary.get("ground_truth", {})
    loop = {"loop_precision": gt.get("loop_precision"), "loop_recall": gt.get("loop_recall"),
            "ate_odometry_m": gt.get("ate_odometry_m"), "ate_optimised_m": gt.get("ate_optimised_m"),
            "loops": summary.get("loops"), "key_places": summary.get("key_places"),
            "kept_percent": summary.get("kept_percent"), "wall_time_s": summary.get("wall_time_s")}
    print(f"\nloop closure of the run: precision {loop['loop_precision']}, recall {loop['loop_recall']}, "
          f"ATE odometry {loop['ate_odometry_m']} m -> optimised {loop['ate_optimised_m']} m, loops {loop['loops']}")
    plot(curves, args.out / "map_compression_pr.png")
    out = {"sequence": seq.name, "frames": len(seq), "laps": laps, "queries": len(query), "positives": n_positives,
           "min_gap_frames": args.min_gap, "max_distance_m": args.max_distance, "max_angle_deg": args.max_angle,
           "bags": "every frame's descriptors re-quantised with the final vocabulary",
           "maps": figures, "run": loop}
    (args.out / "map_compression.json").write_text(json.dumps(out, indent=1))
    print(f"wrote {args.out / 'map_compression.json'} and {args.out / 'map_compression_pr.png'}")


if __name__ == "__main__":
    main()

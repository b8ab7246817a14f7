"""Benchmark of the Online Visual Vocabulary (issue 5).

    python3 benchmarks/vocab.py [--kitti PATH] [--synthetic-frames N] [--width 320 --height 240] [--plot OUT.png]

Runs the slam front end on the KITTI clip and on the synthetic office world (3 laps at 2 m/s),
feeds its ended tracks to an OnlineVocabulary and indexes every frame, on one thread (OpenCV,
OpenMP and BLAS). Prints: indexing time per frame (wall and CPU, median and p90, features per
frame; and per stage, the last frames replayed with the final vocabulary), every update (frame,
new tracks, words, seconds), words / leaves / memory / match rate over time, and on the synthetic
world the place recognition (revisit: camera within 2 m and 30
degrees of a frame at least 100 frames earlier; keyplaces.evaluation) of OVV against a static
k-means vocabulary of the same size trained on another synthetic world (seed 1) and on the real clips
(KITTI 00, 06, EuRoC), and OVV with the merge-only Γ, with each frame quantised when its topic-model batch
completes and then carried by Γ (as MappingSystem's documents are), and with every frame re-quantised by its
final words.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402

from keyplaces.datasets.registry import open_sequence  # noqa: E402
from keyplaces.evaluation import pr_from_similarity, revisit_ground_truth  # noqa: E402
from keyplaces.slam import build_front_end  # noqa: E402
from keyplaces.slam.config import FrontEndConfig  # noqa: E402
from keyplaces.slam.features import build_feature_extractor  # noqa: E402
from keyplaces.topics.config import TopicsConfig  # noqa: E402
from keyplaces.vocab import KMeansVocabulary, VocabularyConfig, build_vocabulary  # noqa: E402
from keyplaces.vocab.bow import document_frequencies, idf_weights, map_through, stack_bags, tfidf  # noqa: E402

KITTI_06 = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti" / "sequences" / "06"


def fold_in_batches(n_frames: int) -> list[int]:
    """The frame after which each of the topic model's document batches completes: its initial batch,
    then every fold-in (TopicsConfig's defaults), the rest at the end of the stream."""
    topics = TopicsConfig()
    first = topics.initial_size or topics.window
    ends = list(range(first, n_frames + 1, topics.fold_in)) if n_frames >= first else []
    return [end - 1 for end in ends] + ([n_frames - 1] if not ends or ends[-1] != n_frames else [])


def run_ovv(sequence, seed: int = 0) -> dict:
    """Front end + OVV over a sequence; per-frame records and every bag mapped to the final version.

    A second OVV with the merge-only Γ (gamma_transitions=False) indexes the same frames: its
    vocabulary evolves identically (Γ changes no word), only the old bags are mapped differently.
    Its bags are also taken as MappingSystem holds its documents: each frame's descriptors wait in
    the topic model's queue and are quantised when their batch completes (`fold_in_batches`), and
    only then carried through Γ.
    """
    front = build_front_end(FrontEndConfig(), sequence.calibration, seed)
    vocab = build_vocabulary(VocabularyConfig(gamma_transitions=True), "orb", seed)
    merges_only = build_vocabulary(VocabularyConfig(gamma_transitions=False), "orb", seed)
    merge_updates, merge_bags, merge_update_cpu = {}, [], []
    batch_ends, queued, queued_bags = set(fold_in_batches(len(sequence))), [], {}
    updates, bags, descriptors, update_log = {}, [], [], []
    index_ms, index_cpu_ms, n_features, words, leaves, memory, poses = [], [], [], [], [], [], []
    front_s = 0.0
    for frame in sequence:
        t0 = time.perf_counter()
        odometry = front.process(frame)
        front_s += time.perf_counter() - t0
        before, pending = vocab.version, vocab.n_pending_tracks + len(odometry.ended_tracks)
        t0, c0 = time.perf_counter(), time.process_time()
        vocab.add_tracks(odometry.ended_tracks)
        if vocab.version != before:
            update_log.append((frame.index, pending, vocab.n_words, time.perf_counter() - t0, time.process_time() - c0))
            updates[vocab.version] = vocab.last_update_
        pending = vocab.n_pending_tracks
        t0, c0 = time.perf_counter(), time.process_time()
        bag, update = vocab.index_frame(odometry.descriptors)
        elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
        if update is not None:
            update_log.append((frame.index, pending, vocab.n_words, elapsed, cpu))
            updates[vocab.version] = update
        elif vocab.version > 0:
            index_ms.append(elapsed * 1e3)
            index_cpu_ms.append(cpu * 1e3)
            n_features.append(len(odometry.descriptors))
        bags.append((bag, vocab.version))
        before, c0 = merges_only.version, time.process_time()
        merges_only.add_tracks(odometry.ended_tracks)
        merge_bags.append((merges_only.index_frame(odometry.descriptors)[0], merges_only.version))
        if merges_only.version != before:
            merge_update_cpu.append(time.process_time() - c0)
            merge_updates[merges_only.version] = merges_only.last_update_
        descriptors.append(odometry.descriptors)
        queued.append(len(descriptors) - 1)
        if len(descriptors) - 1 in batch_ends:
            for i in queued:
                queued_bags[i] = (merges_only.bag_of_words(descriptors[i]), merges_only.version)
            queued = []
        words.append(vocab.n_words)
        leaves.append(vocab.n_leaves)
        memory.append(vocab.memory_bytes())
        poses.append(frame.T_w_c)
    final = vocab.version
    mapped = [map_through(bag, [updates[v] for v in range(version + 1, final + 1)]) for bag, version in bags]
    merge_mapped = [map_through(bag, [merge_updates[v] for v in range(version + 1, merges_only.version + 1)])
                    for bag, version in merge_bags]
    queued_mapped = [map_through(bag, [merge_updates[v] for v in range(version + 1, merges_only.version + 1)])
                     for bag, version in (queued_bags[i] for i in range(len(descriptors)))]
    return {
        "vocab": vocab, "bags": stack_bags(mapped, vocab.n_words), "descriptors": descriptors,
        "merge_only_bags": stack_bags(merge_mapped, merges_only.n_words),
        "queued_bags": stack_bags(queued_mapped, merges_only.n_words),
        "index_ms": np.array(index_ms), "index_cpu_ms": np.array(index_cpu_ms), "n_features": np.array(n_features),
        "updates": update_log, "merge_only_update_cpu": np.array(merge_update_cpu), "words": np.array(words),
        "leaves": np.array(leaves), "memory": np.array(memory),
        "match_rate": vocab.match_rate_history, "poses": np.stack(poses), "front_s": front_s,
    }


def indexing_stages(vocab, descriptors_of_frames: list[np.ndarray], n_frames: int = 100) -> dict:
    """CPU ms median per frame of each indexing stage, replaying the last n_frames with the final vocabulary.

    Stages: ORB bytes to bit vectors, the PCA projection, the root search (nearest roots and the visited
    words, `ForestIndex._visits`), the whole query (the three before it plus the nearest leaves and the
    match test), and the frame's bag of words from its word ids.
    """
    from keyplaces.vocab.bow import counts_vector
    from keyplaces.vocab.descriptors import descriptor_vectors

    index, times = vocab.index_, {}
    frames = [d for d in descriptors_of_frames[-n_frames:] if len(d)]
    for descriptors in frames:
        c0 = time.process_time()
        vectors = descriptor_vectors(descriptors, vocab.descriptor_kind)
        c1 = time.process_time()
        z = index.projection(vectors)
        c2 = time.process_time()
        index._visits(z, every_feature=index.leaf_limit is not None)
        c3 = time.process_time()
        _, words, _ = index.query(vectors)
        c4 = time.process_time()
        counts_vector(words, vocab.n_words)
        c5 = time.process_time()
        for stage, seconds in (("bits", c1 - c0), ("projection", c2 - c1), ("roots", c3 - c2), ("query", c4 - c3),
                               ("bag", c5 - c4)):
            times.setdefault(stage, []).append(seconds * 1e3)
    return {stage: float(np.median(values)) for stage, values in times.items()} | {"frames": len(frames)}


def report_run(name: str, run: dict) -> None:
    ms, cpu, nf = run["index_ms"], run["index_cpu_ms"], run["n_features"]
    n_frames = len(run["words"])
    print(f"\n== {name}: {n_frames} frames (front end {run['front_s'] / n_frames * 1e3:.0f} ms per frame)")
    if len(ms):
        print(f"indexing: wall median {np.median(ms):.2f} ms, p90 {np.percentile(ms, 90):.2f} ms; CPU median "
              f"{np.median(cpu):.2f} ms, p90 {np.percentile(cpu, 90):.2f} ms per frame "
              f"({np.median(nf):.0f} features median, {nf.min()}-{nf.max()})")
        big = nf >= 1000
        if big.any():
            print(f"indexing frames of >= 1000 features: wall median {np.median(ms[big]):.2f} ms, CPU median "
                  f"{np.median(cpu[big]):.2f} ms over {big.sum()} frames")
    if run["vocab"].index_ is not None:
        stages = indexing_stages(run["vocab"], run["descriptors"])
        print(f"indexing stages, CPU median ms, the last {stages['frames']} frames replayed with the final "
              f"{run['vocab'].n_words} words: bits {stages['bits']:.2f}, projection {stages['projection']:.2f}, "
              f"root search {stages['roots']:.2f}, whole query {stages['query']:.2f} (projection, roots, leaves, "
              f"match test), bag {stages['bag']:.2f}")
    print(f"updates: {len(run['updates'])} (frame, tracks added, words after, wall and CPU seconds):")
    for frame, tracks, n_words, seconds, cpu_seconds in run["updates"]:
        print(f"  frame {frame:5d}  +{tracks:5d} tracks  {n_words:6d} words  {seconds:.3f} s wall  {cpu_seconds:.3f} s CPU")
    cpu_s = np.array([u[4] for u in run["updates"]])
    if len(cpu_s):
        print(f"update CPU seconds (Γ with the moved shares): median {np.median(cpu_s):.3f}, p90 "
              f"{np.percentile(cpu_s, 90):.3f}, max {cpu_s.max():.3f}")
    merge_only = run["merge_only_update_cpu"]
    if len(merge_only):
        print(f"update CPU seconds (merge-only Γ, the default; frame's indexing included): median "
              f"{np.median(merge_only):.3f}, p90 {np.percentile(merge_only, 90):.3f}, max {merge_only.max():.3f}")
    v = run["vocab"]
    print(f"final: {v.n_words} words, {v.n_leaves} leaves, version {v.version}, {v.memory_bytes() / 1e6:.2f} MB "
          f"({v.memory_bytes()} bytes), {v.n_pending_tracks} tracks gathered since the last update")
    rate = run["match_rate"]
    learned = rate[np.isfinite(rate)]
    if len(learned):
        print(f"match rate: median {np.median(learned):.3f}, share of frames >= 0.9: {np.mean(learned >= 0.9):.2f}")
    step = max(1, n_frames // 12)
    print("frame  words  leaves  memory_MB  match_rate")
    for i in range(0, n_frames, step):
        print(f"{i:5d}  {run['words'][i]:5d}  {run['leaves'][i]:6d}  {run['memory'][i] / 1e6:9.2f}  {rate[i]:10.3f}")


def place_recognition(bags: sp.csr_matrix, revisits) -> dict:
    """Each query frame claims its most tf-idf-cosine-similar frame >= min_gap back (keyplaces.evaluation)."""
    idf = idf_weights(document_frequencies(bags), bags.shape[0])
    weighted = tfidf(bags, idf)
    similarity = np.asarray((weighted @ weighted.T).todense())
    pr = pr_from_similarity(similarity, revisits)
    return {"max_recall_at_p1": pr.max_recall_at_full_precision, "auc": pr.average_precision,
            "positives": pr.n_positives, "claims": pr.n_claims}


REAL_CLIPS = [KITTI_06.parent / "00", KITTI_06, KITTI_06.parents[2] / "euroc" / "V1_01_easy_micro"]


def training_frames(world: str, stride: int, width: int, height: int) -> tuple[str, list]:
    """(description, left images) of a world other than the benchmark's synthetic seed-0 office.

    "seed1": the synthetic office built with seed 1. Its texels, posters and area themes are drawn
    from that seed, but by the same generator (the same eight wall patterns, fonts and poster
    style), so it is another office of the same kind. "real": the real clips (KITTI 00 and 06
    streets, the EuRoC room), a world that really differs; no change to the synthetic world needed.
    """
    if world == "seed1":
        other = open_sequence("synthetic", format="synthetic", seed=1, width=width, height=height, speed_m_s=2.0)
        return "synthetic office seed 1", [other[i].left for i in range(0, len(other), stride)]
    clips = [open_sequence(path) for path in REAL_CLIPS if path.exists()]
    images = [clip[i].left for clip in clips for i in range(0, len(clip), max(1, stride // 5))]
    return f"real clips ({', '.join(getattr(c, 'name', '?') for c in clips)})", images


def kmeans_baseline(n_words: int, descriptors_of_frames: list[np.ndarray], world: str, train_stride: int, seed: int,
                    width: int, height: int):
    """k-means (n_words) on the front end's ORB descriptors of another world (`training_frames`)."""
    name, images = training_frames(world, train_stride, width, height)
    if not images:
        return name, None
    extractor = build_feature_extractor(FrontEndConfig().features)
    train = np.concatenate([extractor.extract(image).descriptors for image in images])
    t0 = time.perf_counter()
    baseline = KMeansVocabulary(n_words, "orb", seed=seed, n_init=1).fit(train)
    print(f"k-means baseline: {n_words} words from {len(train)} descriptors of {len(images)} frames of {name} "
          f"in {time.perf_counter() - t0:.1f} s")
    return name, stack_bags([baseline.bag_of_words(d) for d in descriptors_of_frames], n_words)


def plot(runs: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, len(runs), figsize=(5 * len(runs), 8), squeeze=False)
    for col, (name, run) in enumerate(runs.items()):
        axes[0, col].plot(run["words"])
        axes[0, col].set_title(name)
        axes[0, col].set_ylabel("words")
        axes[1, col].plot(run["memory"] / 1e6)
        axes[1, col].set_ylabel("memory (MB)")
        axes[2, col].plot(run["match_rate"])
        axes[2, col].axhline(0.9, color="k", lw=0.5)
        axes[2, col].set_ylabel("match rate")
        axes[2, col].set_xlabel("frame")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main() -> None:
    cv2.setNumThreads(1)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--kitti", type=Path, default=KITTI_06)
    parser.add_argument("--synthetic-frames", type=int, default=None, help="limit of synthetic frames read")
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--train-stride", type=int, default=10, help="frames of the k-means training world")
    parser.add_argument("--skip-synthetic", action="store_true")
    parser.add_argument("--skip-kitti", action="store_true")
    parser.add_argument("--plot", type=Path, default=None)
    args = parser.parse_args()

    runs = {}
    if args.skip_kitti:
        pass
    elif args.kitti.exists():
        runs["kitti"] = run_ovv(open_sequence(args.kitti))
        report_run(f"KITTI {args.kitti}", runs["kitti"])
    else:
        print(f"KITTI clip not found at {args.kitti}: skipped")
    if not args.skip_synthetic:
        sequence = open_sequence("synthetic", format="synthetic", width=args.width, height=args.height,
                                 speed_m_s=2.0, limit=args.synthetic_frames)
        run = runs["synthetic"] = run_ovv(sequence)
        report_run(f"synthetic office world {args.width}x{args.height}, 2 m/s", run)
        revisits = revisit_ground_truth(run["poses"], max_distance_m=2.0, max_angle_deg=30.0, min_gap_frames=100)
        if revisits.has_revisit().any():
            results = [("OVV, Γ with the moved shares", place_recognition(run["bags"], revisits)),
                       ("OVV, merge-only Γ", place_recognition(run["merge_only_bags"], revisits)),
                       ("OVV, quantised at fold-in (the system's queue), merge-only Γ",
                        place_recognition(run["queued_bags"], revisits))]
            final_vocab = run["vocab"]
            requantised = stack_bags([final_vocab.bag_of_words(d) for d in run["descriptors"]], final_vocab.n_words)
            results.append(("OVV final words, all re-quantised", place_recognition(requantised, revisits)))
            for world in ("seed1", "real"):
                name, bags = kmeans_baseline(final_vocab.n_words, run["descriptors"], world, args.train_stride, 0,
                                             args.width, args.height)
                if bags is not None:
                    results.append((f"static k-means, {name}", place_recognition(bags, revisits)))
            print(f"place recognition (revisit: <= 2 m, <= 30 deg, >= 100 frames back; {results[0][1]['claims']} "
                  f"queries, {results[0][1]['positives']} with a revisit):")
            for name, pr in results:
                print(f"  {name:60s} max recall at 100% precision {pr['max_recall_at_p1']:.3f}, "
                      f"AUC (average precision) {pr['auc']:.3f}")
        else:
            print("place recognition: no revisits in these frames")
    if args.plot is not None and runs:
        plot(runs, args.plot)
        print(f"plot: {args.plot}")


if __name__ == "__main__":
    main()

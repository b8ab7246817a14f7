"""IpLSI and place-discovery speed, and scikit-learn's online LDA as a peer.

    python3 benchmarks/topics.py            # the grid: K 10/20/30/50 x 5,000/10,000 words
    python3 benchmarks/topics.py --quick    # K 10 and 50 at 5,000 words, 5 fold-ins
    python3 benchmarks/topics.py --window-max-iter 2   # the grid with step 4's window EM capped
    python3 benchmarks/topics.py --option fold_in_max_iter=5 --no-lda   # any TopicsConfig field; IpLSI only
    python3 benchmarks/topics.py --synthetic [--stride 1] [--figure OUT.png]   # end to end only

Part 1, the grid: a planted place stream (places of 40 frames, a 500-document window, 50-document
fold-ins) with documents as long as the pipeline's bags: the synthetic world's frames give 1,500
ORB features, i.e. 1,500 tokens over ~750 distinct words (--doc-length). Each row: IpLSI's
initial window and fold-in CPU ms (one core, BLAS pinned to one thread), its window EM
iterations, DBSCAN plus key-place selection ms, the ARI of the frames' classes against the
planted visits; beside it scikit-learn's online LatentDirichletAllocation (partial_fit per batch,
through topics.lda.SlidingWindowLDA) on the same stream and the same PlaceDiscovery: its CPU ms and ARI.
Part 2: a planted route of 3 laps (ARI / NMI against visits and against places).
Part 3 (--synthetic): end to end on the synthetic office world: slam front end -> OVV bags of
words (vocabulary updates applied to the model by remap_words) -> IpLSI -> key-places, scored
against the world's ground-truth area labels.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import time

import numpy as np
from keyplaces.places import PlaceDiscovery, discover_over_stream
from keyplaces.topics import IncrementalPLSI, TopicsConfig, make_topic_model
from keyplaces.topics.planted import planted_place_stream
from sklearn.metrics import adjusted_rand_score, normalized_mutual_info_score

WINDOW, FOLD_IN = 500, 50
FRAMES_PER_PLACE = 40
PLACES = {"min_pts": 5, "region_width": FOLD_IN, "clustering": "hdbscan"}  # --clustering sets the last


def _visits(labels: np.ndarray) -> np.ndarray:
    """(n,) index of the contiguous run of equal labels each frame belongs to."""
    return np.concatenate([[0], np.cumsum(np.diff(labels) != 0)])


def timed_stream(model, X: np.ndarray, eps: float) -> dict:
    """Feed X to a sliding-window topic model 50 documents at a time, DBSCAN + selection after
    each window; CPU ms of the initial window, of each fold-in and of each discovery update."""
    discovery = PlaceDiscovery(eps=eps, **PLACES)
    fold_in_ms, places_ms = [], []
    t0 = time.process_time()
    model.partial_fit(X[:WINDOW])
    initial_ms = 1e3 * (time.process_time() - t0)
    for start in range(WINDOW, X.shape[0] + 1, FOLD_IN):
        if start > WINDOW:
            t0 = time.process_time()
            model.partial_fit(X[start - FOLD_IN:start])
            fold_in_ms.append(1e3 * (time.process_time() - t0))
        t0 = time.process_time()
        discovery.update(model.p_z_d_, model.doc_ids_, model.window_start_, counts=model.X_)
        places_ms.append(1e3 * (time.process_time() - t0))
    discovery.finish()
    return {"model": model, "discovery": discovery, "initial_ms": initial_ms, "fold_in_ms": np.array(fold_in_ms),
            "places_ms": np.array(places_ms)}


def grid_row(n_topics: int, n_words: int, doc_length: int, n_fold_ins: int, eps: float, seed: int = 0,
             options: dict | None = None, with_lda: bool = True) -> dict:
    n_docs = WINDOW + FOLD_IN * n_fold_ins
    n_places = max(n_topics, 5)
    stream = planted_place_stream(n_places=n_places, frames_per_place=FRAMES_PER_PLACE,
                                  laps=int(np.ceil(n_docs / (FRAMES_PER_PLACE * n_places))),
                                  n_topics=n_topics, n_words=n_words, doc_length=doc_length, seed=seed)
    X, visits = stream.X[:n_docs], _visits(stream.place_labels[:n_docs])
    row = {"K": n_topics, "words": n_words, "nnz/doc": X.nnz / n_docs}
    ours = timed_stream(make_topic_model(TopicsConfig(n_topics=n_topics, **(options or {})), seed), X, eps)
    fold_ins = ours["model"].updates_[1:]
    row.update({"init_ms": ours["initial_ms"], "init_iter": len(ours["model"].updates_[0]["em_history"]),
                "fold_med_ms": float(np.median(ours["fold_in_ms"])), "fold_max_ms": float(np.max(ours["fold_in_ms"])),
                "win_iter_med": float(np.median([len(u["em_history"]) for u in fold_ins])),
                "places_med_ms": float(np.median(ours["places_ms"])), "places_max_ms": float(np.max(ours["places_ms"])),
                "ARI": adjusted_rand_score(visits, ours["discovery"].frame_labels())})
    if with_lda:
        peer = timed_stream(make_topic_model(TopicsConfig(n_topics=n_topics, model="lda"), seed), X, eps)
        row.update({"lda_init_ms": peer["initial_ms"], "lda_fold_med_ms": float(np.median(peer["fold_in_ms"])),
                    "lda_fold_max_ms": float(np.max(peer["fold_in_ms"])),
                    "lda_ARI": adjusted_rand_score(visits, peer["discovery"].frame_labels())})
    return row


def route(seed: int = 7):
    rng = np.random.default_rng(seed)
    order = np.tile(np.arange(6), 3)
    lengths = rng.integers(40, 160, size=order.size)
    stream = planted_place_stream(n_places=6, laps=3, n_topics=8, n_words=3000, doc_length=120,
                                  frame_concentration=30, seed=seed, place_order=order,
                                  segment_lengths=lengths)
    return stream, np.repeat(np.arange(order.size), lengths)


def scores(discovery, stream, visits) -> dict:
    labels, grouped = discovery.frame_labels(), discovery.grouped_frame_labels()
    return {"key_places": len(discovery.key_places_),
            "ARI_visits": adjusted_rand_score(visits, labels),
            "NMI_visits": normalized_mutual_info_score(visits, labels),
            "ARI_places": adjusted_rand_score(stream.place_labels, grouped),
            "NMI_places": normalized_mutual_info_score(stream.place_labels, grouped),
            "noise_frames": float(np.mean(labels == -1))}


def peer_comparison(n_topics: int = 6, seed: int = 7) -> list[dict]:
    """The route through IpLSI and through online LDA, each followed by the same PlaceDiscovery."""
    stream, visits = route(seed)
    rows = []
    for name, model in (("IpLSI (ours)", make_topic_model(TopicsConfig(n_topics=n_topics), 0)),
                        ("sklearn online LDA", make_topic_model(TopicsConfig(n_topics=n_topics, model="lda"), 0))):
        discovery = PlaceDiscovery(eps=0.2, **PLACES)
        t0 = time.process_time()
        discover_over_stream(stream.X, model, discovery)
        seconds = time.process_time() - t0
        rows.append({"model": name, "cpu_ms_per_batch": 1e3 * seconds / len(model.updates_),
                     **scores(discovery, stream, visits)})
    return rows


def synthetic_end_to_end(stride: int, n_topics: int, eps: float, figure: str | None) -> None:
    from keyplaces.datasets.registry import open_sequence
    from keyplaces.places.figures import plot_windows
    from keyplaces.slam import build_front_end
    from keyplaces.slam.config import FrontEndConfig
    from keyplaces.vocab import VocabularyConfig, build_vocabulary

    sequence = open_sequence("synthetic", format="synthetic", stride=stride)
    front = build_front_end(FrontEndConfig(), sequence.calibration, 0)
    vocab = build_vocabulary(VocabularyConfig(), "orb", 0)
    model = IncrementalPLSI(n_topics, window=WINDOW, fold_in=FOLD_IN, seed=0)
    discovery = PlaceDiscovery(eps=eps, **PLACES)
    frame_ids, area_of_frame, snapshots, fold_in_ms, remaps = [], {}, [], [], 0
    n_frames = 0

    def after_update(n_before: int) -> None:
        if model.is_fitted and len(model.updates_) > n_before:
            fold_in_ms.append(1e3 * model.updates_[-1]["seconds"])
            discovery.update(model.p_z_d_, model.doc_ids_, model.window_start_, counts=model.X_)
            snapshots.append(discovery.window_snapshot())

    t_start = time.perf_counter()
    for frame in sequence:
        n_frames += 1
        if n_frames % 200 == 0:
            print(f"  ... {n_frames} frames, {len(discovery.key_places_)} key-places, "
                  f"{time.perf_counter() - t_start:.0f} s", flush=True)
        odometry = front.process(frame)
        before = vocab.version
        vocab.add_tracks(odometry.ended_tracks)
        if vocab.version != before:
            model.remap_words(vocab.last_update_)
            remaps += 1
        bag, update = vocab.index_frame(odometry.descriptors)
        if update is not None:
            model.remap_words(update)
            remaps += 1
        area_of_frame[frame.index] = frame.place_label
        if bag.nnz == 0:
            continue  # no visual words yet (the vocabulary is still empty): not a document
        frame_ids.append(frame.index)
        n_before = len(model.updates_) if model.is_fitted else 0
        model.partial_fit(bag, [frame.index])
        after_update(n_before)
    n_before = len(model.updates_) if model.is_fitted else 0
    model.flush()
    after_update(n_before)
    discovery.finish()
    seconds = time.perf_counter() - t_start

    frame_ids = np.array(frame_ids)
    areas = np.array([area_of_frame[f] for f in frame_ids])
    grouped = discovery.grouped_frame_labels(frame_ids=frame_ids)
    labels = discovery.frame_labels(frame_ids)
    # a visit = a maximal run of one area label; its lap = how many times that area came before
    all_ids = np.array(sorted(area_of_frame))
    all_areas = np.array([area_of_frame[f] for f in all_ids])
    starts = np.concatenate([[0], np.flatnonzero(np.diff(all_areas)) + 1])
    stops = np.concatenate([starts[1:], [all_areas.size]])
    representatives = np.array([k.representative_id for k in discovery.key_places_])
    covered, visits = 0, 0
    missing = []
    for a, b in zip(starts, stops):
        visits += 1
        inside = np.any((representatives >= all_ids[a]) & (representatives <= all_ids[b - 1]))
        covered += bool(inside)
        if not inside:
            missing.append((int(all_areas[a]), int(all_ids[a]), int(all_ids[b - 1])))
    n_kp = len(discovery.key_places_)
    print(f"synthetic office, stride {stride}: {n_frames} frames ({frame_ids.size} with words), "
          f"{len(set(all_areas.tolist()))} areas, {visits} area visits; {remaps} vocabulary updates "
          f"applied; final vocabulary {vocab.n_words} words; {seconds:.0f} s in all (machine loaded)")
    print(f"IpLSI K={n_topics}: fold-in median {np.median(fold_in_ms[1:]):.1f} ms, max {np.max(fold_in_ms[1:]):.1f} ms "
          f"(window nnz {model.X_.nnz})")
    print(f"key-places: {n_kp} = {100 * n_kp / n_frames:.2f} % of frames; visits with a key-place: "
          f"{covered}/{visits}; missing (area, first, last frame): {missing}")
    print(f"ARI/NMI vs areas, key-places grouped by topic signature: "
          f"{adjusted_rand_score(areas, grouped):.3f} / {normalized_mutual_info_score(areas, grouped):.3f}")
    visit_of = np.searchsorted(all_ids[starts], frame_ids, side="right") - 1
    print(f"ARI/NMI vs visits, contiguous classes: {adjusted_rand_score(visit_of, labels):.3f} / "
          f"{normalized_mutual_info_score(visit_of, labels):.3f}; noise frames {np.mean(labels == -1):.3f}")
    if figure:
        picks = [snap for snap in snapshots if snap is not None][1:5]
        print("figure:", plot_windows(picks, figure, title="synthetic office: p(z|d) and classes"))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--doc-length", type=int, default=1500,
                        help="tokens per document (the synthetic world's bags: 1,500 features per frame)")
    parser.add_argument("--fold-ins", type=int, default=None, help="fold-ins per grid row (default 10, quick 5)")
    parser.add_argument("--synthetic", action="store_true", help="only the end-to-end synthetic run")
    parser.add_argument("--stride", type=int, default=1)
    parser.add_argument("--topics", type=int, default=10)
    parser.add_argument("--eps", type=float, default=0.2, help="DBSCAN's Eps (and the place groups' chaining radius)")
    parser.add_argument("--clustering", choices=("hdbscan", "dbscan"), default="hdbscan")
    parser.add_argument("--figure", default=None)
    parser.add_argument("--window-max-iter", type=int, default=None,
                        help="IpLSI step 4 window EM iterations at most (default: TopicsConfig's)")
    parser.add_argument("--option", action="append", default=[], metavar="FIELD=VALUE",
                        help="an IpLSI TopicsConfig field for the grid (repeatable)")
    parser.add_argument("--no-lda", action="store_true", help="the grid without the online-LDA peer")
    args = parser.parse_args()
    PLACES["clustering"] = args.clustering
    if args.synthetic:
        synthetic_end_to_end(args.stride, args.topics, args.eps, args.figure)
        return
    topics, words = ((10, 50), (5000,)) if args.quick else ((10, 20, 30, 50), (5000, 10000))
    n_fold_ins = args.fold_ins or (5 if args.quick else 10)
    options = dict(option.split("=", 1) for option in args.option)
    if args.window_max_iter is not None:
        options["window_max_iter"] = args.window_max_iter
    config = TopicsConfig(**options)
    options = config.model_dump(include=set(options))
    print(f"IpLSI vs online LDA: window {WINDOW}, fold-in {FOLD_IN}, {args.doc_length} tokens/document, "
          f"{n_fold_ins} fold-ins per row, CPU time, one BLAS thread; IpLSI window EM at most "
          f"{config.window_max_iter} E-steps (tol {config.window_tol:g}), steps 2-3 at most "
          f"{config.fold_in_max_iter}{', over-relaxed' if config.over_relaxed else ''}; E-step products in {config.precision}; places by {args.clustering.upper()}, "
          f"MinPts 5" + (f", Eps {args.eps}" if args.clustering == "dbscan" else ""))
    header = ("K", "words", "nnz/doc", "init_ms", "init_iter", "fold_med_ms", "fold_max_ms", "win_iter_med",
              "places_med_ms", "places_max_ms", "ARI")
    if not args.no_lda:
        header += ("lda_init_ms", "lda_fold_med_ms", "lda_fold_max_ms", "lda_ARI")
    print(" ".join(f"{h:>15}" for h in header), flush=True)
    for n_words in words:
        for n_topics in topics:
            row = grid_row(n_topics, n_words, args.doc_length, n_fold_ins, args.eps, options=options,
                           with_lda=not args.no_lda)
            print(" ".join(f"{row[h]:>15.2f}" if isinstance(row[h], float) else f"{row[h]:>15}" for h in header),
                  flush=True)
    if args.no_lda:
        return
    print("\nPeer on a planted route (3 laps x 6 places of 40-160 frames, 1,942 frames, 120 tokens, K = 6):")
    rows = peer_comparison()
    header = list(rows[0])
    print(" ".join(f"{h:>18}" for h in header))
    for row in rows:
        print(" ".join(f"{row[h]:>18.3f}" if isinstance(row[h], float) else f"{row[h]:>18}" for h in header))


if __name__ == "__main__":
    main()

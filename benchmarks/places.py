"""Place discovery per window update, by stage, on the topics benchmark's planted stream.

    python3 benchmarks/places.py              # K 10 and 50, 5,000 words, 10 fold-ins
    python3 benchmarks/places.py --fold-ins 20 --repeats 50

The stream and the IpLSI model are those of `benchmarks/topics.py` (500-document window, 50-document
fold-ins, 1,500 tokens a document). Two figures per K, CPU ms, one BLAS thread:

- in stream: `PlaceDiscovery.update` right after each IpLSI fold-in, as topics.py times it (median
  over the fold-ins; caches hold IpLSI's data, not ours);
- replayed: the recorded windows again, each stage of the HDBSCAN labels and the rest of the update
  (contiguous classes, key-place selection, bags of words, label carry-over) timed on its own, median
  over repeats - the work itself, without the cold caches.

Beside them scikit-learn's `HDBSCAN(...).fit` on the same windows: its CPU ms and whether its labels
equal ours on every window.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import time

import numpy as np
from keyplaces.places import PlaceDiscovery
from keyplaces.places import clustering
from keyplaces.topics import TopicsConfig, make_topic_model
from keyplaces.topics.planted import planted_place_stream
from sklearn.cluster import HDBSCAN
from sklearn.cluster._hdbscan._linkage import make_single_linkage
from sklearn.cluster._hdbscan._tree import _condense_tree

WINDOW, FOLD_IN, FRAMES_PER_PLACE = 500, 50, 40
MIN_CLUSTER_SIZE, MIN_SAMPLES = 10, 5


def recorded_windows(n_topics: int, n_fold_ins: int, seed: int = 0):
    """[(p_z_d, doc_ids, window_start, counts)] of each window and the in-stream update CPU ms."""
    n_docs = WINDOW + FOLD_IN * n_fold_ins
    n_places = max(n_topics, 5)
    stream = planted_place_stream(n_places=n_places, frames_per_place=FRAMES_PER_PLACE,
                                  laps=int(np.ceil(n_docs / (FRAMES_PER_PLACE * n_places))),
                                  n_topics=n_topics, n_words=5000, doc_length=1500, seed=seed)
    X = stream.X[:n_docs]
    model = make_topic_model(TopicsConfig(n_topics=n_topics), seed)
    discovery = PlaceDiscovery(min_pts=MIN_SAMPLES, min_cluster_size=MIN_CLUSTER_SIZE, region_width=FOLD_IN)
    windows, in_stream_ms = [], []
    model.partial_fit(X[:WINDOW])
    for start in range(WINDOW, n_docs + 1, FOLD_IN):
        if start > WINDOW:
            model.partial_fit(X[start - FOLD_IN:start])
        t0 = time.process_time()
        discovery.update(model.p_z_d_, model.doc_ids_, model.window_start_, counts=model.X_)
        in_stream_ms.append(1e3 * (time.process_time() - t0))
        windows.append((model.p_z_d_.copy(), np.asarray(model.doc_ids_).copy(), model.window_start_, model.X_.copy()))
    return windows, float(np.median(in_stream_ms[1:]))


def median_ms(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        function()
        times.append(time.process_time() - t0)
    return 1e3 * float(np.median(times))


def stage_row(windows, repeats: int) -> dict:
    """Median CPU ms of each stage over the windows (each the median over repeats)."""
    stages = {name: [] for name in ("distances", "spanning_tree", "tree_and_labels", "rest_of_update",
                                    "update", "sklearn_fit")}
    identical = True
    discovery = PlaceDiscovery(min_pts=MIN_SAMPLES, min_cluster_size=MIN_CLUSTER_SIZE, region_width=FOLD_IN)
    for p_z_d, doc_ids, window_start, counts in windows:
        X = np.ascontiguousarray(p_z_d)
        if X.shape[1] >= clustering.BRUTE_FROM_DIMENSION:
            rows = clustering._reachability_rows(X, MIN_SAMPLES)
            stages["distances"].append(median_ms(lambda: clustering._reachability_rows(X, MIN_SAMPLES), repeats))
            stages["spanning_tree"].append(median_ms(lambda: clustering._prim_mst(*rows), repeats))
            edges = clustering._prim_mst(*rows)
        else:   # the kd-tree path: core distances by a KDTree, the tree by mst_from_data_matrix
            def core():
                return clustering.KDTree(X, leaf_size=clustering._KD_LEAF_SIZE).query(X, k=MIN_SAMPLES)[0][:, -1]
            core_distances = np.ascontiguousarray(core())
            metric = clustering.DistanceMetric.get_metric("euclidean")
            stages["distances"].append(median_ms(core, repeats))
            stages["spanning_tree"].append(median_ms(
                lambda: clustering.mst_from_data_matrix(X, core_distances, metric, 1.0), repeats))
            edges = clustering.mst_from_data_matrix(X, core_distances, metric, 1.0)

        def tree_and_labels():
            linkage = make_single_linkage(edges[np.argsort(edges["distance"])])
            return clustering._excess_of_mass_labels(_condense_tree(linkage, MIN_CLUSTER_SIZE), X.shape[0])
        stages["tree_and_labels"].append(median_ms(tree_and_labels, repeats))
        labels = clustering.hdbscan_labels(X, MIN_CLUSTER_SIZE, MIN_SAMPLES)

        def fit():
            algorithm = "brute" if X.shape[1] >= clustering.BRUTE_FROM_DIMENSION else "auto"
            return HDBSCAN(min_cluster_size=MIN_CLUSTER_SIZE, min_samples=MIN_SAMPLES, algorithm=algorithm,
                           copy=True).fit(X).labels_
        stages["sklearn_fit"].append(median_ms(fit, max(3, repeats // 5)))
        identical &= bool(np.array_equal(fit(), labels))

        # the whole update on a copy of the discovery state as it was before this window
        def update():
            replica = PlaceDiscovery(min_pts=MIN_SAMPLES, min_cluster_size=MIN_CLUSTER_SIZE, region_width=FOLD_IN)
            replica.__dict__.update({key: (value.copy() if isinstance(value, (dict, set, list)) else value)
                                     for key, value in discovery.__dict__.items()})
            t0 = time.process_time()
            replica.update(p_z_d, doc_ids, window_start, counts=counts)
            return time.process_time() - t0
        update_ms = 1e3 * float(np.median([update() for _ in range(repeats)]))
        stages["update"].append(update_ms)
        clustering_ms = median_ms(lambda: clustering.hdbscan_labels(X, MIN_CLUSTER_SIZE, MIN_SAMPLES), repeats)
        stages["rest_of_update"].append(max(update_ms - clustering_ms, 0.0))
        discovery.update(p_z_d, doc_ids, window_start, counts=counts)
    row = {name: float(np.median(values[1:])) for name, values in stages.items()}
    row["labels_identical"] = identical
    return row


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--fold-ins", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()
    print(f"place discovery per window update: window {WINDOW}, fold-in {FOLD_IN}, HDBSCAN min_cluster_size "
          f"{MIN_CLUSTER_SIZE}, min_samples {MIN_SAMPLES}; CPU ms, one BLAS thread; median over "
          f"{args.fold_ins} fold-ins (the initial window left out)")
    header = ("K", "in_stream", "update", "distances", "spanning_tree", "tree_and_labels", "rest_of_update",
              "sklearn_fit", "labels_identical")
    print(" ".join(f"{h:>16}" for h in header), flush=True)
    for n_topics in (10, 50):
        windows, in_stream = recorded_windows(n_topics, args.fold_ins)
        row = {"K": n_topics, "in_stream": in_stream, **stage_row(windows, args.repeats)}
        print(" ".join(f"{row[h]:>16.2f}" if isinstance(row[h], float) else f"{str(row[h]):>16}" for h in header),
              flush=True)


if __name__ == "__main__":
    main()

"""OVV on real ORB tracks of the first 30 frames of the KITTI 06 clip: no collapse, discriminative words,
and the projected three-sigma rule matches the learned street far more often than raw bits do."""

import numpy as np
import pytest
from conftest import shared_path
from keyplaces.vocab import VocabularyConfig, build_vocabulary
from keyplaces.vocab.bow import (
    cosine_similarity,
    document_frequencies,
    idf_weights,
    stack_bags,
    tfidf,
)

FRAMES = 30
# Every track of the clip is kept until the first update (the default keeps the 3,000 most recent).
CONFIG = VocabularyConfig(max_pending_tracks=20_000)


@pytest.fixture(scope="module")
def kitti_run():
    cv2 = pytest.importorskip("cv2")
    cv2.setNumThreads(1)
    from keyplaces.datasets.registry import open_sequence
    from keyplaces.slam import build_front_end
    from keyplaces.slam.config import FrontEndConfig

    sequence = open_sequence(shared_path("kitti/sequences/06"), limit=FRAMES)
    front = build_front_end(FrontEndConfig(), sequence.calibration, 0)
    tracks, frames = [], []
    for frame in sequence:
        odometry = front.process(frame)
        tracks.extend(odometry.ended_tracks)
        frames.append(odometry.descriptors)
    tracks.extend(front.finish())
    long_enough = [t for t in tracks if len(t.descriptors) >= 2]
    vocab = build_vocabulary(CONFIG, "orb", seed=0).add_tracks(long_enough)
    return long_enough, frames, vocab


def test_words_grow_with_the_tracks_and_do_not_collapse(kitti_run):
    tracks, _, whole = kitti_run
    quarter = build_vocabulary(CONFIG, "orb", seed=0).add_tracks(tracks[: len(tracks) // 4])
    assert whole.n_leaves == len(tracks)
    assert whole.n_words >= 0.10 * whole.n_leaves
    assert quarter.n_words >= 0.10 * quarter.n_leaves
    assert whole.n_words > 2.0 * quarter.n_words


def test_bags_of_words_tell_distant_frames_apart(kitti_run):
    _, frames, vocab = kitti_run
    bags = stack_bags([vocab.bag_of_words(d) for d in frames], vocab.n_words)
    weighted = tfidf(bags, idf_weights(document_frequencies(bags), bags.shape[0]))
    similarity = cosine_similarity(weighted, weighted)
    n = len(frames)
    neighbours = np.mean([similarity[i, i + 1] for i in range(n - 1)])
    distant = np.mean([similarity[i, j] for i in range(n) for j in range(i + 15, n)])
    assert neighbours > 2.0 * distant


def test_features_of_the_learned_street_match(kitti_run):
    _, frames, vocab = kitti_run
    rates = [vocab.quantize(d, return_matched=True)[1].mean() for d in frames[5:]]
    assert np.median(rates) > 0.9
    # The same rule per raw bit (the previous rule) matched 2-3 %: the projected test is the one that works.
    from keyplaces.vocab.descriptors import descriptor_vectors

    words = vocab.quantize(frames[10])
    bits = descriptor_vectors(frames[10], "orb")
    std = np.maximum(np.sqrt(vocab.words_.variance()[words]), vocab.min_std)
    assert np.mean(np.all(np.abs(bits - vocab.words_.mean[words]) <= 3 * std, axis=1)) < 0.2

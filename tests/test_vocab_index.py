"""ForestIndex against a brute-force float64 reference on a built ORB vocabulary: for every feature the
same word, the same reported leaf and the same match decision, whatever the block size of the search."""

import numpy as np
import pytest
from keyplaces.core.types import FeatureTrack
from keyplaces.vocab import VocabularyConfig, build_vocabulary
from keyplaces.vocab import index as index_module
from keyplaces.vocab.descriptors import descriptor_vectors
from keyplaces.vocab.index import ForestIndex, leaf_match_limits

BITS = 256


def orb_world(seed: int, n_families: int = 40, variants: int = 8, n_tracks: int = 2500):
    """(tracks, prototypes (P, 256) 0/1): families of close prototypes, so that a feature often has several
    roots at nearly the same distance (the case the visit ratio is about)."""
    rng = np.random.default_rng(seed)
    bases = rng.integers(0, 2, (n_families, BITS))
    prototypes = np.concatenate([base ^ (rng.random((variants, BITS)) < 0.08) for base in bases])
    tracks = []
    for t in range(n_tracks):
        landmark = prototypes[rng.integers(len(prototypes))] ^ (rng.random(BITS) < 0.03)
        length = int(rng.integers(2, 6))
        bits = landmark[None, :] ^ (rng.random((length, BITS)) < 0.03)
        tracks.append(FeatureTrack(t, np.arange(length), np.zeros((length, 2), np.float32),
                                   np.packbits(bits.astype(np.uint8), axis=1)))
    return tracks, prototypes


def frame(rng, prototypes, n: int) -> np.ndarray:
    """n ORB descriptors near the prototypes, a quarter of them halfway between two (ambiguous)."""
    first = prototypes[rng.integers(len(prototypes), size=n)]
    second = prototypes[rng.integers(len(prototypes), size=n)]
    mix = np.where(rng.random((n, BITS)) < 0.5, first, second)
    bits = np.where((np.arange(n) % 4 == 0)[:, None], mix, first) ^ (rng.random((n, BITS)) < 0.045)
    return np.packbits(bits.astype(np.uint8), axis=1)


def squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) float64 squared Euclidean distances, rows (n, d) float64."""
    return (a**2).sum(axis=1)[:, None] + (b**2).sum(axis=1)[None, :] - 2.0 * a @ b.T


def brute_force(vocab, vectors: np.ndarray, ratio: float, max_visited: int, word_limit, leaf_limit):
    """(leaf ids, words, matched) by the definition, in float64, one feature at a time."""
    projection = vocab.projection_
    z = projection(vectors).astype(np.float64)
    roots = projection(vocab.words_.mean).astype(np.float64)
    leaf_points = projection(vocab.leaves_.mean).astype(np.float64)
    leaf_word = vocab.leaf_word_
    root_sq = squared_distances(z, roots)
    leaf_sq = squared_distances(z, leaf_points)
    m = word_limit.shape[1]
    leaves, words, matched = [], [], []
    for i in range(len(z)):
        order = np.argsort(root_sq[i], kind="stable")[:max_visited]
        visited = order[root_sq[i, order] <= ratio**2 * root_sq[i, order[0]]]
        if len(visited) == 1 and leaf_limit is None:
            word = visited[0]
            leaf = np.flatnonzero(leaf_word == word)[0]
        else:
            candidates = np.flatnonzero(np.isin(leaf_word, visited))
            leaf = candidates[np.argmin(leaf_sq[i, candidates])]
            word = leaf_word[leaf]
        if leaf_limit is None:
            ok = np.all(np.abs(z[i, :m] - roots[word, :m]) <= word_limit[word])
        else:
            ok = np.all(np.abs(z[i, :m] - leaf_points[leaf, :m]) <= leaf_limit[leaf])
        leaves.append(leaf)
        words.append(word)
        matched.append(ok)
    return np.array(leaves), np.array(words), np.array(matched)


# (root_visit_ratio, max_visited_words, match reference)
CASES = {
    "default": (1.05, 3, "word"),
    "wide visits": (1.3, 3, "word"),
    "many visits, leaf reference": (1.3, 6, "leaf"),
    "nearest root only": (1.05, 1, "word"),
}


@pytest.fixture(scope="module")
def built():
    tracks, prototypes = orb_world(seed=3)
    vocab = build_vocabulary(VocabularyConfig(), "orb", seed=0).add_tracks(tracks)
    descriptors = frame(np.random.default_rng(5), prototypes, 2000)
    return vocab, descriptor_vectors(descriptors, "orb")


def case_index(vocab, case: str):
    """(index, its brute-force options) of one CASES entry over the built vocabulary's leaves and words."""
    ratio, max_visited, reference = CASES[case]
    word_limit = vocab.index_.word_limit
    leaf_limit = None
    if reference == "leaf":
        leaf_limit = leaf_match_limits(vocab.leaves_.n, vocab.observation_noise_variance(), vocab.min_std,
                                       vocab.match_sigma, vocab.match_dims)
    index = ForestIndex(vocab.projection_, vocab.leaves_.mean, vocab.leaf_word_, vocab.words_.mean, word_limit,
                        ratio, max_visited, leaf_limit)
    return index, {"ratio": ratio, "max_visited": max_visited, "word_limit": word_limit, "leaf_limit": leaf_limit}


@pytest.mark.parametrize("case", list(CASES))
def test_index_equals_the_brute_force_definition(built, case):
    vocab, vectors = built
    index, options = case_index(vocab, case)
    assert vocab.n_words >= 100 and index._block_rows() < len(vectors)  # several search blocks
    leaves, words, matched = index.query(vectors)
    expected_leaves, expected_words, expected_matched = brute_force(vocab, vectors, **options)
    np.testing.assert_array_equal(words, expected_words)
    np.testing.assert_array_equal(matched, expected_matched)
    np.testing.assert_array_equal(leaves, expected_leaves)
    if options["max_visited"] > 1:  # features that visit several words, and some that hit the maximum
        _, feature_of_visit, _ = index._visits(vocab.projection_(vectors))
        visits = np.bincount(feature_of_visit, minlength=len(vectors))
        assert np.mean(visits > 1) >= 0.05 and np.mean(visits == options["max_visited"]) >= 0.02


def test_block_size_does_not_change_the_result(built, monkeypatch):
    vocab, vectors = built
    index, _ = case_index(vocab, "many visits, leaf reference")
    whole = index.query(vectors)
    monkeypatch.setattr(index_module, "_BLOCK_BYTES", 1)  # 64 features per block
    assert index._block_rows() == 64
    for got, expected in zip(index.query(vectors), whole):
        np.testing.assert_array_equal(got, expected)

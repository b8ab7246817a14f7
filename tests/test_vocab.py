"""OnlineVocabulary on tracks drawn from known Gaussian words; bags of words; the k-means baseline."""

from collections import Counter

import numpy as np
import pytest
import scipy.sparse as sp

from keyplaces.core.errors import StateFileError
from keyplaces.core.types import FeatureTrack
from keyplaces.vocab import DescriptorError, KMeansVocabulary, VocabularyConfig, build_vocabulary
from keyplaces.vocab.bow import (
    cosine_similarity,
    counts_vector,
    document_frequencies,
    idf_weights,
    l1_score,
    map_bag,
    stack_bags,
    tfidf,
)
from keyplaces.vocab.persistence import load_vocabulary, save_vocabulary

DIM = 128


def gaussian_tracks(rng, centres, n_tracks, first_id=0, landmark_std=1.0, noise_std=3.0):
    """Tracks of SIFT-like descriptors: a landmark near its word's centre, observed with noise.

    The landmarks of one Gaussian differ by less than their observation noise (their tracks are not
    separable from each other), while Gaussians are far apart: one word each.
    """
    tracks, labels = [], []
    for t in range(n_tracks):
        g = int(rng.integers(len(centres)))
        length = int(rng.integers(3, 10))
        landmark = centres[g] + rng.normal(0, landmark_std, DIM)
        desc = (landmark + rng.normal(0, noise_std, (length, DIM))).astype(np.float32)
        tracks.append(FeatureTrack(first_id + t, np.arange(length), np.zeros((length, 2), np.float32), desc))
        labels.append(g)
    return tracks, np.array(labels)


def track_words(vocab, tracks):
    return np.array([np.bincount(vocab.quantize(t.descriptors)).argmax() for t in tracks])


def purity(predicted, truth):
    return sum(Counter(truth[predicted == k]).most_common(1)[0][1] for k in np.unique(predicted)) / len(truth)


@pytest.fixture(scope="module")
def world():
    rng = np.random.default_rng(7)
    centres = rng.normal(0, 12, (25, DIM)).astype(np.float32)
    tracks, labels = gaussian_tracks(rng, centres, 1500)
    vocab = build_vocabulary(VocabularyConfig(), "sift", seed=0).add_tracks(tracks)
    return rng, centres, tracks, labels, vocab


def test_words_recover_the_generating_gaussians(world):
    _, centres, tracks, labels, vocab = world
    words = track_words(vocab, tracks)
    assert purity(words, labels) >= 0.95
    assert purity(labels, words) >= 0.95  # and the Gaussians are not split over many words
    assert vocab.n_words == pytest.approx(len(centres), abs=3)
    assert vocab.version == 1


def test_batch_order_does_not_change_the_words(world):
    _, _, tracks, _, vocab = world
    shuffled = [tracks[i] for i in np.random.default_rng(3).permutation(len(tracks))]
    other = build_vocabulary(VocabularyConfig(), "sift", seed=0).add_tracks(shuffled)
    np.testing.assert_array_equal(other.leaf_word_, vocab.leaf_word_)
    probe = np.concatenate([t.descriptors for t in tracks[:200]])
    np.testing.assert_array_equal(other.quantize(probe), vocab.quantize(probe))


def test_gamma_maps_old_bags_onto_requantised_bags():
    rng = np.random.default_rng(11)
    centres = rng.normal(0, 12, (30, DIM)).astype(np.float32)
    first, _ = gaussian_tracks(rng, centres[:20], 800)
    vocab = build_vocabulary(VocabularyConfig(), "sift", seed=0).add_tracks(first)
    probe_tracks, _ = gaussian_tracks(rng, centres[:20], 150)
    features = np.concatenate([t.descriptors for t in probe_tracks])
    old_bag = counts_vector(vocab.quantize(features), vocab.n_words)
    second, _ = gaussian_tracks(rng, centres, 600, first_id=10_000)
    update = vocab.add_tracks(second).update()
    assert update is not None and update.version == 2
    assert update.gamma.shape == (vocab.n_words, update.n_words_old)
    assert vocab.n_words > update.n_words_old  # the new Gaussians got words
    mapped = map_bag(old_bag, update).toarray().ravel()
    requantised = counts_vector(vocab.quantize(features), vocab.n_words).toarray().ravel()
    assert np.minimum(mapped, requantised).sum() >= 0.99 * requantised.sum()
    np.testing.assert_allclose(np.asarray(update.gamma.sum(axis=0)).ravel(), 1.0)


def test_save_load_gives_identical_quantisation(world, tmp_path):
    _, _, tracks, _, vocab = world
    path = save_vocabulary(vocab, tmp_path / "vocab")
    loaded = load_vocabulary(path)
    probe = np.concatenate([t.descriptors for t in tracks[:300]])
    np.testing.assert_array_equal(loaded.quantize(probe), vocab.quantize(probe))
    ids, matched = loaded.quantize(probe, return_matched=True)
    np.testing.assert_array_equal(matched, vocab.quantize(probe, return_matched=True)[1])
    assert loaded.version == vocab.version and loaded.n_words == vocab.n_words
    assert loaded.criterion_.q == pytest.approx(vocab.criterion_.q)


def test_save_load_keeps_the_gathered_orb_tracks(tmp_path):
    rng = np.random.default_rng(9)
    def tracks(first_id):
        return [FeatureTrack(first_id + t, np.arange(3), np.zeros((3, 2), np.float32),
                             rng.integers(0, 256, (3, 32), dtype=np.uint8)) for t in range(40)]
    vocab = build_vocabulary(VocabularyConfig(), "orb", seed=0).add_tracks(tracks(0)).add_tracks(tracks(100))
    assert vocab.n_pending_tracks == 40
    loaded = load_vocabulary(save_vocabulary(vocab, tmp_path / "orb"))
    assert loaded.n_pending_tracks == 40
    for a, b in zip(loaded.pending_, vocab.pending_):
        np.testing.assert_array_equal(a, b)
    vocab.update(), loaded.update()
    np.testing.assert_array_equal(loaded.leaf_word_, vocab.leaf_word_)


def test_bad_state_files_raise_state_file_error(world, tmp_path):
    vocab = world[4]
    path = save_vocabulary(vocab, tmp_path / "vocab.npz")
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(path.read_bytes()[:2000])
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, x=np.arange(3))
    newer = tmp_path / "newer.npz"
    header = b'{"format": "keyplaces.vocab.OnlineVocabulary", "format_version": 99}'
    np.savez(newer, header=np.frombuffer(header, np.uint8))
    for bad, words in ((truncated, "not a readable"), (foreign, "no header"), (newer, "newer")):
        with pytest.raises(StateFileError, match=words) as info:
            load_vocabulary(bad)
        assert str(bad) in str(info.value)


def test_wrong_descriptors_get_clear_errors(world):
    vocab = world[4]
    with pytest.raises(DescriptorError, match=r"\(5, 64\).*\(N, 128\)"):
        vocab.quantize(np.zeros((5, 64), np.float32))
    with pytest.raises(DescriptorError, match="uint8.*float32"):
        vocab.quantize(np.zeros((5, 128), np.uint8))
    orb = build_vocabulary(VocabularyConfig(), "orb", seed=0)
    with pytest.raises(DescriptorError, match="float32.*uint8"):
        orb.quantize(np.zeros((5, 32), np.float32))
    with pytest.raises(DescriptorError, match="kind 'surf'"):
        build_vocabulary(VocabularyConfig(), "surf", seed=0)


def test_empty_frame_gives_empty_bag(world):
    vocab = world[4]
    for empty in (np.zeros((0, DIM), np.float32), np.zeros((0,), np.float32)):
        assert vocab.quantize(empty).shape == (0,)
        bag = vocab.bag_of_words(empty)
        assert bag.shape == (1, vocab.n_words) and bag.nnz == 0


def test_orb_bits_are_clustered():
    rng = np.random.default_rng(5)
    prototypes = rng.integers(0, 2, (12, 256))
    tracks, labels = [], []
    for t in range(600):
        g = int(rng.integers(12))
        length = int(rng.integers(3, 8))
        landmark = prototypes[g] ^ (rng.random(256) < 0.01)
        bits = landmark[None, :] ^ (rng.random((length, 256)) < 0.03)
        desc = np.packbits(bits.astype(np.uint8), axis=1)
        tracks.append(FeatureTrack(t, np.arange(length), np.zeros((length, 2), np.float32), desc))
        labels.append(g)
    vocab = build_vocabulary(VocabularyConfig(), "orb", seed=0).add_tracks(tracks)
    words = track_words(vocab, tracks)
    assert purity(words, np.array(labels)) >= 0.95
    assert purity(np.array(labels), words) >= 0.95


def test_update_is_triggered_by_a_falling_match_rate():
    rng = np.random.default_rng(13)
    centres = rng.normal(0, 12, (20, DIM)).astype(np.float32)
    first, _ = gaussian_tracks(rng, centres[:10], 400, noise_std=1.0, landmark_std=1.0)
    config = VocabularyConfig(min_frames_between_updates=3, min_tracks_per_update=20, match_window_frames=3)
    vocab = build_vocabulary(config, "sift", seed=0).add_tracks(first)
    n_first = vocab.n_words

    def frame(centre_ids):
        picks = rng.choice(centre_ids, 300)
        return (centres[picks] + rng.normal(0, 1.4, (300, DIM))).astype(np.float32)

    for _ in range(5):  # the known part of the world: matched, no update
        bag, update = vocab.index_frame(frame(np.arange(10)))
        assert update is None and bag.sum() == 300
    assert vocab.match_rate_history[-1] > 0.9
    vocab.add_tracks(gaussian_tracks(rng, centres[10:], 100, 10_000, noise_std=1.0, landmark_std=1.0)[0])
    updates = [vocab.index_frame(frame(np.arange(10, 20)))[1] for _ in range(4)]
    assert vocab.match_rate_history[-4] < 0.9  # the first unknown frame triggers the update
    assert updates[0] is not None and updates[1:] == [None] * 3
    assert vocab.version == 2 and vocab.n_words > n_first and vocab.match_rate_history[-1] > 0.9
    _, matched = vocab.quantize(frame(np.arange(10, 20)), return_matched=True)
    assert matched.mean() > 0.9


def test_bag_utilities():
    bags = stack_bags([counts_vector(np.array(ids), 4) for ids in ([0, 0, 1], [1, 2], [0, 0, 1, -1], [])])
    np.testing.assert_array_equal(bags.toarray()[0], [2, 1, 0, 0])
    df = document_frequencies(bags)
    np.testing.assert_array_equal(df, [2, 3, 1, 0])
    idf = idf_weights(df, 4)
    np.testing.assert_allclose(idf, [np.log(2), np.log(4 / 3), np.log(4), 0.0])
    weighted = tfidf(bags, idf)
    norms = np.sqrt(np.asarray(weighted.multiply(weighted).sum(axis=1)).ravel())
    np.testing.assert_allclose(norms, [1, 1, 1, 0])
    cos = cosine_similarity(weighted, weighted)
    assert cos[0, 2] == pytest.approx(1.0) and cos[0, 1] < 1.0 and cos[3, 0] == 0.0
    a = sp.csr_matrix([[1.0, 3.0, 0.0, 0.0]])
    b = sp.csr_matrix([[0.0, 1.0, 1.0, 0.0]])
    expected = 1 - 0.5 * np.abs(np.array([0.25, 0.75, 0, 0]) - np.array([0, 0.5, 0.5, 0])).sum()
    assert l1_score(a, b)[0, 0] == pytest.approx(expected)
    assert l1_score(a, a)[0, 0] == pytest.approx(1.0)


def test_kmeans_baseline_has_the_same_interface():
    rng = np.random.default_rng(3)
    centres = rng.normal(0, 12, (8, DIM)).astype(np.float32)
    labels = rng.integers(0, 8, 2000)
    data = (centres[labels] + rng.normal(0, 2, (2000, DIM))).astype(np.float32)
    baseline = KMeansVocabulary(8, "sift", seed=0).fit(data)
    words = baseline.quantize(data)
    assert purity(words, labels) >= 0.95
    bag, update = baseline.index_frame(data[:10])
    assert bag.shape == (1, 8) and bag.sum() == 10 and update is None
    with pytest.raises(DescriptorError):
        baseline.quantize(np.zeros((3, 32), np.uint8))


def test_index_gives_the_word_of_the_nearest_leaf_among_the_visited_words(world):
    _, centres, tracks, _, vocab = world
    index = vocab.index_
    rng = np.random.default_rng(21)
    features = (centres[rng.integers(len(centres), size=400)] + rng.normal(0, 8, (400, DIM))).astype(np.float32)
    leaves, words, _ = index.query(features)
    z = vocab.projection_(features).astype(np.float64)
    roots = index.root_points.astype(np.float64)
    leaf_points = vocab.projection_(vocab.leaves_.mean).astype(np.float64)
    root_sq = ((z[:, None] - roots[None]) ** 2).sum(axis=2)
    leaf_sq = ((z[:, None] - leaf_points[None]) ** 2).sum(axis=2)
    ratio = vocab.root_visit_ratio**2
    for i in range(len(features)):
        order = np.argsort(root_sq[i])[: vocab.max_visited_words]
        visited = order[root_sq[i, order] <= ratio * root_sq[i, order[0]] + 1e-3]
        allowed = np.isin(vocab.leaf_word_, visited)
        expected = vocab.leaf_word_[np.flatnonzero(allowed)[np.argmin(leaf_sq[i, allowed])]]
        assert words[i] == expected
    np.testing.assert_array_equal(vocab.leaf_word_[leaves], words)  # the leaf reported is one of the word's


def test_update_merges_only_around_the_new_leaves():
    rng = np.random.default_rng(17)
    centres = rng.normal(0, 12, (24, DIM)).astype(np.float32)
    first, _ = gaussian_tracks(rng, centres[:12], 700)
    vocab = build_vocabulary(VocabularyConfig(), "sift", seed=0).add_tracks(first)
    before = vocab.leaf_word_.copy()
    second, labels = gaussian_tracks(rng, centres[12:], 300, first_id=10_000)
    vocab.add_tracks(second).update()
    old = vocab.leaf_word_[: len(before)]
    # The old words are untouched: the same partition of the old leaves, and no new leaf joined them.
    assert len(np.unique(np.stack([before, old]), axis=1).T) == len(np.unique(before))
    assert not np.isin(vocab.leaf_word_[len(before):], old).any()
    new = track_words(vocab, second)
    assert purity(new, labels) >= 0.95 and purity(labels, new) >= 0.95
    # The global criterion is still exact.
    from keyplaces.vocab.clusters import group_stats
    from keyplaces.vocab.fisher import batch_scatter

    words = group_stats(vocab.leaves_, vocab.leaf_word_, vocab.n_words)
    between, within = batch_scatter(words.n, words.mean, words.m2)
    assert vocab.criterion_.between_ == pytest.approx(between, rel=1e-9)
    assert vocab.criterion_.within_ == pytest.approx(within, rel=1e-9)


def test_match_rate_follows_the_environment_with_orb_bits():
    """Two 'worlds' of ORB-like words: the rate stays above 0.9 in the learned one and falls in the other."""
    rng = np.random.default_rng(23)
    prototypes = rng.integers(0, 2, (40, 256))

    def landmark_tracks(kinds, n_tracks, first_id):
        tracks = []
        for t in range(n_tracks):
            landmark = prototypes[rng.choice(kinds)] ^ (rng.random(256) < 0.03)
            bits = landmark[None, :] ^ (rng.random((5, 256)) < 0.03)
            tracks.append(FeatureTrack(first_id + t, np.arange(5), np.zeros((5, 2), np.float32),
                                       np.packbits(bits.astype(np.uint8), axis=1)))
        return tracks

    def frame(kinds):
        bits = prototypes[rng.choice(kinds, 500)] ^ (rng.random((500, 256)) < 0.045)
        return np.packbits(bits.astype(np.uint8), axis=1)

    config = VocabularyConfig(min_frames_between_updates=3, min_tracks_per_update=20, match_window_frames=3)
    vocab = build_vocabulary(config, "orb", seed=0).add_tracks(landmark_tracks(np.arange(20), 600, 0))
    for _ in range(6):
        assert vocab.index_frame(frame(np.arange(20)))[1] is None
    assert vocab.match_rate_history[-6:].min() > 0.9
    assert vocab.quantize(frame(np.arange(20, 40)), return_matched=True)[1].mean() < 0.2
    vocab.add_tracks(landmark_tracks(np.arange(20, 40), 300, 10_000))
    updates = [vocab.index_frame(frame(np.arange(20, 40)))[1] for _ in range(3)]
    assert vocab.match_rate_history[-3] < 0.9
    assert updates[0] is not None and vocab.version == 2
    assert vocab.match_rate_history[-1] > 0.9


def _first_visit_overlap(gamma_transitions: bool):
    """Frames of a new area indexed before its tracks are learned, then one update: the share of each
    frame's Γ-mapped bag that agrees with re-quantising its features (new-area frames, old-area frames)."""
    rng = np.random.default_rng(29)
    centres = rng.normal(0, 12, (30, DIM)).astype(np.float32)
    first, _ = gaussian_tracks(rng, centres[:20], 800)
    config = VocabularyConfig(auto_update=False, gamma_transitions=gamma_transitions)
    vocab = build_vocabulary(config, "sift", seed=0).add_tracks(first)
    new_area, _ = gaussian_tracks(rng, centres[20:], 400, first_id=10_000)
    old_area, _ = gaussian_tracks(rng, centres[:20], 400, first_id=20_000)
    # Observation k of every track is seen in frame k (tracks are 3-9 long).
    frames = [np.stack([t.descriptors[k] for t in area if len(t.descriptors) > k])
              for area in (new_area, old_area) for k in range(3)]
    bags = [vocab.index_frame(f)[0] for f in frames]
    update = vocab.add_tracks(new_area).update()
    overlaps = []
    for bag, features in zip(bags, frames):
        mapped = map_bag(bag, update).toarray().ravel()
        requantised = counts_vector(vocab.quantize(features), vocab.n_words).toarray().ravel()
        overlaps.append(np.minimum(mapped, requantised).sum() / requantised.sum())
    np.testing.assert_allclose(np.asarray(update.gamma.sum(axis=0)).ravel(), 1.0)
    return np.mean(overlaps[:3]), np.mean(overlaps[3:])


def test_gamma_moves_first_visit_mass_to_the_words_learned_from_it():
    """A frame indexed before its landmarks had leaves put their features in the nearest old words; Γ
    carries the share that re-quantising moves to the new words (merges alone carry none of it)."""
    merges_new, merges_old = _first_visit_overlap(gamma_transitions=False)
    moved_new, moved_old = _first_visit_overlap(gamma_transitions=True)
    assert merges_new < 0.05 and merges_old > 0.99
    assert moved_new > 0.9
    # The cost: Γ is one matrix for every bag, so the old area's frames, which share the old words the
    # new features fell into, lose part of their mass with them (here half the frames are new-area).
    assert moved_old > 0.45
    assert (moved_new + moved_old) / 2 > (merges_new + merges_old) / 2 + 0.2


def test_leaf_match_rule_judges_a_feature_against_its_nearest_leaf(world):
    """A broad word (25 Gaussians' landmarks) matches a feature between its leaves; the leaf rule does not.

    Ground truth: re-observations of the learned landmarks (their track means plus fresh noise of
    the generating std) pass the leaf rule at about the 16-axis 3-sigma rate; points halfway
    between two Gaussians' centres lie far from every leaf and fail it.
    """
    rng, centres, tracks, _, vocab = world
    leaf = build_vocabulary(VocabularyConfig(match_reference="leaf"), "sift", seed=0).add_tracks(tracks)
    np.testing.assert_array_equal(leaf.leaf_word_, vocab.leaf_word_)  # the rule changes no word
    landmarks = np.stack([t.descriptors.mean(axis=0) for t in tracks[:300]])
    again = (landmarks + rng.normal(0, 3.0, landmarks.shape)).astype(np.float32)
    words, matched = leaf.quantize(again, return_matched=True)
    np.testing.assert_array_equal(words, vocab.quantize(again))
    assert matched.mean() >= 0.85
    between = ((centres[:-1] + centres[1:]) / 2 + rng.normal(0, 3.0, (len(centres) - 1, DIM))).astype(np.float32)
    assert leaf.quantize(between, return_matched=True)[1].mean() <= 0.1


def test_update_helpers_equal_their_reference_forms():
    from keyplaces.vocab.clusters import ClusterStats, GrowingStats
    from keyplaces.vocab.merging import smallest_per_row
    from keyplaces.vocab.online import canonical_order

    rng = np.random.default_rng(5)
    means = rng.integers(0, 3, (400, 64)) / 2.0  # many ties, as ORB bit frequencies
    means[:, :8] = rng.integers(0, 2, (400, 8))
    n = rng.integers(1, 4, 400)
    np.testing.assert_array_equal(canonical_order(means, n),
                                  np.lexsort([n] + [means[:, d] for d in range(63, -1, -1)]))
    values = rng.normal(size=(50, 5000)).astype(np.float32)
    values[:, ::7] = np.round(values[:, ::7], 1)  # ties broken by column
    values[:, 3] = -0.0
    expected = np.array([np.lexsort((np.arange(5000), row))[:8] for row in values])
    np.testing.assert_array_equal(smallest_per_row(values, 8), expected)
    store = GrowingStats(ClusterStats.empty(3))
    reference = ClusterStats.empty(3)
    for step in range(6):
        keep = rng.random(len(reference)) > 0.2
        batch = ClusterStats(rng.integers(1, 9, 7), rng.normal(size=(7, 3)), rng.random((7, 3)))
        reference, grown = reference.take_concat(keep, batch), store.keep_and_append(keep, batch)
        for a, b in zip((reference.n, reference.mean, reference.m2), (grown.n, grown.mean, grown.m2)):
            np.testing.assert_array_equal(a, b)
        assert store.nbytes() == reference.nbytes()  # the rows in use, not the reserved capacity


def test_leaf_store_moves_rows_in_small_steps_like_a_fresh_copy(monkeypatch):
    from keyplaces.vocab.clusters import ClusterStats, GrowingStats

    monkeypatch.setattr(GrowingStats, "MOVE_ROWS", 3)  # runs of kept rows longer than a step
    rng = np.random.default_rng(6)
    store = GrowingStats(ClusterStats.empty(4))
    reference = ClusterStats.empty(4)
    for step in range(12):
        keep = rng.random(len(reference)) > [0.02, 0.3][step % 2]
        batch = ClusterStats(rng.integers(1, 9, 40), rng.normal(size=(40, 4)), rng.random((40, 4)))
        reference, grown = reference.take_concat(keep, batch), store.keep_and_append(keep, batch)
        for a, b in zip((reference.n, reference.mean, reference.m2), (grown.n, grown.mean, grown.m2)):
            np.testing.assert_array_equal(a, b)


def test_cluster_stats_from_groups_equal_each_group_summed_alone():
    from keyplaces.vocab.clusters import ClusterStats

    rng = np.random.default_rng(7)
    groups = [rng.normal(0, 30, (length, 6)).astype(np.float32) for length in rng.integers(1, 30, 200)]
    stats = ClusterStats.from_groups(groups)
    for group, n, mean, m2 in zip(groups, stats.n, stats.mean, stats.m2):
        assert n == len(group)
        np.testing.assert_array_equal(mean, group.mean(axis=0, dtype=np.float64))
        np.testing.assert_array_equal(m2, ((group - mean) ** 2).sum(axis=0))
    with pytest.raises(ValueError, match="group 1 has no vectors"):
        ClusterStats.from_groups([groups[0], np.zeros((0, 6), np.float32)])

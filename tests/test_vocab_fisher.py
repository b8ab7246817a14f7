"""Fisher's criterion: the incremental traces equal the batch formulas; merging only raises Q."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from keyplaces.vocab.clusters import ClusterStats, group_stats, merge_pair
from keyplaces.vocab.fisher import FisherCriterion, batch_scatter, fisher_q, ward_cost
from keyplaces.vocab.merging import agglomerate
from keyplaces.vocab.projection import Projection

DIM = 5


def raw_scatter(groups):
    """B and W straight from the data points (no sufficient statistics)."""
    points = np.concatenate(groups)
    centroid = points.mean(axis=0)
    between = sum(len(g) * ((g.mean(axis=0) - centroid) ** 2).sum() for g in groups)
    within = sum(((g - g.mean(axis=0)) ** 2).sum() for g in groups)
    return between, within


def random_group(rng):
    return rng.normal(rng.normal(0, 5, DIM), rng.uniform(0.1, 2), (rng.integers(1, 8), DIM))


operations = st.lists(st.tuples(st.sampled_from(["add", "merge", "prune"]), st.integers(0, 10**6)), max_size=40)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), ops=operations)
def test_incremental_traces_equal_batch_after_any_operations(seed, ops):
    rng = np.random.default_rng(seed)
    groups = [random_group(rng) for _ in range(3)]
    criterion = FisherCriterion(DIM)
    stats = ClusterStats.from_groups(groups)
    criterion.add(stats.n, stats.mean, stats.m2.sum(axis=1))
    for op, pick in ops:
        if op == "add":
            group = random_group(rng)
            one = ClusterStats.from_groups([group])
            criterion.add(one.n, one.mean, one.m2.sum(axis=1))
            groups.append(group)
        elif op == "merge" and len(groups) >= 2:
            a = pick % len(groups)
            b = (a + 1 + (pick // len(groups)) % (len(groups) - 1)) % len(groups)
            ga, gb = groups[a], groups[b]
            criterion.merge(float(ward_cost(len(ga), ga.mean(axis=0), len(gb), gb.mean(axis=0))))
            groups = [g for i, g in enumerate(groups) if i not in (a, b)] + [np.concatenate([ga, gb])]
        elif op == "prune" and len(groups) >= 2:
            k = pick % len(groups)
            g = groups.pop(k)
            criterion.remove(len(g), g.mean(axis=0), ((g - g.mean(axis=0)) ** 2).sum())
    between, within = raw_scatter(groups)
    scale = max(1.0, between + within)
    assert abs(criterion.between_ - between) <= 1e-6 * scale
    assert abs(criterion.within_ - within) <= 1e-6 * scale
    assert criterion.n_clusters_ == len(groups)
    assert criterion.n_total_ == sum(len(g) for g in groups)
    np.testing.assert_allclose(criterion.centroid_, np.concatenate(groups).mean(axis=0), atol=1e-9)


def test_merge_pair_and_group_stats_are_exact():
    rng = np.random.default_rng(1)
    a, b, c = (rng.normal(size=(n, DIM)) for n in (3, 6, 1))
    stats = ClusterStats.from_groups([a, b, c])
    n, mean, m2 = merge_pair(stats.n[0], stats.mean[0], stats.m2[0], stats.n[1], stats.mean[1], stats.m2[1])
    ab = np.concatenate([a, b])
    assert n == 9
    np.testing.assert_allclose(mean, ab.mean(axis=0))
    np.testing.assert_allclose(m2, ((ab - ab.mean(axis=0)) ** 2).sum(axis=0))
    grouped = group_stats(stats, np.array([0, 0, 1]), 2)
    np.testing.assert_allclose(grouped.m2[0], m2)
    np.testing.assert_allclose(grouped.variance()[0], ab.var(axis=0, ddof=1))


class RecordingCriterion(FisherCriterion):
    def merge(self, cost):
        super().merge(cost)
        self.history.append(self.q)
        return self


def test_q_never_decreases_over_accepted_merges_and_matches_batch():
    rng = np.random.default_rng(2)
    centres = rng.normal(0, 6, (6, DIM))
    groups = [rng.normal(centres[rng.integers(6)], 1.0, (rng.integers(2, 6), DIM)) for _ in range(150)]
    stats = ClusterStats.from_groups(groups)
    criterion = RecordingCriterion(DIM)
    criterion.history = []
    criterion.add(stats.n, stats.mean, stats.m2.sum(axis=1))
    q_start = criterion.q
    merged, parent = agglomerate(stats, criterion, Projection.fit(stats.mean, 0, 100, 0), n_neighbours=6)
    qs = [q_start] + criterion.history
    assert len(qs) > 100
    assert np.all(np.diff(qs) > 0)
    roots = np.flatnonzero(parent == np.arange(len(parent)))
    words = group_stats(stats, np.searchsorted(roots, parent), len(roots))
    between, within = batch_scatter(words.n, words.mean, words.m2)
    assert fisher_q(between, within, stats.n.sum(), len(roots)) == pytest.approx(criterion.q, rel=1e-9)
    np.testing.assert_allclose(merged.mean[roots], words.mean, atol=1e-9)


def test_q_edge_cases():
    assert fisher_q(5.0, 1.0, 10, 1) == 0.0
    assert fisher_q(5.0, 0.0, 10, 2) == float("inf")
    assert fisher_q(4.0, 2.0, 10, 2) == pytest.approx((4.0 / 1) / (2.0 / 8))


def test_local_q_grows_on_every_accepted_merge_and_local_scatter_is_exact():
    from keyplaces.vocab.merging import candidate_pairs, local_scatter, nearest_words

    rng = np.random.default_rng(4)
    centres = rng.normal(0, 6, (5, DIM))
    groups = [rng.normal(centres[rng.integers(5)], 1.0, (rng.integers(2, 6), DIM)) for _ in range(120)]
    stats = ClusterStats.from_groups(groups)
    nearest = nearest_words(stats.mean, 4)
    pairs = candidate_pairs(nearest)
    local = local_scatter(pairs, nearest, stats.n, stats.mean, stats.m2.sum(axis=1))
    for p in rng.choice(len(pairs), 20, replace=False):
        members = np.union1d(nearest[pairs[p, 0]], nearest[pairs[p, 1]])
        between, within = raw_scatter([groups[k] for k in members])
        assert local.between[p] == pytest.approx(between, rel=1e-9)
        assert local.within[p] == pytest.approx(within, rel=1e-9)
        assert local.n_clusters[p] == len(members)
    seen = []
    criterion = FisherCriterion(DIM)
    criterion.add(stats.n, stats.mean, stats.m2.sum(axis=1))
    _, parent = agglomerate(stats, criterion, lambda x: x, n_neighbours=6,
                                 on_merge=lambda a, b, before, after: seen.append((before, after)))
    assert len(seen) > 50
    assert all(after > before for before, after in seen)
    roots = np.flatnonzero(parent == np.arange(len(parent)))
    words = group_stats(stats, np.searchsorted(roots, parent), len(roots))
    between, within = batch_scatter(words.n, words.mean, words.m2)
    assert criterion.between_ == pytest.approx(between, rel=1e-9)
    assert criterion.within_ == pytest.approx(within, rel=1e-9)


def sequential_greedy(first, second, accepted):
    """The reference: walk the pairs in order, take an accepted pair when both its ends are free."""
    free = {}
    taken = []
    for i, (a, b) in enumerate(zip(first, second)):
        if accepted[i] and free.get(a, True) and free.get(b, True):
            free[a] = free[b] = False
            taken.append(i)
    return np.array(taken, dtype=np.int64)


@pytest.mark.parametrize("seed", range(6))
def test_lazy_greedy_matching_equals_the_sequential_walk_and_asks_each_pair_once(seed):
    from keyplaces.vocab.merging import greedy_matching, lazy_greedy_matching

    rng = np.random.default_rng(seed)
    n_vertices = int(rng.integers(5, 300))
    n_pairs = int(rng.integers(1, 6 * n_vertices))
    first = rng.integers(0, n_vertices - 1, n_pairs)
    second = first + rng.integers(1, n_vertices - first)  # first < second, ends shared by many pairs
    accepted = rng.random(n_pairs) < [0.2, 0.5, 0.9, 0.97, 1.0, 0.0][seed]
    np.testing.assert_array_equal(greedy_matching(first, second, n_vertices),
                                  sequential_greedy(first, second, np.ones(n_pairs, bool)))
    asked = []

    def accepts(positions):
        asked.extend(positions.tolist())
        return accepted[positions]

    taken = lazy_greedy_matching(first, second, n_vertices, accepts)
    np.testing.assert_array_equal(taken, sequential_greedy(first, second, accepted))
    assert len(asked) == len(set(asked))
    assert set(taken.tolist()) <= set(asked)

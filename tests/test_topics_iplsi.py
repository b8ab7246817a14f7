"""IpLSI and batch pLSI against planted topic models."""

import numpy as np
import pytest
import scipy.sparse as sp
from keyplaces.topics import (
    PLSI,
    IncrementalPLSI,
    TopicInputError,
    TopicsConfig,
    make_topic_model,
)
from keyplaces.topics.metrics import match_topics, topic_identity_stability
from keyplaces.topics.planted import planted_corpus, planted_place_stream
from keyplaces.topics.plsi import random_start

from keyplaces.core.types import VocabularyUpdate


@pytest.fixture(scope="module")
def stream():
    return planted_place_stream(n_places=5, frames_per_place=80, laps=3, n_topics=5, n_words=1500,
                                doc_length=150, seed=3)


def feed(model, X, batch=50):
    for start in range(0, X.shape[0], batch):
        model.partial_fit(X[start:start + batch])
    return model


def test_batch_plsi_recovers_planted_topics_and_em_is_monotone():
    corpus = planted_corpus(400, 1000, 6, doc_length=150, seed=1)
    model = PLSI(6, seed=0).fit(corpus.X)
    _, cosines = match_topics(corpus.p_w_z, model.p_w_z_)
    assert cosines.mean() >= 0.9
    history = np.array(model.log_likelihood_)
    assert np.all(np.diff(history) >= -1e-9 * np.abs(history[1:]))
    assert np.allclose(model.p_z_d_.sum(axis=1), 1.0) and np.allclose(model.p_w_z_.sum(axis=0), 1.0)


def test_iplsi_sliding_recovers_topics_with_stable_identities(stream):
    model = IncrementalPLSI(5, window=300, fold_in=50, seed=0)
    identity, cosine = [], []
    previous = None
    for start in range(0, stream.X.shape[0], 50):
        model.partial_fit(stream.X[start:start + 50])
        if model.is_fitted and previous is not None and model.updates_[-1]["kind"] == "fold_in":
            same, cos = topic_identity_stability(previous, model.p_w_z_)
            identity.append(same)
            cosine.append(cos)
        if model.is_fitted:
            previous = model.p_w_z_.copy()
    assert len(identity) == (stream.X.shape[0] - 300) // 50
    assert np.mean(identity) >= 0.95 and min(identity) >= 0.8
    assert np.mean(cosine) >= 0.95
    assert model.p_z_d_.shape == (300, 5)
    np.testing.assert_array_equal(model.doc_ids_, np.arange(stream.X.shape[0] - 300, stream.X.shape[0]))
    _, cosines = match_topics(stream.p_w_z, model.p_w_z_)
    assert cosines.mean() >= 0.9
    for update in model.updates_:
        history = np.array(update["em_history"])
        assert np.all(np.diff(history) >= -1e-9 * np.abs(history[1:])), update
    assert all(u["n_removed"] == 50 for u in model.updates_[1:])


def test_batch_and_incremental_agree_on_a_window_that_never_slides():
    # Unordered documents: every topic is present in the initial batch. (On an ordered stream whose
    # initial batch has not seen every theme yet, IpLSI cannot invent the missing topics later.)
    X = planted_corpus(400, 1500, 5, doc_length=150, seed=3).X
    incremental = IncrementalPLSI(5, window=400, fold_in=50, initial_size=200, window_max_iter=100,
                                  window_tol=1e-7, seed=0)
    feed(incremental, X)
    assert incremental.p_z_d_.shape[0] == 400 and all(u["n_removed"] == 0 for u in incremental.updates_)
    batch = PLSI(5, max_iter=300, tol=1e-7, seed=0).fit(X)
    assignment, cosines = match_topics(batch.p_w_z_, incremental.p_w_z_)
    assert cosines.mean() >= 0.97
    assert np.abs(batch.p_z_d_ - incremental.p_z_d_[:, assignment]).mean() <= 0.03
    ll_batch = batch.score(X)
    ll_incremental = incremental.log_likelihood_[-1]
    assert abs(ll_batch - ll_incremental) <= 2e-3 * abs(ll_batch)


def test_transform_folds_in_documents_without_changing_the_model(stream):
    model = feed(IncrementalPLSI(5, window=300, fold_in=50, seed=0), stream.X[:400])
    phi = model.p_w_z_.copy()
    theta = model.transform(stream.X[400:450, :1000])  # an older, narrower vocabulary is fine
    assert theta.shape == (50, 5) and np.allclose(theta.sum(axis=1), 1.0)
    np.testing.assert_array_equal(model.p_w_z_, phi)
    # the folded-in mixtures of the window's own documents are close to the fitted ones
    assert np.abs(model.transform(model.X_[-50:]) - model.p_z_d_[-50:]).mean() <= 0.05


def test_result_does_not_depend_on_how_documents_are_batched(stream):
    X = stream.X[:450]
    one_by_one = IncrementalPLSI(5, window=300, fold_in=50, seed=4)
    for d in range(X.shape[0]):
        one_by_one.partial_fit(X[d], doc_ids=[d])
    in_chunks = feed(IncrementalPLSI(5, window=300, fold_in=50, seed=4), X, batch=137)
    np.testing.assert_allclose(one_by_one.p_z_d_, in_chunks.p_z_d_, atol=1e-12)
    np.testing.assert_array_equal(one_by_one.doc_ids_, in_chunks.doc_ids_)


def _merge_words_update(n_words, a, b, version=1):
    """Γ merging word b into word a, every later word shifting down by one."""
    new_id = np.arange(n_words)
    new_id[b] = a
    new_id[b + 1:] -= 1
    gamma = sp.csr_matrix((np.ones(n_words), (new_id, np.arange(n_words))), shape=(n_words - 1, n_words))
    return VocabularyUpdate(version=version, gamma=gamma, n_words_old=n_words, n_words_new=n_words - 1)


def test_merging_two_words_combines_their_rows_and_keeps_the_model_consistent(stream):
    n_words = stream.X.shape[1]
    model = feed(IncrementalPLSI(5, window=300, fold_in=50, seed=0), stream.X[:350])
    a, b = 3, 10
    before_phi, before_X = model.p_w_z_.copy(), model.X_.copy()
    update = _merge_words_update(n_words, a, b)
    model.remap_words(update)
    assert model.p_w_z_.shape == (n_words - 1, 5) and model.n_words_ == n_words - 1
    np.testing.assert_allclose(model.p_w_z_[a], before_phi[a] + before_phi[b], rtol=1e-12)
    np.testing.assert_allclose(model.p_w_z_[b:], before_phi[b + 1:], rtol=1e-12)
    np.testing.assert_allclose(model.p_w_z_.sum(axis=0), 1.0)
    np.testing.assert_allclose(model.X_.toarray(), (before_X @ update.gamma.T).toarray())
    # The stream continues in the new vocabulary.
    feed(model, (stream.X[350:] @ update.gamma.T).tocsr())
    merged_truth = update.gamma @ stream.p_w_z
    _, cosines = match_topics(merged_truth, model.p_w_z_)
    assert cosines.mean() >= 0.9
    assert np.all(np.isfinite(model.p_z_d_))


# float32 products sum a document's words in another order once the ids are permuted: equal up to
# float32 rounding (measured 1e-7 on p(z|d)); float64 products agree to 1e-16.
@pytest.mark.parametrize("precision, atol", [("float64", 1e-8), ("float32", 1e-6)])
def test_permuting_word_ids_changes_nothing_but_the_ids(stream, precision, atol):
    n_words = stream.X.shape[1]
    permutation = np.random.default_rng(0).permutation(n_words)
    gamma = sp.csr_matrix((np.ones(n_words), (permutation, np.arange(n_words))), shape=(n_words, n_words))
    update = VocabularyUpdate(version=1, gamma=gamma, n_words_old=n_words, n_words_new=n_words)
    plain = feed(IncrementalPLSI(5, window=300, fold_in=50, precision=precision, seed=0), stream.X)
    remapped = feed(IncrementalPLSI(5, window=300, fold_in=50, precision=precision, seed=0), stream.X[:350])
    remapped.remap_words(update)
    feed(remapped, (stream.X[350:] @ gamma.T).tocsr())
    np.testing.assert_allclose(remapped.p_z_d_, plain.p_z_d_, atol=atol)
    np.testing.assert_allclose(remapped.p_w_z_[permutation], plain.p_w_z_, atol=atol)


def test_growing_vocabulary_adds_new_words_in_step_3():
    corpus = planted_corpus(300, 600, 4, doc_length=120, seed=5)
    X = corpus.X.tolil()
    X[:200, 500:] = 0  # words 500.. first appear in the fold-ins
    X = X.tocsr()
    model = IncrementalPLSI(4, window=300, fold_in=50, initial_size=200, seed=0)
    model.partial_fit(X[:200, :500])
    assert model.p_w_z_.shape == (500, 4)
    feed(model, X[200:])
    assert model.p_w_z_.shape == (600, 4)
    seen_later = np.flatnonzero((X[200:].getnnz(axis=0) > 0) & (X[:200].getnnz(axis=0) == 0))
    assert sum(u["n_new_words"] for u in model.updates_[1:]) == seen_later.size > 50
    assert np.all(model.p_w_z_[seen_later].sum(axis=1) > 0)
    _, cosines = match_topics(corpus.p_w_z, model.p_w_z_)
    assert cosines.mean() >= 0.9


def test_empty_documents_keep_a_uniform_mixture_and_spoil_nothing(stream):
    X = stream.X[:400].tolil()
    X[[5, 6, 320]] = 0
    model = feed(IncrementalPLSI(5, window=300, fold_in=50, seed=0), X.tocsr())
    rows = np.searchsorted(model.doc_ids_, [320])
    np.testing.assert_allclose(model.p_z_d_[rows], 0.2)
    assert np.all(np.isfinite(model.p_z_d_)) and np.allclose(model.p_z_d_.sum(axis=1), 1.0)
    assert model.updates_[0]["n_empty_docs"] == 2


def test_a_sequence_shorter_than_one_fold_in_is_fitted_on_flush(stream):
    model = IncrementalPLSI(5, window=500, fold_in=50, seed=0)
    model.partial_fit(stream.X[:20])
    assert not model.is_fitted and model.n_pending == 20
    model.flush()
    assert model.p_z_d_.shape == (20, 5) and model.updates_[0]["kind"] == "initial"
    assert np.all(np.isfinite(model.p_w_z_))
    model.flush()  # nothing pending: no-op
    assert len(model.updates_) == 1


def test_all_empty_documents_do_not_crash():
    model = IncrementalPLSI(3, window=10, fold_in=5, seed=0)
    model.partial_fit(sp.csr_matrix((10, 4)))
    model.partial_fit(sp.csr_matrix((5, 4)))
    np.testing.assert_allclose(model.p_z_d_, 1 / 3)


def test_bad_input_is_named():
    model = IncrementalPLSI(3)
    with pytest.raises(TopicInputError, match="non-negative"):
        model.partial_fit(np.array([[1.0, -2.0]]))
    with pytest.raises(TopicInputError, match="doc_ids"):
        model.partial_fit(np.ones((3, 4)), doc_ids=[1, 2])
    with pytest.raises(TopicInputError, match="2-D"):
        model.partial_fit(np.ones(4))
    bad = VocabularyUpdate(version=2, gamma=sp.eye(3, 5, format="csr"), n_words_old=4, n_words_new=3)
    with pytest.raises(TopicInputError, match="gamma has shape"):
        model.remap_words(bad)


def test_config_builds_the_model_and_rejects_a_fold_in_wider_than_the_window():
    model = make_topic_model(TopicsConfig(n_topics=7, window=200, fold_in=20), run_seed=9)
    assert (model.n_topics, model.window, model.fold_in, model.seed) == (7, 200, 20, 9)
    with pytest.raises(ValueError, match="fold_in"):
        TopicsConfig(window=10, fold_in=20)


def _dense_expected_counts(X, theta, phi):
    """Reference E-step through the explicit (n_docs, n_words, K) posterior (small inputs only)."""
    joint = theta[:, None, :] * phi[None, :, :]
    posterior = joint / joint.sum(axis=2, keepdims=True)
    weighted = X.toarray()[:, :, None] * posterior
    mask = X.toarray() > 0
    return weighted.sum(axis=1), weighted.sum(axis=0), float((X.toarray()[mask] * np.log(joint.sum(axis=2)[mask])).sum())


def test_sparse_e_step_kernels_match_the_explicit_posterior():
    from keyplaces.topics.em import SparseCounts, e_step

    corpus = planted_corpus(60, 300, 4, doc_length=80, seed=2)
    rng = np.random.default_rng(0)
    theta, phi = rng.dirichlet(np.ones(4), size=60), rng.dirichlet(np.ones(300), size=4).T
    n_dz, n_wz, ll = _dense_expected_counts(corpus.X, theta, phi)
    for dtype, rtol in ((np.float64, 1e-10), (np.float32, 2e-5)):
        got = e_step(SparseCounts(corpus.X, dtype), theta, phi)
        np.testing.assert_allclose(got.n_dz, n_dz, rtol=rtol)
        np.testing.assert_allclose(got.n_wz, n_wz, rtol=rtol, atol=1e-14)
        assert got.log_likelihood == pytest.approx(ll, rel=rtol / 10)
        # f / q per entry, in CSR order
        q = np.einsum("ij,ij->i", theta[np.repeat(np.arange(60), np.diff(corpus.X.indptr))], phi[corpus.X.indices])
        np.testing.assert_allclose(got.entry_ratios(), corpus.X.data / q, rtol=rtol)
    # a zero weight leaves its entry out: the same as deleting it from the matrix
    weights = corpus.X.data.copy()
    weights[::3] = 0.0
    dropped = corpus.X.copy()
    dropped.data = weights.copy()
    dropped.eliminate_zeros()
    with_weights = e_step(corpus.X, theta, phi, weights=weights)
    reference = e_step(dropped, theta, phi)
    np.testing.assert_allclose(with_weights.n_dz, reference.n_dz, rtol=1e-12)
    np.testing.assert_allclose(with_weights.n_wz, reference.n_wz, rtol=1e-12, atol=1e-300)


def test_a_slid_window_carries_its_by_word_order_from_the_last_window():
    """The window's entries word by word, merged from the last window's less its first rows plus
    the new batch (with new words), equal the transposed stacked matrix's."""
    from keyplaces.topics.em import SparseCounts

    X = planted_corpus(80, 300, 4, doc_length=60, seed=3).X
    old, batch = X[:60, :250], X[60:]
    for n_removed in (0, 1, 17):
        for dtype in (np.float64, np.float32):
            merged = SparseCounts(old, dtype).stacked_by_word(n_removed, SparseCounts(batch, dtype), 300)
            transposed = SparseCounts(sp.vstack([sp.hstack([old[n_removed:], sp.csr_matrix((60 - n_removed, 50))]),
                                                 batch], format="csr"), dtype).by_word
            for got, want in zip(merged, transposed):
                np.testing.assert_array_equal(got, want)
                assert got.dtype == want.dtype


def test_parameters_never_go_subnormal():
    X = planted_place_stream(n_places=10, frames_per_place=30, laps=1, n_topics=10, n_words=800,
                             doc_length=100, seed=1).X
    model = IncrementalPLSI(10, window=200, fold_in=50, seed=0)
    model.partial_fit(X)
    for values in (model.p_w_z_, model.p_z_d_):
        assert not np.any((values > 0) & (values < np.finfo(np.float64).tiny))
    np.testing.assert_allclose(model.p_w_z_.sum(axis=0), 1.0, rtol=1e-12)


def test_step_4_old_block_from_the_kept_e_step_equals_its_staying_documents_share(stream):
    # Step 4 takes the old docs x old words posteriors from the previous update's last window
    # E-step: its word counts less the leaving documents' must equal the staying documents' own,
    # also after a vocabulary remap (here a permutation, carried by Γ).
    from keyplaces.topics.em import word_counts

    model = feed(IncrementalPLSI(5, window=300, fold_in=50, seed=0), stream.X[:350])
    kept = model._last_window_e_step
    staying = word_counts(kept.X, kept.expected, 50)
    old_words = np.asarray(kept.X[50:].getnnz(axis=0)).ravel() > 0
    n_dz, n_wz = model._kept_old_block(kept, 50, old_words)
    np.testing.assert_allclose(n_wz, staying, rtol=1e-5, atol=1e-6 * staying.max())
    np.testing.assert_array_equal(n_dz, kept.expected.n_dz[50:])
    n_words = stream.X.shape[1]
    permutation = np.random.default_rng(1).permutation(n_words)
    gamma = sp.csr_matrix((np.ones(n_words), (permutation, np.arange(n_words))), shape=(n_words, n_words))
    model.remap_words(VocabularyUpdate(version=1, gamma=gamma, n_words_old=n_words, n_words_new=n_words))
    _, n_wz_remapped = model._kept_old_block(model._last_window_e_step, 50, old_words[np.argsort(permutation)])
    np.testing.assert_allclose(n_wz_remapped[permutation], n_wz, rtol=1e-12, atol=1e-300)


@pytest.mark.parametrize("remap", [False, True])
def test_saved_and_reloaded_model_continues_bit_for_bit(stream, tmp_path, remap):
    # The state holds step 4's kept E-step, including the vocabulary remap composed since it ran
    # (the case a map file resumed between a vocabulary update and the next fold-in hits).
    from keyplaces.core.state import read_state, write_state
    from keyplaces.topics.persistence import restore_topic_model, topic_model_state_arrays

    n_words = stream.X.shape[1]
    update = _merge_words_update(n_words, 3, 10)
    later = (stream.X[350:] @ update.gamma.T).tocsr() if remap else stream.X[350:]
    uninterrupted = feed(IncrementalPLSI(5, window=300, fold_in=50, seed=0), stream.X[:350])
    if remap:
        uninterrupted.remap_words(update)
    arrays, meta = topic_model_state_arrays(uninterrupted)
    # the E-step's own counts are saved only once a remap makes them differ from the window's
    assert any(name.startswith("kept_X") for name in arrays) == remap
    path = write_state(tmp_path / "topics.npz", {"topics": meta}, arrays)
    header, saved = read_state(path)
    resumed = restore_topic_model(IncrementalPLSI(5, window=300, fold_in=50, seed=0), saved, header["topics"])
    assert (resumed._last_window_e_step.gamma is not None) == remap
    feed(uninterrupted, later)
    feed(resumed, later)
    np.testing.assert_array_equal(resumed.p_z_d_, uninterrupted.p_z_d_)
    np.testing.assert_array_equal(resumed.p_w_z_, uninterrupted.p_w_z_)
    assert resumed.log_likelihood_ == uninterrupted.log_likelihood_


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_window_em_from_the_kept_blocks_never_decreases_the_log_likelihood(stream, precision):
    # Step 4 starts from the M-step of the kept blocks; each of its E-steps must then raise the
    # window's log-likelihood (15 iterations forced by a tolerance EM cannot meet). float32
    # products perturb each q(d,w) by ~1e-7 relative, hence the 1e-9 relative slack there.
    model = feed(IncrementalPLSI(5, window=300, fold_in=50, window_max_iter=15, window_tol=1e-15,
                                 precision=precision, over_relaxed=False, seed=0), stream.X)
    slack = 0.0 if precision == "float64" else 1e-9
    fold_ins = [u for u in model.updates_ if u["kind"] == "fold_in"]
    assert len(fold_ins) == (stream.X.shape[0] - 300) // 50
    for update in fold_ins:
        history = np.array(update["em_history"])
        assert history.size == 15
        assert np.all(np.diff(history) >= -slack * np.abs(history[1:])), update


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_over_relaxed_window_em_never_decreases_the_log_likelihood(stream, precision):
    # Kept steps only raise it; a turned-down one costs an E-step (15 E-steps forced; a plain step
    # found lower, float32 rounding at convergence, may end the run early).
    model = feed(IncrementalPLSI(5, window=300, fold_in=50, window_max_iter=15, window_tol=1e-15,
                                 precision=precision, over_relaxed=True, seed=0), stream.X)
    fold_ins = [u for u in model.updates_ if u["kind"] == "fold_in"]
    assert len(fold_ins) == (stream.X.shape[0] - 300) // 50
    for update in fold_ins:
        history = np.array(update["em_history"])
        assert 2 <= history.size <= update["window_e_steps"] <= 15
        assert update["window_e_steps"] == 15 or precision == "float32"
        assert np.all(np.diff(history) >= 0.0), update
    _, cosines = match_topics(stream.p_w_z, model.p_w_z_)
    assert cosines.mean() >= 0.9


def test_over_relaxed_em_is_monotone_and_gets_further_than_plain_em_in_as_many_e_steps():
    from keyplaces.topics import em

    X = planted_corpus(300, 1000, 6, doc_length=150, seed=5).X
    theta, phi = random_start(X, 6, np.random.default_rng(0))
    relaxed = em.run_em(X, theta, phi, 20, 1e-12, over_relaxed=True)
    plain = em.run_em(X, theta, phi, 20, 1e-12)
    reference = em.run_em(X, theta, phi, 300, 1e-12).history[-1]  # plain EM, near convergence
    start = em.normalise_rows(np.zeros((300, 6)))
    fold_in = em.run_em(X, start, relaxed.phi, 8, 1e-12, fix_phi=True, over_relaxed=True)
    plain_fold_in = em.run_em(X, start, relaxed.phi, 8, 1e-12, fix_phi=True)
    for run in (relaxed, fold_in):
        assert np.all(np.diff(run.history) >= 0.0)
    assert plain.n_e_steps == len(plain.history) == 20 and relaxed.n_e_steps == 20
    # the returned parameters are the plain M-step of the last kept E-step
    assert em.log_likelihood(X, relaxed.theta, relaxed.phi) >= relaxed.history[-1]
    # measured: 1,006 below the reference against plain EM's 3,466
    assert reference - relaxed.history[-1] <= 0.5 * (reference - plain.history[-1])
    assert fold_in.history[-1] > plain_fold_in.history[-1]


def test_a_turned_down_over_relaxed_step_falls_back_to_the_plain_em_step(monkeypatch):
    from keyplaces.topics import em

    X = planted_corpus(200, 800, 5, doc_length=120, seed=6).X
    theta, phi = random_start(X, 5, np.random.default_rng(1))
    monkeypatch.setattr(em, "_FIRST_THETA_STEP", 80.0)  # far too long a step: the likelihood falls
    monkeypatch.setattr(em, "_FIRST_PHI_STEP", 80.0)
    wild = em.run_em(X, theta, phi, 3, 1e-12, over_relaxed=True)
    # E-steps: the start, the turned-down step, the plain step from the start
    assert wild.n_e_steps == 3 and len(wild.history) == 2
    plain = em.run_em(X, theta, phi, 2, 1e-12)
    np.testing.assert_allclose(wild.history, plain.history, rtol=1e-13)
    np.testing.assert_allclose(wild.theta, plain.theta, rtol=1e-10, atol=1e-300)
    np.testing.assert_allclose(wild.phi, plain.phi, rtol=1e-10, atol=1e-300)


def test_e_step_of_words_no_topic_of_their_document_explains():
    """q(d, w) = 0 (the document's topics give the word no mass): those entries are floored, give
    finite counts and contribute none; float32 and float64 agree."""
    from keyplaces.topics.em import SparseCounts, _q_floor, e_step

    X = planted_corpus(60, 300, 4, doc_length=80, seed=2).X
    rng = np.random.default_rng(1)
    theta, phi = rng.dirichlet(np.ones(4), size=60), rng.dirichlet(np.ones(300), size=4).T
    theta[:20, 0] = 0.0  # documents 0-19 without topic 0 ...
    phi[:30, 1:] = 0.0  # ... and words 0-29 in topic 0 only
    theta /= theta.sum(axis=1, keepdims=True)
    phi /= phi.sum(axis=0)
    unexplained = np.asarray(X[:20, :30].sum(axis=1)).ravel()
    assert unexplained.sum() > 0
    expected_totals = np.asarray(X.sum(axis=1)).ravel()
    expected_totals[:20] -= unexplained
    for dtype, rtol in ((np.float64, 1e-12), (np.float32, 1e-5)):
        got, reference = e_step(SparseCounts(X, dtype), theta, phi), e_step(SparseCounts(X, np.float64), theta, phi)
        assert np.all(np.isfinite(got.n_dz)) and np.all(np.isfinite(got.n_wz))
        np.testing.assert_allclose(got.n_dz, reference.n_dz, rtol=rtol, atol=1e-12)
        np.testing.assert_allclose(got.n_wz, reference.n_wz, rtol=rtol, atol=1e-12)
        np.testing.assert_allclose(got.n_dz.sum(axis=1), expected_totals, rtol=rtol)
        q = np.einsum("ij,ij->i", theta[np.repeat(np.arange(60), np.diff(X.indptr))], phi[X.indices])
        floored = np.maximum(q, _q_floor(np.dtype(dtype)))  # an entry's floor is the precision's
        assert got.log_likelihood == pytest.approx(float(X.data @ np.log(floored)), rel=rtol)


def test_fold_in_with_phi_fixed_stops_each_document_at_the_em_optimum():
    """Over-relaxed fixed-phi EM (IpLSI's step 2) runs each document until its own log-likelihood
    settles: it reaches plain EM's fixed point (run 1,124 iterations to convergence) in far fewer
    E-steps. Measured: 133 E-steps and 3e-5 in float64, 28 and 7e-4 in float32, where rounding
    turns the plain step down first."""
    from keyplaces.topics import em

    corpus = planted_corpus(40, 400, 5, doc_length=150, seed=8)
    start = em.normalise_rows(np.zeros((40, 5)))
    reference = em.run_em(corpus.X, start, corpus.p_w_z, 3000, 1e-14, fix_phi=True)
    for dtype, atol in ((np.float64, 1e-4), (np.float32, 2e-3)):
        relaxed = em.run_em(em.SparseCounts(corpus.X, dtype), start, corpus.p_w_z, 200, 1e-10, fix_phi=True,
                            over_relaxed=True)
        assert relaxed.n_e_steps < 200 and len(relaxed.history) == relaxed.n_e_steps
        assert np.all(np.diff(relaxed.history) >= 0.0)
        np.testing.assert_allclose(relaxed.theta, reference.theta, atol=atol)
        assert relaxed.history[-1] == pytest.approx(reference.history[-1], abs=0.05)

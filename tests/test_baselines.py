"""The benchmark baselines: the static k-means vocabulary and scikit-learn's online LDA in place of
OVV and IpLSI, each run through MappingSystem on a tiny synthetic world."""

import numpy as np
import pytest
import scipy.sparse as sp
from sklearn.metrics import adjusted_rand_score

from keyplaces.core.errors import ConfigError, StateFileError
from keyplaces.core.types import VocabularyUpdate
from keyplaces.datasets import open_sequence
from keyplaces.mapping.config import load_config
from keyplaces.mapping.map_state import save_mapping_system
from keyplaces.mapping.system import build_mapping_system
from keyplaces.topics.lda import SlidingWindowLDA
from keyplaces.vocab import KMeansVocabulary, OnlineVocabulary

pytestmark = pytest.mark.slow  # a whole system run in the module's fixture

TINY_WORLD = {
    "dataset": {"format": "synthetic"},
    "synthetic": {"width": 160, "height": 120, "frames": 80},
    "topics": {"window": 40, "fold_in": 10},
}
TINY_KMEANS = {"kind": "kmeans", "kmeans_words": 200, "kmeans_training_frames": 20,
               "kmeans_training_width": 160, "kmeans_training_height": 120}


def run_tiny(overrides: dict):
    config = load_config(overrides=overrides)
    sequence = open_sequence("synthetic", "synthetic", config=config.synthetic)
    system = build_mapping_system(config, sequence.calibration)
    for frame in sequence:
        system.process(frame)
    system.finish()
    return system


@pytest.fixture(scope="module")
def kmeans_system():
    # A static vocabulary's topic mixtures are noisier frame to frame than OVV's: a wider Eps.
    return run_tiny({**TINY_WORLD, "vocabulary": TINY_KMEANS, "places": {"eps": 0.3}})


@pytest.fixture(scope="module")
def lda_system():
    return run_tiny({**TINY_WORLD, "topics": {**TINY_WORLD["topics"], "model": "lda"}})


def test_kmeans_vocabulary_runs_through_the_system(kmeans_system):
    system = kmeans_system
    assert isinstance(system.vocabulary, KMeansVocabulary)
    figures = system.figures()
    assert figures["vocabulary"]["words"] == 200
    assert figures["vocabulary"]["updates"] == [] and figures["vocabulary"]["version"] == 0
    assert figures["key_places"] >= 1
    assert system.topic_model.X_.shape[1] == 200
    frames = [r.keyplace.representative_id for r in system.keyplaces_]
    assert frames == sorted(frames) and all(0 <= f < 80 for f in frames)


def test_lda_topics_run_through_the_system(lda_system):
    system = lda_system
    model = system.topic_model
    assert isinstance(model, SlidingWindowLDA) and isinstance(system.vocabulary, OnlineVocabulary)
    assert system.figures()["key_places"] >= 1
    assert len(model.doc_ids_) == 40 and model.doc_ids_[-1] == 79 and model.window_start_ == 40
    assert model.X_.shape == (40, system.vocabulary.n_words)
    assert model.lda_.components_.shape == (model.n_topics, system.vocabulary.n_words)
    np.testing.assert_allclose(model.p_z_d_.sum(axis=1), 1.0, atol=1e-9)
    assert [u["kind"] for u in model.updates_] == ["initial"] + ["fold_in"] * 4


def test_a_map_of_a_baseline_is_refused_with_a_clear_error(lda_system, tmp_path):
    with pytest.raises(ConfigError, match="topics.model 'lda'"):
        save_mapping_system(lda_system, tmp_path / "map.kpmap")


def planted_two_topic_stream(n_docs: int, rng: np.random.Generator) -> tuple[sp.csr_matrix, np.ndarray]:
    """Documents alternating in blocks of 10 between two topics with disjoint words (0-9, 10-19)."""
    labels = (np.arange(n_docs) // 10) % 2
    rows = []
    for label in labels:
        row = np.zeros(20)
        row[label * 10:(label + 1) * 10] = rng.poisson(5.0, 10)
        rows.append(row)
    return sp.csr_matrix(np.array(rows)), labels


def test_lda_window_slides_and_separates_planted_topics():
    X, labels = planted_two_topic_stream(100, np.random.default_rng(0))
    model = SlidingWindowLDA(n_topics=2, window=40, fold_in=10, seed=0)
    for start in range(0, 100, 7):  # batching independent of the fold-in
        model.partial_fit(X[start:start + 7], np.arange(start, min(start + 7, 100)) + 1000)
    assert len(model.doc_ids_) == 40 and model.window_start_ == 60
    np.testing.assert_array_equal(model.doc_ids_, np.arange(1060, 1100))
    assert (model.X_ != X[60:]).nnz == 0
    assert [u["n_docs"] for u in model.updates_] == [40] + [10] * 6
    assert adjusted_rand_score(labels[60:], model.p_z_d_.argmax(axis=1)) == pytest.approx(1.0)


def test_lda_remaps_words_and_grows_its_vocabulary():
    X, _ = planted_two_topic_stream(50, np.random.default_rng(1))
    model = SlidingWindowLDA(n_topics=2, window=40, fold_in=10, seed=0)
    model.partial_fit(X)
    components = model.lda_.components_.copy()
    window = model.X_.toarray()
    # words 0 and 1 merge into new word 0; the others shift down by one; one new word (19) has no source
    gamma = sp.lil_matrix((20, 20))
    gamma[0, 0] = gamma[0, 1] = 1.0
    for old in range(2, 20):
        gamma[old - 1, old] = 1.0
    model.remap_words(VocabularyUpdate(1, gamma.tocsr(), 20, 20))
    merged = np.asarray(model.X_.toarray())
    np.testing.assert_allclose(merged[:, 0], window[:, 0] + window[:, 1])
    np.testing.assert_allclose(merged[:, 1:19], window[:, 2:20])
    assert np.all(merged[:, 19] == 0)
    np.testing.assert_allclose(model.lda_.components_[:, 0], components[:, 0] + components[:, 1])
    np.testing.assert_allclose(model.lda_.components_[:, 1:19], components[:, 2:20])
    np.testing.assert_allclose(model.lda_.components_[:, 19], model.lda_.topic_word_prior_)
    # documents indexed after the vocabulary grew to 25 words
    wider = sp.hstack([sp.csr_matrix(np.ones((10, 20))), sp.csr_matrix(np.ones((10, 5)))], format="csr")
    model.partial_fit(wider)
    assert model.X_.shape == (40, 25) and model.lda_.components_.shape == (2, 25)
    assert np.isfinite(model.p_z_d_).all()


def test_kmeans_vocabulary_quantises_identically_after_save_and_load(tmp_path):
    rng = np.random.default_rng(3)
    descriptors = rng.integers(0, 256, (600, 32), dtype=np.uint8)
    vocabulary = KMeansVocabulary(30, "orb", seed=2, n_init=1).fit(descriptors)
    path = vocabulary.save(tmp_path / "kmeans")
    loaded = KMeansVocabulary.load(path)
    probe = rng.integers(0, 256, (200, 32), dtype=np.uint8)
    np.testing.assert_array_equal(loaded.quantize(probe), vocabulary.quantize(probe))
    np.testing.assert_array_equal(loaded.quantize(descriptors), vocabulary.quantize(descriptors))
    assert loaded.n_words == 30 and loaded.descriptor_kind == "orb"
    bag, update = loaded.index_frame(probe)
    assert update is None and bag.shape == (1, 30) and bag.sum() == 200
    assert loaded.add_tracks([]) is loaded


def test_kmeans_vocabulary_file_errors(tmp_path):
    with pytest.raises(StateFileError, match="no such k-means vocabulary file"):
        KMeansVocabulary.load(tmp_path / "missing.npz")
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, something=np.zeros(3))
    with pytest.raises(StateFileError, match="not a k-means vocabulary file"):
        KMeansVocabulary.load(foreign)
    truncated = tmp_path / "truncated.npz"
    good = KMeansVocabulary(4, "orb", n_init=1).fit(np.random.default_rng(0).integers(0, 256, (50, 32), np.uint8))
    truncated.write_bytes(good.save(tmp_path / "good.npz").read_bytes()[:100])
    with pytest.raises(StateFileError, match=str(truncated)):
        KMeansVocabulary.load(truncated)


def test_kmeans_vocabulary_file_is_used_by_the_factory(tmp_path):
    from keyplaces.vocab import build_vocabulary
    from keyplaces.vocab.config import VocabularyConfig

    good = KMeansVocabulary(4, "orb", n_init=1).fit(np.random.default_rng(0).integers(0, 256, (50, 32), np.uint8))
    path = good.save(tmp_path / "v.npz")
    built = build_vocabulary(VocabularyConfig(kind="kmeans", kmeans_vocabulary_file=str(path)), "orb", 0)
    np.testing.assert_array_equal(built.centres_, good.centres_)
    with pytest.raises(ConfigError, match="sift"):
        build_vocabulary(VocabularyConfig(kind="kmeans", kmeans_vocabulary_file=str(path)), "sift", 0)

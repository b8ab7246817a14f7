"""keyplaces.vocab: the Online Visual Vocabulary (Murphy & Sibley III-A, after Nicosevici & Garcia).

`build_vocabulary(config, descriptor_kind, seed)` is the factory; `KMeansVocabulary` is the static
baseline used in benchmarks. Bag-of-words helpers live in `keyplaces.vocab.bow`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from keyplaces.core.errors import ConfigError
from keyplaces.vocab.config import VocabularyConfig
from keyplaces.vocab.descriptors import DescriptorError
from keyplaces.vocab.kmeans import KMeansVocabulary, train_kmeans_vocabulary
from keyplaces.vocab.online import OnlineVocabulary

__all__ = ["VocabularyConfig", "OnlineVocabulary", "KMeansVocabulary", "DescriptorError", "build_vocabulary"]


_BASELINE_OPTIONS = ("kind", "kmeans_words", "kmeans_training_world_seed", "kmeans_training_frames",
                     "kmeans_training_width", "kmeans_training_height", "kmeans_vocabulary_file")


def build_vocabulary(config: VocabularyConfig, descriptor_kind: str, seed: int,
                     training_descriptors: Callable[[], np.ndarray] | None = None):
    """The vocabulary of `config` for "orb" or "sift" descriptors: an empty OnlineVocabulary, or for
    kind "kmeans" a KMeansVocabulary read from `kmeans_vocabulary_file` or trained on the (N, D)
    descriptors `training_descriptors()` returns (the mapping system renders another synthetic world
    for them; called only when a k-means vocabulary is to be trained)."""
    if config.kind == "kmeans":
        return _build_kmeans_vocabulary(config, descriptor_kind, seed, training_descriptors)
    options = config.model_dump(exclude=set(_BASELINE_OPTIONS))
    min_std_orb = options.pop("min_std_orb")
    min_std_sift = options.pop("min_std_sift")
    min_std = min_std_orb if descriptor_kind == "orb" else min_std_sift
    return OnlineVocabulary(descriptor_kind, seed=seed, min_std=min_std, **options)


def _build_kmeans_vocabulary(config: VocabularyConfig, descriptor_kind: str, seed: int,
                             training_descriptors: Callable[[], np.ndarray] | None) -> KMeansVocabulary:
    if config.kmeans_vocabulary_file is not None:
        vocabulary = KMeansVocabulary.load(config.kmeans_vocabulary_file)
        if vocabulary.descriptor_kind != descriptor_kind:
            raise ConfigError(f"vocabulary.kmeans_vocabulary_file {config.kmeans_vocabulary_file}: a "
                              f"{vocabulary.descriptor_kind} vocabulary, but the front end gives {descriptor_kind}")
        return vocabulary
    if training_descriptors is None:
        raise ConfigError("vocabulary.kind kmeans without kmeans_vocabulary_file needs descriptors to train on")
    return train_kmeans_vocabulary(config.kmeans_words, training_descriptors(), descriptor_kind, seed)

"""Baseline: a static vocabulary learned offline by k-means (never the default).

The same quantise / bag-of-words / index_frame interface as `OnlineVocabulary`, so benchmarks can
swap them: `add_tracks` is accepted and ignored, `index_frame` never returns an update. Saved as
one `.npz` of plain arrays (a JSON header and the centres), read without pickle.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from sklearn.cluster import MiniBatchKMeans
from threadpoolctl import threadpool_limits

from keyplaces.core.errors import StateFileError
from keyplaces.core.state import read_npz_with_header
from keyplaces.vocab.bow import counts_vector
from keyplaces.vocab.descriptors import DescriptorError, check_kind, descriptor_vectors

_CHUNK = 4096
FORMAT_NAME = "keyplaces.vocab.KMeansVocabulary"
FORMAT_VERSION = 1

log = logging.getLogger(__name__)


class KMeansVocabulary:
    """n_words centres fitted by scikit-learn's MiniBatchKMeans on descriptor vectors (ORB as bits)."""

    def __init__(self, n_words: int, descriptor_kind: str, seed: int = 0, batch_size: int = 4096, n_init: int = 3):
        self.n_words_requested = n_words
        self.descriptor_kind = check_kind(descriptor_kind)
        self.seed = seed
        self.batch_size = batch_size
        self.n_init = n_init
        self.centres_: np.ndarray | None = None
        self.version = 0
        self.update_pending_ = False  # never: the vocabulary is static

    def fit(self, descriptors: np.ndarray) -> KMeansVocabulary:
        """Learn the centres from (N, D) training descriptors (N >= n_words)."""
        vectors = descriptor_vectors(descriptors, self.descriptor_kind, "training descriptors")
        if len(vectors) < self.n_words_requested:
            raise DescriptorError(
                f"training descriptors: {len(vectors)} rows cannot make {self.n_words_requested} words"
            )
        # One thread: the result is the same, and on a shared, loaded machine threads
        # contending for the cores made the fit about 20 times slower.
        with threadpool_limits(limits=1):
            model = MiniBatchKMeans(
                n_clusters=self.n_words_requested, batch_size=self.batch_size, n_init=self.n_init,
                random_state=self.seed).fit(vectors)
        self._set_centres(model.cluster_centers_)
        return self

    def _set_centres(self, centres: np.ndarray) -> None:
        self.centres_ = np.ascontiguousarray(centres, dtype=np.float32)
        self._centre_sqnorm = np.einsum("ij,ij->i", self.centres_, self.centres_)

    def add_tracks(self, tracks) -> KMeansVocabulary:
        """Accepted for OnlineVocabulary's interface and ignored: a static vocabulary learns nothing online."""
        return self

    @property
    def n_words(self) -> int:
        return 0 if self.centres_ is None else len(self.centres_)

    def quantize(self, descriptors: np.ndarray) -> np.ndarray:
        """(N,) int64 id of the nearest centre of each feature."""
        if self.centres_ is None:
            raise RuntimeError("KMeansVocabulary.quantize before fit")
        vectors = descriptor_vectors(descriptors, self.descriptor_kind)
        out = np.empty(len(vectors), np.int64)
        for start in range(0, len(vectors), _CHUNK):
            block = vectors[start : start + _CHUNK]
            out[start : start + _CHUNK] = np.argmin(self._centre_sqnorm - 2.0 * block @ self.centres_.T, axis=1)
        return out

    def bag_of_words(self, descriptors: np.ndarray) -> sp.csr_matrix:
        return counts_vector(self.quantize(descriptors), self.n_words)

    def index_frame(self, descriptors: np.ndarray):
        """Same contract as OnlineVocabulary.index_frame; a static vocabulary never updates."""
        return self.bag_of_words(descriptors), None

    def memory_bytes(self) -> int:
        return 0 if self.centres_ is None else int(self.centres_.nbytes + self._centre_sqnorm.nbytes)

    def save(self, path: str | Path) -> Path:
        """Write the centres to `path` (".npz" appended when missing); returns the path."""
        if self.centres_ is None:
            raise RuntimeError("KMeansVocabulary.save before fit")
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        header = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "descriptor_kind": self.descriptor_kind,
                  "seed": self.seed, "n_words_requested": self.n_words_requested}
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as handle:
            np.savez(handle, header=np.frombuffer(json.dumps(header).encode("utf-8"), dtype=np.uint8),
                     centres=self.centres_)
        return path

    @classmethod
    def load(cls, path: str | Path) -> KMeansVocabulary:
        """The vocabulary saved at `path`; StateFileError naming the file when it is missing, truncated or foreign."""
        path = Path(path)
        header, arrays = read_npz_with_header(path, "k-means vocabulary", FORMAT_NAME)
        if "centres" not in arrays:
            raise StateFileError(f"{path}: not a k-means vocabulary file (no centres)")
        centres = arrays["centres"]
        if header.get("format_version") != FORMAT_VERSION:
            raise StateFileError(f"{path}: k-means vocabulary format version {header.get('format_version')!r}, "
                                 f"this keyplaces reads {FORMAT_VERSION}")
        kind = header.get("descriptor_kind")
        dims = {"orb": 256, "sift": 128}.get(kind)
        if dims is None or centres.ndim != 2 or centres.shape[1] != dims or len(centres) == 0 \
                or not np.issubdtype(centres.dtype, np.floating) or not np.all(np.isfinite(centres)):
            raise StateFileError(f"{path}: centres of shape {centres.shape} dtype {centres.dtype} do not fit "
                                 f"descriptor kind {kind!r} (expected (n_words, {dims}) finite floats)")
        vocabulary = cls(int(header.get("n_words_requested", len(centres))), kind, seed=int(header.get("seed", 0)))
        vocabulary._set_centres(centres)
        return vocabulary


def train_kmeans_vocabulary(n_words: int, descriptors: np.ndarray, descriptor_kind: str,
                            seed: int = 0) -> KMeansVocabulary:
    """A KMeansVocabulary of n_words learned offline on (N, D) `descriptors`."""
    log.info("k-means vocabulary: %d words from %d descriptors", n_words, len(descriptors))
    # One k-means++ start: its cost (n_words x the init sample x the descriptor size) dominates the fit.
    return KMeansVocabulary(n_words, descriptor_kind, seed=seed, n_init=1).fit(descriptors)

"""Saving and loading an OnlineVocabulary without pickle.

One `.npz` archive (numpy's zip of plain arrays), read with allow_pickle=False, so a stranger's file
cannot run code. Its `header` entry is UTF-8 JSON bytes: format name, format version, the
vocabulary's parameters and counters. A truncated, foreign or newer file raises StateFileError
naming the file.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from keyplaces.core.errors import StateFileError
from keyplaces.core.state import read_npz_with_header
from keyplaces.vocab.clusters import ClusterStats
from keyplaces.vocab.descriptors import DESCRIPTOR_BYTES
from keyplaces.vocab.fisher import FisherCriterion
from keyplaces.vocab.online import PENDING_DTYPE, OnlineVocabulary
from keyplaces.vocab.projection import Projection

FORMAT_NAME = "keyplaces.vocab.OnlineVocabulary"
FORMAT_VERSION = 2  # 2: leaves' projected scatter (leaf_projected_m2)


def save_vocabulary(vocabulary, path: str | Path) -> Path:
    """Write the vocabulary to `path` (".npz" is appended by numpy when missing); returns the path.

    Gathered tracks are stored as they were given (uint8 ORB bytes, float32 SIFT vectors).
    """
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(vocabulary_npz_bytes(vocabulary))
    return path


def vocabulary_npz_bytes(vocabulary) -> bytes:
    """The bytes of the `.npz` file `save_vocabulary` writes (a map file embeds them)."""
    v = vocabulary
    criterion = v.criterion_
    header = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "params": v.params(),
        "version": v.version_,
        "frames_since_update": v.frames_since_update_,
        "criterion": {
            "n_total": criterion.n_total_,
            "n_clusters": criterion.n_clusters_,
            "between": criterion.between_,
            "within": criterion.within_,
        },
        "has_projection": v.projection_ is not None,
        "window": [list(pair) for pair in v._window],
    }
    pending_lengths = np.array([len(p) for p in v.pending_], dtype=np.int64)
    raw_dim = DESCRIPTOR_BYTES[v.descriptor_kind]
    pending = np.concatenate(v.pending_) if v.pending_ else np.zeros((0, raw_dim), PENDING_DTYPE[v.descriptor_kind])
    arrays = {
        "header": np.frombuffer(json.dumps(header).encode("utf-8"), dtype=np.uint8),
        "leaf_n": v.leaves_.n, "leaf_mean": v.leaves_.mean, "leaf_m2": v.leaves_.m2,
        "leaf_word": v.leaf_word_, "leaf_born": v.leaf_born_, "leaf_last_hit": v.leaf_last_hit_,
        "leaf_projected_m2": v.leaf_projected_m2_,
        "word_n": v.words_.n, "word_mean": v.words_.mean, "word_m2": v.words_.m2,
        "centroid": criterion.centroid_,
        "pending": pending, "pending_lengths": pending_lengths,
        "match_rate_history": v.match_rate_history,
        "word_hits": v.word_hits_,
    }
    if v.projection_ is not None:
        arrays["projection_mean"] = v.projection_.mean
        arrays["projection_components"] = v.projection_.components
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def _read(source: Path | bytes, path: Path | str) -> tuple[dict, dict]:
    header, arrays = read_npz_with_header(source, "keyplaces vocabulary", FORMAT_NAME, where=path)
    version = header.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise StateFileError(
            f"{path}: format version {version!r} is newer than this keyplaces reads ({FORMAT_VERSION})"
        )
    if version < FORMAT_VERSION:
        raise StateFileError(
            f"{path}: format version {version} is older than this keyplaces reads ({FORMAT_VERSION}): "
            "rebuild the vocabulary (version 1 lacks the leaves' projected scatter)"
        )
    return header, arrays


def load_vocabulary(source: str | Path | bytes, where: str | None = None):
    """Read a vocabulary written by save_vocabulary: a path, or the file's bytes (messages then name
    `where`, the file that holds them)."""
    if not isinstance(source, bytes):
        source = Path(source)
    path = where if where is not None else source
    header, arrays = _read(source, path)
    try:
        vocabulary = OnlineVocabulary(**header["params"])
        v = vocabulary
        v.version_ = int(header["version"])
        v.frames_since_update_ = int(header["frames_since_update"])
        v.leaves_ = ClusterStats(arrays["leaf_n"], arrays["leaf_mean"], arrays["leaf_m2"])
        v.leaf_word_ = arrays["leaf_word"]
        v.leaf_born_ = arrays["leaf_born"]
        v.leaf_last_hit_ = arrays["leaf_last_hit"].copy()
        v.words_ = ClusterStats(arrays["word_n"], arrays["word_mean"], arrays["word_m2"])
        criterion = FisherCriterion(v.dim)
        criterion.n_total_ = float(header["criterion"]["n_total"])
        criterion.n_clusters_ = int(header["criterion"]["n_clusters"])
        criterion.between_ = float(header["criterion"]["between"])
        criterion.within_ = float(header["criterion"]["within"])
        criterion.centroid_ = arrays["centroid"]
        v.criterion_ = criterion
        lengths = arrays["pending_lengths"]
        v.pending_ = list(np.split(arrays["pending"], np.cumsum(lengths)[:-1])) if len(lengths) else []
        v.match_rate_history_ = arrays["match_rate_history"].tolist()
        v.word_hits_ = arrays["word_hits"].astype(np.int64) if "word_hits" in arrays else np.zeros(v.n_words, np.int64)
        for pair in header["window"]:
            v._window.append(tuple(pair))
        if header["has_projection"]:
            v.projection_ = Projection(arrays["projection_mean"], arrays["projection_components"])
            v.leaf_projected_m2_ = arrays["leaf_projected_m2"]
        shapes_ok = (
            v.leaves_.mean.shape == (len(v.leaves_.n), v.dim)
            and v.leaves_.m2.shape == v.leaves_.mean.shape
            and len(v.leaf_word_) == len(v.leaves_.n)
            and (v.projection_ is None or v.leaf_projected_m2_.shape == (len(v.leaves_.n), v.projection_.dims))
            and v.words_.mean.shape == (len(v.words_.n), v.dim)
            and (len(v.leaf_word_) == 0 or (v.leaf_word_.min() >= 0 and v.leaf_word_.max() < len(v.words_.n)))
        )
        if not shapes_ok:
            raise StateFileError(f"{path}: vocabulary arrays have inconsistent shapes")
        if v.n_words > 0:
            if v.projection_ is None:
                raise StateFileError(f"{path}: vocabulary has words but no projection")
            v._build_index()
    except KeyError as exc:
        raise StateFileError(f"{path}: vocabulary file lacks entry {exc}") from None
    except TypeError as exc:
        raise StateFileError(f"{path}: vocabulary parameters do not fit this keyplaces ({exc})") from None
    return vocabulary

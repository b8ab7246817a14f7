"""`frame_words.npz`: what a run kept of every frame for the map-compression evaluation.

A run writes it when asked (`keyplaces run --keep-descriptors`): the system keeps every frame's
descriptors during the run and quantises them all at the end with the final vocabulary, so every
bag is in one vocabulary version. The file is an `.npz` of plain arrays (read with
allow_pickle=False) and a JSON header:

| array | shape, dtype | what |
| --- | --- | --- |
| `timestamps` | (N,) float64 | each frame's time, seconds |
| `counts_data`, `counts_indices`, `counts_indptr` | CSR arrays | (N, W) word counts of each frame |
| `entry_bytes` | (N,) int64 | bytes of the loop-closure data (keypoints, descriptors, 3D points) the frame would keep as a map entry |
| `keyframe_frames` | (F,) int64 | the frames the front end made keyframes |
| `keyplace_ids`, `keyplace_frames` | (K,) int64 | the key-places with a pose-graph node (map entries) and their representative frames |
| `keyplace_member_offsets`, `keyplace_members` | (K + 1,), (M,) int64 | key-place k's member frames: members[offsets[k]:offsets[k + 1]] |
| `keyplace_entry_bytes` | (K,) int64 | bytes of the loop-closure data the map keeps for each key-place |

The header holds `format` (`FORMAT_NAME`), `format_version`, `frames` (N) and `words` (W).
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from keyplaces.core.atomic_io import atomic_write_bytes
from keyplaces.core.errors import StateFileError
from keyplaces.core.state import read_npz_with_header

FILE_NAME = "frame_words.npz"
FORMAT_NAME = "keyplaces-frame-words"
FORMAT_VERSION = 1


@dataclass
class FrameWords:
    """The arrays of the module docstring; counts: (N, W) float64 CSR."""

    timestamps: np.ndarray
    counts: sp.csr_matrix
    entry_bytes: np.ndarray
    keyframe_frames: np.ndarray
    keyplace_ids: np.ndarray
    keyplace_frames: np.ndarray
    keyplace_members: list[np.ndarray]
    keyplace_entry_bytes: np.ndarray

    @property
    def n_frames(self) -> int:
        return len(self.timestamps)

    def check(self, source: str) -> None:
        """StateFileError naming `source` when the arrays do not fit together."""
        n, k = self.n_frames, len(self.keyplace_ids)
        problems = []
        if self.counts.shape[0] != n or len(self.entry_bytes) != n:
            problems.append(f"{self.counts.shape[0]} bags and {len(self.entry_bytes)} entry sizes for {n} frames")
        if not len(self.keyplace_frames) == len(self.keyplace_members) == len(self.keyplace_entry_bytes) == k:
            problems.append("key-place arrays of different lengths")
        frames = [self.keyframe_frames, self.keyplace_frames, *self.keyplace_members]
        if any(len(f) and (f.min() < 0 or f.max() >= n) for f in frames):
            problems.append(f"frame indices outside 0..{n - 1}")
        if any(len(m) == 0 for m in self.keyplace_members):
            problems.append("a key-place without member frames")
        if problems:
            raise StateFileError(f"{source}: not a consistent {FILE_NAME} ({'; '.join(problems)})")


def write_frame_words(path: str | Path, words: FrameWords) -> Path:
    """Write `words` to `path` atomically."""
    counts = sp.csr_matrix(words.counts)
    members = [np.asarray(m, dtype=np.int64) for m in words.keyplace_members]
    offsets = np.r_[0, np.cumsum([len(m) for m in members])].astype(np.int64)
    header = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "frames": int(counts.shape[0]),
              "words": int(counts.shape[1])}
    arrays = {
        "header": np.frombuffer(json.dumps(header).encode("utf-8"), np.uint8),
        "timestamps": np.asarray(words.timestamps, dtype=np.float64),
        "counts_data": counts.data.astype(np.float32),  # word counts: small integers, exact in float32
        "counts_indices": counts.indices.astype(np.int32), "counts_indptr": counts.indptr.astype(np.int64),
        "entry_bytes": np.asarray(words.entry_bytes, dtype=np.int64),
        "keyframe_frames": np.asarray(words.keyframe_frames, dtype=np.int64),
        "keyplace_ids": np.asarray(words.keyplace_ids, dtype=np.int64),
        "keyplace_frames": np.asarray(words.keyplace_frames, dtype=np.int64),
        "keyplace_member_offsets": offsets,
        "keyplace_members": np.concatenate(members) if members else np.zeros(0, np.int64),
        "keyplace_entry_bytes": np.asarray(words.keyplace_entry_bytes, dtype=np.int64),
    }
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return atomic_write_bytes(path, buffer.getvalue())


def read_frame_words(path: str | Path) -> FrameWords:
    """The FrameWords of a `frame_words.npz`; StateFileError naming the file when it is not one."""
    path = Path(path)
    header, arrays = read_npz_with_header(path, "frame words", FORMAT_NAME)
    if header.get("format_version") != FORMAT_VERSION:
        raise StateFileError(f"{path}: format version {header.get('format_version')!r}; this keyplaces reads "
                             f"version {FORMAT_VERSION}")
    missing = [name for name in ("timestamps", "counts_data", "counts_indices", "counts_indptr", "entry_bytes",
                                 "keyframe_frames", "keyplace_ids", "keyplace_frames", "keyplace_member_offsets",
                                 "keyplace_members", "keyplace_entry_bytes") if name not in arrays]
    if missing:
        raise StateFileError(f"{path}: no {', '.join(missing)} (not a complete {FILE_NAME})")
    n, w = int(header.get("frames", -1)), int(header.get("words", -1))
    try:
        counts = sp.csr_matrix((arrays["counts_data"].astype(np.float64), arrays["counts_indices"],
                                arrays["counts_indptr"]), shape=(n, w))
    except ValueError as exc:
        raise StateFileError(f"{path}: the word counts do not form a {n} x {w} matrix ({exc})") from None
    offsets, members = arrays["keyplace_member_offsets"], arrays["keyplace_members"]
    if len(offsets) == 0 or offsets[0] != 0 or offsets[-1] != len(members) or np.any(np.diff(offsets) < 0):
        raise StateFileError(f"{path}: key-place member offsets do not index the {len(members)} member frames")
    words = FrameWords(arrays["timestamps"], counts, arrays["entry_bytes"], arrays["keyframe_frames"],
                       arrays["keyplace_ids"], arrays["keyplace_frames"],
                       [members[a:b] for a, b in zip(offsets[:-1], offsets[1:])], arrays["keyplace_entry_bytes"])
    words.check(str(path))
    return words

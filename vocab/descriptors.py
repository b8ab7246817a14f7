"""Checking descriptors and turning them into the real vectors the vocabulary clusters.

ORB descriptors are binary: (N, 32) uint8 holds 256 bits. They are unpacked with `np.unpackbits`
into (N, 256) float32 vectors of 0/1, so a cluster mean is a per-bit frequency, a per-dimension
variance is p(1-p), and the squared Euclidean distance between two unpacked descriptors is their
Hamming distance. SIFT descriptors are used as they are: (N, 128) float32.
"""

from __future__ import annotations

import numpy as np

from keyplaces.core.errors import KeyplacesError

DESCRIPTOR_BYTES = {"orb": 32, "sift": 128}
VECTOR_DIMS = {"orb": 256, "sift": 128}


class DescriptorError(KeyplacesError, ValueError):
    """Descriptors of the wrong kind, dtype or dimension were given to a vocabulary."""


def check_kind(kind: str) -> str:
    if kind not in DESCRIPTOR_BYTES:
        raise DescriptorError(f"descriptor kind {kind!r} is unknown: expected one of {sorted(DESCRIPTOR_BYTES)}")
    return kind


def descriptor_vectors(descriptors: np.ndarray, kind: str, what: str = "descriptors") -> np.ndarray:
    """(N, D) raw descriptors -> (N, V) float32 vectors (V = 256 for ORB bits, 128 for SIFT).

    ORB wants uint8 (N, 32); SIFT wants float32 (or float64) (N, 128). An empty frame, shape (0,)
    or (0, D), gives (0, V). Anything else raises DescriptorError naming what was given and what
    was expected.
    """
    check_kind(kind)
    arr = np.asarray(descriptors)
    dim = DESCRIPTOR_BYTES[kind]
    if arr.size == 0 and arr.ndim <= 2 and (arr.ndim < 2 or arr.shape[1] in (0, dim)):
        return np.zeros((0, VECTOR_DIMS[kind]), dtype=np.float32)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise DescriptorError(
            f"{what}: shape {arr.shape} does not fit {kind.upper()} descriptors: expected (N, {dim})"
        )
    if kind == "orb":
        if arr.dtype != np.uint8:
            raise DescriptorError(f"{what}: dtype {arr.dtype} does not fit ORB descriptors: expected uint8")
        return np.unpackbits(arr, axis=1).astype(np.float32)
    if arr.dtype not in (np.float32, np.float64):
        raise DescriptorError(f"{what}: dtype {arr.dtype} does not fit SIFT descriptors: expected float32")
    out = arr.astype(np.float32, copy=False)
    if not np.all(np.isfinite(out)):
        raise DescriptorError(f"{what}: SIFT descriptors contain NaN or infinite values")
    return out

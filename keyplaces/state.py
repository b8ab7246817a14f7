"""The map state file: one `.npz` of plain named arrays and a JSON header, never pickle.

Layout: every stage contributes arrays under its own prefix ("frontend/", "topics/", ...) and a
JSON-able metadata dict; the `header` array holds UTF-8 JSON bytes with the format name
(`FORMAT_NAME`), `format_version`, the keyplaces version, the resolved config, the calibration and
the stages' metadata. The file is written with allow_pickle=False to a temporary file in the same
folder and renamed into place, so an interrupted write (Ctrl-C, a crash) leaves the previous file
whole. Reading uses allow_pickle=False: a map file from a stranger cannot run code. A truncated,
foreign or newer-version file, or an array of the wrong dtype or shape, raises StateFileError
naming the file and what is wrong.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from keyplaces.errors import StateFileError
from keyplaces.results import _json_default, atomic_write_bytes

FORMAT_NAME = "keyplaces-map"
FORMAT_VERSION = 1


def write_state(path: str | Path, header: dict, arrays: dict[str, np.ndarray]) -> Path:
    """Write `arrays` and the JSON `header` (format name and version are added) to `path` atomically."""
    path = Path(path)
    full_header = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, **header}
    payload = {"header": np.frombuffer(json.dumps(full_header, default=_json_default).encode("utf-8"), np.uint8)}
    for name, value in arrays.items():
        if name == "header":
            raise ValueError("'header' is reserved for the state file's header")
        value = np.asarray(value)
        if value.dtype == object:
            raise TypeError(f"state array {name!r} has dtype object; only plain arrays are saved")
        payload[name] = value
    buffer = io.BytesIO()
    np.savez(buffer, allow_pickle=False, **payload)
    return atomic_write_bytes(path, buffer.getvalue())


def read_npz_with_header(path: Path, what: str, expected_format: str) -> tuple[dict, dict[str, np.ndarray]]:
    """(the parsed JSON `header` entry, the other arrays) of an `.npz` read with allow_pickle=False;
    StateFileError naming `path` and `what` ("keyplaces map", ...) when the file is missing,
    unreadable, has no valid header, or the header's "format" is not `expected_format`. The caller
    checks the format version."""
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}
    except FileNotFoundError:
        raise StateFileError(f"{path}: no such {what} file") from None
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as exc:
        raise StateFileError(f"{path}: not a readable {what} file, truncated or foreign "
                             f"({exc.__class__.__name__}: {exc})") from None
    if "header" not in arrays:
        raise StateFileError(f"{path}: not a {what} file (no header entry)")
    try:
        header = json.loads(arrays.pop("header").tobytes().decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise StateFileError(f"{path}: the {what} header is not valid JSON ({exc})") from None
    if not isinstance(header, dict) or header.get("format") != expected_format:
        found = header.get("format") if isinstance(header, dict) else type(header).__name__
        raise StateFileError(f"{path}: format {found!r} is not {expected_format!r} (not a {what} file)")
    return header, arrays


def read_state(path: str | Path) -> tuple[dict, StateArrays]:
    """(header, arrays) of a state file written by `write_state`; StateFileError when it is not one."""
    path = Path(path)
    header, arrays = read_npz_with_header(path, "keyplaces map", FORMAT_NAME)
    version = header.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise StateFileError(f"{path}: format version {version!r} is not an integer")
    if version > FORMAT_VERSION:
        raise StateFileError(f"{path}: format version {version} is newer than this keyplaces reads "
                             f"({FORMAT_VERSION}); upgrade keyplaces (the file says it was written by "
                             f"{header.get('keyplaces_version')!r})")
    return header, StateArrays(arrays, path)


class StateArrays:
    """The arrays of a state file, read with their dtype and shape checked.

    `get(name, dtype, shape)`: dtype one numpy dtype or a tuple of allowed ones; shape a tuple
    with None for any length. A missing or mismatching array raises StateFileError naming the file.
    """

    def __init__(self, arrays: dict[str, np.ndarray], path: Path | str, prefix: str = ""):
        self.arrays = arrays
        self.path = Path(path)
        self.prefix = prefix

    def scoped(self, prefix: str) -> StateArrays:
        """The same arrays, names read under `prefix` (a stage's own namespace)."""
        return StateArrays(self.arrays, self.path, self.prefix + prefix)

    def error(self, what: str) -> StateFileError:
        return StateFileError(f"{self.path}: {what}")

    def __contains__(self, name: str) -> bool:
        return self.prefix + name in self.arrays

    def get(self, name: str, dtype, shape: tuple | None = None) -> np.ndarray:
        name = self.prefix + name
        if name not in self.arrays:
            raise self.error(f"array {name!r} is missing")
        value = self.arrays[name]
        allowed = tuple(np.dtype(d) for d in (dtype if isinstance(dtype, tuple) else (dtype,)))
        if value.dtype not in allowed:
            raise self.error(f"array {name!r} has dtype {value.dtype}, expected "
                             f"{' or '.join(str(d) for d in allowed)}")
        if shape is not None:
            if value.ndim != len(shape) or any(s is not None and s != v for s, v in zip(shape, value.shape)):
                wanted = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ")"
                raise self.error(f"array {name!r} has shape {value.shape}, expected {wanted}")
        return value

    def ragged(self, name: str, dtype, row_shape: tuple = ()) -> list[np.ndarray]:
        """A list of arrays saved by `pack_ragged` under `name` (+ `name` + "_lengths")."""
        lengths = self.get(name + "_lengths", np.int64, (None,))
        values = self.get(name, dtype, (None, *row_shape))
        if lengths.min(initial=0) < 0 or int(lengths.sum()) != len(values):
            raise self.error(f"array {self.prefix + name!r}: its lengths sum to {int(lengths.sum())}, it has {len(values)} rows")
        return np.split(values, np.cumsum(lengths)[:-1]) if len(lengths) else []

    def csr(self, name: str) -> sp.csr_matrix:
        """A CSR matrix saved by `pack_csr`, its arrays exactly as they were (no re-sorting)."""
        data = self.get(name + "_data", np.float64, (None,))
        indices = self.get(name + "_indices", (np.int32, np.int64), (None,))
        indptr = self.get(name + "_indptr", (np.int32, np.int64), (None,))
        shape = self.get(name + "_shape", np.int64, (2,))
        n_rows, n_cols = int(shape[0]), int(shape[1])
        if (len(indptr) != n_rows + 1 or len(indices) != len(data) or (len(indptr) and indptr[-1] != len(data))
                or (len(indices) and (indices.min() < 0 or indices.max() >= n_cols))):
            raise self.error(f"sparse matrix {self.prefix + name!r}: inconsistent arrays for shape ({n_rows}, {n_cols})")
        out = sp.csr_matrix((n_rows, n_cols), dtype=np.float64)
        out.data, out.indices, out.indptr = data, indices, indptr
        return out

    def csr_list(self, name: str, count: int) -> list[sp.csr_matrix]:
        return [self.csr(f"{name}{i}") for i in range(count)]


def pack_ragged(name: str, parts: list[np.ndarray], dtype, row_shape: tuple = ()) -> dict[str, np.ndarray]:
    """Arrays of different lengths as one concatenation and their lengths."""
    lengths = np.array([len(p) for p in parts], dtype=np.int64)
    values = np.concatenate([np.asarray(p, dtype=dtype).reshape(-1, *row_shape) for p in parts]) if parts \
        else np.zeros((0, *row_shape), dtype=dtype)
    return {name: values, name + "_lengths": lengths}


def pack_csr(name: str, matrix) -> dict[str, np.ndarray]:
    """A scipy.sparse CSR matrix's arrays as they are (index order kept, so a reload is bit-identical)."""
    matrix = matrix if isinstance(matrix, (sp.csr_matrix, sp.csr_array)) else sp.csr_matrix(matrix)
    return {name + "_data": np.asarray(matrix.data, np.float64), name + "_indices": matrix.indices,
            name + "_indptr": matrix.indptr, name + "_shape": np.array(matrix.shape, dtype=np.int64)}


def pack_csr_list(name: str, matrices: list) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for i, matrix in enumerate(matrices):
        out.update(pack_csr(f"{name}{i}", matrix))
    return out


def prefixed(prefix: str, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {prefix + name: value for name, value in arrays.items()}


def optional_int(value: int | None) -> int:
    return -1 if value is None else int(value)


def int_or_none(value) -> int | None:
    value = int(value)
    return None if value < 0 else value

"""The map state file: one `.npz` of plain named arrays and a JSON header, never pickle.

Layout: every stage contributes arrays under its own prefix ("frontend/", "topics/", ...) and a
JSON-able metadata dict; the `header` array holds UTF-8 JSON bytes with the format name
(`FORMAT_NAME`), `format_version`, the keyplaces version, the resolved config, the calibration and
the stages' metadata. The file is written with allow_pickle=False to a temporary file in the same
folder and renamed into place, so an interrupted write (Ctrl-C, a crash) leaves the previous file
whole. Reading uses allow_pickle=False: a map file from a stranger cannot run code; and every
array's declared size is checked before any is read, so it cannot exhaust memory either. A truncated,
foreign or newer-version file, or an array of the wrong dtype or shape, raises StateFileError
naming the file and what is wrong.
"""

from __future__ import annotations

import io
import json
import math
import zipfile
import zlib
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from keyplaces.core.atomic_io import _json_default, atomic_write_bytes
from keyplaces.core.errors import StateFileError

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
    np.savez(buffer, **payload)
    return atomic_write_bytes(path, buffer.getvalue())


# keyplaces writes its arrays uncompressed (np.savez), so its own files inflate by a factor of 1 when read;
# a file declaring far more than this times its size is a compressed bomb, refused before anything is inflated.
MAX_INFLATION = 8
_MAX_NPY_HEADER_BYTES = 10_000


def read_npz_with_header(source: Path | bytes, what: str, expected_format: str, where: str | Path | None = None,
                         header_only: bool = False) -> tuple[dict, dict[str, np.ndarray]]:
    """(the parsed JSON `header` entry, the other arrays) of an `.npz` file (a path, or its bytes),
    every array read once, without pickle; with `header_only` the other arrays are checked but not read.

    Before anything is inflated, the sizes the archive declares (each member's zip and `.npy`
    headers) are checked: they must agree with each other and add up to at most `MAX_INFLATION`
    times the file's own size. StateFileError naming `where` (default: the path) and `what`
    ("keyplaces map", ...) when the file is missing, foreign, truncated, holds pickled objects, has no
    valid header, or its "format" is not `expected_format`. The caller checks the format version.
    Other operating-system errors (a file that may not be read) are left to the caller.
    """
    where = Path(where if where is not None else source)
    try:
        archive = zipfile.ZipFile(io.BytesIO(source) if isinstance(source, bytes) else source)
    except FileNotFoundError:
        raise StateFileError(f"{where}: no such {what} file") from None
    except (zipfile.BadZipFile, EOFError) as exc:
        raise StateFileError(f"{where}: not a readable {what} file, truncated or foreign ({exc})") from None
    with archive:
        stored = len(source) if isinstance(source, bytes) else Path(source).stat().st_size
        members = _checked_members(archive, where, what, stored)
        if "header" not in members:
            raise StateFileError(f"{where}: not a {what} file (no header entry)")
        wanted = ["header"] if header_only else list(members)
        arrays = {name: _read_member(archive, members[name], where, what) for name in wanted}
    try:
        header = json.loads(arrays.pop("header").tobytes().decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise StateFileError(f"{where}: the {what} header is not valid JSON ({exc})") from None
    if not isinstance(header, dict) or header.get("format") != expected_format:
        found = header.get("format") if isinstance(header, dict) else type(header).__name__
        raise StateFileError(f"{where}: format {found!r} is not {expected_format!r} (not a {what} file)")
    return header, arrays


def _mib(n_bytes: int) -> str:
    return f"{n_bytes / 2**20:.1f} MiB"


def _checked_members(archive: zipfile.ZipFile, where: Path, what: str,
                     stored_bytes: int) -> dict[str, zipfile.ZipInfo]:
    """The archive's `.npy` members by array name, after checking every declared size (nothing inflated)."""
    infos = archive.infolist()
    declared = sum(info.file_size for info in infos)
    budget = MAX_INFLATION * max(stored_bytes, 1)
    if declared > budget:
        raise StateFileError(f"{where}: its arrays would take {_mib(declared)} once read from a file of "
                             f"{_mib(stored_bytes)}, more than {MAX_INFLATION}x (keyplaces writes {what} files "
                             "uncompressed): refused before reading, not a file to trust")
    members = {}
    for info in infos:
        if not info.filename.endswith(".npy") or info.flag_bits & 0x1:
            kind = "an encrypted member" if info.flag_bits & 0x1 else "a member that is not a .npy array"
            raise StateFileError(f"{where}: holds {kind} ({info.filename!r}); not a {what} file")
        try:
            with archive.open(info) as fh:
                version = np.lib.format.read_magic(fh)
                read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                               else np.lib.format.read_array_header_2_0)
                shape, _, dtype = read_header(fh, max_header_size=_MAX_NPY_HEADER_BYTES)
                header_bytes = fh.tell()
        except (zipfile.BadZipFile, zlib.error, EOFError, ValueError) as exc:
            raise StateFileError(f"{where}: array {info.filename[:-4]!r} has no readable .npy header, truncated "
                                 f"or foreign ({exc})") from None
        if dtype.hasobject:
            raise StateFileError(f"{where}: array {info.filename[:-4]!r} holds Python objects (pickle); a {what} "
                                 "file never does, and such a file could run code: refused")
        data_bytes = math.prod(shape) * dtype.itemsize
        if header_bytes + data_bytes != info.file_size:
            raise StateFileError(f"{where}: array {info.filename[:-4]!r} declares shape {shape} of {dtype} "
                                 f"({_mib(data_bytes)}) but its member holds {_mib(info.file_size - header_bytes)}; "
                                 "truncated or forged")
        members[info.filename[:-4]] = info
    return members


def _read_member(archive: zipfile.ZipFile, info: zipfile.ZipInfo, where: Path, what: str) -> np.ndarray:
    try:
        with archive.open(info) as fh:
            return np.lib.format.read_array(fh, allow_pickle=False, max_header_size=_MAX_NPY_HEADER_BYTES)
    except (zipfile.BadZipFile, zlib.error, EOFError, ValueError) as exc:
        raise StateFileError(f"{where}: array {info.filename[:-4]!r} cannot be read, truncated or corrupt "
                             f"({exc})") from None


def read_state(path: str | Path, header_only: bool = False) -> tuple[dict, StateArrays]:
    """(header, arrays) of a state file written by `write_state`; StateFileError when it is not one.
    With `header_only` the arrays are checked but not read (an empty StateArrays)."""
    path = Path(path)
    header, arrays = read_npz_with_header(path, "keyplaces map", FORMAT_NAME, header_only=header_only)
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

"""Loaders registered by name, and format detection from a folder's layout."""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from keyplaces.core.errors import DatasetError
from keyplaces.core.sequence import Sequence, SequenceView
from keyplaces.datasets.plausibility import accepted_checks, check_calibration


@dataclass(frozen=True)
class Loader:
    name: str
    description: str
    detect: Callable[[Path], bool]
    open: Callable[..., Sequence]


LOADERS: dict[str, Loader] = {}


def register(name: str, description: str, detect: Callable[[Path], bool]):
    """Decorator: register `open(path, **options) -> Sequence` under `name`."""

    def wrap(open_fn: Callable[..., Sequence]) -> Callable[..., Sequence]:
        if name in LOADERS:
            raise RuntimeError(f"loader {name!r} registered twice")
        LOADERS[name] = Loader(name, description, detect, open_fn)
        return open_fn

    return wrap


def detect_format(path: str | Path) -> str:
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such file or folder")
    matches = [loader.name for loader in LOADERS.values() if loader.detect(path)]
    if not matches:
        known = ", ".join(sorted(LOADERS))
        raise DatasetError(
            f"{path}: unknown dataset layout; expected one of {known} "
            "(see `keyplaces info --help`), or name it with --format"
        )
    return matches[0]


def loader_options(name: str) -> list[str] | None:
    """The keyword options the named loader's `open` takes (besides the path); None if any."""
    params = list(inspect.signature(LOADERS[name].open).parameters.values())[1:]
    if any(p.kind is p.VAR_KEYWORD for p in params):
        return None
    return [p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]


def check_options(name: str, options: dict, path: Path) -> None:
    """Raise DatasetError naming an option the loader does not take (a calibration file given to a
    loader that reads its own calibration is one)."""
    accepted = loader_options(name)
    if accepted is None:
        return
    for key in options:
        if key in accepted:
            continue
        if key == "calibration":
            takers = ", ".join(n for n in LOADERS if "calibration" in (loader_options(n) or ()))
            raise DatasetError(f"{path}: the {name} loader reads its own calibration; a calibration file "
                               f"(--calib) is for {takers}")
        raise DatasetError(f"{path}: the {name} loader has no option {key!r}; "
                           f"its options are {', '.join(accepted) or 'none'}")


def open_sequence(path: str | Path, format: str | None = None, start: int = 0, stride: int = 1,
                  limit: int | None = None, **options) -> Sequence:
    """Open the sequence at `path` with the named loader (detected when None), lazily, its calibration
    checked for plausibility (keyplaces.datasets.plausibility; option `accept_calibration`, which
    every loader takes, names the checks to skip)."""
    path = Path(path)
    if format is None:
        format = detect_format(path)
    elif format not in LOADERS:
        raise DatasetError(f"unknown dataset format {format!r}; expected one of {', '.join(sorted(LOADERS))}")
    elif not path.exists() and format != "synthetic":
        raise DatasetError(f"{path}: no such file or folder")
    accept = accepted_checks(options.pop("accept_calibration", None), str(path))
    check_options(format, options, path)
    sequence = LOADERS[format].open(path, **options)
    if len(sequence) == 0:
        raise DatasetError(f"{path}: the sequence has no frames")
    check_calibration(sequence, sequence.calibration_source or str(path), accept)
    if start or stride != 1 or limit is not None:
        sequence = SequenceView(sequence, start, stride, limit)
        if len(sequence) == 0:
            raise DatasetError(f"{path}: start={start}, stride={stride}, limit={limit} select no frames")
    return sequence

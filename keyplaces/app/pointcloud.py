"""Point clouds written with open3d, imported only where a cloud is written.

open3d links the system library libusb-1.0 at import. Where the machine lacks it, the copy that
the `libusb-package` wheel carries is loaded first, so `import open3d` resolves against it.
"""

from __future__ import annotations

import ctypes
import os
import tempfile
from pathlib import Path

import numpy as np

from keyplaces.core.atomic_io import file_mode


def import_open3d():
    try:
        import open3d
    except ImportError as exc:
        if "libusb" not in str(exc):
            raise
        _preload_packaged_libusb()
        import open3d
    return open3d


def _preload_packaged_libusb() -> None:
    try:
        import libusb_package
    except ImportError:
        raise ImportError("open3d needs libusb-1.0: install the system package (Debian: libusb-1.0-0) "
                          "or the Python package libusb-package") from None
    folder = Path(libusb_package.__file__).parent
    library = next(iter(sorted(folder.glob("libusb-1.0*.so*"))), None)
    if library is None:
        raise ImportError(f"libusb-package at {folder} holds no libusb-1.0 shared library")
    ctypes.CDLL(str(library), mode=ctypes.RTLD_GLOBAL)


def write_point_cloud(path: str | Path, points_w: np.ndarray, colours: np.ndarray | None = None) -> Path:
    """Write (N, 3) float points (and (N, 3) colours in [0, 1]) as a binary PLY, atomically."""
    o3d = import_open3d()
    path = Path(path)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points_w, dtype=np.float64)))
    if colours is not None:
        cloud.colors = o3d.utility.Vector3dVector(np.asarray(colours, dtype=np.float64))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".ply", dir=path.parent)
    os.close(fd)
    try:
        if not o3d.io.write_point_cloud(tmp, cloud, write_ascii=False):
            raise OSError(f"open3d could not write {path}")
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)
    return path

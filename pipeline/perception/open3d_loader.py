"""Import open3d headless and without root.

open3d-cpu 0.20's pybind module links against ``libusb-1.0.so.0`` (for its sensor
support), which minimal containers lack and which we cannot apt-install. The
``libusb-package`` wheel ships that library (its SONAME is ``libusb-1.0.so.0``); loading it
with RTLD_GLOBAL first lets the dynamic linker satisfy open3d's dependency from the
already-loaded object. Everything in the project imports open3d through
:func:`import_open3d` so that this works the same in tests, tasks and benchmarks.
"""
from __future__ import annotations

import ctypes
import importlib.util
import os
from pathlib import Path
from types import ModuleType

_open3d: ModuleType | None = None


class Open3DImportError(ImportError):
    """open3d (or the libusb it needs) is not available."""


def _bundled_libusb() -> Path | None:
    """Path of the libusb shipped by the ``libusb-package`` wheel, or None."""
    try:
        import libusb_package  # noqa: PLC0415 - optional dependency

        path = libusb_package.get_library_path()
        if path is not None and Path(path).is_file():
            return Path(path)
    except Exception:  # the package may be half-installed; fall back to its directory
        pass
    spec = importlib.util.find_spec("libusb_package")
    if spec is None or not spec.submodule_search_locations:
        return None
    for loc in spec.submodule_search_locations:
        for cand in sorted(Path(loc).glob("libusb-1.0*.so*")):
            return cand
    return None


def _system_has_libusb() -> bool:
    """True when the dynamic linker already finds libusb (system install or LD_LIBRARY_PATH)."""
    try:
        ctypes.CDLL("libusb-1.0.so.0", mode=ctypes.RTLD_GLOBAL)
        return True
    except OSError:
        return False


def import_open3d() -> ModuleType:
    """Return the ``open3d`` module, preloading a bundled libusb when the system has none.

    Raises :class:`Open3DImportError` naming what is missing.
    """
    global _open3d
    if _open3d is not None:
        return _open3d
    # No display here: keep open3d from trying to talk to an X server.
    os.environ.setdefault("OPEN3D_CPU_RENDERING", "true")
    if importlib.util.find_spec("open3d") is None:
        raise Open3DImportError(
            "open3d is not installed: install the 'open3d-cpu==0.20.0' wheel (see pyproject.toml)")
    if not _system_has_libusb():
        lib = _bundled_libusb()
        if lib is None:
            raise Open3DImportError(
                "open3d needs libusb-1.0.so.0, which is neither on the system library path nor "
                "shipped by an installed 'libusb-package' wheel: pip install libusb-package "
                "(or apt-get install libusb-1.0-0)")
        try:
            ctypes.CDLL(str(lib), mode=ctypes.RTLD_GLOBAL)
        except OSError as e:
            raise Open3DImportError(f"could not load the libusb bundled by libusb-package at {lib}: {e}") from e
    try:
        import open3d  # noqa: PLC0415
    except ImportError as e:
        raise Open3DImportError(f"importing open3d failed even with libusb preloaded: {e}") from e
    _open3d = open3d
    return open3d

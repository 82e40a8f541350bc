"""Atomic file writes, for every file the project writes outside a stage's transaction.

The content goes to a temporary file beside the target (same folder, so the same filesystem
and ``os.replace`` is atomic), which is renamed onto the target once complete. A reader never
sees a half-written file, and a failure (an exception, a full disk, a kill before the rename)
leaves the previous file, or none, untouched. The temporary file is removed on any exception;
only a process killed outright can leave one, named ``.{name}.{random}.tmp``.

Stage outputs go through ``out.path(name)`` (:mod:`dag.stage`), which commits a whole directory
at once; this module is for single files (checkpoints, world files, documents, the manifest).
"""
from __future__ import annotations

import contextlib
import json
import os
import uuid
from pathlib import Path
from typing import Any, Callable, Iterator

__all__ = ["temp_beside", "replacing", "atomic_write", "atomic_bytes", "atomic_text", "atomic_json",
           "atomic_parquet"]


def temp_beside(path: str | os.PathLike) -> Path:
    """A new empty file ``.{name}.{random}.tmp`` in ``path``'s folder (created, with its parents,
    if missing). Opened with ``O_EXCL`` and mode 0o666 (less the umask), so the file that
    replaces the target has the permissions a plain ``open(path, "w")`` would give it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:12]}.tmp")
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            return tmp
        except FileExistsError:  # pragma: no cover - 48 random bits
            continue


@contextlib.contextmanager
def replacing(path: str | os.PathLike, fsync: bool = False) -> Iterator[Path]:
    """``with replacing(path) as tmp:`` write ``tmp``; a clean exit renames it onto ``path``, an
    exception removes it. ``fsync``: flush the file to disk before the rename, so the target is
    whole after a power loss too (a crash otherwise may leave it empty on some filesystems)."""
    path = Path(path)
    tmp = temp_beside(path)
    try:
        yield tmp
        if fsync:
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write(path: str | os.PathLike, write: Callable[[Path], Any], fsync: bool = False) -> Path:
    """``write(tmp)`` into a temporary file beside ``path``, then rename it onto ``path`` -> ``path``."""
    with replacing(path, fsync) as tmp:
        write(tmp)
    return Path(path)


def atomic_bytes(path: str | os.PathLike, data: bytes, fsync: bool = False) -> Path:
    return atomic_write(path, lambda tmp: tmp.write_bytes(data), fsync)


def atomic_text(path: str | os.PathLike, text: str, encoding: str = "utf-8", fsync: bool = False) -> Path:
    return atomic_bytes(path, text.encode(encoding), fsync)


def atomic_json(path: str | os.PathLike, obj: Any, fsync: bool = False, **dumps_kw) -> Path:
    """``json.dumps(obj, **dumps_kw)`` written atomically (no trailing newline added)."""
    return atomic_text(path, json.dumps(obj, **dumps_kw), fsync=fsync)


def atomic_parquet(df, path: str | os.PathLike) -> Path:
    """A pandas DataFrame as Parquet, without its index."""
    return atomic_write(path, lambda tmp: df.to_parquet(tmp, index=False))

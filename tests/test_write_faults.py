"""Disk full and read-only: a write that fails mid-stage fails the stage with a message naming
the file and the error, and leaves the previous complete artifact untouched.

The stage is the real ImportDataset on a tiny R2R-format dataset, run in-process through
``luigi.build`` in a temporary artifact root. Faults are injected into the write path (a
Parquet writer that runs out of space after a byte budget, a refused directory creation) and,
where the test does not run as root (root ignores permission bits), with a read-only directory.
"""
from __future__ import annotations

import errno
import hashlib
import json
import os
import pathlib
import stat
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from test_bad_input import build_fails, r2r_cfg, stage_root, write_dataset


def snapshot(stage_dir: Path) -> dict[str, str]:
    """sha256 of every file of a stage directory (the marker included)."""
    return {str(p.relative_to(stage_dir)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(stage_dir.rglob("*")) if p.is_file()}


@pytest.fixture()
def built(tmp_path):
    """A complete ImportDataset, then an input change that makes it stale (so the next build
    rewrites it): yields (artifact root, the import directory, its snapshot)."""
    import luigi

    import tasks

    data = write_dataset(tmp_path)
    with stage_root(tmp_path, r2r_cfg(data)) as root:
        assert luigi.build([tasks.ImportDataset()], local_scheduler=True, log_level="CRITICAL")
        imp = root / "r2r" / "import"
        before = snapshot(imp)
        recs = json.loads((data / "R2R" / "R2R_train.json").read_text())
        recs[0]["instructions"].append("walk to the end of the hall and wait there")
        (data / "R2R" / "R2R_train.json").write_text(json.dumps(recs))
        yield root, imp, before


def _rebuild_fails():
    import tasks
    from luigi.task_register import Register

    import dag.stage

    Register.clear_instance_cache()  # the input changed: a fresh instance, a fresh fingerprint
    dag.stage._COMPLETE.clear()
    return build_fails(tasks.ImportDataset())


def _no_debris(ds: Path) -> None:
    assert not list(ds.glob(".tmp-*")), list(ds.glob(".tmp-*"))
    assert not list(ds.rglob(".*.tmp"))  # pipeline.atomic's temporary files


def disk_with(budget: int):
    """pq.write_table onto a disk with ``budget`` bytes left: the bytes that fit are written,
    then ENOSPC, as a full filesystem does."""
    real = pq.write_table
    left = [budget]

    def write_table(table, where, *args, **kwargs):
        import io

        buf = io.BytesIO()
        real(table, buf, *args, **kwargs)
        data = buf.getvalue()
        with open(where, "wb") as f:
            f.write(data[: left[0]])
        if len(data) > left[0]:
            left[0] = 0
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(where))
        left[0] -= len(data)

    return write_table


def test_disk_full_mid_stage_fails_and_keeps_the_previous_artifact(built, monkeypatch):
    root, imp, before = built
    monkeypatch.setattr(pq, "write_table", disk_with(3000))  # the first table fits, the second does not
    errors = _rebuild_fails()
    e = next(e for e in errors if isinstance(e, OSError))
    assert e.errno == errno.ENOSPC and e.filename and ".tmp-import-" in e.filename, e
    assert "No space left on device" in str(e)
    assert snapshot(imp) == before  # untouched, marker included: still the complete previous import
    _no_debris(root / "r2r")


def test_permission_denied_for_the_stage_directory_fails_and_keeps_the_previous_artifact(built, monkeypatch):
    root, imp, before = built
    real = pathlib.Path.mkdir

    def mkdir(self, *args, **kwargs):
        if self.name.startswith(".tmp-import-"):
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(self))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(pathlib.Path, "mkdir", mkdir)
    errors = _rebuild_fails()
    e = next(e for e in errors if isinstance(e, OSError))
    assert e.errno == errno.EACCES and str(root / "r2r") in e.filename
    assert snapshot(imp) == before
    _no_debris(root / "r2r")


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores permission bits: chmod does not bind")
def test_read_only_dataset_directory_fails_and_keeps_the_previous_artifact(built):
    root, imp, before = built
    ds = root / "r2r"
    mode = ds.stat().st_mode
    ds.chmod(stat.S_IRUSR | stat.S_IXUSR)
    try:
        errors = _rebuild_fails()
    finally:
        ds.chmod(mode)
    e = next(e for e in errors if isinstance(e, OSError))
    assert e.errno == errno.EACCES
    assert snapshot(imp) == before
    _no_debris(ds)


def test_disk_full_while_writing_the_marker_leaves_no_debris(built, monkeypatch):
    root, imp, before = built
    real = pathlib.Path.write_text

    def write_text(self, *args, **kwargs):
        if self.name == "_stage.json":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(pathlib.Path, "write_text", write_text)
    errors = _rebuild_fails()
    assert any(isinstance(e, OSError) and e.errno == errno.ENOSPC for e in errors)
    assert snapshot(imp) == before
    _no_debris(root / "r2r")


def test_a_failed_swap_puts_the_previous_artifact_back(built, monkeypatch):
    root, imp, before = built
    real = os.rename

    def rename(src, dst):
        if Path(src).name.startswith(".tmp-import-"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(src))
        return real(src, dst)

    monkeypatch.setattr(os, "rename", rename)
    errors = _rebuild_fails()
    assert any(isinstance(e, OSError) and e.errno == errno.ENOSPC for e in errors)
    assert imp.is_dir() and snapshot(imp) == before
    _no_debris(root / "r2r")


def test_disk_full_while_updating_the_manifest_leaves_no_debris_and_a_later_run_catches_up(built, monkeypatch):
    import luigi
    import pandas as pd

    import tasks

    root, imp, before = built
    real = pq.write_table

    def write_table(table, where, *args, **kwargs):
        name = Path(str(where)).name
        if name.startswith(".manifest.parquet.") and name.endswith(".tmp"):
            with open(where, "wb") as f:
                f.write(b"PAR1")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(where))
        return real(table, where, *args, **kwargs)

    monkeypatch.setattr(pq, "write_table", write_table)
    errors = _rebuild_fails()
    assert any(isinstance(e, OSError) and e.errno == errno.ENOSPC for e in errors)
    ds = root / "r2r"
    marker = json.loads((imp / "_stage.json").read_text())  # the import itself was committed
    assert snapshot(imp) != before
    _no_debris(ds)
    monkeypatch.setattr(pq, "write_table", real)  # space again: the next run (nothing to build) catches up
    assert luigi.build([tasks.ImportDataset()], local_scheduler=True, log_level="CRITICAL")
    man = pd.read_parquet(ds / "manifest.parquet")
    assert set(man.loc[man.stage == "import", "fingerprint"]) == {marker["fingerprint"]}

"""pipeline.atomic: the one atomic-write helper (a temporary file beside the target, renamed
onto it when complete, removed on any failure)."""
import json
import os
import stat

import pytest

from pipeline.atomic import (atomic_bytes, atomic_json, atomic_parquet, atomic_text, atomic_write, replacing,
                             temp_beside)


def test_writes_create_parents_and_replace(tmp_path):
    p = tmp_path / "a" / "b" / "x.bin"
    assert atomic_bytes(p, b"one") == p and p.read_bytes() == b"one"
    atomic_bytes(p, b"two")
    assert p.read_bytes() == b"two" and os.listdir(p.parent) == ["x.bin"]
    atomic_text(tmp_path / "t.txt", "é\n")
    assert (tmp_path / "t.txt").read_bytes() == "é\n".encode()
    atomic_json(tmp_path / "j.json", {"b": 1, "a": [1, 2]}, fsync=True, sort_keys=True)
    assert (tmp_path / "j.json").read_text() == '{"a": [1, 2], "b": 1}'


def test_failure_keeps_the_previous_file_and_leaves_no_temporary(tmp_path):
    p = tmp_path / "x.json"
    atomic_json(p, {"v": 1})

    def half(tmp):
        tmp.write_text('{"v": 2')  # half written, then the writer dies
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match="No space"):
        atomic_write(p, half)
    assert json.loads(p.read_text()) == {"v": 1} and os.listdir(tmp_path) == ["x.json"]
    with pytest.raises(KeyboardInterrupt):  # BaseException too: a Ctrl-C mid-write
        with replacing(p) as tmp:
            tmp.write_text("partial")
            raise KeyboardInterrupt
    assert json.loads(p.read_text()) == {"v": 1} and os.listdir(tmp_path) == ["x.json"]


def test_temporary_is_hidden_unique_and_has_umask_permissions(tmp_path):
    a, b = temp_beside(tmp_path / "f.h5"), temp_beside(tmp_path / "f.h5")
    assert a != b and a.parent == tmp_path and a.name.startswith(".f.h5.") and a.name.endswith(".tmp")
    umask = os.umask(0)
    os.umask(umask)
    atomic_bytes(tmp_path / "perm", b"x")
    assert stat.S_IMODE((tmp_path / "perm").stat().st_mode) == 0o666 & ~umask


def test_parquet(tmp_path):
    import pandas as pd

    df = pd.DataFrame({"a": [1, 2], "b": ["x", "y"]}, index=[5, 6])
    atomic_parquet(df, tmp_path / "t.parquet")
    got = pd.read_parquet(tmp_path / "t.parquet")
    assert got.equals(df.reset_index(drop=True))

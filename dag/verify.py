"""Check an artifact tree, and compare two by content.

What a killed, interrupted or concurrent run must never leave behind, checked from the files
alone (no task objects, so it runs on any tree: ``python -m dag.verify artifacts/synthetic``):

* ``problems``: a ``_stage.json`` whose outputs are missing, of another size than it recorded,
  or unreadable (Parquet that does not open, an HDF5 dataset that does not read, a checkpoint
  zip with a bad member, JSON that does not parse); input run ids that no committed stage has
  (the stage was built on an artifact that was replaced since); a ``manifest.parquet`` that
  does not list exactly the committed outputs.
* ``debris``: ``.tmp-*`` build and swap directories, temporary files of atomic writes
  (``.{name}.{random}.tmp``, ``*.part``), and training scratch directories under ``.work/``.

``digest`` maps every artifact to a hash of its *content*: a Parquet table's data without its
schema metadata (which holds run ids), every HDF5 dataset and attribute, a checkpoint's tensors
and values, a JSON document's values; measurements of the run itself (wall times, throughput,
the iteration a training run resumed from: ``VOLATILE``) left out. Two runs of one
configuration on one machine give equal digests; so must a run that was killed and rerun.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import sys
import zipfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

MARKER = "_stage.json"

# Keys (JSON, checkpoints) and columns (Parquet) that measure the run, not its result.
VOLATILE = frozenset({"seconds", "cpu_seconds", "images_per_s", "iters_per_s", "over_time_budget",
                      "sec_per_it", "resumed_from", "build_seconds", "decode_seconds", "instructions_per_s"})
# Files whose bytes are not the result: the lock files, the manifest (its rows carry commit
# times; its consistency is checked by ``problems``).
_SKIP_NAMES = {"manifest.parquet", ".manifest.lock"}


def _subdirs(p: Path) -> list[Path]:
    """Visible sub-directories; [] when ``p`` vanished meanwhile (not ``Path.glob``: a running
    DAG renames ``.tmp-*`` directories while we look, and glob raises on one that vanished)."""
    try:
        with os.scandir(p) as it:
            return [Path(e.path) for e in it if not e.name.startswith(".") and e.is_dir()]
    except (FileNotFoundError, NotADirectoryError):
        return []


def stage_markers(ds_dir: Path) -> list[Path]:
    """Every committed ``_stage.json`` (``<stage>/`` and ``<stage>_shards/<shard>/``)."""
    out = []
    for d in _subdirs(Path(ds_dir)):
        out += [d / MARKER] if (d / MARKER).is_file() else []
        out += [s / MARKER for s in _subdirs(d) if (s / MARKER).is_file()]
    return sorted(out)


def debris(ds_dir: Path) -> list[str]:
    """Leftovers of interrupted work, relative to ``ds_dir``."""
    ds_dir = Path(ds_dir)
    found = [p for p in ds_dir.rglob(".tmp-*") if p.is_dir()]
    found += [p for p in ds_dir.rglob(".*.tmp") if p.is_file()]
    found += [p for p in ds_dir.rglob("*.part") if p.is_file()]
    work = ds_dir / ".work"
    if work.is_dir():
        found += list(work.iterdir())
    # inside a leftover directory is the same leftover
    tops = [p for p in found if not any(q != p and q in p.parents for q in found)]
    return sorted(str(p.relative_to(ds_dir)) for p in tops)


def _read_marker(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def check_readable(path: Path) -> None:
    """Raise when ``path`` cannot be read back whole as the kind of file its suffix says."""
    suf = path.suffix
    if suf == ".parquet":
        pq.read_table(path)
    elif suf in (".h5", ".hdf5"):
        import h5py

        def read(_, obj):
            if isinstance(obj, h5py.Dataset):
                obj[()]

        with h5py.File(path, "r") as f:
            f.visititems(read)
    elif suf in (".pt", ".pth"):
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
            if bad is not None:
                raise ValueError(f"bad member {bad}")
    elif suf == ".json":
        json.loads(path.read_text())


def problems(ds_dir: Path) -> list[str]:
    """What is wrong with a tree's committed stages (empty: nothing)."""
    ds_dir = Path(ds_dir)
    out: list[str] = []
    markers = {}
    for mp in stage_markers(ds_dir):
        m = _read_marker(mp)
        rel = str(mp.parent.relative_to(ds_dir))
        if m is None:
            out.append(f"{rel}: unreadable {MARKER}")
            continue
        markers[rel] = m
        for o in m.get("outputs", []):
            p = mp.parent / o["path"]
            if not p.is_file():
                out.append(f"{rel}: output {o['path']} missing")
                continue
            if o.get("bytes") is not None and p.stat().st_size != o["bytes"]:
                out.append(f"{rel}: output {o['path']} has {p.stat().st_size} bytes, the marker says {o['bytes']}")
                continue
            try:
                check_readable(p)
            except Exception as e:  # noqa: BLE001 - any failure to read is the finding
                out.append(f"{rel}: output {o['path']} unreadable: {type(e).__name__}: {e}")
    runs = {m.get("run_id") for m in markers.values()}
    for rel, m in sorted(markers.items()):
        for name, rid in sorted(m.get("input_runs", {}).items()):
            if rid not in runs:
                out.append(f"{rel}: built on input {name!r} run {rid}, which no committed stage has")
    man = ds_dir / "manifest.parquet"
    if markers:
        want = {str((ds_dir / rel / o["path"]).relative_to(ds_dir)) for rel, m in markers.items()
                for o in m.get("outputs", [])}
        try:
            got = set(pq.read_table(man, columns=["path"]).column("path").to_pylist())
        except Exception as e:  # noqa: BLE001
            out.append(f"manifest.parquet unreadable: {type(e).__name__}: {e}")
        else:
            if got != want:
                out.append(f"manifest.parquet: {len(want - got)} committed outputs not listed "
                           f"(e.g. {sorted(want - got)[:3]}), {len(got - want)} listed that are not committed "
                           f"(e.g. {sorted(got - want)[:3]})")
    return out


# ----------------------------------------------------------------------------- content digest


def _h(*parts: bytes) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(p)
    return h.hexdigest()


def _canon(obj, volatile=VOLATILE):
    """A JSON-able, order-stable stand-in for a checkpoint / JSON value (tensors by hash)."""
    if isinstance(obj, dict):
        return {str(k): _canon(v, volatile) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))
                if str(k) not in volatile}
    if isinstance(obj, (list, tuple)):
        return [_canon(v, volatile) for v in obj]
    if type(obj).__module__.startswith("torch") and hasattr(obj, "detach"):
        import torch

        a = obj.detach().cpu().contiguous()
        try:
            b = a.numpy().tobytes()
        except TypeError:  # bfloat16 and other dtypes numpy lacks
            b = a.reshape(-1).view(torch.uint8).numpy().tobytes()
        return {"tensor": str(a.dtype), "shape": list(a.shape), "sha256": _h(b)}
    if isinstance(obj, np.ndarray):
        return {"array": str(obj.dtype), "shape": list(obj.shape), "sha256": _h(np.ascontiguousarray(obj).tobytes())}
    if isinstance(obj, float):
        return repr(obj)  # NaN-stable
    if isinstance(obj, (str, int, bool)) or obj is None:
        return obj
    return repr(obj)


def digest_file(path: Path, volatile=VOLATILE) -> str:
    suf = path.suffix
    if suf == ".parquet":
        t = pq.read_table(path)
        t = t.drop([c for c in t.column_names if c in volatile]).replace_schema_metadata(None).combine_chunks()
        buf = io.BytesIO()
        with pa.ipc.new_stream(buf, t.schema) as w:
            w.write_table(t)
        return _h(buf.getvalue())
    if suf in (".h5", ".hdf5"):
        import h5py

        parts: list[bytes] = []

        def visit(name, obj):
            parts.append(name.encode())
            for k in sorted(obj.attrs):
                parts.append(f"@{k}={_canon(obj.attrs[k])!r}".encode())
            if isinstance(obj, h5py.Dataset):
                a = obj[()]
                parts.append(f"{a.dtype}{getattr(a, 'shape', ())}".encode())
                parts.append(np.ascontiguousarray(a).tobytes() if isinstance(a, np.ndarray) else repr(a).encode())

        with h5py.File(path, "r") as f:
            visit("/", f)
            f.visititems(visit)
        return _h(*parts)
    if suf in (".pt", ".pth"):
        import torch

        obj = torch.load(path, map_location="cpu", weights_only=True)
        return _h(json.dumps(_canon(obj, volatile), sort_keys=True).encode())
    if suf == ".json":
        obj = json.loads(path.read_text())
        if path.name == MARKER:  # run ids and times differ by design: what it committed, under which fingerprint
            obj = {"fingerprint": obj.get("fingerprint"),
                   "outputs": [[o["path"], o.get("rows")] for o in obj.get("outputs", [])]}
        return _h(json.dumps(_canon(obj, volatile), sort_keys=True).encode())
    return _h(path.read_bytes())


def digest(ds_dir: Path, volatile=VOLATILE) -> dict[str, str]:
    """{path relative to ds_dir: content hash} of every committed artifact (markers included)."""
    ds_dir = Path(ds_dir)
    out = {}
    for mp in stage_markers(ds_dir):
        m = _read_marker(mp)
        if m is None:
            continue
        for o in m.get("outputs", []) + [{"path": MARKER}]:
            p = mp.parent / o["path"]
            if p.name in _SKIP_NAMES or not p.is_file():
                continue
            out[str(p.relative_to(ds_dir))] = digest_file(p, volatile)
    return out


def compare(a: dict[str, str], b: dict[str, str]) -> list[str]:
    """Differences between two digests (empty: equal)."""
    out = [f"only in the first: {k}" for k in sorted(set(a) - set(b))]
    out += [f"only in the second: {k}" for k in sorted(set(b) - set(a))]
    out += [f"content differs: {k}" for k in sorted(set(a) & set(b)) if a[k] != b[k]]
    return out


def main(argv: list[str]) -> int:
    """``python -m dag.verify A`` checks tree A; ``python -m dag.verify A --compare B`` also
    compares A's artifacts with B's by content (two fresh runs of one commit must agree)."""
    if not argv or (len(argv) != 1 and (len(argv) != 3 or argv[1] != "--compare")):
        print("usage: python -m dag.verify <dataset dir, e.g. artifacts/synthetic> [--compare <other dataset dir>]",
              file=sys.stderr)
        return 2
    ds = Path(argv[0])
    bad, left = problems(ds), debris(ds)
    for line in bad:
        print("problem:", line)
    for line in left:
        print("debris:", line)
    print(f"{len(stage_markers(ds))} committed stages, {len(bad)} problems, {len(left)} leftovers")
    if len(argv) == 3:
        a, b = digest(ds), digest(Path(argv[2]))
        diff = compare(a, b)
        for line in diff:
            print(line)
        print(f"compared {len(set(a) | set(b))} artifacts by content: {len(diff)} differ")
        return 1 if bad or diff else 0
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""R2R / FGR2R JSON <-> canonical paths and instructions tables.

paths:        split, path_id (int64), scan, path (list[str]), heading (rad), distance (m)
instructions: split, instr_id ("{path_id}_{k}", k 0-based as in R2R), path_id, text,
              sub_instructions (list[str], [] when unknown),
              chunk_view (list[[start, end]], 1-based inclusive viewpoint spans, or None)

Every problem is an InputError naming the file, the record (path_id, or instr_id for an
instruction, or "#<index>" before the path_id is known) and the field.
"""
from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.atomic import atomic_json
from pipeline.dataset.connectivity import check_scan_id, load_json
from pipeline.errors import InputError

R2R_FIELDS = ("distance", "scan", "path_id", "path", "heading", "instructions")
FGR2R_FIELDS = R2R_FIELDS + ("new_instructions", "chunk_view")
PATH_COLUMNS = ["split", "path_id", "scan", "path", "heading", "distance"]
INSTRUCTION_COLUMNS = ["split", "instr_id", "path_id", "text", "sub_instructions", "chunk_view"]


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _is_number(v) -> bool:
    return (_is_int(v) or isinstance(v, (float, np.floating))) and np.isfinite(v)


def _path_id(rec, i, file) -> int:
    pid = rec["path_id"]
    if _is_int(pid):
        return int(pid)
    if isinstance(pid, str) and pid.strip().lstrip("-").isdigit():
        return int(pid)
    raise InputError(file, f"#{i}", "path_id", "an integer path id", pid)


def _load_records(file, fields):
    recs = load_json(file)
    if not isinstance(recs, list):
        raise InputError(file, None, None, "a JSON list of path records", type(recs).__name__)
    for i, r in enumerate(recs):
        if not isinstance(r, dict):
            raise InputError(file, f"#{i}", None, "a JSON object", type(r).__name__)
        rid = r.get("path_id", f"#{i}")
        for key in fields:
            if key not in r:
                raise InputError(file, rid, key, "a required field", "missing")
    return recs


def _check_path_record(r, i, file):
    """Validate the R2R fields of one record -> (path_id, scan, path, heading, distance, texts)."""
    pid = _path_id(r, i, file)
    scan = check_scan_id(r["scan"], file, pid)
    path = r["path"]
    if not isinstance(path, list) or not path or not all(isinstance(v, str) and v for v in path):
        raise InputError(file, pid, "path", "a non-empty list of viewpoint ids", path)
    for key in ("heading", "distance"):
        if not _is_number(r[key]):
            raise InputError(file, pid, key, "a finite number", r[key])
    if r["distance"] < 0:
        raise InputError(file, pid, "distance", "a distance >= 0", r["distance"])
    texts = r["instructions"]
    if not isinstance(texts, list) or not texts:
        raise InputError(file, pid, "instructions", "a non-empty list of strings", texts)
    for k, t in enumerate(texts):
        if not isinstance(t, str) or not t.strip():
            raise InputError(file, f"{pid}_{k}", f"instructions[{k}]", "a non-empty instruction", t)
    return pid, scan, list(path), float(r["heading"]), float(r["distance"]), texts


def chunk_view_problem(spans, n_sub: int, path_len: int) -> str | None:
    """Why ``spans`` is not a valid chunk_view for n_sub sub-instructions over a path, or None.

    Valid: one [start, end] per sub-instruction, 1 <= start <= end <= path_len, the first
    starting at 1 and the last ending at path_len, starts and ends non-decreasing and no
    viewpoint left uncovered (a chunk may start on the previous chunk's last viewpoint,
    as FGR2R's human annotations do).
    """
    if not isinstance(spans, list) or len(spans) != n_sub:
        return f"one [start, end] span per sub-instruction ({n_sub})"
    if not all(isinstance(s, list) and len(s) == 2 and _is_int(s[0]) and _is_int(s[1]) for s in spans):
        return "[start, end] pairs of integers"
    a = np.array([s[0] for s in spans])
    b = np.array([s[1] for s in spans])
    if (a < 1).any() or (b > path_len).any() or (a > b).any():
        return f"spans with 1 <= start <= end <= {path_len} (the path length)"
    if a[0] != 1 or b[-1] != path_len:
        return f"spans covering the path: first starting at 1, last ending at {path_len}"
    if (np.diff(a) < 0).any() or (np.diff(b) < 0).any():
        return "monotone spans (starts and ends non-decreasing)"
    if (a[1:] > b[:-1] + 1).any():
        return "spans without gaps (each starts at most one after the previous end)"
    return None


def _frames(split, rows, irows):
    paths = pd.DataFrame(rows, columns=PATH_COLUMNS[1:])
    paths.insert(0, "split", split)
    paths = paths.astype({"split": "str", "path_id": "int64", "scan": "str",
                          "heading": "float64", "distance": "float64"})
    instr = pd.DataFrame(irows, columns=INSTRUCTION_COLUMNS[1:])
    instr.insert(0, "split", split)
    instr = instr.astype({"split": "str", "instr_id": "str", "path_id": "int64", "text": "str"})
    return paths, instr


def _check_unique(file, pids):
    s = pd.Series(pids, dtype="int64")
    dup = s.duplicated().to_numpy()
    if dup.any():
        pid = int(s[dup].iloc[0])
        raise InputError(file, pid, "path_id", "path ids unique within a split", f"{pid} repeated")


def read_r2r(path, split: str):
    """R2R JSON (``[{distance, scan, path_id, path, heading, instructions}]``) -> (paths, instructions)."""
    recs = _load_records(path, R2R_FIELDS)
    rows, irows = [], []
    for i, r in enumerate(recs):
        pid, scan, vps, heading, dist, texts = _check_path_record(r, i, path)
        rows.append((pid, scan, vps, heading, dist))
        irows.extend((f"{pid}_{k}", pid, t, [], None) for k, t in enumerate(texts))
    _check_unique(path, [row[0] for row in rows])
    return _frames(split, rows, irows)


def _parse_new_instructions(value, pid, file):
    """FGR2R new_instructions (a Python-literal string) -> list (per instruction) of sub-instruction strings."""
    if isinstance(value, str):
        try:
            value = ast.literal_eval(value)
        except (ValueError, SyntaxError, MemoryError, RecursionError) as e:
            raise InputError(file, pid, "new_instructions",
                             "a Python literal list of lists of token lists", f"unparsable ({e.__class__.__name__})") from None
    ok = isinstance(value, list) and all(
        isinstance(ins, list) and all(isinstance(sub, list) and all(isinstance(t, str) for t in sub) for sub in ins)
        for ins in value)
    if not ok:
        raise InputError(file, pid, "new_instructions",
                         "per instruction a list of sub-instructions, each a list of token strings", value)
    out = []
    for k, ins in enumerate(value):
        subs = [" ".join(tok for tok in sub if tok.strip()) for sub in ins]
        if not subs or not all(subs):
            raise InputError(file, f"{pid}_{k}", f"new_instructions[{k}]",
                             "non-empty sub-instructions", ins)
        out.append(subs)
    return out


def read_fgr2r(path, split: str):
    """FGR2R JSON (R2R fields + new_instructions + chunk_view) -> (paths, instructions).

    FGR2R annotates only the first len(new_instructions) instructions of a path (3 in the
    released data); the rest get sub_instructions [] and chunk_view None.
    """
    recs = _load_records(path, FGR2R_FIELDS)
    rows, irows = [], []
    for i, r in enumerate(recs):
        pid, scan, vps, heading, dist, texts = _check_path_record(r, i, path)
        subs = _parse_new_instructions(r["new_instructions"], pid, path)
        views = r["chunk_view"]
        if len(subs) > len(texts):
            raise InputError(path, pid, "new_instructions",
                             f"at most one entry per instruction ({len(texts)})", f"{len(subs)} entries")
        if not isinstance(views, list) or len(views) != len(subs):
            raise InputError(path, pid, "chunk_view",
                             f"one span list per annotated instruction ({len(subs)})", views)
        for k, (sub, spans) in enumerate(zip(subs, views)):
            problem = chunk_view_problem(spans, len(sub), len(vps))
            if problem:
                raise InputError(path, f"{pid}_{k}", f"chunk_view[{k}]", problem, spans)
        rows.append((pid, scan, vps, heading, dist))
        for k, t in enumerate(texts):
            covered = k < len(subs)
            irows.append((f"{pid}_{k}", pid, t, subs[k] if covered else [],
                          [list(map(int, s)) for s in views[k]] if covered else None))
    _check_unique(path, [row[0] for row in rows])
    return _frames(split, rows, irows)


# ---------------------------------------------------------------------------- writing

def write_r2r(paths_df: pd.DataFrame, instructions_df: pd.DataFrame, path, with_chunks: bool = False) -> Path:
    """Write paths + their instructions as R2R JSON (atomically); returns the path written.

    Keys: distance, scan, path_id, path, heading, instructions (ordered by the k of
    ``instr_id``), which is what R2R followers load. ``with_chunks`` also writes FGR2R's
    new_instructions (tokens = whitespace split of sub_instructions) and chunk_view for the
    annotated instructions, so ``read_fgr2r`` reads the file back. Instructions of paths not
    in ``paths_df`` are ignored; a path without instructions is an error.
    """
    path = Path(path)
    if paths_df["path_id"].duplicated().any():
        pid = paths_df.loc[paths_df["path_id"].duplicated(), "path_id"].iloc[0]
        raise ValueError(f"{path}: path_id {pid} appears twice (mixing splits?); an R2R file has one split")
    ins = instructions_df[instructions_df["path_id"].isin(paths_df["path_id"])]
    if "split" in paths_df and "split" in ins:
        ins = ins.merge(paths_df[["split", "path_id"]], on=["split", "path_id"])
    k = ins["instr_id"].astype("str").str.rsplit("_", n=1).str[-1]
    ins = ins.assign(_k=pd.to_numeric(k, errors="raise")).sort_values(["path_id", "_k"], kind="stable")
    grouped = ins.groupby("path_id", sort=False)
    texts = grouped["text"].agg(list)
    if with_chunks:
        subs_by, views_by = grouped["sub_instructions"].agg(list), grouped["chunk_view"].agg(list)
    records = []
    for row in paths_df.itertuples(index=False):
        pid = int(row.path_id)
        if pid not in texts.index:
            raise ValueError(f"{path}: path_id {pid} has no instructions")
        rec = {"distance": float(row.distance), "scan": str(row.scan), "path_id": pid,
               "path": [str(v) for v in row.path], "heading": float(row.heading),
               "instructions": [str(t) for t in texts[pid]]}
        if with_chunks:
            covered = [v is not None and len(s) > 0 for s, v in zip(subs_by[pid], views_by[pid])]
            n = int(np.argmin(covered)) if not all(covered) else len(covered)
            if any(covered[n:]):
                raise ValueError(f"{path}: path_id {pid}: FGR2R can only annotate a prefix of the instructions")
            rec["new_instructions"] = repr([[s.split() for s in subs] for subs in subs_by[pid][:n]])
            rec["chunk_view"] = [[[int(a), int(b)] for a, b in v] for v in views_by[pid][:n]]
        records.append(rec)
    atomic_json(path, records, fsync=True)
    return path

"""R4R (Jain et al. 2019) derived from R2R, reproducing google-research ``r4r_generate_data.py``.

Rule (published script, distance threshold 3.0 m, heading threshold off): for every ordered
pair (A, B) of paths of one scan, join them when the shortest-path distance from A's last
viewpoint to B's first is ``<= 3.0`` (the script filters ``distance > threshold``, so the
bound is inclusive). The joined path is ``A[:-1] + sp(A[-1], B[0]) + B[1:]``; the connecting
shortest path includes both of its ends, so when A ends where B starts it is ``[A[-1]]`` and
the join has no repeated node. Instructions are every pairing (a of A, b of B) in A-major
order. Checked against the script's published summary: R2R val_seen -> 115 paths and 1035
instructions (tests/test_r4r.py).

Choices that differ from the script, all stated here:
- A == B is skipped (``allow_self=False``). The script's double loop does not exclude it,
  but an R2R path is a shortest path of >= 5 m, so end->start is never <= 3 m and the
  published counts are the same; on other data a self-join would walk a path twice.
- Instruction text is ``a.strip() + " " + b.strip()``; the script's ``x + y`` glues the two
  (R2R instructions rarely end in whitespace: "...stop.Walk ...").
- ``distance`` is the joined path's graph length; the script adds A's and B's rounded R2R
  ``distance`` fields and the connection (differences ~0.01 m).
- Path ids follow the script's ``len(outputs)`` numbering: scans in order of first
  appearance in ``paths``, then A, then B, in row order; feed the R2R file's order to get
  the published ids.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
import pyarrow as pa

from pipeline.dataset.importer import ARROW_SCHEMAS as _CANONICAL
from pipeline.errors import InputError
from pipeline.dataset.graph import Graphs

DISTANCE_THRESHOLD = 3.0

PATH_COLUMNS = ["split", "path_id", "scan", "path", "heading", "distance"]
INSTRUCTION_COLUMNS = ["split", "instr_id", "path_id", "text", "sub_instructions", "chunk_view"]
# Provenance columns (names from the published R4R JSON where it has them).
R4R_PATH_EXTRA = ["first_path_id", "second_path_id", "connect_path", "connect_distance",
                  "shortest_path", "shortest_path_distance"]
R4R_INSTR_EXTRA = ["first_instr_id", "second_instr_id"]
# Parquet schemas (canonical + provenance): pass to pa.Table.from_pandas(df, schema=...),
# which drops columns a schema does not name and cannot infer list<string> from [] cells.
ARROW_SCHEMAS = {
    "paths": pa.schema(list(_CANONICAL["paths"]) + [
        ("first_path_id", pa.int64()), ("second_path_id", pa.int64()), ("connect_path", pa.list_(pa.string())),
        ("connect_distance", pa.float64()), ("shortest_path", pa.list_(pa.string())),
        ("shortest_path_distance", pa.float64())]),
    "instructions": pa.schema(list(_CANONICAL["instructions"]) + [
        ("first_instr_id", pa.string()), ("second_instr_id", pa.string())]),
}


def _need(df: pd.DataFrame, cols, name: str) -> None:
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise InputError(name, None, ", ".join(missing), f"columns {cols}", list(df.columns))


def _as_list(v) -> list:
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return []
    return list(v)


def derive_r4r(paths: pd.DataFrame, instructions: pd.DataFrame, graph, split: str,
               distance_threshold: float = DISTANCE_THRESHOLD, allow_self: bool = False,
               progress=None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """R4R paths and instructions of one R2R ``split``.

    ``paths``/``instructions``: canonical tables (other splits are ignored); ``graph``: a
    :class:`pipeline.dataset.graph.Graphs` or the edges table. Returns ``(paths_df, instructions_df)``
    in the canonical schema, ``split`` unchanged, plus the provenance columns
    ``R4R_PATH_EXTRA`` / ``R4R_INSTR_EXTRA``. ``chunk_view`` of a joined instruction is A's
    spans followed by B's shifted onto the joined path when both have spans, else None.
    """
    _need(paths, PATH_COLUMNS, "paths")
    _need(instructions, ["split", "instr_id", "path_id", "text"], "instructions")
    graphs = Graphs.coerce(graph)
    p = paths[paths["split"] == split]
    ins = instructions[instructions["split"] == split]
    if len(p) == 0:
        raise InputError("paths", None, "split", f"paths of split {split!r}", sorted(paths["split"].unique()))
    if p["path_id"].duplicated().any():
        dup = p.loc[p["path_id"].duplicated(), "path_id"].iloc[0]
        raise InputError("paths", dup, "path_id", f"unique path ids within split {split!r}", dup)
    # Instructions per path in instr_id order k = 0, 1, ... (the R2R list order), as plain
    # tuples: the pair loop below must not touch pandas per row.
    ins = ins.assign(_k=ins["instr_id"].astype(str).str.rsplit("_", n=1).str[-1].astype(int))
    ins = ins.sort_values(["path_id", "_k"], kind="stable")
    cols = [ins["path_id"].tolist(), ins["instr_id"].astype(str).tolist(), ins["text"].astype(str).str.strip().tolist(),
            (ins["sub_instructions"] if "sub_instructions" in ins else pd.Series([None] * len(ins))).tolist(),
            (ins["chunk_view"] if "chunk_view" in ins else pd.Series([None] * len(ins))).tolist()]
    by_path: dict = {}
    for pid, iid, text, subs, cv in zip(*cols):
        cv = None if cv is None or (isinstance(cv, float) and np.isnan(cv)) else [[int(x) for x in sp] for sp in cv]
        by_path.setdefault(pid, []).append((iid, text, _as_list(subs), cv))

    pid_l, scan_l, head_l = p["path_id"].tolist(), p["scan"].tolist(), p["heading"].astype(float).tolist()
    path_l = [list(x) for x in p["path"]]
    for r, pl in enumerate(path_l):
        if len(pl) < 2:
            raise InputError("paths", pid_l[r], "path", "at least 2 viewpoints", pl)
    out_paths, out_instr = [], []
    scans = list(dict.fromkeys(scan_l))  # first-appearance order, as the script's dict
    rows_of: dict = {}
    for r, sc in enumerate(scan_l):
        rows_of.setdefault(sc, []).append(r)
    for si, scan in enumerate(scans):
        g = graphs[scan]
        rows = rows_of[scan]
        starts = g.indices([path_l[r][0] for r in rows], record=f"paths of scan {scan}")
        ends = g.indices([path_l[r][-1] for r in rows], record=f"paths of scan {scan}")
        d = g.distances[ends[:, None], starts[None, :]]  # d[a, b]: end of A -> start of B
        ok = d <= distance_threshold
        if not allow_self:
            np.fill_diagonal(ok, False)
        for a, b in zip(*np.nonzero(ok)):  # row-major = the script's A-then-B loop order
            ra, rb = rows[a], rows[b]
            A, B = path_l[ra], path_l[rb]
            conn = g.shortest_path_idx(int(ends[a]), int(starts[b]))
            conn_ids = [g.nodes[k] for k in conn]
            new = A[:-1] + conn_ids + B[1:]
            pid_a, pid_b = pid_l[ra], pid_l[rb]
            new_id = len(out_paths)
            s0, t1 = int(starts[a]), int(ends[b])
            out_paths.append((split, new_id, scan, new, head_l[ra],
                              g.path_length(new, record=f"R4R {pid_a}+{pid_b}"), pid_a, pid_b, conn_ids,
                              float(d[a, b]), [g.nodes[k] for k in g.shortest_path_idx(s0, t1)],
                              float(g.distances[s0, t1])))
            shift = len(A) + len(conn) - 2  # B's viewpoint v sits at v + shift on the join
            k = 0
            for iid_a, text_a, subs_a, cv_a in by_path.get(pid_a, ()):
                for iid_b, text_b, subs_b, cv_b in by_path.get(pid_b, ()):
                    cv = None
                    if cv_a is not None and cv_b is not None:
                        cv = cv_a + [[x + shift, y + shift] for x, y in cv_b]
                    out_instr.append((split, f"{new_id}_{k}", new_id, f"{text_a} {text_b}",
                                      subs_a + subs_b, cv, iid_a, iid_b))
                    k += 1
        if progress is not None:
            progress(f"r4r {split} {scan}", (si + 1) / len(scans))

    pdf = pd.DataFrame(out_paths, columns=PATH_COLUMNS + R4R_PATH_EXTRA)
    idf = pd.DataFrame(out_instr, columns=INSTRUCTION_COLUMNS + R4R_INSTR_EXTRA)
    pdf["path_id"] = pdf["path_id"].astype(np.int64)
    idf["path_id"] = idf["path_id"].astype(np.int64)
    return pdf, idf


def r4r_summary(paths_df: pd.DataFrame, instructions_df: pd.DataFrame) -> dict:
    """The figures the published script prints, for comparison with its README."""
    return {
        "total_instructions": int(len(instructions_df)),
        "total_paths": int(len(paths_df)),
        "avg_path_distance_m": float(paths_df["distance"].mean()) if len(paths_df) else float("nan"),
        "avg_shortest_path_distance_m": float(paths_df["shortest_path_distance"].mean()) if len(paths_df) else float("nan"),
        "avg_path_length_steps": float(paths_df["path"].map(len).mean()) if len(paths_df) else float("nan"),
        "avg_shortest_path_length_steps": float(paths_df["shortest_path"].map(len).mean()) if len(paths_df) else float("nan"),
    }


def sample_paths(paths_df: pd.DataFrame, instructions_df: pd.DataFrame, max_paths: int,
                 seed: int = 0) -> tuple[pd.DataFrame, pd.DataFrame]:
    """At most ``max_paths`` R4R paths (``0`` = all), chosen uniformly without replacement
    with ``seed``, kept in their original order with all their instructions.

    Why: on small worlds every pair of nearby paths joins, so R4R has 10-50x the paths of
    its R2R split and scoring it (METEOR: ~9 references per path) would dominate a CPU run.
    The published R4R numbers use every path; a sample is a labelled, reproducible estimate
    (the ``counts.json`` of DeriveR4R keeps the full counts next to the sampled ones).
    """
    if max_paths < 0:
        raise ValueError(f"max_paths must be >= 0 (0 = all), got {max_paths}")
    if max_paths == 0 or len(paths_df) <= max_paths:
        return paths_df, instructions_df
    rng = np.random.default_rng(seed)
    keep = np.sort(rng.choice(len(paths_df), size=max_paths, replace=False))
    p = paths_df.iloc[keep].reset_index(drop=True)
    i = instructions_df[instructions_df["path_id"].isin(set(p["path_id"].tolist()))].reset_index(drop=True)
    return p, i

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

from .errors import InputError
from .graph import Graphs

DISTANCE_THRESHOLD = 3.0

PATH_COLUMNS = ["split", "path_id", "scan", "path", "heading", "distance"]
INSTRUCTION_COLUMNS = ["split", "instr_id", "path_id", "text", "sub_instructions", "chunk_view"]
# Provenance columns (names from the published R4R JSON where it has them).
R4R_PATH_EXTRA = ["first_path_id", "second_path_id", "connect_path", "connect_distance",
                  "shortest_path", "shortest_path_distance"]
R4R_INSTR_EXTRA = ["first_instr_id", "second_instr_id"]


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
    :class:`pipeline.graph.Graphs` or the edges table. Returns ``(paths_df, instructions_df)``
    in the canonical schema, ``split`` unchanged, plus the provenance columns
    ``R4R_PATH_EXTRA`` / ``R4R_INSTR_EXTRA``. ``chunk_view`` of a joined instruction is A's
    spans followed by B's shifted onto the joined path when both have spans, else None.
    """
    _need(paths, PATH_COLUMNS, "paths")
    _need(instructions, ["split", "instr_id", "path_id", "text"], "instructions")
    graphs = Graphs.coerce(graph)
    p = paths[paths["split"] == split].reset_index(drop=True)
    ins = instructions[instructions["split"] == split]
    if len(p) == 0:
        raise InputError("paths", None, "split", f"paths of split {split!r}", sorted(paths["split"].unique()))
    if p["path_id"].duplicated().any():
        dup = p.loc[p["path_id"].duplicated(), "path_id"].iloc[0]
        raise InputError("paths", dup, "path_id", f"unique path ids within split {split!r}", dup)
    # Instructions per path in instr_id order k = 0, 1, ... (the R2R list order).
    ins = ins.assign(_k=ins["instr_id"].astype(str).str.rsplit("_", n=1).str[-1].astype(int))
    ins = ins.sort_values(["path_id", "_k"], kind="stable")
    by_path = {pid: g for pid, g in ins.groupby("path_id", sort=False)}

    out_paths, out_instr = [], []
    scans = list(dict.fromkeys(p["scan"]))  # first-appearance order, as the script's dict
    for si, scan in enumerate(scans):
        g = graphs[scan]
        rows = p.index[p["scan"] == scan].to_numpy()
        plist = [list(p.at[r, "path"]) for r in rows]
        for r, pl in zip(rows, plist):
            if len(pl) < 2:
                raise InputError("paths", p.at[r, "path_id"], "path", "at least 2 viewpoints", pl)
        starts = g.indices([pl[0] for pl in plist])
        ends = g.indices([pl[-1] for pl in plist])
        d = g.distances[ends[:, None], starts[None, :]]  # d[a, b]: end of A -> start of B
        ok = d <= distance_threshold
        if not allow_self:
            np.fill_diagonal(ok, False)
        for a, b in zip(*np.nonzero(ok)):  # row-major = the script's A-then-B loop order
            A, B = plist[a], plist[b]
            conn = g.shortest_path_idx(int(ends[a]), int(starts[b]))
            conn_ids = [g.nodes[k] for k in conn]
            new = A[:-1] + conn_ids + B[1:]
            pid_a, pid_b = p.at[rows[a], "path_id"], p.at[rows[b], "path_id"]
            new_id = len(out_paths)
            s0, t1 = g.idx(A[0]), g.idx(B[-1])
            sp = g.shortest_path_idx(s0, t1)
            out_paths.append({
                "split": split, "path_id": new_id, "scan": scan, "path": new,
                "heading": float(p.at[rows[a], "heading"]),
                "distance": g.path_length(new, record=f"R4R {pid_a}+{pid_b}"),
                "first_path_id": pid_a, "second_path_id": pid_b,
                "connect_path": conn_ids, "connect_distance": float(d[a, b]),
                "shortest_path": [g.nodes[k] for k in sp],
                "shortest_path_distance": float(g.distances[s0, t1]),
            })
            ia, ib = by_path.get(pid_a), by_path.get(pid_b)
            if ia is None or ib is None:
                continue  # a path without instructions contributes a path but no pairs
            shift = len(A) + len(conn) - 2  # B's viewpoint 1 sits at this 0-based offset + 1
            k = 0
            for ra in ia.itertuples(index=False):
                for rb in ib.itertuples(index=False):
                    cva = getattr(ra, "chunk_view", None)
                    cvb = getattr(rb, "chunk_view", None)
                    cv = None
                    if cva is not None and cvb is not None:
                        cv = [list(map(int, s)) for s in cva] + [[int(s[0]) + shift, int(s[1]) + shift] for s in cvb]
                    out_instr.append({
                        "split": split, "instr_id": f"{new_id}_{k}", "path_id": new_id,
                        "text": f"{str(ra.text).strip()} {str(rb.text).strip()}",
                        "sub_instructions": _as_list(getattr(ra, "sub_instructions", None))
                        + _as_list(getattr(rb, "sub_instructions", None)),
                        "chunk_view": cv,
                        "first_instr_id": ra.instr_id, "second_instr_id": rb.instr_id,
                    })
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

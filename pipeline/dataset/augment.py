"""Speaker augmentation data: new trajectories in the training houses, exported as R2R JSON.

Sampling follows the Speaker-Follower / EnvDrop augmentation recipe: every ordered pair of
viewpoints (a, b) of a *training* house whose shortest path (by metres, the way R2R paths
were built) has ``min_steps``..``max_steps`` hops is a candidate; pairs that a training path
already covers (same start and end) are removed; ``n`` candidates are drawn uniformly without
replacement, each with a random initial heading in [0, 2*pi) like R2R's ``heading``.
Excluding by (start, end) also excludes every identical viewpoint sequence, since a
sequence fixes its ends.

All-pairs shortest paths come from :class:`pipeline.dataset.graph.Graphs` (numpy Floyd-Warshall,
once per scan). Hop counts and the sampled paths are read off its next-hop matrix with
array walks of at most ``max_steps`` steps over all pairs at once, so Python loops run per
scan and per hop, and per output row only to build the list column.

The speaker then writes instructions for these paths and :func:`export_r2r_json` writes
the pairs as an R2R file (``pipeline.dataset.r2r_json.write_r2r``) that followers load unchanged.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from pipeline.errors import InputError
from pipeline.dataset.graph import Graphs
from pipeline.dataset.r2r_json import INSTRUCTION_COLUMNS, PATH_COLUMNS, write_r2r

__all__ = ["sample_augmentation_paths", "candidate_pairs", "export_r2r_json", "augmentation_stats"]


def _need(df, columns: Sequence[str], what: str) -> None:
    if not isinstance(df, pd.DataFrame):
        raise InputError(what, None, None, f"a DataFrame with columns {list(columns)}", type(df).__name__)
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise InputError(what, None, missing[0], f"columns {list(columns)}", list(df.columns))


def _hops(nxt: np.ndarray, max_steps: int) -> np.ndarray:
    """(n, n) hop count of the next-hop shortest path i -> j; -1 when unreachable or longer than max_steps."""
    n = len(nxt)
    cols = np.broadcast_to(np.arange(n)[None, :], (n, n))
    cur = np.broadcast_to(np.arange(n)[:, None], (n, n)).copy()
    hops = np.where(cur == cols, 0, -1)
    for t in range(1, max_steps + 1):
        live = (hops < 0) & (cur >= 0)
        cur = np.where(live, nxt[np.maximum(cur, 0), cols], -1)
        hops[live & (cur == cols)] = t
    return hops


def candidate_pairs(graph, scan: str, excluded: np.ndarray | None = None, min_steps: int = 4, max_steps: int = 7,
                    min_distance: float | None = None):
    """Candidate (start, end) node indices of one scan -> (graph of the scan, i, j, hops).

    ``excluded``: (k, 2) node-index pairs to leave out. Rows are in (i, j) order.
    """
    g = graph[scan]
    nxt = g.next_hop
    hops = _hops(nxt, max_steps)
    ok = (hops >= min_steps) & (hops <= max_steps)
    if min_distance is not None:
        ok &= g.distances >= min_distance
    if excluded is not None and len(excluded):
        ok[excluded[:, 0], excluded[:, 1]] = False
    i, j = np.nonzero(ok)
    return g, i, j, hops[i, j]


def _walk(nxt: np.ndarray, i: np.ndarray, j: np.ndarray, steps: int) -> np.ndarray:
    """(k, steps + 1) node indices of the next-hop paths i -> j, padded with -1 after j."""
    out = np.full((len(i), steps + 1), -1, dtype=np.int64)
    out[:, 0] = cur = i
    for t in range(1, steps + 1):
        cur = np.where((cur >= 0) & (cur != j), nxt[np.maximum(cur, 0), j], -1)
        out[:, t] = cur
    return out


def sample_augmentation_paths(viewpoints: pd.DataFrame, edges: pd.DataFrame, train_paths: pd.DataFrame,
                              n: int | None, seed: int, min_steps: int = 4, max_steps: int = 7, *,
                              split: str = "aug", exclude_paths: pd.DataFrame | None = None,
                              reserved_ids: Sequence[int] = (), start_id: int | None = None,
                              min_distance: float | None = None, graph: Graphs | None = None) -> pd.DataFrame:
    """Sample ``n`` new shortest paths in the houses of ``train_paths`` -> a canonical paths table.

    Columns: split, path_id, scan, path (list of viewpoint ids), heading (rad, uniform in
    [0, 2*pi)), distance (m, sum of the path's edge lengths). ``n=None`` returns every
    candidate (shuffled); ``n`` above the number of candidates is an error naming it.

    Only scans of ``train_paths`` are used (pass the training split only). Start/end pairs of
    ``train_paths`` and of ``exclude_paths`` (e.g. val_seen, which shares the training houses)
    are not sampled. New path ids are consecutive from ``start_id`` (default: one above the
    largest id in ``train_paths``, ``exclude_paths`` and ``reserved_ids``) and never collide
    with those. ``min_distance`` (m) optionally keeps R2R's >= 5 m rule. Deterministic for a
    seed: scans are taken in sorted order and graph nodes in sorted-id order.
    """
    _need(viewpoints, ("scan", "viewpoint"), "viewpoints")
    _need(edges, ("scan", "src", "dst", "distance"), "edges")
    _need(train_paths, ("path_id", "scan", "path"), "train_paths")
    if exclude_paths is not None:
        _need(exclude_paths, ("path_id", "scan", "path"), "exclude_paths")
    if not (isinstance(min_steps, (int, np.integer)) and isinstance(max_steps, (int, np.integer))
            and 1 <= min_steps <= max_steps):
        raise ValueError(f"need integers 1 <= min_steps <= max_steps, got {min_steps}, {max_steps}")
    if n is not None and (not isinstance(n, (int, np.integer)) or n < 0):
        raise ValueError(f"n must be a non-negative integer or None, got {n!r}")
    if train_paths.empty:
        raise InputError("train_paths", None, None, "at least one training path (its scans are the houses used)",
                         "an empty table")
    graph = graph if graph is not None else Graphs(edges, viewpoints)

    known = [train_paths] + ([exclude_paths] if exclude_paths is not None else [])
    ends = pd.concat([pd.DataFrame({"scan": p["scan"].astype(str).to_numpy(),
                                    "a": p["path"].map(lambda v: v[0]).astype(str).to_numpy(),
                                    "b": p["path"].map(lambda v: v[-1]).astype(str).to_numpy()}) for p in known],
                     ignore_index=True)
    scans = sorted(train_paths["scan"].astype(str).unique())
    ends = ends[ends["scan"].isin(scans)]
    ends_by_scan = {s: g for s, g in ends.groupby("scan", sort=False)}

    parts = []  # (scan, graph, i, j, hops) per scan
    for scan in scans:
        if scan not in graph:
            rec = train_paths.loc[train_paths["scan"] == scan, "path_id"].iloc[0]
            raise InputError("train_paths", int(rec), "scan", "a scan present in the edges table", scan)
        g = graph[scan]
        ex = ends_by_scan.get(scan)
        excluded = None
        if ex is not None:
            # Known paths whose ends are not graph nodes cannot collide with a sampled one.
            ia = np.fromiter((g.index.get(v, -1) for v in ex["a"]), np.int64, len(ex))
            ib = np.fromiter((g.index.get(v, -1) for v in ex["b"]), np.int64, len(ex))
            keep = (ia >= 0) & (ib >= 0)
            excluded = np.stack([ia[keep], ib[keep]], axis=1)
        g, i, j, h = candidate_pairs(graph, scan, excluded, min_steps, max_steps, min_distance)
        parts.append((scan, g, i, j, h))

    counts = np.array([len(p[2]) for p in parts], dtype=np.int64)
    total = int(counts.sum())
    if n is None:
        n = total
    if n > total:
        raise ValueError(f"asked for {n} augmentation paths but the {len(scans)} training scans have only "
                         f"{total} candidate pairs with {min_steps}-{max_steps} steps not in the training set")
    rng = np.random.default_rng(seed)
    pick = rng.choice(total, size=n, replace=False) if n < total else rng.permutation(total)
    heading = rng.uniform(0.0, 2 * np.pi, size=n)

    reserved = np.concatenate([np.asarray(p["path_id"], dtype=np.int64) for p in known]
                              + [np.asarray(list(reserved_ids), dtype=np.int64)])
    first = int(reserved.max()) + 1 if start_id is None else int(start_id)
    new_ids = np.arange(first, first + n, dtype=np.int64)
    clash = np.intersect1d(new_ids, reserved)
    if len(clash):
        raise ValueError(f"start_id {first} gives path ids that already exist (e.g. {int(clash[0])}); "
                         f"use start_id > {int(reserved.max())}")

    offsets = np.concatenate([[0], np.cumsum(counts)])
    which = np.searchsorted(offsets, pick, side="right") - 1  # scan part of each pick
    out_scan = np.empty(n, dtype=object)
    out_path = np.empty(n, dtype=object)
    out_dist = np.empty(n, dtype=np.float64)
    for k in np.unique(which):  # per scan, one array walk over its picks
        scan, g, i, j, _ = parts[k]
        rows = np.flatnonzero(which == k)
        local = pick[rows] - offsets[k]
        walk = _walk(g.next_hop, i[local], j[local], max_steps)
        valid = walk >= 0
        a, b = walk[:, :-1], walk[:, 1:]
        hop = valid[:, 1:]
        w = np.where(hop, g.weight[np.maximum(a, 0), np.maximum(b, 0)], 0.0)
        out_dist[rows] = w.sum(axis=1)
        out_scan[rows] = scan
        ids = g.nodes[np.maximum(walk, 0)].tolist()  # one conversion, then list slices per row
        out_path[rows] = [r[:m] for r, m in zip(ids, valid.sum(axis=1).tolist())]
    df = pd.DataFrame({"split": split, "path_id": new_ids, "scan": out_scan, "path": out_path,
                       "heading": heading, "distance": out_dist}, columns=PATH_COLUMNS)
    return df.astype({"split": "str", "path_id": "int64", "scan": "str", "heading": "float64",
                      "distance": "float64"})


def augmentation_stats(paths_df: pd.DataFrame) -> dict:
    """Counts and means of a sampled set (for the report): paths, scans, steps and metres."""
    steps = paths_df["path"].map(len).to_numpy() - 1 if len(paths_df) else np.zeros(0)
    dist = paths_df["distance"].to_numpy(np.float64) if len(paths_df) else np.zeros(0)
    nan = float("nan")
    return {"paths": int(len(paths_df)), "scans": int(paths_df["scan"].nunique()),
            "mean_steps": float(steps.mean()) if len(steps) else nan,
            "min_steps": int(steps.min()) if len(steps) else 0, "max_steps": int(steps.max()) if len(steps) else 0,
            "mean_distance_m": float(dist.mean()) if len(dist) else nan}


def _generation_lists(generations, what: str) -> dict[int, list[str]]:
    if isinstance(generations, pd.DataFrame):
        _need(generations, ("path_id", "text"), what)
        return generations.groupby("path_id", sort=False)["text"].agg(list).to_dict()
    if isinstance(generations, Mapping):
        return {k: ([v] if isinstance(v, str) else list(v)) for k, v in generations.items()}
    raise InputError(what, None, None, "a dict path_id -> [texts] or a DataFrame with path_id, text",
                     type(generations).__name__)


def export_r2r_json(paths_df: pd.DataFrame, generations, out_path, drop_missing: bool = False,
                    what: str = "generations") -> Path:
    """Write sampled paths with their generated instructions as an R2R JSON file; returns its path.

    ``generations``: ``{path_id: [texts]}`` (a single string is one instruction) or the
    canonical generations table (rows with path_id, text; several rows per path give several
    instructions, in row order). A path without a generation is an error unless
    ``drop_missing``; an empty text is an error naming the path and index. Keys written:
    distance, scan, path_id, path, heading, instructions, what R2R followers load; the file
    reads back with :func:`pipeline.dataset.importer.read_r2r` / ``import_dataset``.
    """
    _need(paths_df, ("path_id", "scan", "path", "heading", "distance"), "paths_df")
    gens = _generation_lists(generations, what)
    gens = {int(k): v for k, v in gens.items()}
    pids = paths_df["path_id"].astype("int64").to_numpy()
    has = np.fromiter((int(p) in gens and len(gens[int(p)]) > 0 for p in pids), bool, len(pids))
    if not has.all():
        if not drop_missing:
            raise InputError(what, int(pids[np.argmin(has)]), "path_id",
                             f"generated instructions for every path ({int((~has).sum())} of {len(pids)} have none)",
                             "no generation")
        paths_df, pids = paths_df[has], pids[has]
    if not len(pids):
        raise InputError(what, None, None, "at least one path with generated instructions", "none")
    split = paths_df["split"].to_numpy() if "split" in paths_df else np.full(len(pids), "aug", dtype=object)
    rows = []
    for s, pid in zip(split, pids):
        for k, t in enumerate(gens[int(pid)]):
            if not isinstance(t, str) or not t.strip():
                raise InputError(what, f"{int(pid)}_{k}", "text", "a non-empty instruction string", t)
            rows.append((s, f"{int(pid)}_{k}", int(pid), t.strip(), [], None))
    instr = pd.DataFrame(rows, columns=INSTRUCTION_COLUMNS)
    paths = paths_df if "split" in paths_df else paths_df.assign(split=split)
    return write_r2r(paths, instr, out_path)

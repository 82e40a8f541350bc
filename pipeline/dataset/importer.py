"""ImportDataset: a data directory (real R2R or the embedded world) -> the four canonical tables.

Layout accepted (sub-directory names are parameters)::

    <data_dir>/R2R/R2R_<split>.json        or  <data_dir>/R2R_<split>.json      (flat, embedded world)
    <data_dir>/FGR2R/FGR2R_<split>.json    or  <data_dir>/FGR2R_<split>.json    (optional per split)
    <data_dir>/connectivity/<scan>_connectivity.json (+ scans.txt)
    <data_dir>/rooms/                      (optional Matterport region labels)

Everything is validated before anything is returned, so a caller that writes the result
never writes a partial import.
"""
from __future__ import annotations

from itertools import chain
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import pandas as pd
import pyarrow as pa

from pipeline.dataset.connectivity import (EDGE_COLUMNS, VIEWPOINT_COLUMNS, attach_rooms, is_plain_id, read_connectivity,
                           read_room_labels)
from pipeline.errors import InputError
from pipeline.dataset.r2r_json import INSTRUCTION_COLUMNS, PATH_COLUMNS, read_fgr2r, read_r2r, write_r2r

__all__ = ["import_dataset", "check_paths_against_graph", "read_connectivity", "read_room_labels",
           "read_r2r", "read_fgr2r", "write_r2r", "attach_rooms", "ARROW_SCHEMAS", "InputError"]

Progress = Callable[[str, float], None]

# Parquet schemas of the four tables: pyarrow cannot infer list<string> from a column of
# empty lists (R2R train's sub_instructions), so writers should pass these explicitly:
# pa.Table.from_pandas(df, schema=ARROW_SCHEMAS[name], preserve_index=False).
ARROW_SCHEMAS = {
    "viewpoints": pa.schema([("scan", pa.string()), ("viewpoint", pa.string()), ("x", pa.float64()),
                             ("y", pa.float64()), ("z", pa.float64()), ("height", pa.float64()),
                             ("included", pa.bool_()), ("room", pa.string())]),
    "edges": pa.schema([("scan", pa.string()), ("src", pa.string()), ("dst", pa.string()),
                        ("distance", pa.float64()), ("heading", pa.float64()), ("elevation", pa.float64())]),
    "paths": pa.schema([("split", pa.string()), ("path_id", pa.int64()), ("scan", pa.string()),
                        ("path", pa.list_(pa.string())), ("heading", pa.float64()), ("distance", pa.float64())]),
    "instructions": pa.schema([("split", pa.string()), ("instr_id", pa.string()), ("path_id", pa.int64()),
                               ("text", pa.string()), ("sub_instructions", pa.list_(pa.string())),
                               ("chunk_view", pa.list_(pa.list_(pa.int64())))]),
}
assert [f.name for f in ARROW_SCHEMAS["viewpoints"]] == VIEWPOINT_COLUMNS
assert [f.name for f in ARROW_SCHEMAS["edges"]] == EDGE_COLUMNS
assert [f.name for f in ARROW_SCHEMAS["paths"]] == PATH_COLUMNS
assert [f.name for f in ARROW_SCHEMAS["instructions"]] == INSTRUCTION_COLUMNS


def _first(candidates: Iterable[Path]) -> Path | None:
    return next((p for p in candidates if p.is_file()), None)


def split_files(data_dir, split: str, r2r_subdir="R2R", fgr2r_subdir="FGR2R", fgr2r_dir=None):
    """(R2R file or None, FGR2R file or None) of a split, nested layout first, then flat."""
    data_dir = Path(data_dir)
    r2r = _first([data_dir / r2r_subdir / f"R2R_{split}.json", data_dir / f"R2R_{split}.json"])
    fg_dirs = [Path(fgr2r_dir)] if fgr2r_dir is not None else [data_dir / fgr2r_subdir, data_dir]
    fg = _first(d / f"FGR2R_{split}.json" for d in fg_dirs)
    return r2r, fg


def check_paths_against_graph(paths: pd.DataFrame, viewpoints: pd.DataFrame, edges: pd.DataFrame | None,
                              files: dict[str, Path]) -> None:
    """Raise InputError unless every path's scan and viewpoints are in the graphs and, when
    ``edges`` is given, every hop of a path is an edge (R2R paths are shortest paths on the graph).
    ``files`` maps split -> the file its paths came from, for the message. Vectorised."""
    if paths.empty:
        return
    lens = paths["path"].map(len).to_numpy()
    row = np.repeat(np.arange(len(paths)), lens)
    pos = np.arange(lens.sum()) - np.repeat(np.cumsum(lens) - lens, lens)
    scan = paths["scan"].to_numpy(dtype=object)[row]
    vp = np.fromiter(chain.from_iterable(paths["path"]), dtype=object, count=int(lens.sum()))

    def fail(k, field, expected, got):
        r = paths.iloc[row[k]]
        raise InputError(files.get(r["split"], r["split"]), int(r["path_id"]), field, expected, got)

    # object-dtype Index.isin is a hash lookup; Arrow-string isin would loop in Python.
    def isin(values, universe):
        return pd.Index(values, dtype=object).isin(np.asarray(universe, dtype=object))

    bad = ~isin(scan, viewpoints["scan"].unique())
    if bad.any():
        k = int(np.argmax(bad))
        fail(k, "scan", "a scan with a connectivity graph", scan[k])
    bad = ~isin(scan + "/" + vp,
                viewpoints["scan"].to_numpy(dtype=object) + "/" + viewpoints["viewpoint"].to_numpy(dtype=object))
    if bad.any():
        k = int(np.argmax(bad))
        fail(k, f"path[{pos[k]}]", f"a viewpoint of scan {scan[k]}'s connectivity graph", vp[k])
    if edges is not None:
        hop = pos[1:] > 0  # element k+1 continues the path of element k
        src, dst, hs = vp[:-1][hop], vp[1:][hop], scan[1:][hop]
        ekey = (edges["scan"].to_numpy(dtype=object) + "/" + edges["src"].to_numpy(dtype=object) + "/"
                + edges["dst"].to_numpy(dtype=object))
        bad = ~isin(hs + "/" + src + "/" + dst, ekey)
        if bad.any():
            k = int(np.flatnonzero(hop)[np.argmax(bad)]) + 1
            fail(k, f"path[{pos[k]}]", f"a viewpoint reachable by an unobstructed edge from path[{pos[k] - 1}] "
                 f"({vp[k - 1]})", vp[k])


def import_dataset(data_dir, splits: Iterable[str], fgr2r_dir=None, rooms=None, progress: Progress | None = None,
                   *, r2r_subdir="R2R", fgr2r_subdir="FGR2R", connectivity_subdir="connectivity",
                   rooms_subdir="rooms", check_hops: bool = True) -> dict[str, pd.DataFrame]:
    """Read and validate a dataset -> {"viewpoints", "edges", "paths", "instructions"} DataFrames.

    Per split the FGR2R file is used when present (it carries sub_instructions and
    chunk_view), else the R2R file. All scans of the connectivity directory are read
    (scans.txt, else every file), not only those the paths use, so later stages (path
    mixing, R4R) see whole houses. ``rooms``: None -> ``<data_dir>/<rooms_subdir>`` when it
    exists; False -> no room labels; else a directory or table for ``read_room_labels``.
    ``progress(message, fraction)`` is called as files are read. ``check_hops`` also
    requires consecutive path viewpoints to be joined by an edge.
    """
    data_dir = Path(data_dir)
    splits = list(splits)
    if not splits:
        raise ValueError("import_dataset: no splits given")
    for s in splits:
        if not is_plain_id(s):
            raise ValueError(f"import_dataset: split {s!r} is not a plain name ([A-Za-z0-9_-]+)")
    if len(set(splits)) != len(splits):
        raise ValueError(f"import_dataset: splits repeated: {splits}")

    def tell(msg, frac):
        if progress is not None:
            progress(msg, frac)

    conn_dir = data_dir / connectivity_subdir
    if not conn_dir.is_dir():
        raise FileNotFoundError(f"{conn_dir}: connectivity directory not found")
    # Graphs take ~60% of the time; report them as the first part of the import.
    viewpoints, edges = read_connectivity(conn_dir, progress=lambda m, f: tell(m, 0.6 * f))

    if rooms is None:
        rooms = data_dir / rooms_subdir if (data_dir / rooms_subdir).is_dir() else False
    if rooms is not False:
        viewpoints = attach_rooms(viewpoints, read_room_labels(rooms))

    path_frames, instr_frames, files = [], [], {}
    for n, split in enumerate(splits):
        r2r, fg = split_files(data_dir, split, r2r_subdir, fgr2r_subdir, fgr2r_dir)
        if fg is None and r2r is None:
            raise FileNotFoundError(f"{data_dir}: no R2R_{split}.json (in {r2r_subdir}/ or flat) "
                                    f"and no FGR2R_{split}.json")
        files[split] = fg or r2r
        p, i = read_fgr2r(fg, split) if fg is not None else read_r2r(r2r, split)
        path_frames.append(p)
        instr_frames.append(i)
        tell(f"{files[split].name}", 0.6 + 0.35 * (n + 1) / len(splits))
    paths = pd.concat(path_frames, ignore_index=True)
    instructions = pd.concat(instr_frames, ignore_index=True)
    check_paths_against_graph(paths, viewpoints, edges if check_hops else None, files)
    tell("validated", 1.0)
    return {"viewpoints": viewpoints, "edges": edges, "paths": paths, "instructions": instructions}

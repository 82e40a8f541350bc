"""Matterport3D navigation graphs and region (room) labels -> canonical tables.

Tables (DESIGN.md): viewpoints (scan, viewpoint, x, y, z, height, included, room) and
edges (scan, src, dst, distance, heading, elevation).

Angle convention (Matterport3D simulator, also what R2R's path ``heading`` uses):
world frame with z up; heading is measured from the +y axis *clockwise* (towards +x),
``heading = atan2(dx, dy)`` wrapped to [0, 2*pi); elevation is positive upwards,
``elevation = atan2(dz, hypot(dx, dy))``. Both are taken from the camera positions in
the poses, so they are the direction a follower must look to face the next viewpoint.
"""
from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import pandas as pd

from pipeline.errors import InputError

# Scan ids become file names (<scan>_connectivity.json): anything else could escape the
# directory or collide, so only plain identifiers are accepted.
SCAN_ID_RE = re.compile(r"[A-Za-z0-9_-]+")

CONNECTIVITY_SUFFIX = "_connectivity.json"


def connectivity_file(conn_dir, scan: str) -> Path:
    """``<conn_dir>/<scan>_connectivity.json``: the one place a graph's file name is made."""
    return Path(conn_dir) / f"{scan}{CONNECTIVITY_SUFFIX}"
# Released poses are orthonormal to ~5e-6 (6 printed decimals); 1e-3 leaves room for rounding.
POSE_TOL = 1e-3

# Matterport3D region-classification label ids -> names. The table is NOT published with
# the label files; it is inferred from co-occurrence (see shared/data/SOURCES.md), so treat
# the names as a best guess.
ROOM_NAMES = {
    1: "office", 2: "lounge", 3: "family room", 4: "entryway", 5: "dining room",
    6: "living room", 7: "stairs", 8: "kitchen", 9: "porch", 10: "bathroom",
    11: "bedroom", 12: "hallway",
}

VIEWPOINT_COLUMNS = ["scan", "viewpoint", "x", "y", "z", "height", "included", "room"]
EDGE_COLUMNS = ["scan", "src", "dst", "distance", "heading", "elevation"]
ROOM_COLUMNS = ["scan", "viewpoint", "room"]

Progress = Callable[[str, float], None]


def is_plain_id(value) -> bool:
    return isinstance(value, str) and SCAN_ID_RE.fullmatch(value) is not None


def check_scan_id(scan, file, record=None, field="scan") -> str:
    """Return ``scan`` if it is a plain identifier, else raise InputError."""
    if not is_plain_id(scan):
        raise InputError(file, record, field, "a plain scan id matching [A-Za-z0-9_-]+", scan)
    return scan


def load_json(file):
    """json.load with malformed JSON reported as InputError naming line and column."""
    try:
        with open(file, "rb") as fh:
            return json.load(fh)
    except json.JSONDecodeError as e:
        raise InputError(file, f"line {e.lineno} column {e.colno}", None, "valid JSON", e.msg) from None
    except UnicodeDecodeError as e:
        raise InputError(file, f"byte {e.start}", None, "UTF-8 text", e.reason) from None


def list_scans(conn_dir) -> list[str]:
    """Scans of a connectivity directory: scans.txt when present, else every graph file."""
    conn_dir = Path(conn_dir)
    listing = conn_dir / "scans.txt"
    if listing.is_file():
        scans = []
        for lineno, line in enumerate(listing.read_text().splitlines(), 1):
            if line.strip():
                scans.append(check_scan_id(line.strip(), listing, f"line {lineno}"))
        return scans
    files = sorted(conn_dir.glob("*" + CONNECTIVITY_SUFFIX))
    if not files:
        raise FileNotFoundError(f"{conn_dir}: no scans.txt and no *{CONNECTIVITY_SUFFIX} files")
    return [check_scan_id(f.name[: -len(CONNECTIVITY_SUFFIX)], f, None, "file name") for f in files]


def _parse_graph(file: Path, scan: str):
    """One connectivity file -> (ids, positions (N,3), height (N,), included (N,), unobstructed (N,N))."""
    recs = load_json(file)
    if not isinstance(recs, list) or not recs:
        raise InputError(file, None, None, "a non-empty JSON list of viewpoint records", type(recs).__name__)
    n = len(recs)
    # One O(N) pass for structure so errors can name the record; the O(N^2) work below is numpy.
    ids = []
    for i, r in enumerate(recs):
        if not isinstance(r, dict):
            raise InputError(file, f"#{i}", None, "a JSON object", type(r).__name__)
        name = r.get("image_id")
        rid = name if isinstance(name, str) else f"#{i}"
        for key in ("image_id", "pose", "included", "unobstructed", "height"):
            if key not in r:
                raise InputError(file, rid, key, "a required field", "missing")
        if not isinstance(name, str) or not name:
            raise InputError(file, rid, "image_id", "a non-empty string", name)
        if not isinstance(r["included"], bool):
            raise InputError(file, rid, "included", "true or false", r["included"])
        if not isinstance(r["pose"], list) or len(r["pose"]) != 16:
            raise InputError(file, rid, "pose", "a list of 16 numbers (4x4 row-major)", r["pose"])
        if not isinstance(r["unobstructed"], list) or len(r["unobstructed"]) != n:
            raise InputError(file, rid, "unobstructed", f"a list of {n} booleans (one per viewpoint)",
                             r["unobstructed"])
        # `visible` is not used here, but a ragged one means the file is not a graph of n viewpoints.
        if "visible" in r and (not isinstance(r["visible"], list) or len(r["visible"]) != n):
            raise InputError(file, rid, "visible", f"a list of {n} booleans (one per viewpoint)", r["visible"])
        ids.append(name)
    if len(set(ids)) != n:
        dup = pd.Series(ids)[pd.Series(ids).duplicated()].iloc[0]
        raise InputError(file, dup, "image_id", "viewpoint ids unique within a scan", dup)
    try:
        pose = np.asarray([r["pose"] for r in recs], dtype=np.float64)
        height = np.asarray([r["height"] for r in recs], dtype=np.float64)
    except (TypeError, ValueError):
        for r in recs:  # failure path only: find the offending record
            for key in ("pose", "height"):
                try:
                    np.asarray(r[key], dtype=np.float64)
                except (TypeError, ValueError):
                    raise InputError(file, r["image_id"], key, "numbers", r[key]) from None
        raise
    unob = np.asarray([r["unobstructed"] for r in recs])
    if unob.dtype != np.bool_:
        bad = next(r for r in recs if not all(isinstance(v, bool) for v in r["unobstructed"]))
        raise InputError(file, bad["image_id"], "unobstructed", "booleans", bad["unobstructed"])
    finite = np.isfinite(pose).all(axis=1) & np.isfinite(height)
    if not finite.all():
        raise InputError(file, ids[int(np.argmin(finite))], "pose/height", "finite numbers", "NaN/inf")
    # The pose maps the skybox frame to the world: a rotation (R R^T = I, det +1) plus a
    # translation, last row (0, 0, 0, 1). Anything else would give wrong headings silently.
    m = pose.reshape(n, 4, 4)
    rot = m[:, :3, :3]
    err = np.abs(np.einsum("nij,nkj->nik", rot, rot) - np.eye(3)).max(axis=(1, 2))
    bad = (err > POSE_TOL) | (np.linalg.det(rot) < 0) | (np.abs(m[:, 3] - [0, 0, 0, 1]).max(axis=1) > POSE_TOL)
    if bad.any():
        k = int(np.argmax(bad))
        raise InputError(file, ids[k], "pose", "a rigid 4x4 transform (orthonormal rotation, det +1, "
                         "last row 0 0 0 1)", f"|R R^T - I| = {err[k]:.3g}, det {np.linalg.det(rot[k]):.3g}, "
                         f"last row {m[k, 3].tolist()}")
    included = np.asarray([r["included"] for r in recs], dtype=bool)
    # Camera position is the translation column of the row-major 4x4 pose.
    pos = pose[:, [3, 7, 11]]
    return np.asarray(ids, dtype=object), pos, height, included, unob


def edge_geometry(src_pos: np.ndarray, dst_pos: np.ndarray):
    """(distance, heading, elevation) from src to dst positions (M,3), simulator convention."""
    d = dst_pos - src_pos
    horiz = np.hypot(d[:, 0], d[:, 1])
    distance = np.sqrt(horiz**2 + d[:, 2] ** 2)
    heading = np.mod(np.arctan2(d[:, 0], d[:, 1]), 2 * np.pi)  # clockwise from +y
    heading[heading >= 2 * np.pi] = 0.0  # mod of a tiny negative rounds up to 2*pi
    elevation = np.arctan2(d[:, 2], horiz)
    return distance, heading, elevation


def read_connectivity(conn_dir, scans: Iterable[str] | None = None, progress: Progress | None = None):
    """Read ``<scan>_connectivity.json`` graphs -> (viewpoints_df, edges_df).

    ``scans`` None means every scan of the directory (scans.txt, else all files). Edges are
    the ordered pairs (i, j), i != j, with ``unobstructed[i][j]`` true and both viewpoints
    included; ``room`` is left missing (see ``attach_rooms``).
    """
    conn_dir = Path(conn_dir)
    scans = list_scans(conn_dir) if scans is None else list(scans)
    for scan in scans:  # all ids before any file name is built from one
        check_scan_id(scan, conn_dir, None, "scans")
    vparts, eparts = [], []
    for k, scan in enumerate(scans):
        file = connectivity_file(conn_dir, scan)
        if not file.is_file():
            raise InputError(file, None, None, f"the connectivity graph of scan {scan}", "no such file")
        ids, pos, height, included, unob = _parse_graph(file, scan)
        vparts.append((scan, ids, pos, height, included))
        mask = unob & included[:, None] & included[None, :]
        np.fill_diagonal(mask, False)
        i, j = np.nonzero(mask)
        dist, head, elev = edge_geometry(pos[i], pos[j])
        eparts.append((scan, ids[i], ids[j], dist, head, elev))
        if progress is not None:
            progress(f"connectivity {scan}", (k + 1) / len(scans))

    def col(parts, idx, dtype=None):
        return np.concatenate([p[idx] for p in parts]) if parts else np.empty(0, dtype=dtype or object)

    nv = [len(p[1]) for p in vparts]
    ne = [len(p[1]) for p in eparts]
    pos = np.concatenate([p[2] for p in vparts]) if vparts else np.empty((0, 3))
    viewpoints = pd.DataFrame({
        "scan": pd.Series(np.repeat([p[0] for p in vparts], nv).astype(object), dtype="str"),
        "viewpoint": pd.Series(col(vparts, 1), dtype="str"),
        "x": pos[:, 0], "y": pos[:, 1], "z": pos[:, 2],
        "height": col(vparts, 3, np.float64).astype(np.float64),
        "included": col(vparts, 4, bool).astype(bool),
        "room": pd.Series(np.full(sum(nv), None, dtype=object), dtype="str"),
    })
    edges = pd.DataFrame({
        "scan": pd.Series(np.repeat([p[0] for p in eparts], ne).astype(object), dtype="str"),
        "src": pd.Series(col(eparts, 1), dtype="str"),
        "dst": pd.Series(col(eparts, 2), dtype="str"),
        "distance": col(eparts, 3, np.float64).astype(np.float64),
        "heading": col(eparts, 4, np.float64).astype(np.float64),
        "elevation": col(eparts, 5, np.float64).astype(np.float64),
    })
    return viewpoints, edges


# ---------------------------------------------------------------------------- rooms

_IMAGE_RE = r"(?:^|/)([A-Za-z0-9_-]+)/([A-Za-z0-9_-]+)\.jpe?g$"


def _read_lines(file: Path) -> list[str]:
    lines = file.read_text().splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    return lines


def _read_matterport_pair(image_file: Path, label_file: Path) -> pd.DataFrame:
    images, labels = _read_lines(image_file), _read_lines(label_file)
    if len(images) != len(labels):
        # the record is the first line that has no partner in the other file
        short = label_file if len(labels) < len(images) else image_file
        raise InputError(short, f"line {min(len(images), len(labels)) + 1}", None,
                         f"{len(images) if short is label_file else len(labels)} lines, one per line of "
                         f"{(image_file if short is label_file else label_file).name}",
                         f"{min(len(images), len(labels))} lines")
    parts = pd.Series(images, dtype="str").str.strip().str.extract(_IMAGE_RE)
    bad = parts[0].isna().to_numpy()
    if bad.any():
        k = int(np.argmax(bad))
        raise InputError(image_file, f"line {k + 1}", "image path", "'<scan>/<pano_id>.jpg'", images[k])
    ids = pd.to_numeric(pd.Series(labels).str.strip(), errors="coerce")
    ok = ids.notna() & ids.isin(list(ROOM_NAMES))
    if not ok.all():
        k = int(np.argmin(ok.to_numpy()))
        raise InputError(label_file, f"line {k + 1}", "label", "an integer 1..12", labels[k])
    return pd.DataFrame({
        "scan": parts[0].to_numpy(), "viewpoint": parts[1].to_numpy(),
        "room": ids.astype(int).map(ROOM_NAMES).to_numpy(),
    })


def _read_room_table(file: Path) -> pd.DataFrame:
    if file.suffix == ".parquet":
        df = pd.read_parquet(file)
    else:
        df = pd.read_csv(file, sep="\t", dtype=str, keep_default_na=False, na_values=[""])
    for c in ROOM_COLUMNS:
        if c not in df.columns:
            raise InputError(file, None, c, f"a column '{c}' (table needs {', '.join(ROOM_COLUMNS)})",
                             list(df.columns))
    df = df[ROOM_COLUMNS].dropna(subset=["room"])
    ok = df["scan"].astype("str").str.fullmatch(SCAN_ID_RE.pattern).fillna(False).to_numpy(bool)
    if not ok.all():
        k = int(np.argmin(ok))
        raise InputError(file, f"row {k}", "scan", "a plain scan id matching [A-Za-z0-9_-]+", df["scan"].iloc[k])
    return df


def read_room_labels(rooms) -> pd.DataFrame:
    """Room label per viewpoint -> DataFrame (scan, viewpoint, room); one row per viewpoint.

    ``rooms`` is either a Matterport region-classification directory holding
    ``{train,test}_room_pano_image.txt`` / ``..._label.txt`` pairs (ids named by the inferred
    ``ROOM_NAMES``), or a Parquet / TSV table with columns scan, viewpoint, room (extra
    columns such as the embedded world's ``room_id`` are ignored). A directory without the
    Matterport files is searched for ``viewpoint_rooms.{parquet,tsv}``.
    """
    rooms = Path(rooms)
    if rooms.is_dir():
        frames = []
        for part in ("train", "val", "test"):
            img, lab = rooms / f"{part}_room_pano_image.txt", rooms / f"{part}_room_pano_label.txt"
            if img.is_file() != lab.is_file():
                raise InputError(lab if img.is_file() else img, None, None, "an image/label file pair", "missing")
            if img.is_file():
                frames.append((img, _read_matterport_pair(img, lab)))
        if not frames:
            for name in ("viewpoint_rooms.parquet", "viewpoint_rooms.tsv"):
                if (rooms / name).is_file():
                    frames.append((rooms / name, _read_room_table(rooms / name)))
                    break
        if not frames:
            raise FileNotFoundError(f"{rooms}: no *_room_pano_image.txt/label.txt pair and no viewpoint_rooms table")
    elif rooms.is_file():
        frames = [(rooms, _read_room_table(rooms))]
    else:
        raise FileNotFoundError(f"{rooms}: no such room label file or directory")
    df = pd.concat([f for _, f in frames], ignore_index=True).astype("str")
    df = df.drop_duplicates(ignore_index=True)
    dup = df.duplicated(["scan", "viewpoint"], keep=False).to_numpy()
    if dup.any():
        k = int(np.argmax(dup))
        scan, vp = df["scan"].iloc[k], df["viewpoint"].iloc[k]
        clash = sorted(df.loc[(df["scan"] == scan) & (df["viewpoint"] == vp), "room"])
        where = rooms if len(frames) > 1 else frames[0][0]
        raise InputError(where, f"{scan}/{vp}", "room", "one room label per viewpoint", clash)
    return df.reset_index(drop=True)


def attach_rooms(viewpoints: pd.DataFrame, rooms: pd.DataFrame) -> pd.DataFrame:
    """viewpoints with ``room`` filled from a (scan, viewpoint, room) table; unknown stay missing.

    Labels for viewpoints that are not in the graphs are ignored (the Matterport label
    files cover scans a user may not have imported).
    """
    keyed = rooms.set_index(["scan", "viewpoint"])["room"]
    idx = pd.MultiIndex.from_arrays([viewpoints["scan"], viewpoints["viewpoint"]])
    found = keyed.reindex(idx).to_numpy()
    out = viewpoints.copy()
    out["room"] = pd.Series(found, index=out.index, dtype="str")
    return out

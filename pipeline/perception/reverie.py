"""REVERIE objects as the object source of real R2R: boxes, classes and 3-D geometry per view.

Real R2R has no imagery here, so no detector can run; REVERIE publishes what a detector
would give: per R2R viewpoint ``BBox/{scan}_{viewpoint}.json`` = ``{viewpoint: {object_id:
{name, visible_pos: [view 0..35], bbox2d: [[x, y, w, h] per visible view]}}}`` in pixels of
the 640x480 R2R view (VFOV 60, view = 12 * elevation_row + heading_step), and
``objpos.json`` = ``{scan: {object_id: [x, y, z]}}``, the 3-D centre of every house object in
the connectivity frame (z up, metres). Only objects within about 2 m of the camera are listed,
and walls, floors, ceilings and most doors are left out (``../shared/data/SOURCES.md``).

This module turns them into the canonical tables the detector path writes:

- :func:`to_detections` -> ``detections`` (scan, viewpoint, view, det, class_id, class_name,
  score, x1, y1, x2, y2, roi_row) plus ``object_id``, ``raw_name``, ``mpcat40``,
  ``mpcat40_index``, ``area``, ``source`` = "reverie". ``class_name`` is the clean Matterport
  category of the raw label (``category_mapping.tsv``; REVERIE writes ``#`` for a space and
  keeps the raw typos, which the mapping resolves). ``score`` = 1: these are annotations.
  **Top-K per view** (K = 6, the paper's): the K largest boxes by pixel area, ties by
  ascending object id; ``det`` is that rank. A larger box is a nearer or bigger object, what
  a person would name first, and area is the one saliency measure every box has.
- :func:`roi_features` -> the per-object feature the speakers read as the ROI feature: GloVe
  of the class name plus the 2-D geometry of the box (no pixels exist to pool from).
- :func:`lift` -> ``objects3d``: the centre from objpos relative to the viewpoint's camera
  (the connectivity pose translation): ``pos_x/y/z`` (world axes = the lifting stage's agent
  frame on Matterport data: x east, y north, z up), ``distance``, ``heading`` (clockwise from
  +y, [0, 2 pi)) and ``elevation`` of the centre, ``rel_heading`` / ``rel_elevation`` of the
  centre relative to the view the box is in, the box centre ``cx``, ``cy`` (0..1) and a
  **size estimated** from the box's angular extent at the centre's distance (``size_estimated``
  = True: REVERIE publishes no sizes). One object keeps one ``object_id`` (also written as
  ``object_group``, the lifting stage's "same object across views" column) in every view.
- :func:`view_descriptors` -> a per-view stand-in for a ResNet feature for every speaker: the
  classes visible in each view, weighted by box area.
- :func:`derive_far_boxes` (``[PrecomputeBoxes] far_radius``, off by default) -> objects placed at
  farther viewpoints that see them, ``derived`` = True, ``source`` = "reverie_derived"; they rank
  after REVERIE's own boxes in the top-K and are never the truth of Score's landmark figures.

Size estimate. Per view the box spans the angles ``a_w = atan((x2 - W/2)/f) - atan((x1 -
W/2)/f)`` and ``a_h`` likewise in y; at the centre's distance ``d`` that is ``w = 2 d tan(a_w /
2)`` wide and ``h = 2 d tan(a_h / 2)`` high. One estimate per object and viewpoint is kept, from
the view whose optical axis is closest to the object's centre (the least cut and least distorted
box), so all views of an object agree. Depth along the view is not visible in a box; it is taken
equal to the width (``extent_x = extent_y = w``, ``extent_z = h``, ``size = w * w * h`` m^3), the
same "as deep as wide" assumption the depth-based lifting makes for its tolerance. Boxes cut by
the view border (``truncated``) under-estimate.

Bad input. Structural errors raise :class:`pipeline.errors.InputError` naming the file and the
``viewpoint/object`` key: a BBox file whose name is not ``{scan}_{viewpoint}.json`` of a graph
viewpoint, a top-level key that is not that viewpoint, a ``visible_pos`` / ``bbox2d`` length
mismatch, a view outside 0..35 or repeated, a box that is not four finite numbers, a malformed
objpos entry. Content the pipeline can go without is a documented, counted skip (the counts go
into the stage's quality JSON): an object with an empty ``visible_pos`` (REVERIE has 10,233),
a box with no pixel inside the 640x480 view (boxes partly outside are clipped and counted), a raw
name absent from the mapping (dropped, names listed), an included graph viewpoint with no BBox
file, and an object id missing from objpos.json (kept as a 2-D detection, ``valid`` = False,
``reason`` = "no_position" in objects3d, like a box the depth lifting cannot measure).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

import numpy as np
import pandas as pd

from pipeline.dataset.connectivity import load_json
from pipeline.errors import InputError
from pipeline.perception import camera

VIEW_W, VIEW_H = 640, 480
FOCAL = (VIEW_H / 2) / np.tan(np.deg2rad(camera.VFOV_DEG) / 2)  # 415.69 px
TOP_K = 6
SOURCE = "reverie"
BBOX_SUBDIR = "BBox"
OBJPOS_FILE = "objpos.json"
N_MPCAT40 = 42  # mpcat40 indices 0 (void) .. 41 (unlabeled)

DERIVED_SOURCE = "reverie_derived"
# a derived object's centre lies between 2 m below and 1 m above the camera (~1.5 m over the floor): the same storey
FLOOR_BELOW, FLOOR_ABOVE = 2.0, 1.0

DETECTION_COLUMNS = ["scan", "viewpoint", "view", "det", "class_id", "class_name", "score", "x1", "y1", "x2", "y2",
                     "roi_row", "object_id", "raw_name", "mpcat40", "mpcat40_index", "area", "source", "derived"]
# the depth lifting's OUT_COLUMNS (pipeline/perception/lift.py), then what REVERIE adds
OBJECT_COLUMNS = ["scan", "viewpoint", "view", "det", "class_id", "class_name", "score", "roi_row",
                  "cx", "cy", "pos_x", "pos_y", "pos_z", "distance", "size", "extent_x", "extent_y", "extent_z",
                  "n_points", "valid", "reason", "truncated", "whole_box", "gt_object_id", "object_group",
                  "object_id", "heading", "elevation", "rel_heading", "rel_elevation", "size_estimated",
                  "raw_name", "mpcat40", "source", "derived"]
ROI_GEOMETRY = ["sin_heading", "cos_heading", "sin_elevation", "cos_elevation", "angular_width", "angular_height",
                "area_fraction"]


# counted skips and sizes of one scan (read_scan_boxes + to_detections); a merge sums them
COUNT_KEYS = ("files", "objects", "objects_not_visible", "boxes", "viewpoints_without_file", "boxes_unmapped",
              "boxes_outside_view", "boxes_clipped", "boxes_beyond_top_k", "detections")
# what derive_far_boxes adds (zero with far_radius = 0)
DERIVED_COUNT_KEYS = ("derivable_objects", "derived_pairs", "pairs_outside_views", "derived_boxes",
                      "derived_detections")


def _empty_counts() -> dict:
    return {"files": 0, "objects": 0, "objects_not_visible": 0, "boxes": 0, "viewpoints_without_file": 0}


# ----------------------------------------------------------------------------- category mapping

def read_category_mapping(path) -> pd.DataFrame:
    """``category_mapping.tsv`` -> DataFrame indexed by ``raw_category`` with ``category``,
    ``mpcat40``, ``mpcat40_index`` and ``class_id`` (1 + rank of the category among the sorted
    categories; 0 is the detector's background). A raw label without a category (one row,
    'ceiling design') keeps its raw label as the category."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, None, None, "the Matterport3D category_mapping.tsv", "no such file")
    m = pd.read_csv(path, sep="\t", dtype=str, keep_default_na=False)
    need = ["raw_category", "category", "mpcat40index", "mpcat40"]
    missing = [c for c in need if c not in m.columns]
    if missing:
        raise InputError(path, "header", missing[0], f"tab-separated columns including {need}", list(m.columns))
    raw = m["raw_category"].str.strip()
    dup = raw.duplicated()
    if dup.any():
        k = int(np.argmax(dup.to_numpy()))
        raise InputError(path, f"line {k + 2}", "raw_category", "each raw label once", raw.iloc[k])
    idx = pd.to_numeric(m["mpcat40index"], errors="coerce")
    bad = idx.isna() | (idx < 0) | (idx >= N_MPCAT40)
    if bad.any():
        k = int(np.argmax(bad.to_numpy()))
        raise InputError(path, f"line {k + 2} ({raw.iloc[k]})", "mpcat40index", f"an integer 0..{N_MPCAT40 - 1}",
                         m["mpcat40index"].iloc[k])
    cat = m["category"].str.strip()
    cat = cat.where(cat != "", raw)
    cats = sorted(cat.unique())
    out = pd.DataFrame({"category": cat.to_numpy(), "mpcat40": m["mpcat40"].str.strip().to_numpy(),
                        "mpcat40_index": idx.astype(np.int64).to_numpy(),
                        "class_id": np.searchsorted(cats, cat.to_numpy()).astype(np.int64) + 1},
                       index=pd.Index(raw.to_numpy(), name="raw_category"))
    out.attrs["source"] = str(path)
    return out


def normalise_raw(names: pd.Series) -> pd.Series:
    """REVERIE's raw labels write '#' for a space ('bath#cabinet'); the mapping has spaces."""
    return names.str.replace("#", " ", regex=False).str.strip()


# ----------------------------------------------------------------------------- BBox files

def scan_files(bbox_dir, scan: str, names: Iterable[str] | None = None) -> dict[str, Path]:
    """{viewpoint: file} of one scan's BBox files (``{scan}_{viewpoint}.json``), sorted.
    ``names``: the directory's file names when already listed (one listing for many scans)."""
    bbox_dir = Path(bbox_dir)
    out = {}
    for name in (os.listdir(bbox_dir) if names is None else names):
        if name.startswith(scan) and name.endswith(".json"):
            s, _, vp = name[:-5].rpartition("_")
            if s == scan:  # a scan id may itself contain '_': keep only exact owners
                out[vp] = bbox_dir / name
    return dict(sorted(out.items()))


def read_scan_boxes(bbox_dir, scan: str, viewpoints: pd.DataFrame, names: Iterable[str] | None = None
                    ) -> tuple[pd.DataFrame, dict]:
    """Every box of one scan's BBox files -> (boxes, counts).

    ``viewpoints``: the scan's rows of the viewpoints table (``viewpoint``, ``included``), the
    graph a file name must name. boxes: scan, viewpoint, object_id (int64), raw_name (as in the
    file), view, x, y, w, h (float64, pixels). Raises InputError on structural errors (module
    docstring); counts: files, objects, objects_not_visible, boxes, viewpoints_without_file.
    ``names``: see :func:`scan_files`.
    """
    bbox_dir = Path(bbox_dir)
    graph = set(viewpoints["viewpoint"].astype(str))
    files = scan_files(bbox_dir, scan, names)
    counts = _empty_counts()
    inc = viewpoints.loc[viewpoints["included"].astype(bool), "viewpoint"].astype(str)
    counts["viewpoints_without_file"] = int((~inc.isin(list(files))).sum())
    vp_of, oid_of, name_of, nvis, views, boxes = [], [], [], [], [], []
    where: list[tuple[Path, str]] = []  # (file, "viewpoint/object") of each object, for errors
    for vp, file in files.items():
        if vp not in graph:
            raise InputError(file, vp, "file name", f"{scan}_<viewpoint of the {scan} connectivity graph>.json",
                             file.name)
        data = load_json(file)
        if not isinstance(data, dict) or list(data) != [vp]:
            got = list(data)[:3] if isinstance(data, dict) else type(data).__name__
            raise InputError(file, "top level", None, f"one key, the file's viewpoint {vp}", got)
        objs = data[vp]
        if not isinstance(objs, dict):
            raise InputError(file, vp, None, "an object {object_id: {name, visible_pos, bbox2d}}", type(objs).__name__)
        counts["files"] += 1
        for oid, o in objs.items():
            rec = f"{vp}/{oid}"
            if not oid.isdigit():
                raise InputError(file, rec, "object id", "a non-negative integer id (a key of objpos.json)", oid)
            if not isinstance(o, dict) or not all(k in o for k in ("name", "visible_pos", "bbox2d")):
                raise InputError(file, rec, None, "an object with name, visible_pos, bbox2d",
                                 sorted(o) if isinstance(o, dict) else type(o).__name__)
            vis, bb, name = o["visible_pos"], o["bbox2d"], o["name"]
            if not isinstance(name, str) or not name.strip():
                raise InputError(file, rec, "name", "a raw Matterport3D label", name)
            if not isinstance(vis, list) or not isinstance(bb, list):
                raise InputError(file, rec, "visible_pos/bbox2d", "two lists", (type(vis).__name__, type(bb).__name__))
            if len(vis) != len(bb):
                raise InputError(file, rec, "bbox2d", f"{len(vis)} boxes, one per visible_pos entry", f"{len(bb)} boxes")
            counts["objects"] += 1
            if not vis:  # listed but seen in no view: nothing to place in a view
                counts["objects_not_visible"] += 1
                continue
            vp_of.append(vp)
            oid_of.append(int(oid))
            name_of.append(name)
            nvis.append(len(vis))
            where.append((file, rec))
            views.extend(vis)
            boxes.extend(bb)
    n = np.asarray(nvis, np.int64)
    obj_of_box = np.repeat(np.arange(len(n)), n)

    def fail(box: int, field: str, expected: str, got):
        f, rec = where[obj_of_box[box]]
        raise InputError(f, rec, field, expected, got)

    try:
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4) if boxes else np.zeros((0, 4))
        ok = len(b) == len(boxes)
    except (ValueError, TypeError):
        ok = False
    if not ok:  # ragged or non-numeric: find the first offender (error path only)
        for i, x in enumerate(boxes):
            if not (isinstance(x, list) and len(x) == 4 and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                                  for v in x)):
                fail(i, "bbox2d", "[x, y, w, h]: four numbers", x)
    bad = ~np.isfinite(b).all(1)
    if bad.any():
        k = int(np.argmax(bad))
        fail(k, "bbox2d", "finite numbers", boxes[k])
    try:
        v = np.asarray(views, dtype=np.float64) if views else np.zeros(0)
    except (ValueError, TypeError):
        k = next(i for i, x in enumerate(views) if not isinstance(x, (int, float)) or isinstance(x, bool))
        fail(k, "visible_pos", "view indices 0..35", views[k])
    bad = (v != np.round(v)) | (v < 0) | (v >= camera.N_VIEWS) | ~np.isfinite(v)
    if bad.any():
        k = int(np.argmax(bad))
        fail(k, "visible_pos", f"view indices 0..{camera.N_VIEWS - 1}", views[k])
    v = v.astype(np.int64)
    # an object's views are consecutive boxes: a repeated view is a repeat within its run
    run = np.repeat(np.arange(len(n)), n)
    order = np.lexsort((v, run))
    rep = np.flatnonzero((np.diff(run[order]) == 0) & (np.diff(v[order]) == 0))
    if len(rep):
        fail(int(order[rep[0] + 1]), "visible_pos", "each view once per object", int(v[order[rep[0] + 1]]))
    df = pd.DataFrame({"scan": np.full(len(v), scan, dtype=object),
                       "viewpoint": np.asarray(vp_of, dtype=object)[obj_of_box],
                       "object_id": np.asarray(oid_of, np.int64)[obj_of_box],
                       "raw_name": np.asarray(name_of, dtype=object)[obj_of_box],
                       "view": v, "x": b[:, 0], "y": b[:, 1], "w": b[:, 2], "h": b[:, 3]})
    counts["boxes"] = len(df)
    return df, counts


# ----------------------------------------------------------------------------- detections

def to_detections(boxes: pd.DataFrame, mapping: pd.DataFrame, top_k: int = TOP_K) -> tuple[pd.DataFrame, dict]:
    """Boxes (:func:`read_scan_boxes`) -> the canonical detections table (module docstring) and
    counts: boxes_unmapped (+ unmapped_names), boxes_outside_view, boxes_clipped,
    boxes_beyond_top_k, detections."""
    if top_k < 1:
        raise ValueError(f"top_k must be >= 1, got {top_k}")
    counts = {}
    key = normalise_raw(boxes["raw_name"].astype(str))
    pos = mapping.index.get_indexer(key)
    unmapped = pos < 0
    counts["boxes_unmapped"] = int(unmapped.sum())
    counts["unmapped_names"] = sorted(boxes.loc[unmapped, "raw_name"].unique().tolist())[:50]
    b = boxes[~unmapped]
    pos = pos[~unmapped]
    x1, y1 = b["x"].to_numpy(), b["y"].to_numpy()
    x2, y2 = x1 + b["w"].to_numpy(), y1 + b["h"].to_numpy()
    derived = b["derived"].to_numpy(bool) if "derived" in b else np.zeros(len(b), bool)
    # a box with no pixel inside the view cannot be a view's object (w or h <= 0 included)
    outside = (x2 <= np.maximum(x1, 0)) | (y2 <= np.maximum(y1, 0)) | (x1 >= VIEW_W) | (y1 >= VIEW_H) | \
        (x2 <= 0) | (y2 <= 0)
    counts["boxes_outside_view"] = int(outside.sum())
    keep = ~outside
    x1c, y1c = np.clip(x1, 0, VIEW_W), np.clip(y1, 0, VIEW_H)
    x2c, y2c = np.clip(x2, 0, VIEW_W), np.clip(y2, 0, VIEW_H)
    clipped = keep & ((x1c != x1) | (y1c != y1) | (x2c != x2) | (y2c != y2))
    counts["boxes_clipped"] = int(clipped.sum())
    m = mapping.iloc[pos[keep]]
    d = pd.DataFrame({
        "scan": b["scan"].to_numpy()[keep], "viewpoint": b["viewpoint"].to_numpy()[keep],
        "view": b["view"].to_numpy()[keep].astype(np.int64),
        "class_id": m["class_id"].to_numpy(), "class_name": m["category"].to_numpy(),
        "score": 1.0, "x1": x1c[keep], "y1": y1c[keep], "x2": x2c[keep], "y2": y2c[keep],
        "object_id": b["object_id"].to_numpy()[keep], "raw_name": b["raw_name"].to_numpy()[keep],
        "mpcat40": m["mpcat40"].to_numpy(), "mpcat40_index": m["mpcat40_index"].to_numpy(),
        "derived": derived[keep]})
    area = (d["x2"] - d["x1"]).to_numpy() * (d["y2"] - d["y1"]).to_numpy()
    d["area"] = area
    # top-K rule: REVERIE's own boxes before derived ones, then largest area first, ties by ascending
    # object id (a total order: reproducible)
    vpc = _codes(d["scan"], d["viewpoint"])
    view = d["view"].to_numpy()
    order = np.lexsort((d["object_id"].to_numpy(), -area, d["derived"].to_numpy(), view, vpc))
    d = d.iloc[order].reset_index(drop=True)
    det = _rank(vpc[order] * camera.N_VIEWS + view[order])
    counts["boxes_beyond_top_k"] = int((det >= top_k).sum())
    keep = det < top_k
    d = d[keep].reset_index(drop=True)
    d["det"] = det[keep]
    # ROI rows are stored per viewpoint in (view, det) order, which is this table's order
    d["roi_row"] = _rank(vpc[order][keep])
    d["source"] = np.where(d["derived"].to_numpy(bool), DERIVED_SOURCE, SOURCE).astype(object)
    counts["detections"] = len(d)
    counts["derived_detections"] = int(d["derived"].sum())
    return d[DETECTION_COLUMNS], counts


def _codes(*cols: pd.Series) -> np.ndarray:
    """Integer codes of the rows' key tuple, ordered like the sorted keys."""
    key = cols[0].astype(str).to_numpy(dtype=object)
    for c in cols[1:]:
        key = key + "\x00" + c.astype(str).to_numpy(dtype=object)
    if not len(key):
        return np.zeros(0, np.int64)
    return np.unique(key.astype(str), return_inverse=True)[1].astype(np.int64).reshape(-1)


def _rank(group: np.ndarray) -> np.ndarray:
    """Position of each row within its run of equal ``group`` values (rows sorted by group)."""
    n = len(group)
    if not n:
        return np.zeros(0, np.int64)
    start = np.r_[True, group[1:] != group[:-1]]
    first = np.maximum.accumulate(np.where(start, np.arange(n), 0))
    return (np.arange(n) - first).astype(np.int64)


def box_angles(det: pd.DataFrame) -> dict[str, np.ndarray]:
    """Angles of each box from its pixels: heading/elevation of the box centre (the view's angle
    plus the pixel offset through the pinhole, the convention of the VLN object features) and the
    angular width/height the box spans."""
    vh, ve = camera.view_angles()
    view = det["view"].to_numpy()
    x1, x2 = det["x1"].to_numpy(float), det["x2"].to_numpy(float)
    y1, y2 = det["y1"].to_numpy(float), det["y2"].to_numpy(float)
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    return {"heading": np.mod(vh[view] + np.arctan2(cx - VIEW_W / 2, FOCAL), 2 * np.pi),
            "elevation": ve[view] + np.arctan2(VIEW_H / 2 - cy, FOCAL),
            "angular_width": np.arctan2(x2 - VIEW_W / 2, FOCAL) - np.arctan2(x1 - VIEW_W / 2, FOCAL),
            "angular_height": np.arctan2(y2 - VIEW_H / 2, FOCAL) - np.arctan2(y1 - VIEW_H / 2, FOCAL)}


def class_words(names: Iterable[str]) -> set[str]:
    """Lower-case words of class names (the GloVe vocabulary to load)."""
    import re

    out = set()
    for n in names:
        out.update(w for w in re.split(r"[^a-z0-9']+", str(n).lower().replace("_", " ")) if w)
    return out


def encode_classes(names: np.ndarray, glove) -> np.ndarray:
    """(N, D) GloVe of each class name, encoding each distinct name once."""
    uniq, inv = np.unique(np.asarray(names, dtype=str), return_inverse=True)
    return glove.encode(uniq.tolist())[inv] if len(uniq) else np.zeros((len(names), glove.dim), np.float32)


def roi_features(det: pd.DataFrame, glove) -> np.ndarray:
    """(N, D + 7) float32 per detection, row-aligned with ``det``: GloVe(class_name) then
    ROI_GEOMETRY = sin/cos of the box centre's heading and elevation, the angular width and
    height (radians) and the box's fraction of the view. The class embedding is what an ROI
    feature of a detector carries about the object; the geometry places it, since no pixels
    exist here."""
    a = box_angles(det)
    geo = np.stack([np.sin(a["heading"]), np.cos(a["heading"]), np.sin(a["elevation"]), np.cos(a["elevation"]),
                    a["angular_width"], a["angular_height"], det["area"].to_numpy(float) / (VIEW_W * VIEW_H)], 1)
    return np.concatenate([encode_classes(det["class_name"].to_numpy(), glove), geo], 1).astype(np.float32)


# ----------------------------------------------------------------------------- 3-D

def read_objpos(path, scans: Iterable[str] | None = None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """objpos.json -> {scan: (object ids sorted int64, (n, 3) float64 centres)} for ``scans``
    (None = all). Raises InputError on a malformed entry."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, None, None, "REVERIE objpos.json ({scan: {object_id: [x, y, z]}})", "no such file")
    data = load_json(path)
    if not isinstance(data, dict):
        raise InputError(path, "top level", None, "an object {scan: {object_id: [x, y, z]}}", type(data).__name__)
    out = {}
    for scan in (sorted(data) if scans is None else scans):
        objs = data.get(scan, {})
        if not isinstance(objs, dict):
            raise InputError(path, scan, None, "an object {object_id: [x, y, z]}", type(objs).__name__)
        ids = list(objs)
        bad = [k for k in ids if not k.isdigit()]
        if bad:
            raise InputError(path, f"{scan}/{bad[0]}", "object id", "a non-negative integer id", bad[0])
        try:
            p = np.asarray([objs[k] for k in ids], dtype=np.float64).reshape(len(ids), 3)
        except (ValueError, TypeError):
            k = next(k for k in ids if not (isinstance(objs[k], list) and len(objs[k]) == 3))
            raise InputError(path, f"{scan}/{k}", None, "[x, y, z]: three numbers", objs[k]) from None
        fin = np.isfinite(p).all(1)
        if not fin.all():
            k = ids[int(np.argmin(fin))]
            raise InputError(path, f"{scan}/{k}", None, "finite coordinates", objs[k])
        i = np.asarray(ids, dtype=np.int64)
        order = np.argsort(i, kind="stable")
        out[scan] = (i[order], p[order])
    return out


def lift(det: pd.DataFrame, viewpoints: pd.DataFrame, objpos: dict[str, tuple[np.ndarray, np.ndarray]]
         ) -> tuple[pd.DataFrame, dict]:
    """Detections + objpos centres + camera positions -> the objects3d table (module docstring)
    and counts: rows, no_position (object id not in objpos.json), distinct_objects ((scan, id) pairs).

    ``viewpoints``: rows (scan, viewpoint, x, y, z) covering every detection's viewpoint."""
    n = len(det)
    scan, vp = det["scan"].to_numpy(dtype=object), det["viewpoint"].to_numpy(dtype=object)
    oid = det["object_id"].to_numpy(np.int64)
    vkey = pd.Index(viewpoints["scan"].astype(str) + "/" + viewpoints["viewpoint"].astype(str))
    vi = vkey.get_indexer(pd.Index(scan.astype(str) + "/" + vp.astype(str))) if n else np.zeros(0, np.int64)
    if (vi < 0).any():
        k = int(np.argmax(vi < 0))
        raise InputError(viewpoints.attrs.get("source", "viewpoints"), f"{scan[k]}_{vp[k]}", "viewpoint",
                         "a viewpoint of the connectivity graph for every detection", "missing")
    cam = viewpoints[["x", "y", "z"]].to_numpy(np.float64)[vi] if n else np.zeros((0, 3))
    centre = np.full((n, 3), np.nan)
    found = np.zeros(n, bool)
    for s in pd.unique(scan):  # one lookup per scan (few), vectorised over its rows
        rows = np.flatnonzero(scan == s)
        ids, p = objpos.get(s, (np.zeros(0, np.int64), np.zeros((0, 3))))
        j = np.clip(np.searchsorted(ids, oid[rows]), 0, max(len(ids) - 1, 0))
        hit = (ids[j] == oid[rows]) if len(ids) else np.zeros(len(rows), bool)
        centre[rows[hit]] = p[j[hit]]
        found[rows[hit]] = True
    d = centre - cam
    dist = np.linalg.norm(d, axis=1)
    head = np.mod(np.arctan2(d[:, 0], d[:, 1]), 2 * np.pi)
    elev = np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))
    vh, ve = camera.view_angles()
    view = det["view"].to_numpy(np.int64)
    a = box_angles(det)
    # per object and viewpoint, the size from the view whose axis is nearest the centre
    axis = camera.direction(vh[view], ve[view])
    cosang = np.einsum("ij,ij->i", np.nan_to_num(d), axis) / np.maximum(dist, 1e-9)
    w_view = 2 * dist * np.tan(a["angular_width"] / 2)
    h_view = 2 * dist * np.tan(a["angular_height"] / 2)
    c = np.where(found, cosang, -np.inf)
    vpc = _codes(det["scan"], det["viewpoint"])
    order = np.lexsort((-c, oid, vpc))  # per (viewpoint, object) the most central view first
    gs, go = vpc[order], oid[order]
    start = np.r_[True, (gs[1:] != gs[:-1]) | (go[1:] != go[:-1])] if n else np.zeros(0, bool)
    best = np.empty(n, np.int64)
    best[order] = order[np.maximum.accumulate(np.where(start, np.arange(n), 0))] if n else order
    w, h = w_view[best], h_view[best]
    x1, y1, x2, y2 = (det[c].to_numpy(float) for c in ("x1", "y1", "x2", "y2"))
    out = pd.DataFrame({
        "scan": scan, "viewpoint": vp, "view": view, "det": det["det"].to_numpy(np.int64),
        "class_id": det["class_id"].to_numpy(np.int64), "class_name": det["class_name"].to_numpy(),
        "score": det["score"].to_numpy(float), "roi_row": det["roi_row"].to_numpy(np.int64),
        "cx": (x1 + x2) / 2 / VIEW_W, "cy": (y1 + y2) / 2 / VIEW_H,
        "pos_x": d[:, 0], "pos_y": d[:, 1], "pos_z": d[:, 2], "distance": dist,
        "size": w * w * h, "extent_x": w, "extent_y": w, "extent_z": h,
        "n_points": np.zeros(n, np.int64), "valid": found,
        "reason": np.where(found, "ok", "no_position").astype(object),
        "truncated": (x1 <= 0) | (y1 <= 0) | (x2 >= VIEW_W) | (y2 >= VIEW_H),
        "whole_box": np.zeros(n, bool),
        # REVERIE boxes are the annotation: their own object id is the ground-truth id
        "gt_object_id": oid, "object_group": oid, "object_id": oid,
        "heading": head, "elevation": elev,
        "rel_heading": camera.wrap_angle(head - vh[view]), "rel_elevation": elev - ve[view],
        "size_estimated": np.ones(n, bool),
        "raw_name": det["raw_name"].to_numpy(), "mpcat40": det["mpcat40"].to_numpy(),
        "source": det["source"].to_numpy() if "source" in det else SOURCE,
        "derived": det["derived"].to_numpy(bool) if "derived" in det else np.zeros(n, bool)})
    sc = _codes(det["scan"])
    counts = {"rows": n, "no_position": int((~found).sum()),
              "distinct_objects": int(len(np.unique(sc * (int(oid.max()) + 1) + oid))) if n else 0}
    return out[OBJECT_COLUMNS], counts


def read_visibility(path) -> tuple[np.ndarray, np.ndarray]:
    """A connectivity file -> (viewpoint ids, ``visible`` (n, n) bool): a clear line between two
    panorama centres (wider than ``unobstructed``, which is also walkable)."""
    path = Path(path)
    recs = load_json(path)
    ids = np.asarray([r.get("image_id") for r in recs], dtype=object)
    rows = [r.get("visible") for r in recs]
    bad = next((k for k, v in enumerate(rows) if not isinstance(v, list) or len(v) != len(recs)), None)
    if bad is not None:
        raise InputError(path, ids[bad], "visible", f"a list of {len(recs)} booleans (one per viewpoint)", rows[bad])
    return ids, np.asarray(rows, dtype=bool)


def derive_far_boxes(boxes: pd.DataFrame, mapping: pd.DataFrame, viewpoints: pd.DataFrame,
                     objpos: dict[str, tuple[np.ndarray, np.ndarray]], visibility: tuple[np.ndarray, np.ndarray],
                     radius: float) -> tuple[pd.DataFrame, dict]:
    """REVERIE objects placed at the farther viewpoints of one scan that see them: boxes in
    :func:`read_scan_boxes`' columns plus ``derived`` = True, and counts.

    REVERIE lists an object only at viewpoints within about 2 m of it. An object listed at some
    viewpoint is derived at a viewpoint v that does not list it when (``bench/probe_far_objects.py``
    measures the rule; docs/DECISIONS.md "Far objects on R2R"): its centre is within ``radius``
    of v's camera; it is on v's storey (``FLOOR_BELOW`` below to ``FLOOR_ABOVE`` above the camera);
    and v sees a viewpoint that lists it (``visible``), i.e. it stands within 2 m of a place v has
    a clear line to. The occlusion test the data allows without meshes; furniture in between is
    not seen. Its box in each of v's 36 views that contains the centre: the centre projected by
    the view convention of :func:`box_angles`, the extent from the object's width and height
    estimated at its nearest listing viewpoint (:func:`lift`), seen at v's distance.
    """
    scan = str(boxes["scan"].iloc[0]) if len(boxes) else None
    empty = pd.DataFrame({c: pd.Series(dtype=t) for c, t in
                          [("scan", object), ("viewpoint", object), ("object_id", np.int64), ("raw_name", object),
                           ("view", np.int64), ("x", float), ("y", float), ("w", float), ("h", float),
                           ("derived", bool)]})
    counts = {"derived_pairs": 0, "derived_boxes": 0, "derivable_objects": 0, "pairs_outside_views": 0}
    if radius <= 0 or scan is None:
        return empty, counts
    listed, _ = to_detections(boxes, mapping, top_k=camera.N_VIEWS * 10 ** 6)
    o3, _ = lift(listed, viewpoints, objpos)
    o3 = o3[o3["valid"]].sort_values(["object_id", "distance", "viewpoint", "view"], kind="stable")
    size = o3.drop_duplicates("object_id")  # the estimate at the nearest listing viewpoint
    oid = size["object_id"].to_numpy(np.int64)
    counts["derivable_objects"] = len(oid)
    if not len(oid):
        return empty, counts
    ids, vis = visibility
    vrow = viewpoints.set_index(viewpoints["viewpoint"].astype(str))
    missing = [v for v in ids if str(v) not in vrow.index]
    if missing:
        raise InputError(viewpoints.attrs.get("source", "viewpoints"), f"{scan}_{missing[0]}", "viewpoint",
                         "every viewpoint of the connectivity file in the viewpoints table", "missing")
    vrow = vrow.loc[[str(v) for v in ids]]
    cam = vrow[["x", "y", "z"]].to_numpy(np.float64)
    included = vrow["included"].to_numpy(bool)
    pid, centres = objpos[scan]
    centre = centres[np.searchsorted(pid, oid)]
    col = {str(v): i for i, v in enumerate(ids)}
    row = {int(o): k for k, o in enumerate(oid)}
    pairs = listed[["viewpoint", "object_id"]].drop_duplicates()
    pairs = pairs[pairs["object_id"].isin(row)]
    lists = np.zeros((len(ids), len(oid)), dtype=bool)
    lists[pairs["viewpoint"].astype(str).map(col).to_numpy(), pairs["object_id"].map(row).to_numpy()] = True
    delta = centre[None, :, :] - cam[:, None, :]
    dist = np.linalg.norm(delta, axis=2)
    seen = (vis.astype(np.int32) @ lists.astype(np.int32)) > 0
    cand = (dist <= radius) & (delta[:, :, 2] >= -FLOOR_BELOW) & (delta[:, :, 2] <= FLOOR_ABOVE) & seen & ~lists
    cand &= included[:, None]
    v, o = np.nonzero(cand)
    if not len(v):
        return empty, counts
    d = delta[v, o]
    head = np.arctan2(d[:, 0], d[:, 1])
    elev = np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))
    half_w = np.arctan2(size["extent_x"].to_numpy()[o] / 2, dist[v, o])  # half the angle it spans at v
    half_h = np.arctan2(size["extent_z"].to_numpy()[o] / 2, dist[v, o])
    vh, ve = camera.view_angles()
    rel_h = camera.wrap_angle(head[:, None] - vh[None, :])  # (pairs, 36)
    rel_e = elev[:, None] - ve[None, :]
    cx = VIEW_W / 2 + FOCAL * np.tan(np.clip(rel_h, -1.5, 1.5))
    cy = VIEW_H / 2 - FOCAL * np.tan(np.clip(rel_e, -1.5, 1.5))
    inside = (np.abs(rel_h) < np.pi / 2) & (np.abs(rel_e) < np.pi / 2) & \
        (cx >= 0) & (cx < VIEW_W) & (cy >= 0) & (cy < VIEW_H)
    k, view = np.nonzero(inside)
    counts["derived_pairs"] = len(np.unique(k))  # a centre straight above or below the camera is in no view
    counts["pairs_outside_views"] = len(v) - counts["derived_pairs"]
    lim = np.pi / 2 - 1e-3
    x1 = VIEW_W / 2 + FOCAL * np.tan(np.clip(rel_h[k, view] - half_w[k], -lim, lim))
    x2 = VIEW_W / 2 + FOCAL * np.tan(np.clip(rel_h[k, view] + half_w[k], -lim, lim))
    y1 = VIEW_H / 2 - FOCAL * np.tan(np.clip(rel_e[k, view] + half_h[k], -lim, lim))
    y2 = VIEW_H / 2 - FOCAL * np.tan(np.clip(rel_e[k, view] - half_h[k], -lim, lim))
    out = pd.DataFrame({"scan": scan, "viewpoint": np.asarray([str(x) for x in ids])[v[k]],
                        "object_id": oid[o[k]], "raw_name": size["raw_name"].to_numpy()[o[k]],
                        "view": view.astype(np.int64), "x": x1, "y": y1, "w": x2 - x1, "h": y2 - y1,
                        "derived": True})
    counts["derived_boxes"] = len(out)
    return out, counts


def centre_box_offsets(objects3d: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """Heading and elevation (radians) of each object's centre (objpos) minus those of its box
    centre in its view: ~0 where both conventions agree and the box is not cut by the border."""
    vh, ve = camera.view_angles()
    view = objects3d["view"].to_numpy(np.int64)
    bh = vh[view] + np.arctan2(objects3d["cx"].to_numpy(float) * VIEW_W - VIEW_W / 2, FOCAL)
    be = ve[view] + np.arctan2(VIEW_H / 2 - objects3d["cy"].to_numpy(float) * VIEW_H, FOCAL)
    return (camera.wrap_angle(objects3d["heading"].to_numpy(float) - bh),
            objects3d["elevation"].to_numpy(float) - be)


def geometry_summary(objects3d: pd.DataFrame) -> dict:
    """Figures for the lifting stage's quality JSON: distances, estimated sizes, truncation and
    how well the objpos centres fall on their boxes (whole boxes only: a cut box's centre is
    not the object's)."""
    o = objects3d[objects3d["valid"].astype(bool)]
    if o.empty:
        return {}
    dh, de = centre_box_offsets(o)
    whole = ~o["truncated"].to_numpy(bool)
    q = lambda x, p: float(np.percentile(x, p)) if len(x) else None  # noqa: E731
    return {"distance_m": {"median": q(o["distance"], 50), "max": float(o["distance"].max())},
            "size_estimated_m3": {"median": q(o["size"], 50), "p90": q(o["size"], 90)},
            "truncated_fraction": float(1 - whole.mean()),
            "centre_vs_box_deg_whole_boxes": {
                "n": int(whole.sum()), "heading_median_abs": q(np.degrees(np.abs(dh[whole])), 50),
                "heading_p90_abs": q(np.degrees(np.abs(dh[whole])), 90),
                "elevation_median_abs": q(np.degrees(np.abs(de[whole])), 50)},
            "centre_within_view_fov": float(np.mean(np.abs(o["rel_heading"]) <= np.arctan2(VIEW_W / 2, FOCAL)))}


# ----------------------------------------------------------------------------- view descriptors

def view_descriptors(det: pd.DataFrame, glove, keys: list[str]) -> dict[str, np.ndarray]:
    """{scan}_{viewpoint} -> (36, N_MPCAT40 + D) float32 for every key: per view the area
    fraction of the view covered by each mpcat40 class (summed over its boxes, capped at 1),
    then the area-weighted mean GloVe of the class names (zeros for a view without boxes).
    The same boxes SAS reads as objects, so every speaker sees the same evidence."""
    kidx = {k: i for i, k in enumerate(keys)}
    dk = (det["scan"].astype(str) + "_" + det["viewpoint"].astype(str)).map(kidx)
    sel = dk.notna().to_numpy()
    dd = det[sel]
    row = dk[sel].to_numpy(np.int64) * camera.N_VIEWS + dd["view"].to_numpy(np.int64)
    a = dd["area"].to_numpy(np.float64) / (VIEW_W * VIEW_H)
    V = len(keys) * camera.N_VIEWS
    # one (V, C + D) float32 block (all 10,800 R2R viewpoints: ~140 MB), filled in place
    x = np.zeros((V, N_MPCAT40 + glove.dim), np.float32)
    np.add.at(x, (row, dd["mpcat40_index"].to_numpy(np.int64)), a.astype(np.float32))
    np.minimum(x[:, :N_MPCAT40], 1.0, out=x[:, :N_MPCAT40])
    wsum = np.zeros(V)
    np.add.at(wsum, row, a)
    emb = encode_classes(dd["class_name"].to_numpy(), glove)
    np.add.at(x[:, N_MPCAT40:], row, (emb * (a / np.maximum(wsum[row], 1e-12))[:, None]).astype(np.float32))
    x = x.reshape(len(keys), camera.N_VIEWS, -1)
    return {k: x[i] for i, k in enumerate(keys)}


# ----------------------------------------------------------------------------- splits

def split_scans(paths: pd.DataFrame, all_scans: Iterable[str]) -> dict[str, list[str]]:
    """{split: scans} from the R2R paths; scans of the graph in no imported split are 'test'
    (R2R's test split is not published with paths here; its scans are the remaining ones)."""
    out = {s: sorted(g["scan"].unique()) for s, g in paths.groupby("split")}
    used = {s for v in out.values() for s in v}
    rest = sorted(set(all_scans) - used)
    if rest:
        out["test"] = sorted(set(out.get("test", [])) | set(rest))
    return out


def counts_per_split(objects: pd.DataFrame, splits: dict[str, list[str]], paths: pd.DataFrame | None = None
                     ) -> dict[str, dict]:
    """Per split, over its scans: viewpoints with objects, boxes (rows), distinct objects (scan,
    object_id), classes; with ``paths`` also ``on_paths``, the same over the viewpoints its paths
    visit (R2R's val_seen shares its houses with train: only its paths tell them apart)."""
    def figures(o):
        return {"viewpoints_with_objects": int(o[["scan", "viewpoint"]].drop_duplicates().shape[0]),
                "boxes": len(o), "objects": int(o[["scan", "object_id"]].drop_duplicates().shape[0]),
                "classes": int(o["class_name"].nunique()),
                "derived_boxes": int(o["derived"].sum()) if "derived" in o else 0}

    key = objects["scan"].astype(str) + "_" + objects["viewpoint"].astype(str)
    out = {}
    for split, scans in splits.items():
        out[split] = {"scans": len(scans), **figures(objects[objects["scan"].isin(scans)])}
        if paths is not None and (paths["split"] == split).any():
            p = paths[paths["split"] == split]
            on = {f"{s}_{v}" for s, vs in zip(p["scan"], p["path"]) for v in vs}
            out[split]["on_paths"] = {"viewpoints": len(on), **figures(objects[key.isin(on).to_numpy()])}
    return out

"""Detector inputs: training samples from the embedded world's renders, ground-truth
tables from instance buffers, and real views from disk.

Ground truth comes from the renderer's instance buffers (``gt_boxes_table``), classed
through a ``class_of_object`` mapping. A mapping value of 0 means "not a detector target"
(the object is ignored); an object absent from the mapping is an error, because a silent
skip would quietly train the detector to call that object background.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from pipeline.perception.detection.infer import DETECTION_COLUMNS
from pipeline.errors import InputError
from pipeline.world.render import gt_boxes_table

GT_COLUMNS = ["view", "object_id", "class_id", "x1", "y1", "x2", "y2", "n_pixels"]


def _lookup_arrays(class_of_object: Mapping, scan: str | None) -> tuple[np.ndarray, np.ndarray]:
    """Sorted object ids and their class ids for one scan. Keys are object ids, or
    (scan, object_id) pairs (then only ``scan``'s are used)."""
    ids, cls = [], []
    for k, v in class_of_object.items():
        if isinstance(k, tuple):
            if scan is None:
                raise ValueError("class_of_object is keyed by (scan, object_id): pass scan=")
            if k[0] != scan:
                continue
            k = k[1]
        ids.append(int(k))
        cls.append(int(v))
    ids_a, cls_a = np.asarray(ids, dtype=np.int64), np.asarray(cls, dtype=np.int64)
    order = np.argsort(ids_a, kind="stable")
    return ids_a[order], cls_a[order]


def gt_objects_table(instance: np.ndarray, class_of_object: Mapping, min_pixels: int = 1,
                     scan: str | None = None, source: str = "instance buffer") -> pd.DataFrame:
    """Ground-truth boxes with classes for a (V, H, W) (or (H, W)) instance stack.

    Columns ``GT_COLUMNS`` (view, object_id, class_id, x1, y1, x2, y2, n_pixels; boxes in
    pixels, xyxy with x2/y2 exclusive). Objects mapped to class 0 are dropped; objects
    missing from ``class_of_object`` raise :class:`InputError` naming ``source``.
    """
    gt = gt_boxes_table(instance, min_pixels)
    ids, cls = _lookup_arrays(class_of_object, scan)
    oid = gt["object_id"].to_numpy(np.int64)
    pos = np.searchsorted(ids, oid)
    found = (pos < len(ids)) & (ids[np.minimum(pos, max(len(ids) - 1, 0))] == oid) if len(ids) else np.zeros(len(oid), bool)
    if not found.all():
        bad = int(oid[~found][0])
        raise InputError(source, f"scan {scan} object_id {bad}" if scan else f"object_id {bad}", "class_of_object",
                         "a class id for every object visible in the instance buffer (0 to ignore it)", "missing")
    gt.insert(2, "class_id", cls[pos] if len(oid) else np.zeros(0, np.int64))
    gt = gt[gt["class_id"] > 0].reset_index(drop=True)
    return gt[GT_COLUMNS]


def _check_rng(rng, what: str):
    if rng is None:
        raise ValueError(f"{what} > 0 needs an explicit rng (numpy default_rng(seed)) for reproducibility")
    return rng


def groundtruth_detections(instance: np.ndarray, class_of_object: Mapping, class_names: Sequence[str],
                           jitter_px: float = 0.0, miss_rate: float = 0.0, rng: np.random.Generator | None = None,
                           min_pixels: int = 1, top_k: int | None = None, scan: str | None = None) -> pd.DataFrame:
    """The ``groundtruth`` detection backend: a detections table (``DETECTION_COLUMNS``,
    the same as :func:`detect_views`) made from instance buffers instead of a detector.

    This is an explicit, labelled alternative for measuring downstream stages with
    perfect (or controllably degraded) perception — never a silent default. ``jitter_px``:
    std of Gaussian noise added to each box coordinate (clipped to the image, boxes kept
    >= 1 px); ``miss_rate``: probability of dropping each object. Both need ``rng``.
    Score is 1.0; within a view boxes are ordered by visible pixel count (largest
    first), and ``top_k`` keeps the largest ones, mirroring a detector's top-K.
    """
    if not 0.0 <= miss_rate <= 1.0:
        raise ValueError(f"miss_rate must be in [0, 1], got {miss_rate}")
    if jitter_px < 0:
        raise ValueError(f"jitter_px must be >= 0, got {jitter_px}")
    inst = np.asarray(instance)
    h, w = inst.shape[-2:]
    gt = gt_objects_table(inst, class_of_object, min_pixels, scan=scan)
    if miss_rate > 0 and len(gt):
        gt = gt[_check_rng(rng, "miss_rate").random(len(gt)) >= miss_rate]
    gt = gt.sort_values(["view", "n_pixels", "object_id"], ascending=[True, False, True], kind="stable")
    if top_k is not None:
        gt = gt.groupby("view", sort=False).head(int(top_k))
    box = gt[["x1", "y1", "x2", "y2"]].to_numpy(np.float64)
    if jitter_px > 0 and len(box):
        box = box + _check_rng(rng, "jitter_px").normal(0.0, jitter_px, box.shape)
        lim = np.array([w, h, w, h], dtype=np.float64)
        box = np.clip(box, 0, lim)
        # keep every box at least 1 px wide/high inside the image
        box[:, 2:] = np.minimum(np.maximum(box[:, 2:], box[:, :2] + 1.0), lim[2:])
        box[:, :2] = np.minimum(box[:, :2], box[:, 2:] - 1.0)
    names = np.asarray(list(class_names), dtype=object)
    cid = gt["class_id"].to_numpy(np.int64)
    if len(cid) and cid.max() >= len(names):
        raise ValueError(f"class_names has {len(names)} entries but class_of_object uses class {cid.max()}")
    view = gt["view"].to_numpy(np.int64)
    return pd.DataFrame({
        "view": view, "det": pd.Series(view).groupby(view).cumcount().to_numpy(np.int64), "class_id": cid,
        "class_name": names[cid] if len(cid) else np.zeros(0, object), "score": np.ones(len(gt), np.float32),
        "x1": box[:, 0].astype(np.float32), "y1": box[:, 1].astype(np.float32),
        "x2": box[:, 2].astype(np.float32), "y2": box[:, 3].astype(np.float32),
    })[DETECTION_COLUMNS]


def _viewpoints(f) -> list[str]:
    return sorted(k for k in f.keys() if hasattr(f[k], "keys"))


def samples_from_renders(h5_paths: Sequence[str | os.PathLike], class_of_object: Mapping[tuple[str, int], int],
                         min_pixels: int = 20, max_views: int | None = None, seed: int = 0,
                         keep_empty: bool = True, return_meta: bool = False):
    """Detector training samples from rendered-views HDF5 files (``render_house``).

    Returns a list of ``(rgb (H, W, 3) uint8, boxes (N, 4) float32 xyxy pixels, labels
    (N,) int64)``, one per view; boxes are the instance-buffer boxes of objects with at
    least ``min_pixels`` visible pixels, labelled ``class_of_object[(scan, object_id)]``
    (scan from the file's ``scan`` attribute). ``max_views`` picks that many views at
    random (``default_rng(seed)``, without replacement, in file order). ``keep_empty``
    keeps views with no box (background-only negatives). With ``return_meta`` also
    returns a DataFrame (sample, h5, scan, viewpoint, view).

    When every view has the same size, the images are rows of ONE preallocated (N, H, W, 3)
    uint8 array (``rgb.base``), so thousands of views cost one allocation and batches are
    gathered from contiguous memory. Each viewpoint's datasets are read whole and indexed
    in numpy: h5py's list indexing of a chunked, compressed dataset was ~10x slower than
    reading all 36 views (68 s instead of ~7 s for 4,000 views).
    """
    import h5py  # noqa: PLC0415

    index = []  # (file idx, viewpoint, n_views, (H, W))
    scans = []
    for fi, p in enumerate(h5_paths):
        p = Path(p)
        if not p.is_file():
            raise InputError(p, None, None, "an existing rendered-views HDF5 file")
        with h5py.File(p, "r") as f:
            if "scan" not in f.attrs:
                raise InputError(p, None, "scan", "a root attribute naming the scan (render_house writes it)", "missing")
            scans.append(str(f.attrs["scan"]))
            for vp in _viewpoints(f):
                if "rgb" not in f[vp] or "instance" not in f[vp]:
                    raise InputError(p, f"viewpoint {vp}", "rgb/instance", "both datasets", "missing")
                shape = f[vp]["rgb"].shape
                index.append((fi, vp, int(shape[0]), tuple(shape[1:3])))
    total = sum(n for _, _, n, _ in index)
    starts = np.cumsum([0] + [n for _, _, n, _ in index])
    if max_views is not None and max_views < total:
        pick = np.sort(np.random.default_rng(seed).choice(total, int(max_views), replace=False))
    else:
        pick = np.arange(total)
    which = np.searchsorted(starts, pick, side="right") - 1
    sizes = {index[gi][3] for gi in np.unique(which)}
    pool = np.empty((len(pick), *next(iter(sizes)), 3), np.uint8) if len(sizes) == 1 else None
    samples, meta = [], []
    files: dict[int, h5py.File] = {}
    try:
        for gi in np.unique(which):
            fi, vp, _, _ = index[gi]
            views = (pick[which == gi] - starts[gi]).astype(int)
            p = Path(h5_paths[fi])
            if fi not in files:
                files[fi] = h5py.File(p, "r")
            f = files[fi]
            rgb = f[vp]["rgb"][()]
            inst = f[vp]["instance"][()][views]
            if rgb.dtype != np.uint8 or rgb.ndim != 4 or rgb.shape[-1] != 3:
                raise InputError(p, f"viewpoint {vp}", "rgb", "(V, H, W, 3) uint8", f"{rgb.dtype} {rgb.shape}")
            rgb = rgb[views]
            gt = gt_objects_table(inst, class_of_object, min_pixels, scan=scans[fi], source=str(p))
            v_of = gt["view"].to_numpy()
            bx = gt[["x1", "y1", "x2", "y2"]].to_numpy(np.float32)
            lb = gt["class_id"].to_numpy(np.int64)
            bounds = np.searchsorted(v_of, np.arange(len(views) + 1))  # gt is sorted by view
            for j, v in enumerate(views):
                sl = slice(bounds[j], bounds[j + 1])
                if not keep_empty and bounds[j + 1] == bounds[j]:
                    continue
                if pool is not None:
                    pool[len(samples)] = rgb[j]
                    img = pool[len(samples)]
                else:
                    img = rgb[j].copy()
                samples.append((img, bx[sl].copy(), lb[sl].copy()))
                meta.append((len(meta), str(p), scans[fi], vp, int(v)))
    finally:
        for f in files.values():
            f.close()
    if return_meta:
        return samples, pd.DataFrame(meta, columns=["sample", "h5", "scan", "viewpoint", "view"])
    return samples


def gt_from_renders(h5_paths: Sequence[str | os.PathLike], class_of_object: Mapping[tuple[str, int], int],
                    min_pixels: int = 20) -> pd.DataFrame:
    """Ground-truth table of every view of the given render files: ``GT_COLUMNS`` plus
    scan and viewpoint (for :func:`evaluate_detections` against per-viewpoint detections)."""
    import h5py  # noqa: PLC0415

    frames = []
    for p in h5_paths:
        p = Path(p)
        if not p.is_file():
            raise InputError(p, None, None, "an existing rendered-views HDF5 file")
        with h5py.File(p, "r") as f:
            scan = str(f.attrs["scan"])
            for vp in _viewpoints(f):
                g = gt_objects_table(f[vp]["instance"][()], class_of_object, min_pixels, scan=scan, source=str(p))
                g.insert(0, "viewpoint", vp)
                g.insert(0, "scan", scan)
                frames.append(g)
    if not frames:
        return pd.DataFrame(columns=["scan", "viewpoint", *GT_COLUMNS])
    return pd.concat(frames, ignore_index=True)


def load_real_views(directory: str | os.PathLike, indices: Sequence[int] | None = None) -> list[np.ndarray]:
    """Real views as (H, W, 3) uint8 arrays (RGB), read with PIL from ``<i>.jpg`` in
    ``directory`` or in its ``rgb/`` subfolder (the layout of ``views/<scan>_<viewpoint>/``).
    ``indices`` default to 0..35."""
    from PIL import Image  # noqa: PLC0415

    d = Path(directory)
    if (d / "rgb").is_dir():
        d = d / "rgb"
    if not d.is_dir():
        raise InputError(d, None, None, "a folder of <view>.jpg images")
    out = []
    for i in (range(36) if indices is None else indices):
        p = d / f"{int(i)}.jpg"
        if not p.is_file():
            raise InputError(p, f"view {i}", None, "an existing view image")
        try:
            with Image.open(p) as im:
                out.append(np.asarray(im.convert("RGB"), dtype=np.uint8).copy())
        except OSError as e:
            raise InputError(p, f"view {i}", None, "a readable JPEG", str(e)) from e
    return out

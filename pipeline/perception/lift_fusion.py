"""LiftBoxes across views: the per-view boxes of :mod:`pipeline.perception.lift` fused into
objects, with amodal completion.

**Across views** (:func:`fuse_viewpoint`). An object cut by one view's border is whole, or cut
elsewhere, in a neighbouring view; the views share the agent frame, so detections of the
same class in *different* views whose 3-D boxes overlap are one object and get the union
box. A view never contributes two boxes to one object (the detector already separated
them), which keeps touching same-class objects (the steps of a staircase, chairs around a
table) apart.

**Amodal support** (optional, ``floor_classes``). Points only cover what the camera sees; the
lower part of furniture is often hidden behind what stands in front of it (the steps below,
a table). Classes that stand on the floor in the training houses (:func:`floor_standing_classes`,
a statistic of ground truth *of the train split only*) get their box extended down to the
floor.

**Amodal depth** (optional, ``depth_prior``). Depth only shows the surface facing the camera:
a picture or a window is coplanar with its wall, a wardrobe seen face-on shows its doors, so
the extent along the viewing direction is ~0 and the volume with it. Measured on val_unseen
with detector boxes, that thin axis was the whole size error: face extents within 1-5 %,
thickness at 0.21-0.72x of the truth (closet, picture, window, refrigerator). Where the
fused box's thinner horizontal extent is below its class's median thickness in the *train*
houses (:func:`class_depth_prior`), it is extended to that thickness on the far side (the
hidden back), the way 3-D detectors use class size priors. ``size_measured`` keeps the fused
size without either completion so both can be reported.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from pipeline.perception.lift import njit_cached


# added by fuse_viewpoint (see there)
FUSED_COLUMNS = ["size_view", "distance_view", "size_measured", "distance_measured", "object_group", "amodal_floor",
                 "amodal_depth"]
_POS, _EXT = ["pos_x", "pos_y", "pos_z"], ["extent_x", "extent_y", "extent_z"]
FUSE_MARGIN = 0.05   # metres added around each 3-D box before testing overlap (thin objects have ~0 depth)
FUSE_OVERLAP = 0.3   # overlap / smaller box volume (of the margin-grown boxes) that joins two detections


def floor_standing_classes(gt_objects: pd.DataFrame, viewpoints: pd.DataFrame, scans=None,
                           min_fraction: float = 0.9, tol: float = 0.03) -> list[str]:
    """Class names whose ground-truth boxes rest on the floor (bottom within ``tol`` m of it) in at
    least ``min_fraction`` of the instances of ``scans`` (pass the *training* scans: this is a learned
    prior, never taken from the houses it is measured on). The floor of a scan is the median of
    its viewpoints' z - height."""
    g = gt_objects if scans is None else gt_objects[gt_objects["scan"].isin(set(scans))]
    if g.empty:
        return []
    floor = (viewpoints["z"] - viewpoints["height"]).groupby(viewpoints["scan"]).median()
    bottom = g["cz"] - g["ez"] / 2 - g["scan"].map(floor)
    frac = (bottom < tol).groupby(g["class_name"]).mean()
    return sorted(frac[frac >= min_fraction].index)


def class_depth_prior(gt_objects: pd.DataFrame, scans=None) -> dict[str, float]:
    """Class name -> median horizontal thickness (the smaller of the two horizontal extents, m) of
    its ground-truth boxes in ``scans`` (pass the *training* scans: a learned prior, like
    :func:`floor_standing_classes`)."""
    g = gt_objects if scans is None else gt_objects[gt_objects["scan"].isin(set(scans))]
    if g.empty:
        return {}
    thick = np.minimum(g["ex"].to_numpy(float), g["ey"].to_numpy(float))
    med = pd.Series(thick, index=g["class_name"].to_numpy()).groupby(level=0).median()
    return {str(k): float(v) for k, v in med.items()}


def _complete_depth(g_lo: np.ndarray, g_hi: np.ndarray, prior: np.ndarray) -> np.ndarray:
    """Amodal depth completion of fused object boxes (in place): where the thinner horizontal
    extent is below the class prior ``prior`` (NaN = none), extend that axis to the prior on the
    side away from the camera (the hidden back). Returns which groups were extended."""
    ext = g_hi[:, :2] - g_lo[:, :2]
    axis = np.argmin(ext, 1)
    short = ext[np.arange(len(ext)), axis] < prior  # False where prior is NaN
    for a in (0, 1):
        k = short & (axis == a)
        lo_k, hi_k, p_k = g_lo[k, a], g_hi[k, a], prior[k]
        far_pos = (lo_k + hi_k) >= 0  # centre on the + side of the camera: the hidden back is further +
        g_hi[k, a] = np.where(far_pos, lo_k + p_k, hi_k)
        g_lo[k, a] = np.where(far_pos, lo_k, hi_k - p_k)
    return short


def _associate(lo: np.ndarray, hi: np.ndarray, cls: np.ndarray, view: np.ndarray, margin: float,
               min_overlap: float) -> np.ndarray:
    """Group labels (0..G-1): greedy merging of same-class boxes of different views by decreasing
    3-D overlap, never putting two boxes of one view in a group."""
    cls_code = np.unique(np.asarray(cls), return_inverse=True)[1].astype(np.int64).reshape(-1)
    view_code = np.unique(np.asarray(view), return_inverse=True)[1].astype(np.int64).reshape(-1)
    pi, pj, ov = _overlap_pairs(np.ascontiguousarray(lo, np.float64), np.ascontiguousarray(hi, np.float64),
                                cls_code, view_code, margin, min_overlap)
    order = np.argsort(-ov, kind="stable")  # decreasing overlap; ties in pair order
    roots = _merge_groups(pi[order], pj[order], view_code)
    return np.unique(roots, return_inverse=True)[1]


@njit_cached
def _overlap_pairs(lo, hi, cls, view, margin, min_overlap):
    """Same-class pairs i < j of different views (row-major) whose margin-grown boxes overlap by
    at least ``min_overlap`` of the smaller one, with that overlap."""
    n = len(lo)
    a, b = lo - margin, hi + margin
    vol = np.empty(n)
    for k in range(n):
        vol[k] = ((b[k, 0] - a[k, 0]) * (b[k, 1] - a[k, 1])) * (b[k, 2] - a[k, 2])
    m = n * (n - 1) // 2
    pi, pj, pov = np.empty(m, np.int64), np.empty(m, np.int64), np.empty(m)
    c = 0
    for i in range(n):
        for j in range(i + 1, n):
            if cls[i] != cls[j] or view[i] == view[j]:
                continue
            inter = 1.0
            for d in range(3):
                inter *= max(min(b[i, d], b[j, d]) - max(a[i, d], a[j, d]), 0.0)
            ov = inter / min(vol[i], vol[j])
            if ov >= min_overlap:
                pi[c], pj[c], pov[c] = i, j, ov
                c += 1
    return pi[:c], pj[:c], pov[:c]


@njit_cached
def _merge_groups(pi, pj, view):
    """Union of the pairs in the given order, skipping a merge that would put two boxes of one view
    in a group; the group root (smallest member) of every box."""
    n = len(view)
    parent = np.arange(n)
    members = np.zeros((n, view.max() + 1 if n else 1), np.bool_)  # views in each group (at its root)
    for k in range(n):
        members[k, view[k]] = True
    for k in range(len(pi)):
        ra, rb = pi[k], pj[k]
        while parent[ra] != ra:
            ra = parent[ra]
        while parent[rb] != rb:
            rb = parent[rb]
        if ra == rb:
            continue
        clash = False
        for u in range(members.shape[1]):
            clash |= members[ra, u] & members[rb, u]
        if clash:
            continue
        ra, rb = min(ra, rb), max(ra, rb)
        parent[rb] = ra
        for u in range(members.shape[1]):
            members[ra, u] |= members[rb, u]
    roots = np.empty(n, np.int64)
    for k in range(n):
        r = k
        while parent[r] != r:
            r = parent[r]
        roots[k] = r
    return roots


def fuse_viewpoint(obj: pd.DataFrame, camera_height: float = 1.5, floor_classes=(),
                   margin: float = FUSE_MARGIN, min_overlap: float = FUSE_OVERLAP,
                   depth_prior: dict | None = None) -> pd.DataFrame:
    """Fuse the detections of one viewpoint that are the same physical object seen in
    neighbouring views, with optional amodal floor completion (see the module doc).

    Needs ``valid``, ``class_id``, ``view``, ``pos_*``, ``extent_*`` (and ``class_name`` with
    ``floor_classes``). Every valid member of a group gets the union box: ``pos_*``, ``extent_*``,
    ``distance``, ``size`` are replaced by the fused (and completed) values; ``size_view`` /
    ``distance_view`` keep the single-view values, ``size_measured`` / ``distance_measured`` the
    fused values without completion, ``amodal_floor`` marks boxes extended down to the floor,
    ``amodal_depth`` boxes whose hidden depth was completed from ``depth_prior``
    (:func:`class_depth_prior`; needs ``class_name``), and
    ``object_group`` numbers the fused objects within the viewpoint. Invalid rows are
    left alone (group -1).
    """
    valid = obj["valid"].to_numpy(bool)
    size, dist = obj["size"].to_numpy(float), obj["distance"].to_numpy(float)
    # plain numpy per column: pandas multi-column selection / concat cost more than the fusion itself
    pos = np.stack([obj[c].to_numpy(float) for c in _POS], 1)
    ext = np.stack([obj[c].to_numpy(float) for c in _EXT], 1)
    cols = {"size_view": size, "distance_view": dist, "size_measured": size.copy(), "distance_measured": dist.copy(),
            "object_group": np.full(len(obj), -1, np.int64), "amodal_floor": np.zeros(len(obj), bool),
            "amodal_depth": np.zeros(len(obj), bool)}
    v = np.flatnonzero(valid)
    size, dist = size.copy(), dist.copy()
    if len(v):
        lo, hi = pos[v] - ext[v] / 2, pos[v] + ext[v] / 2
        lo_c = lo.copy()
        if (len(floor_classes) or depth_prior) and "class_name" not in obj:
            raise ValueError("fuse_viewpoint: floor_classes / depth_prior need a class_name column")
        if len(floor_classes):
            names = obj["class_name"].to_numpy(object)[v]
            floor_set = set(floor_classes)
            on_floor = np.fromiter((c in floor_set for c in names), bool, len(names))
            on_floor &= lo[:, 2] > -camera_height
            lo_c[on_floor, 2] = -camera_height
            cols["amodal_floor"][v[on_floor]] = True
        group = _associate(lo_c, hi, obj["class_id"].to_numpy()[v], obj["view"].to_numpy()[v], margin, min_overlap)
        # a whole-box member (background removal undone, see lift_viewpoint) is the least reliable
        # measurement: it joins the union only where its object has no other member
        weak = obj["whole_box"].to_numpy(bool)[v] if "whole_box" in obj else np.zeros(len(v), bool)
        strong_group = np.bincount(group, ~weak) > 0
        use = ~weak | ~strong_group[group]
        fused = {}
        for name, low in (("measured", lo), ("completed", lo_c)):
            g_lo = np.full((group.max() + 1, 3), np.inf)
            g_hi = np.full((group.max() + 1, 3), -np.inf)
            np.minimum.at(g_lo, group[use], low[use])
            np.maximum.at(g_hi, group[use], hi[use])
            if name == "completed" and depth_prior:
                gname = np.empty(len(g_lo), object)
                gname[group] = obj["class_name"].to_numpy(object)[v]
                prior = np.array([depth_prior.get(c, np.nan) for c in gname], float)
                cols["amodal_depth"][v] = _complete_depth(g_lo, g_hi, prior)[group]
            fused[name] = ((g_lo + g_hi)[group] / 2, (g_hi - g_lo)[group])
        fc, fe = fused["completed"]
        pos[v], ext[v] = fc, fe
        dist[v], size[v] = np.linalg.norm(fc, axis=1), fe.prod(1)
        mc, me = fused["measured"]
        cols["distance_measured"][v] = np.linalg.norm(mc, axis=1)
        cols["size_measured"][v] = me.prod(1)
        cols["object_group"][v] = group
    cols.update({"distance": dist, "size": size})
    cols.update({c: pos[:, k] for k, c in enumerate(_POS)})
    cols.update({c: ext[:, k] for k, c in enumerate(_EXT)})
    data = {c: cols[c] if c in cols else obj[c].array for c in obj.columns}
    data.update({c: a for c, a in cols.items() if c not in data})
    return pd.DataFrame(data, index=obj.index)

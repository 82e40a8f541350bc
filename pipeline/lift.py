"""LiftBoxes: detected 2-D boxes + depth -> 3-D position, distance, extent and size.

Per view, the depth image is back-projected with its pinhole intrinsics (VFOV 60 at the
view's resolution) into a pixel-aligned point cloud with open3d
(``PointCloud.create_from_depth_image(..., project_valid_depth_only=False)``; a numpy
back-projection gives identical points and is the fallback/benchmark twin). Points are then
rotated into the **agent's egocentric frame** at the viewpoint: x right, y forward, z up,
levelled, with y along the panorama's heading 0 (the viewpoint's base heading), origin at the
camera. That frame is the same for all 36 views of a viewpoint, so boxes of different views
are comparable, and on Matterport data it is world-axis aligned like the houses.

For each box, outliers are rejected robustly (the common failure is background seen behind
or around a thin object, and floor seen below it):
1. floor points (less than ``FLOOR_EPS`` above the floor, from the camera height) are dropped;
2. a seed range is the median range of the box's central window (objects fill the centre of
   their box), and only points within a tolerance of it are kept, the tolerance scaled with
   the box's metric width (objects are about as deep as they are wide), clipped to
   [``TOL_MIN``, ``TOL_MAX``]; the seed is re-estimated on the inliers once;
3. the extent is the 2nd..98th percentile range of the inliers along each axis.
Distance = |centre| (camera to the centre of the inliers' bounding box), size = the volume
of that box (m^3). A box is ``valid = False`` with a ``reason`` when depth is missing/NaN
over the box (``no_depth``), fewer than ``min_points`` inliers remain (``too_few_points``), or
the box is degenerate/outside the image (``bad_box``).

A single view sees only the near faces of an object, so depth extent is underestimated
for objects seen face-on at eye level; the camera at 1.5 m sees the tops of most furniture,
which bounds this error in practice (measured against ground truth by the stage).
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from pipeline import camera

FLOOR_EPS = 0.06
TOL_MIN, TOL_MAX, TOL_SCALE = 0.25, 1.5, 0.75
CENTRAL = 0.4  # central window fraction (per axis) used for the seed range
OUT_COLUMNS = ["cx", "cy", "pos_x", "pos_y", "pos_z", "distance", "size", "extent_x", "extent_y", "extent_z",
               "n_points", "valid", "reason"]


def view_points(depth: np.ndarray, K: np.ndarray, backend: str = "open3d") -> np.ndarray:
    """(H, W) or (V, H, W) z-depth -> (..., H, W, 3) camera-frame points (OpenCV axes), NaN where
    depth <= 0 / NaN.

    open3d backend: all V views go through ONE ``create_from_depth_image`` call on the views
    stacked into a (V*H, W) image; a pixel of view k then sits k*H rows below its own row, so
    its y comes out k*H*z/f too large and is corrected exactly afterwards.
    """
    d = np.ascontiguousarray(depth, np.float32)
    single = d.ndim == 2
    if single:
        d = d[None]
    V, h, w = d.shape
    bad = ~np.isfinite(d) | (d <= 0)
    d0 = np.where(bad, 0, d).astype(np.float32)
    if backend == "open3d":
        from pipeline.o3d import import_open3d

        o3d = import_open3d()
        # open3d puts pixel centres at integer coordinates: shift the principal point by half a pixel
        intr = o3d.camera.PinholeCameraIntrinsic(w, V * h, K[0, 0], K[1, 1], K[0, 2] - 0.5, K[1, 2] - 0.5)
        pcd = o3d.geometry.PointCloud.create_from_depth_image(
            o3d.geometry.Image(d0.reshape(V * h, w)), intr, depth_scale=1.0, depth_trunc=1e6, stride=1,
            project_valid_depth_only=False)
        pts = np.asarray(pcd.points, dtype=np.float32).reshape(V, h, w, 3)
        pts[..., 1] -= (np.arange(V, dtype=np.float32) * h)[:, None, None] * d0 / np.float32(K[1, 1])
    elif backend == "numpy":
        pts = camera.backproject(d0, K).reshape(V, h, w, 3).astype(np.float32)
    else:
        raise ValueError(f"backend must be 'open3d' or 'numpy', got {backend!r}")
    pts[bad] = np.nan
    return pts[0] if single else pts


def to_agent_frame(pts_cam: np.ndarray, heading, elevation) -> np.ndarray:
    """Camera-frame points -> agent frame (x right, y forward, z up at panorama heading 0).
    Scalars: one view (..., 3); arrays of V angles: (V, H, W, 3) points."""
    R = camera.camera_rotation(heading, elevation).astype(np.float32)  # world-from-camera
    if R.ndim == 2:
        return pts_cam @ R.T
    V = len(R)
    # batched matmul (einsum without optimisation is ~10x slower here)
    return np.matmul(pts_cam.reshape(V, -1, 3), R.transpose(0, 2, 1)).reshape(pts_cam.shape)


def _quantiles(p: np.ndarray, lo: float = 0.02, hi: float = 0.98) -> tuple[np.ndarray, np.ndarray]:
    """Per-column 2nd/98th percentiles by one sort (np.percentile's overhead dominates small boxes)."""
    s = np.sort(p, axis=0)
    n = len(s) - 1
    return s[int(round(lo * n))], s[int(round(hi * n))]


def lift_viewpoint(depth: np.ndarray, boxes: np.ndarray, views: np.ndarray, K: np.ndarray,
                   headings=None, elevations=None, camera_height: float = 1.5, min_points: int = 20,
                   backend: str = "open3d") -> pd.DataFrame:
    """Lift every box of one viewpoint: depth (V, H, W) of its views, boxes (N, 4) xyxy pixels
    with ``views`` (N,) the view of each box. Angles default to the 36-view convention.
    Returns one row per box (OUT_COLUMNS), in input order."""
    V, h, w = depth.shape
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    views = np.asarray(views, dtype=np.int64).reshape(-1)
    if headings is None:
        headings, elevations = camera.view_angles()
    used = np.unique(views)
    pts_all = to_agent_frame(view_points(depth[used], K, backend), np.asarray(headings)[used],
                             np.asarray(elevations)[used])
    slot = np.searchsorted(used, views)
    rng_all = np.linalg.norm(pts_all, axis=-1)
    rng_all[pts_all[..., 2] + camera_height < FLOOR_EPS] = np.nan  # floor rejection
    f = K[1, 1]
    out = np.full((len(boxes), 10), np.nan)
    n_pts = np.zeros(len(boxes), np.int64)
    reason = np.full(len(boxes), "ok", dtype=object)
    x1 = np.clip(np.floor(boxes[:, 0]), 0, w).astype(int)
    y1 = np.clip(np.floor(boxes[:, 1]), 0, h).astype(int)
    x2 = np.clip(np.ceil(boxes[:, 2]), 0, w).astype(int)
    y2 = np.clip(np.ceil(boxes[:, 3]), 0, h).astype(int)
    out[:, 0] = (boxes[:, 0] + boxes[:, 2]) / 2 / w
    out[:, 1] = (boxes[:, 1] + boxes[:, 3]) / 2 / h
    for i in range(len(boxes)):  # a handful of small numpy calls per box
        if x2[i] <= x1[i] or y2[i] <= y1[i]:
            reason[i] = "bad_box"
            continue
        r = rng_all[slot[i], y1[i]:y2[i], x1[i]:x2[i]]
        bw, bh = x2[i] - x1[i], y2[i] - y1[i]
        mx, my = int(bw * (1 - CENTRAL) / 2), int(bh * (1 - CENTRAL) / 2)
        centre = r[my:bh - my, mx:bw - mx]
        finite_c = centre[np.isfinite(centre)]
        if finite_c.size == 0:
            finite_c = r[np.isfinite(r)]
            if finite_c.size == 0:
                reason[i] = "no_depth"
                continue
        seed = np.median(finite_c)
        tol = np.clip(TOL_SCALE * bw * seed / f, TOL_MIN, TOL_MAX)
        with np.errstate(invalid="ignore"):
            keep = np.abs(r - seed) < tol
            if keep.any():
                seed = np.median(r[keep])
                keep = np.abs(r - seed) < tol
        p = pts_all[slot[i], y1[i]:y2[i], x1[i]:x2[i]][keep]
        n_pts[i] = len(p)
        if len(p) < min_points:
            reason[i] = "too_few_points"
            continue
        lo, hi = _quantiles(p)
        c, ext = (lo + hi) / 2, np.maximum(hi - lo, 1e-3)
        out[i, 2:5] = c
        out[i, 5] = np.sqrt(c @ c)
        out[i, 6] = ext.prod()
        out[i, 7:10] = ext
    df = pd.DataFrame(out, columns=OUT_COLUMNS[:10])
    df["n_points"] = n_pts
    df["valid"] = reason == "ok"
    df["reason"] = reason
    return df


def lift_view(depth: np.ndarray, boxes: np.ndarray, K: np.ndarray, heading: float, elevation: float,
              camera_height: float = 1.5, min_points: int = 20, backend: str = "open3d") -> pd.DataFrame:
    """Lift the (N, 4) xyxy pixel boxes of one view (see :func:`lift_viewpoint`)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return lift_viewpoint(np.asarray(depth)[None], boxes, np.zeros(len(boxes), np.int64), K, [heading], [elevation],
                          camera_height, min_points, backend)


# ----------------------------------------------------------------------------- measurement

def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,4) x (M,4) xyxy -> (N, M) IoU."""
    a, b = np.asarray(a, float).reshape(-1, 4), np.asarray(b, float).reshape(-1, 4)
    ix = np.clip(np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    iy = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    inter = ix * iy
    area = lambda x: (x[:, 2] - x[:, 0]) * (x[:, 3] - x[:, 1])  # noqa: E731
    union = area(a)[:, None] + area(b)[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-9), 0.0)


def match_to_ground_truth(det_boxes: np.ndarray, det_classes: list[str], gt: pd.DataFrame,
                          class_of_object: dict[int, str], iou: float = 0.5) -> np.ndarray:
    """Object id of the ground-truth box each detection correctly detects (same class, IoU >= iou,
    greedy in the given order, one detection per object), else -1. ``gt``: gt_boxes_table rows of one view."""
    out = np.full(len(det_boxes), -1, np.int64)
    if len(gt) == 0 or len(det_boxes) == 0:
        return out
    g = gt[["x1", "y1", "x2", "y2"]].to_numpy(float)
    gid = gt["object_id"].to_numpy()
    gcls = np.array([class_of_object.get(int(o), "") for o in gid], dtype=object)
    m = box_iou(det_boxes, g)
    used = np.zeros(len(g), bool)
    for i in range(len(det_boxes)):
        cand = (m[i] >= iou) & ~used & (gcls == det_classes[i])
        if cand.any():
            j = int(np.argmax(np.where(cand, m[i], -1)))
            out[i], used[j] = gid[j], True
    return out


def lifting_errors(objects3d: pd.DataFrame, gt_objects: pd.DataFrame, viewpoints: pd.DataFrame) -> dict:
    """Median relative error of distance and size for correctly detected objects.

    Ground truth: distance from the camera to the object's box centre, size = its box volume.
    ``objects3d`` needs gt_object_id (>= 0 where matched); gt_objects: scan, object_id, cx, cy, cz, ex, ey, ez.
    """
    o = objects3d[(objects3d["gt_object_id"] >= 0) & objects3d["valid"]]
    if o.empty:
        return {"n": 0, "note": "no correctly detected objects with valid lifting"}
    o = o.merge(gt_objects.rename(columns={"object_id": "gt_object_id", "cx": "gx", "cy": "gy", "cz": "gz"}),
                on=["scan", "gt_object_id"]).merge(viewpoints[["scan", "viewpoint", "x", "y", "z"]],
                                                   on=["scan", "viewpoint"])
    gd = np.sqrt((o.gx - o.x) ** 2 + (o.gy - o.y) ** 2 + (o.gz - o.z) ** 2)
    gs = o.ex * o.ey * o.ez
    de = np.abs(o["distance"] - gd) / gd
    se = np.abs(o["size"] - gs) / gs
    return {"n": int(len(o)), "median_rel_distance_error": float(np.median(de)),
            "median_rel_size_error": float(np.median(se)),
            "p90_rel_distance_error": float(np.quantile(de, 0.9)), "p90_rel_size_error": float(np.quantile(se, 0.9)),
            "target": {"distance": 0.10, "size": 0.35}}


# ----------------------------------------------------------------------------- multi-view fusion

FUSE_MARGIN = 0.05  # metres of slack when testing whether two 3-D boxes overlap


def fuse_viewpoint(obj: pd.DataFrame) -> pd.DataFrame:
    """Fuse the detections of one viewpoint that are the same physical object seen in
    neighbouring views.

    The 36 views overlap (30 degree steps, ~80 degree horizontal field of view) and an object
    cut by one view's border is usually whole, or cut elsewhere, in the next one; a single
    view's box then under-estimates its size (two thirds of boxes touch a border at 160x120).
    All views share the agent frame, so detections of the same class whose 3-D boxes overlap
    are joined (connected components), and every member gets the union box: ``pos_*``,
    ``extent_*``, ``distance`` and ``size`` are replaced by the fused values, the single-view
    values are kept as ``size_view`` / ``distance_view``, and ``object_group`` numbers the
    fused objects within the viewpoint. Invalid rows are left alone (group -1).
    """
    out = obj.copy()
    out["size_view"] = out["size"]
    out["distance_view"] = out["distance"]
    out["object_group"] = -1
    v = out.index[out["valid"].to_numpy(bool)]
    if len(v) == 0:
        return out
    c = out.loc[v, ["pos_x", "pos_y", "pos_z"]].to_numpy(float)
    e = out.loc[v, ["extent_x", "extent_y", "extent_z"]].to_numpy(float)
    lo, hi = c - e / 2, c + e / 2
    cls = out.loc[v, "class_id"].to_numpy()
    adj = (cls[:, None] == cls[None, :]) & np.all(
        (lo[:, None, :] <= hi[None, :, :] + FUSE_MARGIN) & (lo[None, :, :] <= hi[:, None, :] + FUSE_MARGIN), axis=2)
    labels = np.arange(len(v))
    for _ in range(len(v)):  # min-label propagation: converges in (component diameter) steps
        new = np.where(adj, labels[None, :], len(v)).min(1)
        if np.array_equal(new, labels):
            break
        labels = new
    _, group = np.unique(labels, return_inverse=True)
    g_lo = np.full((group.max() + 1, 3), np.inf)
    g_hi = np.full((group.max() + 1, 3), -np.inf)
    np.minimum.at(g_lo, group, lo)
    np.maximum.at(g_hi, group, hi)
    fc, fe = (g_lo + g_hi)[group] / 2, (g_hi - g_lo)[group]
    out.loc[v, ["pos_x", "pos_y", "pos_z"]] = fc
    out.loc[v, ["extent_x", "extent_y", "extent_z"]] = fe
    out.loc[v, "distance"] = np.linalg.norm(fc, axis=1)
    out.loc[v, "size"] = fe.prod(1)
    out.loc[v, "object_group"] = group
    return out

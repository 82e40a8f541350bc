"""LiftBoxes' quality: lifted boxes against the embedded world's ground truth (2-D matching of
detections to instance-buffer boxes, relative distance and size errors)."""
from __future__ import annotations

import numpy as np
import pandas as pd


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


ERROR_DEFINITION = (
    "median over correctly detected boxes (a detection matched to a ground-truth object of the same class at "
    "2-D IoU >= 0.5 with its instance-buffer box) that were lifted (valid): |d - d_gt| / d_gt with d_gt the "
    "camera-to-centre distance of the object's ground-truth 3-D box, and |s - s_gt| / s_gt with s_gt that box's "
    "volume. Every box counts, also boxes cut by the image border (fused across views). 'untruncated': only "
    "boxes not touching the image border; 'measured_only': fused size without the amodal floor completion; "
    "'single_view': each box's own view, no fusion, no completion.")


def _rel_errors(o: pd.DataFrame, dcol: str, scol: str) -> dict:
    if o.empty:
        return {"n": 0}
    gd = np.sqrt((o.gx - o.x) ** 2 + (o.gy - o.y) ** 2 + (o.gz - o.z) ** 2)
    gs = o.ex * o.ey * o.ez
    de = np.abs(o[dcol] - gd) / gd
    se = np.abs(o[scol] - gs) / gs
    return {"n": int(len(o)), "median_rel_distance_error": float(np.median(de)),
            "median_rel_size_error": float(np.median(se)),
            "p90_rel_distance_error": float(np.quantile(de, 0.9)), "p90_rel_size_error": float(np.quantile(se, 0.9))}


def lifting_errors(objects3d: pd.DataFrame, gt_objects: pd.DataFrame, viewpoints: pd.DataFrame) -> dict:
    """Median relative error of distance and size for correctly detected objects (``ERROR_DEFINITION``),
    plus the same figures on un-truncated boxes, without amodal completion and for single views
    where ``objects3d`` has the columns for them.

    Ground truth: distance from the camera to the object's box centre, size = its box volume.
    ``objects3d`` needs gt_object_id (>= 0 where matched); gt_objects: scan, object_id, cx, cy, cz, ex, ey, ez.
    """
    matched = objects3d[objects3d["gt_object_id"] >= 0]
    o = matched[matched["valid"].astype(bool)]
    if o.empty:
        return {"n": 0, "note": "no correctly detected objects with valid lifting", "definition": ERROR_DEFINITION}
    o = o.merge(gt_objects.rename(columns={"object_id": "gt_object_id", "cx": "gx", "cy": "gy", "cz": "gz"}),
                on=["scan", "gt_object_id"]).merge(viewpoints[["scan", "viewpoint", "x", "y", "z"]],
                                                   on=["scan", "viewpoint"])
    q = {"definition": ERROR_DEFINITION, **_rel_errors(o, "distance", "size"),
         "matched": int(len(matched)), "matched_invalid": int(len(matched) - len(o)),
         "target": {"distance": 0.10, "size": 0.35}}
    if "truncated" in o:
        q["untruncated"] = _rel_errors(o[~o["truncated"].astype(bool)], "distance", "size")
    if "size_measured" in o:
        q["measured_only"] = _rel_errors(o, "distance_measured", "size_measured")
    if "size_view" in o:
        q["single_view"] = _rel_errors(o, "distance_view", "size_view")
    return q

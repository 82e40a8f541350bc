"""Detection quality against ground truth: greedy IoU matching, precision / recall / AP.

Matching is the PASCAL VOC rule: within one image and one class, detections in order of
decreasing score each take the still-unmatched ground-truth box they overlap most, if
that IoU is >= the threshold; every other detection is a false positive. It is computed
for all images at once: round r matches the r-th best detection of every (image, class)
group simultaneously, which is exactly the sequential rule because groups never share a
ground-truth box. The number of rounds is the largest group size (<= top_k), not the
number of detections.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

_BOX = ["x1", "y1", "x2", "y2"]
KEY_CANDIDATES = ("scan", "viewpoint", "view")


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of (N, 4) and (M, 4) xyxy boxes -> (N, M)."""
    a, b = np.asarray(a, dtype=np.float64).reshape(-1, 4), np.asarray(b, dtype=np.float64).reshape(-1, 4)
    return _iou(a[:, None, :], b[None, :, :])


def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Element-wise IoU of broadcastable (..., 4) box arrays."""
    iw = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    ih = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    inter = iw * ih
    area_a = np.clip(a[..., 2] - a[..., 0], 0, None) * np.clip(a[..., 3] - a[..., 1], 0, None)
    area_b = np.clip(b[..., 2] - b[..., 0], 0, None) * np.clip(b[..., 3] - b[..., 1], 0, None)
    union = area_a + area_b - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def _average_precision(scores: np.ndarray, tp: np.ndarray, n_gt: int) -> float:
    """VOC all-point AP: area under the precision envelope of the score-ranked list."""
    if n_gt == 0:
        return float("nan")
    if len(scores) == 0:
        return 0.0
    order = np.argsort(-scores, kind="stable")
    ctp = np.cumsum(tp[order])
    prec = ctp / np.arange(1, len(order) + 1)
    rec = ctp / n_gt
    prec = np.maximum.accumulate(prec[::-1])[::-1]  # envelope
    return float(np.sum(np.diff(np.r_[0.0, rec]) * prec))


def evaluate_detections(dets_df: pd.DataFrame, gt_df: pd.DataFrame, iou: float = 0.5, keys=None,
                        class_agnostic: bool = False, class_names=None) -> dict:
    """Precision and recall of ``dets_df`` (class_id, score, x1..y2 + key columns)
    against ``gt_df`` (class_id, x1..y2 + key columns) at IoU >= ``iou``.

    ``keys``: the columns naming an image; by default those of scan, viewpoint, view that
    both tables have. ``class_agnostic``: match boxes regardless of class (localisation
    quality only). Returns dict(precision, recall, tp, n_det, n_gt, mAP (mean AP over
    classes with ground truth), per_class (DataFrame class_id, class_name, n_gt, n_det,
    tp, precision, recall, ap), det_tp (bool array aligned with dets_df rows),
    gt_matched (bool array aligned with gt_df rows)).
    """
    if keys is None:
        keys = [k for k in KEY_CANDIDATES if k in dets_df.columns and k in gt_df.columns]
    keys = list(keys)
    for name, df, need in (("detections", dets_df, ["class_id", "score", *_BOX]), ("ground truth", gt_df, ["class_id", *_BOX])):
        missing = [c for c in need + keys if c not in df.columns]
        if missing:
            raise ValueError(f"{name} table lacks columns {missing} (has {list(df.columns)})")
    nd, ng = len(dets_df), len(gt_df)
    # image ids shared by both tables
    if keys:
        both = pd.concat([dets_df[keys], gt_df[keys]], ignore_index=True)
        img = both.groupby(keys, sort=False, dropna=False).ngroup().to_numpy()
    else:
        img = np.zeros(nd + ng, dtype=np.int64)
    img_d, img_g = img[:nd], img[nd:]
    cls_d = dets_df["class_id"].to_numpy(np.int64)
    cls_g = gt_df["class_id"].to_numpy(np.int64)
    if class_agnostic:
        grp_d, grp_g = img_d, img_g
    else:
        ncls = int(max(cls_d.max(initial=0), cls_g.max(initial=0))) + 1
        grp_d, grp_g = img_d * ncls + cls_d, img_g * ncls + cls_g
    score = dets_df["score"].to_numpy(np.float64)
    bd = dets_df[_BOX].to_numpy(np.float64)
    bg = gt_df[_BOX].to_numpy(np.float64)

    # rank of each detection inside its group (0 = best score; ties keep table order)
    order = np.lexsort((np.arange(nd), -score, grp_d))
    rank = np.empty(nd, dtype=np.int64)
    if nd:
        g_sorted = grp_d[order]
        first = np.r_[0, np.flatnonzero(g_sorted[1:] != g_sorted[:-1]) + 1]
        rank[order] = np.arange(nd) - np.repeat(first, np.diff(np.r_[first, nd]))

    # candidate (det, gt) pairs of the same group with IoU >= threshold
    pairs = pd.merge(pd.DataFrame({"g": grp_d, "d": np.arange(nd)}), pd.DataFrame({"g": grp_g, "t": np.arange(ng)}), on="g")
    pd_, pt = pairs["d"].to_numpy(np.int64), pairs["t"].to_numpy(np.int64)
    piou = _iou(bd[pd_], bg[pt]) if len(pairs) else np.zeros(0)
    ok = piou >= iou
    pd_, pt, piou = pd_[ok], pt[ok], piou[ok]
    prank = rank[pd_]

    det_tp = np.zeros(nd, dtype=bool)
    gt_matched = np.zeros(ng, dtype=bool)
    for r in range(int(prank.max()) + 1 if len(prank) else 0):
        sel = np.flatnonzero((prank == r) & ~gt_matched[pt])
        if not len(sel):
            continue
        # per detection, its best still-free GT: sort by (det, -iou), take the first of each det
        sel = sel[np.lexsort((-piou[sel], pd_[sel]))]
        firsts = sel[np.r_[True, pd_[sel][1:] != pd_[sel][:-1]]]
        det_tp[pd_[firsts]] = True
        gt_matched[pt[firsts]] = True

    classes = np.union1d(cls_d, cls_g)
    rows = []
    for c in classes:
        md, mg = cls_d == c, cls_g == c
        n_det, n_gt, tp = int(md.sum()), int(mg.sum()), int(det_tp[md].sum())
        rows.append((int(c), n_gt, n_det, tp, tp / n_det if n_det else float("nan"),
                     gt_matched[mg].sum() / n_gt if n_gt else float("nan"),
                     _average_precision(score[md], det_tp[md], n_gt) if not class_agnostic else float("nan")))
    per_class = pd.DataFrame(rows, columns=["class_id", "n_gt", "n_det", "tp", "precision", "recall", "ap"])
    if class_names is not None:
        names = np.asarray(list(class_names), dtype=object)
        per_class.insert(1, "class_name", names[per_class["class_id"].to_numpy()] if len(per_class) else [])
    elif "class_name" in gt_df.columns or "class_name" in dets_df.columns:
        src = pd.concat([df[["class_id", "class_name"]] for df in (gt_df, dets_df) if "class_name" in df.columns])
        name_of = src.drop_duplicates("class_id").set_index("class_id")["class_name"]
        per_class.insert(1, "class_name", per_class["class_id"].map(name_of).to_numpy())
    tp = int(det_tp.sum())
    if class_agnostic:
        m_ap = _average_precision(score, det_tp, ng)
    else:
        aps = per_class.loc[per_class["n_gt"] > 0, "ap"]
        m_ap = float(aps.mean()) if len(aps) else float("nan")
    return {
        "precision": tp / nd if nd else float("nan"),
        "recall": float(gt_matched.sum() / ng) if ng else float("nan"),
        "tp": tp, "n_det": nd, "n_gt": ng, "mAP": m_ap, "iou": float(iou), "class_agnostic": bool(class_agnostic),
        "per_class": per_class, "det_tp": det_tp, "gt_matched": gt_matched,
    }

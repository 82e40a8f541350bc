"""Batched detection over views: boxes, classes, scores and pooled ROI features.

The forward pass is torchvision's (transform -> backbone -> RPN -> box head), run step by
step so the final boxes can be pooled again for their features without a second
backbone pass. Post-processing differs from torchvision's on purpose: each proposal keeps
only its best non-background class (as bottom-up-attention does), then one class-agnostic
NMS. torchvision's per-class NMS would return the same box once per plausible class,
and downstream stages want one row per object; it also loops over classes, which with
a 1601-class vocabulary and ``score_threshold=0`` is very slow.
"""
from __future__ import annotations

import time
from typing import NamedTuple, Sequence

import numpy as np
import pandas as pd
import torch

from pipeline.perception.detection.model import roi_feature_dim

DETECTION_COLUMNS = ["view", "det", "class_id", "class_name", "score", "x1", "y1", "x2", "y2"]


class DetectionResult(NamedTuple):
    table: pd.DataFrame  # DETECTION_COLUMNS, one row per kept box
    roi_features: np.ndarray  # (len(table), D) float32, row-aligned with table
    stats: dict  # n_views, n_empty_views, n_detections, seconds, views_per_s


def _as_image_list(images) -> list[np.ndarray]:
    """(N, H, W, 3) uint8 array or a sequence of (H, W, 3) uint8 arrays -> list of arrays."""
    if isinstance(images, np.ndarray):
        if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
            raise ValueError(f"images must be a (N, H, W, 3) uint8 array, got {images.dtype} {images.shape}")
        return list(images)
    out = []
    for i, im in enumerate(images):
        a = np.asarray(im)
        if a.ndim != 3 or a.shape[-1] != 3 or a.dtype != np.uint8 or min(a.shape[:2]) < 1:
            raise ValueError(f"images[{i}] must be a (H, W, 3) uint8 array, got {a.dtype} {a.shape}")
        out.append(a)
    return out


def _to_tensors(arrs: Sequence[np.ndarray], device) -> list[torch.Tensor]:
    return [torch.from_numpy(np.ascontiguousarray(a)).to(device).permute(2, 0, 1).float().div_(255.0) for a in arrs]


def _scale_boxes(boxes: torch.Tensor, from_hw, to_hw) -> torch.Tensor:
    sy, sx = to_hw[0] / from_hw[0], to_hw[1] / from_hw[1]
    return boxes * boxes.new_tensor([sx, sy, sx, sy])


def _pooled(model, feats, boxes: list[torch.Tensor], image_sizes) -> torch.Tensor:
    rh = model.roi_heads
    if sum(len(b) for b in boxes) == 0:
        return feats[next(iter(feats))].new_zeros((0, roi_feature_dim(model)))
    return rh.box_head(rh.box_roi_pool(feats, boxes, image_sizes))


@torch.inference_mode()
def _detect_batch(model, imgs: list[torch.Tensor], top_k: int, score_threshold: float, nms_iou: float):
    from torchvision.ops import boxes as box_ops  # noqa: PLC0415

    orig = [tuple(t.shape[-2:]) for t in imgs]
    il, _ = model.transform(imgs)
    feats = model.backbone(il.tensors)
    proposals, _ = model.rpn(il, feats)
    rh = model.roi_heads
    logits, reg = rh.box_predictor(_pooled(model, feats, proposals, il.image_sizes))
    decoded = rh.box_coder.decode(reg, proposals)  # (P, C, 4), resized-image pixels
    probs = torch.softmax(logits, -1)
    score, cls = probs[:, 1:].max(dim=1)
    cls = cls + 1
    box = decoded[torch.arange(len(cls)), cls]
    kept_boxes, kept = [], []
    start = 0
    for p, size in zip(proposals, il.image_sizes):
        sl = slice(start, start + len(p))
        start += len(p)
        b = box_ops.clip_boxes_to_image(box[sl], size)
        s, c = score[sl], cls[sl]
        ok = (s > score_threshold) & ((b[:, 2] - b[:, 0]) >= 1e-2) & ((b[:, 3] - b[:, 1]) >= 1e-2)
        b, s, c = b[ok], s[ok], c[ok]
        keep = box_ops.nms(b, s, nms_iou)[:top_k]  # sorted by decreasing score
        kept_boxes.append(b[keep])
        kept.append((s[keep], c[keep]))
    feat = _pooled(model, feats, kept_boxes, il.image_sizes)
    out = []
    for b, (s, c), size, o in zip(kept_boxes, kept, il.image_sizes, orig):
        out.append((_scale_boxes(b, size, o), s, c))
    return out, feat


def detect_views(model, images, batch_size: int = 8, top_k: int = 6, score_threshold: float = 0.2,
                 class_names: Sequence[str] | None = None, nms_iou: float | None = None) -> DetectionResult:
    """Detect objects in every image; keep the ``top_k`` best boxes per image scoring
    above ``score_threshold``.

    ``images``: (N, H, W, 3) uint8 (e.g. a viewpoint's 36 renders) or a list of uint8
    images of any sizes (real 640x480 views); the model's transform resizes them and the
    boxes come back in each input image's pixels (xyxy, float). ``view`` in the table is
    the index of the image in ``images``. ``class_names`` (by class id) fills
    ``class_name``; without it the names are ``str(class_id)``. ``nms_iou`` defaults to
    the model's ``roi_heads.nms_thresh``.

    ROI features are the box head's representation (``box_roi_pool`` + ``box_head``)
    recomputed on the final boxes, (M, D) float32 row-aligned with the table. Images with
    no kept box have no rows; ``stats`` counts them (``n_empty_views``).
    """
    if top_k < 1:
        raise ValueError(f"top_k must be >= 1, got {top_k}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    arrs = _as_image_list(images)
    nms_iou = float(model.roi_heads.nms_thresh if nms_iou is None else nms_iou)
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    t0 = time.perf_counter()
    boxes, scores, classes, views, feats = [], [], [], [], []
    try:
        for b0 in range(0, len(arrs), batch_size):
            res, feat = _detect_batch(model, _to_tensors(arrs[b0:b0 + batch_size], device), top_k,
                                      float(score_threshold), nms_iou)
            feats.append(feat.cpu())
            for j, (b, s, c) in enumerate(res):
                boxes.append(b.cpu())
                scores.append(s.cpu())
                classes.append(c.cpu())
                views.append(torch.full((len(b),), b0 + j, dtype=torch.int64))
    finally:
        model.train(was_training)
    dt = time.perf_counter() - t0
    dim = roi_feature_dim(model)
    if arrs:
        bx = torch.cat(boxes).numpy().astype(np.float32)
        sc = torch.cat(scores).numpy().astype(np.float32)
        cid = torch.cat(classes).numpy().astype(np.int64)
        vw = torch.cat(views).numpy()
        roi = torch.cat(feats).numpy().astype(np.float32)
    else:
        bx, sc = np.zeros((0, 4), np.float32), np.zeros(0, np.float32)
        cid, vw, roi = np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, dim), np.float32)
    # det = rank within its view (boxes are already in score order per view)
    det = pd.Series(vw).groupby(vw).cumcount().to_numpy()
    if class_names is not None:
        names = np.asarray(list(class_names), dtype=object)
        if len(cid) and cid.max() >= len(names):
            raise ValueError(f"class_names has {len(names)} entries but the model predicts class {cid.max()}")
        cname = names[cid] if len(cid) else np.zeros(0, dtype=object)
    else:
        cname = cid.astype(str).astype(object)
    table = pd.DataFrame({
        "view": vw, "det": det.astype(np.int64), "class_id": cid, "class_name": cname, "score": sc,
        "x1": bx[:, 0], "y1": bx[:, 1], "x2": bx[:, 2], "y2": bx[:, 3],
    })
    n_with = len(np.unique(vw))
    stats = {"n_views": len(arrs), "n_empty_views": len(arrs) - n_with, "n_detections": len(table),
             "seconds": dt, "views_per_s": len(arrs) / dt if dt > 0 else float("inf")}
    return DetectionResult(table, roi, stats)


@torch.inference_mode()
def box_features(model, images, boxes: Sequence[np.ndarray], batch_size: int = 8) -> np.ndarray:
    """Box-head ROI features of given boxes (e.g. ground-truth boxes): ``boxes[i]`` is an
    (n_i, 4) xyxy array in ``images[i]``'s pixels. Returns (sum n_i, D) float32 in the
    order of the boxes."""
    arrs = _as_image_list(images)
    if len(boxes) != len(arrs):
        raise ValueError(f"{len(boxes)} box arrays for {len(arrs)} images")
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    out = []
    try:
        for b0 in range(0, len(arrs), batch_size):
            imgs = _to_tensors(arrs[b0:b0 + batch_size], device)
            orig = [tuple(t.shape[-2:]) for t in imgs]
            il, _ = model.transform(imgs)
            feats = model.backbone(il.tensors)
            bl = []
            for j, (o, size) in enumerate(zip(orig, il.image_sizes)):
                b = torch.tensor(np.asarray(boxes[b0 + j], dtype=np.float32).reshape(-1, 4), device=device)
                bl.append(_scale_boxes(b, o, size))
            out.append(_pooled(model, feats, bl, il.image_sizes).cpu())
    finally:
        model.train(was_training)
    if not out:
        return np.zeros((0, roi_feature_dim(model)), np.float32)
    return torch.cat(out).numpy().astype(np.float32)


def detect_rendered_views(model, h5_path, class_names: Sequence[str] | None = None, viewpoints: Sequence[str] | None = None,
                          batch_size: int = 12, top_k: int = 6, score_threshold: float = 0.2,
                          nms_iou: float | None = None, progress=None) -> DetectionResult:
    """:func:`detect_views` over every viewpoint (or the given ones) of a rendered-views
    HDF5 file (``render_house``), for one PrecomputeBoxes shard. The table gets ``scan``
    and ``viewpoint`` in front of ``DETECTION_COLUMNS`` (the detections contract) and
    stays row-aligned with ``roi_features``; ``stats`` sums views over viewpoints and adds
    ``n_viewpoints``. ``progress(done, total)`` is called after each viewpoint."""
    import h5py  # noqa: PLC0415

    from pipeline.errors import InputError  # noqa: PLC0415
    from pipeline.world.render import read_views  # noqa: PLC0415

    try:
        with h5py.File(h5_path, "r") as f:
            scan = str(f.attrs["scan"])
            vps = sorted(k for k in f.keys() if hasattr(f[k], "keys")) if viewpoints is None else list(viewpoints)
    except (OSError, KeyError) as e:
        raise InputError(h5_path, None, "scan", "a rendered-views HDF5 file with a 'scan' attribute", str(e)) from e
    tables, feats = [], []
    stats = {"n_viewpoints": len(vps), "n_views": 0, "n_empty_views": 0, "n_detections": 0, "seconds": 0.0}
    for i, vp in enumerate(vps):
        r = detect_views(model, read_views(h5_path, vp)["rgb"], batch_size=batch_size, top_k=top_k,
                         score_threshold=score_threshold, class_names=class_names, nms_iou=nms_iou)
        t = r.table
        t.insert(0, "viewpoint", vp)
        t.insert(0, "scan", scan)
        tables.append(t)
        feats.append(r.roi_features)
        for k in ("n_views", "n_empty_views", "n_detections", "seconds"):
            stats[k] += r.stats[k]
        if progress is not None:
            progress(i + 1, len(vps))
    stats["views_per_s"] = stats["n_views"] / stats["seconds"] if stats["seconds"] > 0 else float("nan")
    if not tables:
        dtypes = {"scan": object, "viewpoint": object, "view": np.int64, "det": np.int64, "class_id": np.int64,
                  "class_name": object}
        empty = pd.DataFrame({c: pd.Series(dtype=dtypes.get(c, np.float32)) for c in ["scan", "viewpoint", *DETECTION_COLUMNS]})
        return DetectionResult(empty, np.zeros((0, roi_feature_dim(model)), np.float32), stats)
    return DetectionResult(pd.concat(tables, ignore_index=True), np.concatenate(feats), stats)

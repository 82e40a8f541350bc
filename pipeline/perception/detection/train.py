"""Training a Faster R-CNN from scratch on the embedded world's renders (CPU-sized).

Determinism: given the seed, the batch order and flips come from ``default_rng(seed)``,
weight init and torchvision's proposal/ROI samplers from ``torch.manual_seed(seed)``;
two runs on the same machine with the same thread count give the same losses and
weights. What torch cannot promise on CPU: bit-identical results across thread counts
(parallel reductions change the summation order) or across CPUs/builds (oneDNN picks
kernels by instruction set). Training always runs ``iterations``: ``time_budget_s`` only
warns when a run takes longer, so the boxes never depend on machine load.
"""
from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch

from pipeline.perception.detection.model import build_detector, build_kwargs, save_detector
from pipeline.config import Config
from pipeline.errors import InputError

log = logging.getLogger(__name__)


@dataclass
class TrainConfig(Config):
    """CPU-sized defaults; ``configs/`` profiles can scale them up."""

    arch: str = "fasterrcnn_tiny"  # see pipeline.perception.detection.tiny; torchvision's archs for real images
    min_size: int = 120  # model input height; the renders' native 160x120 (see build_detector)
    max_size: int = 160
    anchor_scale: float | None = None  # None: the arch's default for min_size (see build_detector)
    representation_size: int | None = None  # None: the arch's default (tiny 256, torchvision 1024)
    model_kwargs: dict = field(default_factory=dict)  # any other build_detector kwargs
    iterations: int = 300
    time_budget_s: float | None = None  # warn (never stop) when training takes longer than this
    # 4 images x 1600 iterations learned a little more than 8 x 800 for the same CPU time
    batch_size: int = 4
    # AdamW learned ~5x more per iteration than SGD from random weights on the renders
    # (tiny arch, 400 iterations of 8: class-aware mAP 0.20 vs 0.04 on val_unseen), and
    # more at 1e-3 than at 5e-4 or 2e-3.
    optimizer: str = "adamw"  # "adamw" or "sgd" (momentum)
    lr: float = 1e-3
    momentum: float = 0.9
    weight_decay: float = 1e-4
    warmup_iters: int = 100
    schedule: str = "cosine"  # "cosine" (to 0 at the end of the run) or "constant" after warmup
    hflip: float = 0.5  # probability of a horizontal flip (boxes flipped with the image)
    grad_clip: float | None = 10.0
    # torch intra-op threads while training. On a CPU shared with other jobs OpenMP's
    # spin-waiting made 2 threads 3-7x slower than 1 here (bench/bench_detect.py);
    # OMP_WAIT_POLICY=passive in the environment (read at process start) mostly fixes it.
    num_threads: int = 1


def _check_samples(samples, num_classes: int) -> int:
    n_boxes = 0
    for i, s in enumerate(samples):
        if len(s) != 3:
            raise InputError("training samples", f"sample {i}", None, "(rgb, boxes, labels)", f"{len(s)} items")
        rgb, boxes, labels = (np.asarray(x) for x in s)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[-1] != 3:
            raise InputError("training samples", f"sample {i}", "rgb", "(H, W, 3) uint8", f"{rgb.dtype} {rgb.shape}")
        h, w = rgb.shape[:2]
        if boxes.ndim != 2 or boxes.shape[1] != 4 or labels.shape != (len(boxes),):
            raise InputError("training samples", f"sample {i}", "boxes/labels", "(N, 4) boxes and (N,) labels",
                             f"{boxes.shape} and {labels.shape}")
        if len(boxes):
            ok = (np.isfinite(boxes).all(1) & (boxes[:, 0] >= 0) & (boxes[:, 1] >= 0) & (boxes[:, 2] <= w)
                  & (boxes[:, 3] <= h) & (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1]))
            if not ok.all():
                raise InputError("training samples", f"sample {i} box {int(np.argmin(ok))}", "boxes",
                                 f"xyxy with 0 <= x1 < x2 <= {w}, 0 <= y1 < y2 <= {h}", boxes[np.argmin(ok)].tolist())
            if labels.min() < 1 or labels.max() >= num_classes:
                raise InputError("training samples", f"sample {i}", "labels", f"class ids in 1..{num_classes - 1}",
                                 labels.tolist())
        n_boxes += len(boxes)
    return n_boxes


def _batch(samples, idx, flips):
    imgs, targets = [], []
    for i, flip in zip(idx, flips):
        rgb, boxes, labels = samples[i]
        t = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div_(255.0)
        b = torch.as_tensor(np.asarray(boxes, dtype=np.float32)).reshape(-1, 4)
        if flip:
            w = t.shape[-1]
            t = t.flip(-1)
            b = torch.stack([w - b[:, 2], b[:, 1], w - b[:, 0], b[:, 3]], dim=1)
        imgs.append(t)
        targets.append({"boxes": b, "labels": torch.as_tensor(np.asarray(labels, dtype=np.int64))})
    return imgs, targets


def _lr_factor(cfg: TrainConfig, it: int, frac: float) -> float:
    if it < cfg.warmup_iters:
        return (it + 1) / cfg.warmup_iters
    if cfg.schedule == "constant":
        return 1.0
    return 0.5 * (1.0 + math.cos(math.pi * min(frac, 1.0)))


def train_detector(samples: Sequence, class_names: Sequence[str], cfg: TrainConfig | None = None,
                   out_path: str | os.PathLike | None = None, progress: Callable[[int, int], None] | None = None,
                   seed: int = 0) -> dict:
    """Train a randomly initialised detector on ``samples`` ((rgb, boxes, labels) from
    :func:`samples_from_renders`) and save it to ``out_path`` (atomically; skipped when
    None). Runs exactly ``cfg.iterations``; past ``cfg.time_budget_s`` seconds it logs one
    warning and goes on (a wall-clock stop would make the result depend on machine load).

    Returns stats: iterations, seconds, iters_per_s, images_per_s, stopped_by, loss_first
    and loss_last (mean total loss over the first/last 10 % of iterations, at least 5),
    losses (per-iteration total), components_last (mean of each loss term over the last
    window), n_samples, n_boxes, seed, and the ``model`` itself under ``"model"``.
    """
    cfg = cfg or TrainConfig()
    if cfg.optimizer not in ("sgd", "adamw"):
        raise ValueError(f"optimizer must be 'sgd' or 'adamw', got {cfg.optimizer!r}")
    if cfg.schedule not in ("cosine", "constant"):
        raise ValueError(f"schedule must be 'cosine' or 'constant', got {cfg.schedule!r}")
    if not samples:
        raise InputError("training samples", None, None, "at least one sample", "none")
    class_names = list(class_names)
    n_boxes = _check_samples(samples, len(class_names))
    if n_boxes == 0:
        raise InputError("training samples", None, "boxes", "at least one box over all samples", 0)

    prev_threads = torch.get_num_threads()
    torch.set_num_threads(cfg.num_threads)
    try:
        torch.manual_seed(seed)
        rng = np.random.default_rng(seed)
        build = build_kwargs(len(class_names), cfg.arch, min_size=cfg.min_size, max_size=cfg.max_size,
                             anchor_scale=cfg.anchor_scale, representation_size=cfg.representation_size,
                             **cfg.model_kwargs)
        model = build_detector(**build)
        model.train()
        params = [p for p in model.parameters() if p.requires_grad]
        if cfg.optimizer == "sgd":
            opt = torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
        else:
            opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)

        n = len(samples)
        order, pos = rng.permutation(n), 0
        losses, comps = [], []
        t0, c0 = time.perf_counter(), time.process_time()
        it, over_budget = 0, False
        while it < cfg.iterations:
            if cfg.time_budget_s and not over_budget and time.perf_counter() - t0 > cfg.time_budget_s:
                over_budget = True
                log.warning("detector training passed its time budget of %.0f s at iteration %d of %d; "
                            "it runs all iterations (the result does not depend on speed)",
                            cfg.time_budget_s, it, cfg.iterations)
            frac = it / cfg.iterations
            for g in opt.param_groups:
                g["lr"] = cfg.lr * _lr_factor(cfg, it, frac)
            idx = []
            while len(idx) < min(cfg.batch_size, n):  # epoch-wise shuffling, no repeats within an epoch
                if pos == n:
                    order, pos = rng.permutation(n), 0
                idx.append(int(order[pos]))
                pos += 1
            flips = rng.random(len(idx)) < cfg.hflip
            imgs, targets = _batch(samples, idx, flips)
            loss_dict = model(imgs, targets)
            loss = sum(loss_dict.values())
            if not torch.isfinite(loss):
                raise FloatingPointError(f"training loss became {loss.item()} at iteration {it} "
                                         f"(lr {opt.param_groups[0]['lr']:.3g}): lower cfg.lr")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            losses.append(float(loss.item()))
            comps.append({k: float(v.item()) for k, v in loss_dict.items()})
            it += 1
            if progress is not None:
                progress(it, cfg.iterations)
        seconds, cpu_seconds = time.perf_counter() - t0, time.process_time() - c0
    finally:
        torch.set_num_threads(prev_threads)

    win = max(5, len(losses) // 10)
    stats = {
        "iterations": it, "seconds": seconds, "cpu_seconds": cpu_seconds, "iters_per_s": it / seconds if seconds > 0 else 0.0,
        "images_per_s": it * min(cfg.batch_size, n) / seconds if seconds > 0 else 0.0, "over_time_budget": over_budget,
        "loss_first": float(np.mean(losses[:win])) if losses else float("nan"),
        "loss_last": float(np.mean(losses[-win:])) if losses else float("nan"),
        "losses": losses,
        "components_last": {k: float(np.mean([c[k] for c in comps[-win:]])) for k in (comps[0] if comps else {})},
        "n_samples": n, "n_boxes": int(n_boxes), "seed": int(seed),
    }
    model.eval()
    if out_path is not None:
        save_detector(model, out_path, class_names, build,
                      training={"config": cfg.to_dict(), "seed": int(seed),
                                **{k: v for k, v in stats.items() if k != "components_last"},
                                "components_last": stats["components_last"]})
    stats["model"] = model
    return stats

"""Detector figures on this CPU: inference views/s, training iterations/s, and detection
quality (precision / recall at IoU 0.5) on val_unseen houses after a short CPU training.

Usage: .venv/bin/python bench/bench_detect.py [--budget 180] [--train-houses 3] [--val-houses 2]
       [--val-viewpoints 8] [--vocab compact|genome] [--threads 2] [--speed-threads 1 2]
       [--min-size 120] [--lr 0.02] [--optimizer sgd] [--save det.pt] [--skip-speed] [--skip-quality]

World: houses from `pipeline.world.generate` (WorldConfig(seed=0); train houses from the
"seen" group, evaluation houses from "val_unseen", so none of their layouts or objects
were seen in training), rendered at 160x120 into a temporary folder.

Speed (random init, weights=None: nothing is downloaded): `detect_views` on 36 renders
(160x120) and on 6 real Matterport views (640x480) for both archs, and training
iterations/s (batch 4). Quality: mobilenet_v3 FPN trained from scratch for --budget
seconds on every render of the train houses (boxes from instance buffers, objects with
>= --min-pixels visible pixels), then evaluated on --val-viewpoints viewpoints per
val_unseen house, class-aware and class-agnostic, with the pipeline's top-6 at score
thresholds 0.2 and 0.05 and with a loose top-20 / 0.01 setting (the recall ceiling). Timings on a shared CPU are noisy: the load average
is printed with them.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from pipeline.detection import (
    ARCHS, TrainConfig, build_detector, class_of_objects, compact_vocab, detect_rendered_views, detect_views, evaluate_detections,
    gt_from_renders, load_real_views, load_vocab, load_vocab_synonyms, roi_feature_dim, samples_from_renders,
    train_detector,
)
from pipeline.world.generate import WorldConfig, generate_house, house_rng, random_scan_id
from pipeline.world.render import read_views, render_house
from pipeline.world.vocab import CLASSES

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
REAL = DATA / "views" / "17DRP5sb8fy_10c252c90fa24ef3b698c6f54d984c5c"


# (arch, model input height, anchor scale): the two archs at the default 240 px (renders
# upsampled 2x) and mobilenet at the renders' native 120 px.
SPEED_CONFIGS = (("fasterrcnn_mobilenet_v3_large_fpn", 240, 0.5), ("fasterrcnn_mobilenet_v3_large_fpn", 120, 0.25),
                 ("fasterrcnn_resnet50_fpn", 240, 0.5))


def load() -> str:
    return "load avg %.1f %.1f %.1f" % os.getloadavg()


def make_world(tmp: Path, n_train: int, n_val: int):
    cfg = WorldConfig(seed=0)
    out = {"train": [], "val_unseen": []}
    houses = []
    t0 = time.perf_counter()
    for group, split, n in (("seen", "train", n_train), ("val_unseen", "val_unseen", n_val)):
        for i in range(n):
            rng = house_rng(cfg, group, i, 0)
            h = generate_house(rng, random_scan_id(rng), cfg)
            p = tmp / f"{h.scan}.h5"
            render_house(h, p)
            houses.append(h)
            out[split].append(p)
    n_vp = sum(len(h.viewpoints) for h in houses)
    print(f"world: {n_train} train + {n_val} val_unseen houses, {n_vp} viewpoints, "
          f"{sum(len(h.objects) for h in houses)} objects, rendered 160x120 in {time.perf_counter() - t0:.0f} s")
    return houses, out


def bench_speed(train_h5, cls_map, vocab, threads: int):
    import h5py  # noqa: PLC0415

    torch.set_num_threads(threads)
    with h5py.File(train_h5[0], "r") as f:
        vp = sorted(f.keys())[0]
    renders = read_views(train_h5[0], vp)["rgb"]
    real = load_real_views(REAL, range(6)) if REAL.is_dir() else None
    samples = samples_from_renders(train_h5[:1], cls_map, min_pixels=30, max_views=64, seed=0, keep_empty=False)
    print(f"\n== speed ({threads} threads, {len(vocab)} classes, random init; {load()}) ==")
    print(f"{'arch @ model input height':<42} {'160x120 views/s':>16} {'640x480 views/s':>16} "
          f"{'train it/s (bs 4)':>18} {'D':>5}")
    for arch, min_size, anchor_scale in SPEED_CONFIGS:
        torch.manual_seed(0)
        kw = dict(min_size=min_size, max_size=min_size * 4 // 3, anchor_scale=anchor_scale)
        m = build_detector(len(vocab), arch, **kw).eval()
        detect_views(m, renders[:4], batch_size=4, score_threshold=0.0)  # warm-up
        r = detect_views(m, renders, batch_size=12, top_k=6, score_threshold=0.0)
        rr = detect_views(m, real, batch_size=6, top_k=6, score_threshold=0.0) if real is not None else None
        stamps = []
        iters = 4 if arch == ARCHS[0] else 3
        train_detector(samples, vocab, TrainConfig(arch=arch, iterations=iters + 1, batch_size=4, num_threads=threads,
                                                   warmup_iters=1, **kw),
                       progress=lambda i, n: stamps.append(time.perf_counter()))
        it_s = iters / (stamps[-1] - stamps[0])  # the first iteration (warm-up) is excluded
        print(f"{arch + ' @ ' + str(min_size):<42} {r.stats['views_per_s']:>16.2f} "
              f"{(rr.stats['views_per_s'] if rr else float('nan')):>16.2f} {it_s:>18.3f} {roi_feature_dim(m):>5}")
    print(f"({load()})")


def run_detector_on(model, h5s, vocab, n_viewpoints: int, top_k: int, thr: float):
    """detect_rendered_views over the first n_viewpoints of each file; stats summed."""
    import h5py  # noqa: PLC0415

    frames, keys, tot = [], set(), {"n_views": 0, "n_empty_views": 0, "seconds": 0.0}
    for p in h5s:
        with h5py.File(p, "r") as f:
            scan, vps = str(f.attrs["scan"]), sorted(f.keys())[:n_viewpoints]
        r = detect_rendered_views(model, p, vocab, viewpoints=vps, top_k=top_k, score_threshold=thr)
        frames.append(r.table)
        keys |= {(scan, v) for v in vps}
        for k in tot:
            tot[k] += r.stats[k]
    tot["keys"] = keys
    return pd.concat(frames, ignore_index=True), tot


def _restrict(gt, keys):
    return gt[[k in keys for k in zip(gt["scan"], gt["viewpoint"])]]


def report(name, dets, gt, vocab):
    r = evaluate_detections(dets, gt, iou=0.5, class_names=vocab)
    ra = evaluate_detections(dets, gt, iou=0.5, class_agnostic=True)
    print(f"  {name}: {r['n_det']} dets / {r['n_gt']} GT boxes | class-aware P {r['precision']:.3f} "
          f"R {r['recall']:.3f} mAP {r['mAP']:.3f} | class-agnostic P {ra['precision']:.3f} R {ra['recall']:.3f} "
          f"AP {ra['mAP']:.3f}")
    return r


def bench_quality(houses, h5s, vocab, cls_map, args):
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    samples = samples_from_renders(h5s["train"], cls_map, min_pixels=args.min_pixels, keep_empty=True)
    n_boxes = sum(len(s[1]) for s in samples)
    print(f"\n== quality: train {len(samples)} views ({n_boxes} boxes) of {len(h5s['train'])} train houses "
          f"[loaded in {time.perf_counter() - t0:.0f} s], vocab {args.vocab} ({len(vocab)} classes incl. background) ==")
    cfg = TrainConfig(iterations=10 ** 6, time_budget_s=args.budget, batch_size=args.batch_size, lr=args.lr,
                      optimizer=args.optimizer, warmup_iters=20, num_threads=args.threads, min_size=args.min_size,
                      max_size=args.min_size * 4 // 3, anchor_scale=args.anchor_scale,
                      model_kwargs=dict(box_batch_size_per_image=args.box_batch))
    print(f"config: {cfg}")
    st = train_detector(samples, vocab, cfg, out_path=args.save, seed=0)
    L = np.asarray(st["losses"])
    marks = np.linspace(0, len(L) - 1, 6).astype(int) if len(L) else []
    print(f"trained {st['iterations']} iterations x batch {cfg.batch_size} in {st['seconds']:.0f} s "
          f"({st['iters_per_s']:.3f} it/s, {st['images_per_s']:.2f} images/s, "
          f"{st['iterations'] * cfg.batch_size / len(samples):.2f} epochs; {load()})")
    print("loss (running mean of 10) at 0/20/40/60/80/100 %: "
          + " ".join(f"{np.mean(L[max(0, i - 9):i + 1]):.3f}" for i in marks))
    print("last-window loss terms: " + ", ".join(f"{k} {v:.3f}" for k, v in st["components_last"].items()))
    model = st["model"]
    gt_val = gt_from_renders(h5s["val_unseen"], cls_map, min_pixels=args.min_pixels)
    for top_k, thr in ((6, 0.2), (6, 0.05), (20, 0.01)):
        dets, s = run_detector_on(model, h5s["val_unseen"], vocab, args.val_viewpoints, top_k, thr)
        gt = _restrict(gt_val, s["keys"])
        print(f"\nval_unseen, top_k={top_k}, score>{thr}: {s['n_views']} views ({s['n_empty_views']} without a "
              f"detection), {s['n_views'] / s['seconds']:.2f} views/s")
        r = report("IoU 0.5", dets, gt, vocab)
        if (top_k, thr) == (6, 0.05):
            pc = r["per_class"].sort_values("n_gt", ascending=False).head(12)
            print(pc.to_string(index=False, float_format=lambda x: f"{x:.2f}"))
    # the same on a few train viewpoints: is the model under-fitting (both poor) or not generalising?
    dets, s = run_detector_on(model, h5s["train"][:1], vocab, 4, 6, 0.2)
    gt_tr = _restrict(gt_from_renders(h5s["train"][:1], cls_map, min_pixels=args.min_pixels), s["keys"])
    print(f"\ntrain (seen) views, top_k=6, score>0.2: {s['n_views']} views")
    report("IoU 0.5", dets, gt_tr, vocab)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budget", type=float, default=180.0, help="training seconds for the quality figure")
    ap.add_argument("--train-houses", type=int, default=3)
    ap.add_argument("--val-houses", type=int, default=2)
    ap.add_argument("--val-viewpoints", type=int, default=8, help="viewpoints evaluated per val_unseen house")
    ap.add_argument("--min-pixels", type=int, default=30)
    ap.add_argument("--vocab", choices=("compact", "genome"), default="compact",
                    help="compact: the world's 64 classes; genome: the 1600 Visual Genome classes")
    ap.add_argument("--optimizer", choices=("sgd", "adamw"), default="sgd")
    ap.add_argument("--lr", type=float, default=0.02)
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2, help="torch threads for the quality run")
    ap.add_argument("--speed-threads", type=int, nargs="+", default=[1, 2],
                    help="thread counts for the speed table (on a shared CPU, OpenMP spin-waiting can make 2 slower than 1)")
    ap.add_argument("--min-size", type=int, default=120, help="model input height (renders are 120 px high)")
    ap.add_argument("--anchor-scale", type=float, default=None, help="default: min_size / 480")
    ap.add_argument("--box-batch", type=int, default=64, help="sampled ROIs per image in training")
    ap.add_argument("--save", type=Path, default=None, help="also write the trained checkpoint here")
    ap.add_argument("--skip-speed", action="store_true")
    ap.add_argument("--skip-quality", action="store_true")
    args = ap.parse_args()
    if args.vocab == "genome":
        vocab = load_vocab(DATA / "genome" / "objects_vocab.txt")
        lookup = load_vocab_synonyms(DATA / "genome" / "objects_vocab.txt")
    else:
        vocab = compact_vocab(CLASSES)
        lookup = vocab
    with tempfile.TemporaryDirectory(prefix="bench_detect_") as tmp:
        houses, h5s = make_world(Path(tmp), args.train_houses, args.val_houses)
        cls_map = class_of_objects(houses, lookup)
        if not args.skip_speed:
            for th in args.speed_threads:
                bench_speed(h5s["train"], cls_map, vocab, th)
        if not args.skip_quality:
            bench_quality(houses, h5s, vocab, cls_map, args)


if __name__ == "__main__":
    main()

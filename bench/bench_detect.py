"""Detector figures on this CPU: inference views/s, training iterations/s and images/s, and
detection quality (precision / recall at IoU 0.5) on val_unseen houses after the default
TrainDetector budget, plus the PrecomputeBoxes time this implies for a world.

Usage: .venv/bin/python bench/bench_detect.py [--artifacts artifacts/synthetic] [--train-houses 6]
       [--val-houses 2] [--iterations 2000] [--budget 240] [--threads 1] [--speed-threads 1 2]
       [--arch fasterrcnn_tiny] [--optimizer adamw] [--lr 1e-3] [--batch-size 4] [--save det.pt]
       [--skip-speed] [--skip-quality]

World: with ``--artifacts`` the renders of an existing embedded-world run (its
``render_shards/`` and ``import/paths.parquet``: train and val_unseen houses as the DAG
splits them); otherwise houses from ``pipeline.world.generate`` (WorldConfig(seed=0): train
houses from the "seen" group, evaluation houses from "val_unseen", so none of their
layouts or objects were seen in training), rendered at 160x120 into a temporary folder.

Speed (random init, weights=None: nothing is downloaded): ``detect_views`` on the 36
renders of a viewpoint (160x120, batch 36 as PrecomputeBoxes runs it) and on 6 real
Matterport views (640x480), and training iterations/s (batch 4, the default), per arch
and thread count. Wall and process-CPU seconds are both printed: on a shared CPU the wall clock
mostly measures the other jobs. Quality: the TrainDetector defaults (TrainConfig(), i.e.
the tiny arch, AdamW, ``--iterations`` capped by ``--budget`` seconds) on every render of
the train houses (at most 4,000 views, as TrainDetector samples them), evaluated on every
val_unseen view, class-aware and class-agnostic, with top-6 at several score thresholds
(the pipeline's default is marked) and a loose top-20 / 0.01 setting (the recall ceiling).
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

from pipeline.perception.detection import (
    TrainConfig, build_detector, class_of_objects, compact_vocab, detect_rendered_views, detect_views,
    evaluate_detections, gt_from_renders, load_real_views, roi_feature_dim, samples_from_renders, train_detector,
)
from pipeline.world.generate import WorldConfig, generate_house, house_rng, random_scan_id
from pipeline.world.render import read_views, render_house
from pipeline.world.catalogue import CLASSES

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
REAL = DATA / "views" / "17DRP5sb8fy_10c252c90fa24ef3b698c6f54d984c5c"
DEFAULT_THRESHOLD = 0.3  # PrecomputeBoxes.score_threshold, read from the config when tasks import

# (arch, model input height): the embedded default, and torchvision's mobilenet at the
# renders' native 120 px (the FPN arch for real images, at the embedded input size).
SPEED_CONFIGS = (("fasterrcnn_tiny", 120), ("fasterrcnn_mobilenet_v3_large_fpn", 120))


def load() -> str:
    return "load avg %.1f %.1f %.1f" % os.getloadavg()


def pipeline_threshold() -> float:
    try:
        from tasks.perception import PrecomputeBoxes  # noqa: PLC0415

        return float(PrecomputeBoxes().score_threshold)
    except Exception:  # noqa: BLE001 - the bench also runs without a luigi.cfg
        return DEFAULT_THRESHOLD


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
    vocab = compact_vocab(CLASSES)
    print(f"world: {n_train} train + {n_val} val_unseen houses, {sum(len(h.viewpoints) for h in houses)} viewpoints, "
          f"{sum(len(h.objects) for h in houses)} objects, rendered 160x120 in {time.perf_counter() - t0:.0f} s")
    return out, vocab, class_of_objects(houses, vocab)


def world_from_artifacts(root: Path):
    """Train / val_unseen render files, vocabulary and object classes of a DAG run."""
    paths = pd.read_parquet(root / "import" / "paths.parquet")
    split = {s: sorted(g.scan.unique()) for s, g in paths.groupby("split")}
    gt = pd.read_parquet(root / "world" / "ground_truth" / "objects.parquet")
    vocab = compact_vocab(gt.class_name)  # what TrainDetector uses: the world's classes
    ids = {n: i for i, n in enumerate(vocab)}
    cls_map = {(s, int(o)): ids[c] for s, o, c in zip(gt.scan, gt.object_id, gt.class_name)}
    h5s = {k: [root / "render_shards" / s / "views.h5" for s in split[k]] for k in ("train", "val_unseen")}
    print(f"world: {root} ({len(h5s['train'])} train + {len(h5s['val_unseen'])} val_unseen houses)")
    return h5s, vocab, cls_map


def _timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def bench_speed(train_h5, cls_map, vocab, threads: int):
    import h5py  # noqa: PLC0415

    torch.set_num_threads(threads)
    with h5py.File(train_h5[0], "r") as f:
        vp = sorted(f.keys())[0]
    renders = read_views(train_h5[0], vp)["rgb"]
    real = load_real_views(REAL, range(6)) if REAL.is_dir() else None
    samples = samples_from_renders(train_h5[:1], cls_map, min_pixels=20, max_views=200, seed=0, keep_empty=False)
    print(f"\n== speed ({threads} torch thread{'s' if threads > 1 else ''}, {len(vocab)} classes, random init; {load()}) ==")
    print(f"{'arch @ model input height':<40} {'160x120 views/s wall (cpu)':>27} {'640x480 views/s':>16} "
          f"{'train it/s wall (cpu), bs 4':>28} {'images/s':>9} {'D':>5}")
    tiny_views_s = float("nan")
    for arch, min_size in SPEED_CONFIGS:
        torch.manual_seed(0)
        kw = dict(min_size=min_size, max_size=min_size * 4 // 3)
        m = build_detector(len(vocab), arch, **kw).eval()
        detect_views(m, renders[:6], batch_size=6, score_threshold=0.0)  # warm-up
        runs = [_timed(lambda: detect_views(m, renders, batch_size=36, top_k=6, score_threshold=0.0))
                for _ in range(3)]
        wall = min(r[1] for r in runs)
        cpu = min(r[2] for r in runs)
        rr = detect_views(m, real, batch_size=6, top_k=6, score_threshold=0.0) if real is not None else None
        iters = 8 if arch == "fasterrcnn_tiny" else 3
        stamps = []
        st = train_detector(samples, vocab, TrainConfig(arch=arch, iterations=iters + 1, batch_size=4,
                                                        num_threads=threads, warmup_iters=1, **kw),
                            progress=lambda i, n: stamps.append((time.perf_counter(), time.process_time())))
        it_w = iters / (stamps[-1][0] - stamps[0][0])  # the first iteration (warm-up) is excluded
        it_c = iters / (stamps[-1][1] - stamps[0][1])
        print(f"{arch + ' @ ' + str(min_size):<40} {36 / wall:>17.1f} ({36 / cpu:>6.1f}) "
              f"{(rr.stats['views_per_s'] if rr else float('nan')):>16.2f} {it_w:>18.2f} ({it_c:>6.2f}) "
              f"{it_w * 4:>9.1f} {roi_feature_dim(m):>5}")
        del st
        if arch == "fasterrcnn_tiny":
            tiny_views_s = 36 / wall
    print(f"({load()})")
    return tiny_views_s


def run_detector_on(model, h5s, vocab, top_k: int, thr: float):
    """detect_rendered_views over every viewpoint of each file, batch 36 as PrecomputeBoxes."""
    frames, tot = [], {"n_views": 0, "n_empty_views": 0, "seconds": 0.0}
    c0 = time.process_time()
    for p in h5s:
        r = detect_rendered_views(model, p, vocab, batch_size=36, top_k=top_k, score_threshold=thr)
        frames.append(r.table)
        for k in tot:
            tot[k] += r.stats[k]
    tot["cpu_seconds"] = time.process_time() - c0
    return pd.concat(frames, ignore_index=True), tot


def report(name, dets, gt, vocab):
    r = evaluate_detections(dets, gt, iou=0.5, class_names=vocab)
    ra = evaluate_detections(dets, gt, iou=0.5, class_agnostic=True)
    print(f"  {name}: {r['n_det']} dets / {r['n_gt']} GT boxes | class-aware P {r['precision']:.3f} "
          f"R {r['recall']:.3f} mAP {r['mAP']:.3f} | class-agnostic P {ra['precision']:.3f} R {ra['recall']:.3f}")
    return r


def bench_quality(h5s, vocab, cls_map, args):
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    samples = samples_from_renders(h5s["train"], cls_map, min_pixels=20, max_views=4000, seed=0)
    n_boxes = sum(len(s[1]) for s in samples)
    print(f"\n== quality: train {len(samples)} views ({n_boxes} boxes) of {len(h5s['train'])} train houses "
          f"[loaded in {time.perf_counter() - t0:.1f} s], {len(vocab)} classes incl. background ==")
    cfg = TrainConfig(arch=args.arch, iterations=args.iterations, time_budget_s=args.budget,
                      batch_size=args.batch_size, optimizer=args.optimizer, lr=args.lr, num_threads=args.threads)
    print(f"config: {cfg}")
    st = train_detector(samples, vocab, cfg, out_path=args.save, seed=0)
    L = np.asarray(st["losses"])
    marks = np.linspace(0, len(L) - 1, 6).astype(int) if len(L) else []
    print(f"trained {st['iterations']} iterations x batch {cfg.batch_size} (over the time budget: {st['over_time_budget']}) in "
          f"{st['seconds']:.0f} s wall / {st['cpu_seconds']:.0f} s CPU: {st['iters_per_s']:.2f} it/s, "
          f"{st['images_per_s']:.1f} images/s wall; {st['iterations'] / st['cpu_seconds']:.2f} it/s, "
          f"{st['iterations'] * cfg.batch_size / st['cpu_seconds']:.1f} images/s per CPU second ({load()})")
    print("loss (running mean of 10) at 0/20/40/60/80/100 %: "
          + " ".join(f"{np.mean(L[max(0, i - 9):i + 1]):.3f}" for i in marks))
    print("last-window loss terms: " + ", ".join(f"{k} {v:.3f}" for k, v in st["components_last"].items()))
    model = st["model"]
    gt = gt_from_renders(h5s["val_unseen"], cls_map, min_pixels=20)
    default = pipeline_threshold()
    dets, s = run_detector_on(model, h5s["val_unseen"], vocab, 20, 0.01)
    print(f"\nval_unseen: {s['n_views']} views, {s['n_views'] / s['seconds']:.1f} views/s wall, "
          f"{s['n_views'] / s['cpu_seconds']:.1f} per CPU second (top-20 > 0.01; {load()})")
    top6 = dets[dets["det"] < 6]
    for thr in sorted({0.05, 0.1, 0.2, 0.3, 0.5, default}):
        r = report(f"top-6, score > {thr:<4}{' (pipeline default)' if thr == default else ''}",
                   top6[top6["score"] > thr], gt, vocab)
        if thr == default:
            per_class = r["per_class"].sort_values("n_gt", ascending=False).head(12)
    report("top-20, score > 0.01 (recall ceiling)", dets, gt, vocab)
    print(f"per class at the pipeline default (score > {default}), 12 most frequent:")
    print(per_class.to_string(index=False, float_format=lambda x: f"{x:.2f}"))
    return model


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    d = TrainConfig()
    ap.add_argument("--artifacts", type=Path, default=None, help="an embedded-world artifact root to read renders from")
    ap.add_argument("--train-houses", type=int, default=6, help="without --artifacts (the default world has 6)")
    ap.add_argument("--val-houses", type=int, default=2)
    ap.add_argument("--arch", default=d.arch)
    ap.add_argument("--iterations", type=int, default=2000, help="TrainDetector's default")
    ap.add_argument("--budget", type=float, default=240.0, help="training seconds cap (TrainDetector's default)")
    ap.add_argument("--optimizer", choices=("sgd", "adamw"), default=d.optimizer)
    ap.add_argument("--lr", type=float, default=d.lr)
    ap.add_argument("--batch-size", type=int, default=d.batch_size)
    ap.add_argument("--threads", type=int, default=1, help="torch threads for the quality run")
    ap.add_argument("--speed-threads", type=int, nargs="+", default=[1, 2],
                    help="thread counts for the speed table (on a shared CPU, OpenMP spin-waiting can make 2 slower than 1)")
    ap.add_argument("--save", type=Path, default=None, help="also write the trained checkpoint here")
    ap.add_argument("--skip-speed", action="store_true")
    ap.add_argument("--skip-quality", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_detect_") as tmp:
        if args.artifacts:
            h5s, vocab, cls_map = world_from_artifacts(args.artifacts)
        else:
            h5s, vocab, cls_map = make_world(Path(tmp), args.train_houses, args.val_houses)
        speed = {}
        if not args.skip_speed:
            for th in args.speed_threads:
                speed[th] = bench_speed(h5s["train"], cls_map, vocab, th)
        if not args.skip_quality:
            bench_quality(h5s, vocab, cls_map, args)
        if speed:
            print("\n== PrecomputeBoxes estimate (detector inference only, tiny arch, batch 36) ==")
            # the default world: 10 houses, 324 viewpoints; a smaller one at its 32.4 viewpoints a house
            for name, views in (("default world (10 houses, 324 viewpoints)", 11664),
                                ("4 train + 2 unseen + 1 test houses (~227 viewpoints)", round(7 * 32.4 * 36))):
                for th, vs in speed.items():
                    print(f"  {name}: {views} views / {vs:.1f} views/s ({th} torch thread{'s' if th > 1 else ''}) = {views / vs / 60:.1f} min on "
                          f"one worker, {views / vs / 120:.1f} min with --workers 2 (two scans at once)")


if __name__ == "__main__":
    main()

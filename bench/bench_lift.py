"""LiftBoxes throughput: boxes/s of pipeline.lift.lift_viewpoint (+ multi-view fusion) on rendered views.

    .venv/bin/python bench/bench_lift.py [--backend open3d|numpy] [--viewpoints 12] [--reps 3]

Renders one generated house at 160x120, takes the instance-buffer boxes of every view (up
to 6 per view, like the detector's top-K, with the objects' real classes) and times lifting
them one viewpoint at a time, as LiftBoxes runs it: ``lift_viewpoint`` alone, then with
``fuse_viewpoint`` (association across views + amodal floor completion). Prints the load
average next to the figures: the development machine's 2 cores are shared.
"""
import argparse
import os
import time

import numpy as np
import pandas as pd
import torch

from pipeline import camera, lift
from pipeline.world import generate
from pipeline.world.house import CAMERA_HEIGHT
from pipeline.world.render import HouseRenderer, gt_boxes_table


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--backend", default="open3d", choices=["open3d", "numpy"])
    ap.add_argument("--viewpoints", type=int, default=12)
    ap.add_argument("--reps", type=int, default=3, help="timed passes over all viewpoints (best is reported)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    cfg = generate.WorldConfig()
    house = generate.generate_house(generate.house_rng(cfg, "seen", 0, 0), "benchHouse01", cfg)
    names = {o.object_id: o.class_name for o in house.objects}
    cls_id = {c: i + 1 for i, c in enumerate(sorted(set(names.values())))}
    # the bench house's own floor-standing classes (timing only; the stage learns them on train houses)
    floor = sorted({o.class_name for o in house.objects if o.box.lo[2] < 0.03})
    r = HouseRenderer(house)
    vps = house.viewpoints[:args.viewpoints]
    views = [r.render_viewpoint(v) for v in vps]
    K = camera.intrinsics(160, 120)
    heads, elevs = camera.view_angles()
    jobs = []
    for vp, v in zip(vps, views):  # one job per viewpoint, as LiftBoxes runs it
        gt = gt_boxes_table(v["instance"], min_pixels=20)
        gt = gt.sort_values("n_pixels", ascending=False).groupby("view").head(6).sort_values(["view", "object_id"])
        meta = pd.DataFrame({"view": gt.view.to_numpy(), "class_id": [cls_id[names[o]] for o in gt.object_id],
                             "class_name": [names[o] for o in gt.object_id]})
        jobs.append((v["depth"], gt[["x1", "y1", "x2", "y2"]].to_numpy(float), meta, CAMERA_HEIGHT))
    n_boxes = sum(len(j[1]) for j in jobs)
    lift.lift_viewpoint(jobs[0][0], jobs[0][1], jobs[0][2].view.to_numpy(), K, heads, elevs, backend=args.backend)
    for fuse in (False, True):
        best, valid = np.inf, []
        for _ in range(args.reps):
            t0 = time.perf_counter()
            valid = []
            for depth, boxes, meta, height in jobs:
                df = lift.lift_viewpoint(depth, boxes, meta.view.to_numpy(), K, heads, elevs, camera_height=height,
                                         backend=args.backend)
                if fuse:
                    df = lift.fuse_viewpoint(pd.concat([meta, df], axis=1), height, floor)
                valid.append(df.valid.to_numpy())
            best = min(best, time.perf_counter() - t0)
        print(f"backend={args.backend} fuse={fuse}: {n_boxes} boxes in {len(jobs)} viewpoints, {best:.2f} s "
              f"-> {n_boxes / best:,.0f} boxes/s (valid {np.concatenate(valid).mean():.1%}; "
              f"load average {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    main()

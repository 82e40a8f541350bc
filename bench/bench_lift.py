"""LiftBoxes throughput: boxes/s of pipeline.lift.lift_view (+ multi-view fusion) on rendered views.

    .venv/bin/python bench/bench_lift.py [--backend open3d|numpy] [--houses 1]

Renders one generated house at 160x120, takes the instance-buffer boxes of every view (up
to 6 per view, like the detector's top-K) and times lifting them.
"""
import argparse
import time

import numpy as np
import torch

from pipeline import camera, lift
from pipeline.world import generate
from pipeline.world.render import HouseRenderer, gt_boxes_table


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--backend", default="open3d", choices=["open3d", "numpy"])
    ap.add_argument("--viewpoints", type=int, default=12)
    args = ap.parse_args()
    torch.set_num_threads(2)
    cfg = generate.WorldConfig()
    house = generate.generate_house(generate.house_rng(cfg, "seen", 0, 0), "benchHouse01", cfg)
    r = HouseRenderer(house)
    views = [r.render_viewpoint(i) for i in range(min(args.viewpoints, len(house.viewpoints)))]
    K = camera.intrinsics(160, 120)
    heads, elevs = camera.view_angles()
    jobs = []
    for v in views:  # one job per viewpoint, as LiftBoxes runs it
        gt = gt_boxes_table(v["instance"], min_pixels=20)
        gt = gt.sort_values("n_pixels", ascending=False).groupby("view").head(6).sort_values(["view", "object_id"])
        jobs.append((v["depth"], gt[["x1", "y1", "x2", "y2"]].to_numpy(float), gt.view.to_numpy(),
                     gt.object_id.to_numpy()))
    n_boxes = sum(len(j[1]) for j in jobs)
    for fuse in (False, True):
        t0 = time.perf_counter()
        valid = []
        for depth, boxes, vw, oid in jobs:
            df = lift.lift_viewpoint(depth, boxes, vw, K, heads, elevs, backend=args.backend).assign(class_id=oid)
            if fuse:
                df = lift.fuse_viewpoint(df)
            valid.append(df.valid.to_numpy())
        dt = time.perf_counter() - t0
        print(f"backend={args.backend} fuse={fuse}: {n_boxes} boxes in {len(jobs)} viewpoints, {dt:.2f} s "
              f"-> {n_boxes / dt:,.0f} boxes/s (valid {np.concatenate(valid).mean():.1%})")


if __name__ == "__main__":
    main()

"""LiftBoxes throughput: boxes/s of pipeline.perception.lift.lift_viewpoint (+ multi-view fusion,
pipeline.perception.lift_fusion) on rendered views.

    .venv/bin/python bench/bench_lift.py [--backend both|open3d|numpy] [--viewpoints 12] [--reps 5]
                                         [--cold] [--reference]

Renders one generated house at 160x120, takes the instance-buffer boxes of every view (up
to 6 per view, like the detector's top-K, with the objects' real classes) and times lifting
them one viewpoint at a time, as LiftBoxes runs it: ``lift_viewpoint`` alone, then with
``fuse_viewpoint`` (association across views + amodal floor and depth completion). Prints, per backend,
boxes/s from the best wall time and from the best process CPU time of ``--reps`` passes (the
development machine's 2 cores are shared: the CPU figure is the steadier one), with the load
average.

The numba kernels' warm-up is timed separately: the import and the first call. They come
from numba's on-disk cache when it holds them (pipeline/__pycache__); ``--cold`` compiles them
afresh into an empty cache (what the first process of a fresh checkout pays).
``--reference`` also times the vectorised numpy implementation the kernels replaced
(tests/lift_reference.py), in the same process and under the same load.
"""
import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd


def _render_jobs(n_viewpoints: int):
    from pipeline.perception import camera
    from pipeline.world import generate
    from pipeline.world.house import CAMERA_HEIGHT
    from pipeline.world.render import HouseRenderer, gt_boxes_table

    cfg = generate.WorldConfig()
    house = generate.generate_house(generate.house_rng(cfg, "seen", 0, 0), "benchHouse01", cfg)
    names = {o.object_id: o.class_name for o in house.objects}
    cls_id = {c: i + 1 for i, c in enumerate(sorted(set(names.values())))}
    # the bench house's own floor-standing classes (timing only; the stage learns them on train houses)
    floor = sorted({o.class_name for o in house.objects if o.box.lo[2] < 0.03})
    # and its class thickness prior (amodal depth; the stage learns it on train houses too)
    thick = pd.Series({o.object_id: min(o.box.hi[0] - o.box.lo[0], o.box.hi[1] - o.box.lo[1]) for o in house.objects})
    prior = thick.groupby(pd.Series({o.object_id: o.class_name for o in house.objects})).median().to_dict()
    r = HouseRenderer(house)
    jobs = []
    for vp in house.viewpoints[:n_viewpoints]:  # one job per viewpoint, as LiftBoxes runs it
        v = r.render_viewpoint(vp)
        gt = gt_boxes_table(v["instance"], min_pixels=20)
        gt = gt.sort_values("n_pixels", ascending=False).groupby("view").head(6).sort_values(["view", "object_id"])
        meta = pd.DataFrame({"view": gt.view.to_numpy(), "class_id": [cls_id[names[o]] for o in gt.object_id],
                             "class_name": [names[o] for o in gt.object_id]})
        jobs.append((v["depth"], gt[["x1", "y1", "x2", "y2"]].to_numpy(float), meta, CAMERA_HEIGHT))
    return jobs, (floor, prior), camera.intrinsics(160, 120), camera.view_angles()


def _time(impl, fusion, jobs, priors, K, angles, backend: str, fuse: bool, reps: int):
    """Best wall and best CPU seconds of ``reps`` passes over all viewpoints, and the valid fraction
    (``impl`` lifts the views, ``fusion`` fuses them)."""
    heads, elevs = angles
    best_wall = best_cpu = np.inf
    valid = []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        valid = []
        for depth, boxes, meta, height in jobs:
            df = impl.lift_viewpoint(depth, boxes, meta.view.to_numpy(), K, heads, elevs, camera_height=height,
                                     backend=backend)
            if fuse:  # with the amodal depth completion where the implementation has it
                kw = {"depth_prior": priors[1]} if hasattr(fusion, "class_depth_prior") else {}
                df = fusion.fuse_viewpoint(pd.concat([meta, df], axis=1), height, priors[0], **kw)
            valid.append(df.valid.to_numpy())
        best_wall = min(best_wall, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    return best_wall, best_cpu, float(np.concatenate(valid).mean())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--backend", default="both", choices=["both", "open3d", "numpy"])
    ap.add_argument("--viewpoints", type=int, default=12)
    ap.add_argument("--reps", type=int, default=5, help="timed passes over all viewpoints (the best is reported)")
    ap.add_argument("--cold", action="store_true", help="compile the numba kernels afresh (empty cache)")
    ap.add_argument("--reference", action="store_true",
                    help="also time the pre-numba numpy implementation (tests/lift_reference.py)")
    args = ap.parse_args()
    repo = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(repo))
    if args.cold:  # numba reads its cache dir at import: set it before pipeline.perception.lift imports numba
        os.environ["NUMBA_CACHE_DIR"] = tempfile.mkdtemp(prefix="bench_lift_numba_")
    import torch

    torch.set_num_threads(2)
    from pipeline.perception.open3d_loader import import_open3d

    import_open3d()  # not part of the warm-up
    jobs, priors, K, angles = _render_jobs(args.viewpoints)  # priors: (floor classes, depth prior)
    backends = ["open3d", "numpy"] if args.backend == "both" else [args.backend]

    t0 = time.perf_counter()
    from pipeline.perception import lift, lift_fusion
    t_import = time.perf_counter() - t0
    first = {}
    for b in backends:
        t0 = time.perf_counter()
        depth, boxes, meta, height = jobs[0]
        lift_fusion.fuse_viewpoint(pd.concat([meta, lift.lift_viewpoint(depth, boxes, meta.view.to_numpy(), K, *angles,
                                                                         backend=b)], axis=1), height, priors[0])
        first[b] = time.perf_counter() - t0
    print(f"JIT warm-up ({'cold: compiled into an empty cache' if args.cold else 'numba cache as found'}): "
          f"import {t_import:.2f} s, first viewpoint " + ", ".join(f"{b} {t:.2f} s" for b, t in first.items()) +
          f" (load average {os.getloadavg()[0]:.1f})")

    impls = [("numba", lift, lift_fusion)]
    if args.reference:
        sys.path.insert(0, str(repo / "tests"))
        import lift_reference

        impls.append(("reference numpy", lift_reference, lift_reference))
    n_boxes = sum(len(j[1]) for j in jobs)
    for name, impl, fusion in impls:
        for b in backends:
            for fuse in (False, True):
                wall, cpu, valid = _time(impl, fusion, jobs, priors, K, angles, b, fuse, args.reps)
                print(f"{name:>15} backend={b:<6} fuse={str(fuse):<5}: {n_boxes} boxes in {len(jobs)} viewpoints, "
                      f"best wall {wall:.3f} s -> {n_boxes / wall:,.0f} boxes/s, best CPU {cpu:.3f} s -> "
                      f"{n_boxes / cpu:,.0f} boxes/s (valid {valid:.1%}; load average {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    main()

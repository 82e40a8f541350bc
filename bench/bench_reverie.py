"""Time the REVERIE object import of every R2R viewpoint (what PrecomputeBoxes + LiftBoxes do on
dataset = r2r, all 90 scans in one process): BBox files -> detections (top-K) -> ROI features
(class GloVe + box geometry) -> objects3d (objpos centres, estimated sizes).

Usage: .venv/bin/python bench/bench_reverie.py [--data ../shared/data] [--scans N]
Prints the time of each part, the total, viewpoints/s, and the object counts per split (train /
val_seen / val_unseen scans from the R2R files; test = the graph's other scans). Target: the
whole import under 60 s on the shared 2-core machine.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.dataset.connectivity import list_scans, read_connectivity
from pipeline.knowledge import glove
from pipeline.perception import reverie

ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--scans", type=int, default=0, help="only the first N scans (0 = all)")
    ap.add_argument("--top-k", type=int, default=reverie.TOP_K)
    args = ap.parse_args()
    d = args.data
    scans = list_scans(d / "connectivity")
    scans = scans[: args.scans] if args.scans else scans
    t = time.perf_counter()
    vps, _ = read_connectivity(d / "connectivity", scans)
    t_graph = time.perf_counter() - t

    times = dict.fromkeys(["mapping+objpos+glove", "read BBox", "detections", "roi features", "lift"], 0.0)
    t0 = time.perf_counter()
    mapping = reverie.read_category_mapping(d / "matterport" / "category_mapping.tsv")
    objpos = reverie.read_objpos(d / "REVERIE" / reverie.OBJPOS_FILE, scans)
    g = glove.load_glove(vocab=reverie.class_words(mapping["category"].unique()))
    times["mapping+objpos+glove"] = time.perf_counter() - t0
    dets, objs, counts = [], [], []
    bbox_dir = d / "REVERIE" / reverie.BBOX_SUBDIR
    names = os.listdir(bbox_dir)  # one listing for all scans (a stage shard lists its own)
    by_scan = dict(tuple(vps.groupby("scan", sort=False)))
    for s in scans:
        v = by_scan[s]
        t = time.perf_counter()
        boxes, c = reverie.read_scan_boxes(bbox_dir, s, v, names)
        t1 = time.perf_counter()
        det, c2 = reverie.to_detections(boxes, mapping, args.top_k)
        t2 = time.perf_counter()
        roi = reverie.roi_features(det, g)
        t3 = time.perf_counter()
        obj, c3 = reverie.lift(det, v, objpos)
        t4 = time.perf_counter()
        times["read BBox"] += t1 - t
        times["detections"] += t2 - t1
        times["roi features"] += t3 - t2
        times["lift"] += t4 - t3
        dets.append(det)
        objs.append(obj)
        counts.append({**c, **c2, "no_position": c3["no_position"], "roi_dim": roi.shape[1]})
    total = time.perf_counter() - t0
    det = pd.concat(dets, ignore_index=True)
    obj = pd.concat(objs, ignore_index=True)
    n_vp = sum(c["files"] for c in counts)
    print(f"REVERIE import, {len(scans)} scans, {n_vp} viewpoints (BBox files): {total:.1f} s total, "
          f"{n_vp / total:,.0f} viewpoints/s  (connectivity read apart: {t_graph:.1f} s)")
    for k, v in times.items():
        print(f"  {k:22s} {v:6.2f} s")
    summed = {k: sum(c[k] for c in counts) for k in reverie.COUNT_KEYS + ("no_position",)}
    print("  counts:", json.dumps(summed))
    print(f"  detections {len(det)} (top-{args.top_k} per view), objects3d {len(obj)} rows, "
          f"ROI feature dim {counts[0]['roi_dim'] if counts else 0}, {det['class_name'].nunique()} classes")

    splits = {}
    for sp in ("train", "val_seen", "val_unseen", "test"):
        f = d / "R2R" / f"R2R_{sp}.json"
        if f.is_file():
            recs = json.loads(f.read_text())
            splits[sp] = pd.DataFrame({"split": sp, "scan": [r["scan"] for r in recs],
                                       "path": [r["path"] for r in recs]})
    paths = pd.concat(splits.values(), ignore_index=True)
    per = reverie.counts_per_split(obj, reverie.split_scans(paths, scans), paths)
    print(f"  {'split':11s} {'scans':>5s} {'viewpoints':>10s} {'boxes':>8s} {'objects':>8s} {'classes':>7s}"
          f"   on paths: {'viewpoints':>10s} {'boxes':>7s} {'objects':>7s}")
    for sp, c in per.items():
        op = c.get("on_paths", {})
        print(f"  {sp:11s} {c['scans']:5d} {c['viewpoints_with_objects']:10d} {c['boxes']:8d} {c['objects']:8d} "
              f"{c['classes']:7d}   {'':10s}{op.get('viewpoints', 0):10d} {op.get('boxes', 0):7d} "
              f"{op.get('objects', 0):7d}")
    geo = reverie.geometry_summary(obj)
    def rounded(x):
        return {k: rounded(v) for k, v in x.items()} if isinstance(x, dict) else round(x, 3)

    print("  geometry:", json.dumps(rounded(geo)))
    top = obj.drop_duplicates(["scan", "viewpoint", "object_id"])["class_name"].value_counts().head(15)
    print("  commonest classes (objects per viewpoint):", ", ".join(f"{k} {v}" for k, v in top.items()))
    print(f"  estimated size median {np.median(obj['size']):.3f} m^3, distance median {np.median(obj['distance']):.2f} m")


if __name__ == "__main__":
    main()

"""Room inference on all of real R2R (what InferRooms does, in one process, without the DAG):
REVERIE boxes of every viewpoint -> the room of every viewpoint, fitted on the train houses' labels.

Usage: .venv/bin/python bench/bench_rooms.py [--data ../shared/data] [--select] [--use-labels]

Prints the accuracy per split of the model fitted on every train viewpoint ("full"), of the
cross-fitted models (train houses: fitted on the other train houses, the rooms the speakers see
there) and of the published rooms, against the training-majority baseline; per-room recall on the
R2R test houses; the coverage of the R2R splits; the time. ``--select`` first runs the choice on
val_seen (pipeline/knowledge/rooms.py: feature_grid, then L2_GRID) and prints every candidate.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.dataset.connectivity import attach_rooms, list_scans, read_connectivity, read_room_labels
from pipeline.knowledge import rooms
from pipeline.perception import reverie

ROOT = Path(__file__).resolve().parents[1]


def load(d: Path):
    scans = list_scans(d / "connectivity")
    vps, edges = read_connectivity(d / "connectivity", scans)
    vps = attach_rooms(vps, read_room_labels(d / "rooms"))
    mapping = reverie.read_category_mapping(d / "matterport" / "category_mapping.tsv")
    bbox = d / "REVERIE" / reverie.BBOX_SUBDIR
    names = os.listdir(bbox)
    by_scan = dict(tuple(vps.groupby("scan", sort=False)))
    det = pd.concat([reverie.to_detections(reverie.read_scan_boxes(bbox, s, by_scan[s], names)[0], mapping)[0]
                     for s in scans], ignore_index=True)
    paths = pd.DataFrame([{"split": sp, "path_id": r["path_id"], "scan": r["scan"], "path": r["path"]}
                          for sp in ("train", "val_seen", "val_unseen")
                          for r in json.loads((d / "R2R" / f"R2R_{sp}.json").read_text())])
    return vps, edges, det, paths


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--select", action="store_true", help="choose features/model/L2 on val_seen first")
    ap.add_argument("--use-labels", action="store_true", help="publish labels where they exist")
    args = ap.parse_args()
    t0 = time.perf_counter()
    vps, edges, det, paths = load(args.data)
    t_load = time.perf_counter() - t0
    cfg = rooms.RoomConfig()
    if args.select:
        t = time.perf_counter()
        cfg, tried = rooms.select(vps, edges, det, paths, rooms.feature_grid(cfg),
                                  progress=lambda n, k, m: print(f"  [{n}/{k}] {m}", flush=True))
        cols = ["vocab", "weight", "hops", "graph", "model", "l2", "features", "val_seen_cross_fitted", "val_seen_full"]
        print(pd.DataFrame(tried)[cols].round(4).to_string())
        print(f"selection: {time.perf_counter() - t:.0f} s")
    print("config:", cfg)
    t = time.perf_counter()
    table, q = rooms.infer_rooms(vps, edges, det, paths, cfg, use_labels=args.use_labels)
    t_fit = time.perf_counter() - t
    print(f"inputs read in {t_load:.1f} s ({len(det)} boxes); inference {t_fit:.1f} s "
          f"({q['features']} features, {len(q['rooms'])} rooms; majority class of train: {q['majority_class']})")
    print(f"{'split':11s} {'labelled':>8s} {'baseline':>8s} {'full':>6s} {'cross':>6s} {'published':>9s}")
    for s, e in q["splits"].items():
        print(f"{s:11s} {e['labelled']:8d} {e['baseline_accuracy']:8.3f} {e['accuracy']:6.3f} "
              f"{e.get('cross_fitted_accuracy', float('nan')):6.3f} {e['published_accuracy']:9.3f}")
    print("test houses, per room:", ", ".join(f"{r['room']} {r['recall']:.2f} (n={r['n']})" for r in q["per_room_test"]))
    cov = pd.DataFrame(q["coverage"]).T
    print("coverage (viewpoints on each split's paths):")
    print(cov.to_string())
    print("published sources:", table["source"].value_counts().to_dict(),
          f"mean probability {table['probability'].mean():.3f}", f"rows {len(table)}",
          f"distinct rooms {table['room'].nunique()}")
    print(f"unseen houses (val_unseen paths): room shares",
          table[np.isin(table["scan"], paths.loc[paths.split == "val_unseen", "scan"].unique())]["room"]
          .value_counts(normalize=True).round(3).to_dict())


if __name__ == "__main__":
    main()

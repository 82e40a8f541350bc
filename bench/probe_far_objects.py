"""Far objects on real R2R: what projecting REVERIE's named objects into farther viewpoints adds.

Usage: .venv/bin/python bench/probe_far_objects.py [--data ../shared/data] [--radii 3 5 8]

REVERIE lists, per viewpoint, the objects within about 2 m that its views see; ``objpos.json``
places every object of a house in 3-D. ``pipeline.perception.reverie.derive_far_boxes`` (the
``[PrecomputeBoxes] far_radius`` option) places an object listed at one viewpoint at another
viewpoint v within the radius when it is on v's storey and v sees (connectivity ``visible``) a
viewpoint that lists it. Without meshes this is the occlusion test the data allows.

Prints (1) the rule where REVERIE is the truth: every other viewpoint of each scan held out, the
rule at radius 2 m from the rest, precision / recall against what REVERIE lists at the held-out
viewpoints, with the storey test alone ("floor": every viewpoint seen) and with sight; (2) per
radius, derived objects and detections per viewpoint (top 6 per view, REVERIE's boxes first, as
the DAG writes them); (3) on val_seen and val_unseen, the human references against those
detections along their path (bench/bench_landmarks.py's vocabulary): the share of their landmark
mentions that is visible, and of instructions naming at least one visible class.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.dataset.connectivity import connectivity_file, list_scans, read_connectivity
from pipeline.evaluation import landmarks
from pipeline.perception import reverie

ROOT = Path(__file__).resolve().parents[1]
SPLITS = ("val_seen", "val_unseen")


def pairs(table: pd.DataFrame) -> set:
    return set(zip(table["viewpoint"], table["object_id"]))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--radii", type=float, nargs="+", default=[3.0, 5.0, 8.0])
    args = ap.parse_args()
    d = args.data
    t0 = time.perf_counter()
    scans = list_scans(d / "connectivity")
    vps, _ = read_connectivity(d / "connectivity", scans)
    mapping = reverie.read_category_mapping(d / "matterport" / "category_mapping.tsv")
    bbox = d / "REVERIE" / reverie.BBOX_SUBDIR
    names = os.listdir(bbox)
    objpos = reverie.read_objpos(d / "REVERIE" / reverie.OBJPOS_FILE, scans)
    hold = {"floor": [0, 0], "floor + sight": [0, 0]}  # [put, right]
    truth_n = 0
    dets = {r: [] for r in [0.0] + args.radii}
    derived_pairs = {r: 0 for r in args.radii}
    for scan in scans:
        v = vps[vps.scan == scan]
        boxes, _ = reverie.read_scan_boxes(bbox, scan, v, names)
        if boxes.empty:
            continue
        ids, vis = reverie.read_visibility(connectivity_file(d / "connectivity", scan))
        # (1) half of the viewpoints held out: is what the rule puts there within 2 m what REVERIE lists?
        listed = reverie.to_detections(boxes, mapping, top_k=10 ** 6)[0]
        held = set(sorted(listed.viewpoint.unique())[1::2])
        kept = boxes[~boxes.viewpoint.isin(held)]
        kept_objs = set(reverie.to_detections(kept, mapping, top_k=10 ** 6)[0].object_id)
        truth = pairs(listed[listed.viewpoint.isin(held) & listed.object_id.isin(kept_objs)])
        truth_n += len(truth)
        for rule, sight in (("floor", np.ones_like(vis)), ("floor + sight", vis)):
            far, _ = reverie.derive_far_boxes(kept, mapping, v, objpos, (ids, sight), 2.0)
            put = pairs(far[far.viewpoint.isin(held)])
            hold[rule][0] += len(put)
            hold[rule][1] += len(put & truth)
        # (2), (3): the detections the DAG writes (top 6 per view, REVERIE's boxes first)
        dets[0.0].append(reverie.to_detections(boxes, mapping)[0])
        for r in args.radii:
            far, c = reverie.derive_far_boxes(boxes, mapping, v, objpos, (ids, vis), r)
            derived_pairs[r] += c["derived_pairs"]
            dets[r].append(reverie.to_detections(pd.concat([boxes.assign(derived=False), far]), mapping)[0])
    dets = {r: pd.concat(x, ignore_index=True) for r, x in dets.items()}
    print(f"{len(scans)} scans, {dets[0.0].viewpoint.nunique()} viewpoints with objects, {len(dets[0.0])} detections "
          f"(top {reverie.TOP_K} per view); {time.perf_counter() - t0:.1f} s")
    print("(1) the rule where REVERIE is the truth: every other viewpoint of a scan held out, objects within 2 m")
    for rule, (put, right) in hold.items():
        print(f"  {rule:14s}: precision {right / max(put, 1):.3f}, recall {right / max(truth_n, 1):.3f} "
              f"({put} (viewpoint, object) pairs put, {truth_n} listed by REVERIE)")
    n_vp = int(vps.included.sum())
    print(f"(2) derived objects (floor + sight), per included viewpoint ({n_vp})")
    for r in args.radii:
        x = dets[r]
        print(f"  radius {r:g} m: {derived_pairs[r] / n_vp:.1f} derived objects per viewpoint; detections "
              f"{len(x) / n_vp:.1f} per viewpoint, {x.derived.mean():.1%} derived (REVERIE only: "
              f"{len(dets[0.0]) / n_vp:.1f})")
    classes, terms, key_of = landmarks.reverie_vocabulary(mapping, dets[0.0])
    recs = {s: json.loads((d / "R2R" / f"R2R_{s}.json").read_text()) for s in SPLITS}
    print("(3) human references against the objects along the path")
    print(f"  {'split':11s} {'objects':24s} {'mentions visible':>16s} {'instr. naming a visible':>24s}")
    for s in SPLITS:
        paths = pd.DataFrame({"path_id": [r["path_id"] for r in recs[s]], "scan": [r["scan"] for r in recs[s]],
                              "path": [r["path"] for r in recs[s]]})
        refs = pd.DataFrame([{"path_id": r["path_id"], "text": x} for r in recs[s] for x in r["instructions"]])
        ments = landmarks.text_mentions(refs.text, classes, terms)
        for r, table in dets.items():
            along = landmarks.path_visible(paths, landmarks.visible_keys(table, key_of))
            n = sum(len(m) for m in ments)
            ok = sum(k in along[p] for p, m in zip(refs.path_id, ments) for k in m)
            named = np.mean([bool(set(m) & along[p]) for p, m in zip(refs.path_id, ments)])
            label = "REVERIE only" if r == 0 else f"+ derived within {r:g} m"
            print(f"  {s:11s} {label:24s} {ok / n:16.3f} {named:24.3f}")
    print(f"total {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()

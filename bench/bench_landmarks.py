"""The human ceiling of Score's landmark rows on real R2R (what Score._landmarks computes for the model
"human"): REVERIE's boxes along each path, the category vocabulary with its raw-label synonyms.

Usage: .venv/bin/python bench/bench_landmarks.py [--data ../shared/data] [--generations G.parquet ...]

Prints, for val_seen and val_unseen: landmark precision / recall / reference precision and mentions
per instruction of the human references (each against the other references of its path), the
share of instructions naming at least one visible landmark, the vocabulary size, the time, and
the most named landmarks of val_unseen with the share of their mentions visible along the path.
``--generations``: the same most-named line for a speaker's ``generations.parquet`` (Generate's
output, e.g. ``artifacts/r2r/generate_sas_seed0/generations.parquet``), which shows the classes a
speaker names where they are not visible.
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import time
from pathlib import Path

import pandas as pd

from pipeline.dataset.connectivity import list_scans, read_connectivity
from pipeline.evaluation import landmarks
from pipeline.perception import reverie

ROOT = Path(__file__).resolve().parents[1]
SPLITS = ("val_seen", "val_unseen")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--generations", type=Path, nargs="*", default=[])
    args = ap.parse_args()
    d = args.data
    t0 = time.perf_counter()
    recs = {s: json.loads((d / "R2R" / f"R2R_{s}.json").read_text()) for s in SPLITS}
    scans = list_scans(d / "connectivity")  # every house, as PrecomputeBoxes: the vocabulary is Score's
    vps, _ = read_connectivity(d / "connectivity", scans)
    mapping = reverie.read_category_mapping(d / "matterport" / "category_mapping.tsv")
    bbox = d / "REVERIE" / reverie.BBOX_SUBDIR
    names = os.listdir(bbox)
    det = pd.concat([reverie.to_detections(reverie.read_scan_boxes(bbox, s, vps[vps.scan == s], names)[0], mapping)[0]
                     for s in scans], ignore_index=True)
    t_read = time.perf_counter() - t0
    t = time.perf_counter()
    classes, terms, key_of = landmarks.reverie_vocabulary(mapping, det)
    vis = landmarks.visible_keys(det, key_of)
    print(f"{len(scans)} scans, {len(det)} boxes read in {t_read:.1f} s; vocabulary: {len(classes)} landmark keys, "
          f"{sum(v is not None for v in terms.values())} names (+{sum(v is None for v in terms.values())} left out)")
    print(f"{'split':11s} {'refs':>5s} {'precision':>9s} {'recall':>7s} {'ref_prec':>8s} {'ment/instr':>10s} "
          f"{'>=1 visible':>11s}")
    for s in SPLITS:
        paths = pd.DataFrame({"path_id": [r["path_id"] for r in recs[s]], "scan": [r["scan"] for r in recs[s]],
                              "path": [r["path"] for r in recs[s]]})
        refs = pd.DataFrame([{"path_id": r["path_id"], "text": x} for r in recs[s] for x in r["instructions"]])
        h = landmarks.human_landmark_scores(refs, paths, vis, classes, terms)
        along = landmarks.path_visible(paths, vis)
        ments = landmarks.text_mentions(refs.text, classes, terms)
        named_vis = [bool(set(m) & along[p]) for p, m in zip(refs.path_id, ments)]
        print(f"{s:11s} {h['n']:5d} {h['landmark_precision']:9.3f} {h['landmark_recall']:7.3f} "
              f"{h['landmark_ref_precision']:8.3f} {h['mentions_per_instruction']:10.2f} "
              f"{sum(named_vis) / len(named_vis):11.3f}")
        if s == "val_unseen":
            print("  most named (mentions, share visible):", most_named(refs.path_id, ments, along))
            for g in args.generations:
                gen = pd.read_parquet(g)
                gen = gen[gen.split == s]
                gm = landmarks.text_mentions(gen.text, classes, terms)
                n_vis = sum(m in along[p] for p, ms in zip(gen.path_id, gm) for m in ms)
                n_all = sum(len(ms) for ms in gm)
                print(f"  {g.parent.name}: {n_all / max(len(gm), 1):.2f} mentions per instruction, "
                      f"{n_vis / max(n_all, 1):.3f} visible; most named:", most_named(gen.path_id, gm, along))
    print(f"scoring: {time.perf_counter() - t:.1f} s")


def most_named(path_ids, mentions, along, k: int = 15) -> str:
    n, ok = collections.Counter(), collections.Counter()
    for p, ms in zip(path_ids, mentions):
        for m in ms:
            n[m] += 1
            ok[m] += m in along[p]
    return ", ".join(f"{c} {x} ({ok[c] / x:.2f})" for c, x in n.most_common(k))


if __name__ == "__main__":
    main()

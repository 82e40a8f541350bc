"""Time ImportDataset on the real data: 3 R2R splits (val_seen via FGR2R), 90 graphs, room labels.

Usage: .venv/bin/python bench/bench_import.py [--data ../shared/data] [--repeat 3]
Prints the best wall time over the repeats, per-part times and records/s.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.dataset.connectivity import read_connectivity, read_room_labels
from pipeline.dataset.importer import import_dataset
from pipeline.dataset.r2r_json import read_fgr2r, read_r2r
from timing import best  # noqa: E402  (bench/timing.py: the script's folder is on sys.path)

ROOT = Path(__file__).resolve().parents[1]



def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    d = args.data
    splits = ["train", "val_seen", "val_unseen"]

    t_all, out = best(lambda: import_dataset(d, splits), args.repeat)
    n = {k: len(v) for k, v in out.items()}
    records = sum(n.values())
    print(f"import_dataset (3 splits, FGR2R val_seen, {out['viewpoints']['scan'].nunique()} graphs, rooms): "
          f"{t_all:.3f} s, {records} rows ({', '.join(f'{k} {v}' for k, v in n.items())}), "
          f"{records / t_all:,.0f} rows/s")

    t, (v, e) = best(lambda: read_connectivity(d / "connectivity"), args.repeat)
    print(f"  read_connectivity: {t:.3f} s, {len(v)} viewpoints + {len(e)} edges, {(len(v) + len(e)) / t:,.0f} rows/s")
    for s in splits:
        t, (p, i) = best(lambda: read_r2r(d / "R2R" / f"R2R_{s}.json", s), args.repeat)
        print(f"  read_r2r {s}: {t:.3f} s, {len(p)} paths + {len(i)} instructions, {(len(p) + len(i)) / t:,.0f} rows/s")
    t, (p, i) = best(lambda: read_fgr2r(d / "FGR2R" / "FGR2R_val_seen.json", "val_seen"), args.repeat)
    print(f"  read_fgr2r val_seen: {t:.3f} s, {len(p)} paths + {len(i)} instructions, {(len(p) + len(i)) / t:,.0f} rows/s")
    t, r = best(lambda: read_room_labels(d / "rooms"), args.repeat)
    print(f"  read_room_labels: {t:.3f} s, {len(r)} labels, {len(r) / t:,.0f} rows/s")


if __name__ == "__main__":
    main()

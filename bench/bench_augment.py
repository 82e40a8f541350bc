"""Speaker-augmentation path sampling throughput on the real R2R train houses.

    .venv/bin/python bench/bench_augment.py [--n 100000] [--seed 0] [--repeat 3]

Reads ../shared/data with ``import_dataset`` (R2R train: 61 houses), then times
``sample_augmentation_paths`` in two parts: the one-off all-pairs shortest paths per house
(numpy Floyd-Warshall, cached on the graph) and the sampling itself (hop counts, exclusion,
draw, path reconstruction) with the graphs warm. Also writes the sampled paths as R2R JSON
(with placeholder texts) to time the export.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.dataset.augment import augmentation_stats, export_r2r_json, sample_augmentation_paths  # noqa: E402
from pipeline.dataset.importer import import_dataset  # noqa: E402
from pipeline.dataset.graph import Graphs  # noqa: E402

DATA = REPO.parent / "shared" / "data"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000, help="paths per run (default 100000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    t = time.perf_counter()
    d = import_dataset(DATA, ["train", "val_seen"], rooms=False)
    print(f"import_dataset(train, val_seen): {time.perf_counter() - t:.2f} s")
    train = d["paths"][d["paths"]["split"] == "train"]
    val_seen = d["paths"][d["paths"]["split"] == "val_seen"]
    scans = sorted(train["scan"].unique())

    graph = Graphs(d["edges"], d["viewpoints"])
    t = time.perf_counter()
    for s in scans:
        graph[s].next_hop
    solve = time.perf_counter() - t
    sizes = [len(graph[s]) for s in scans]
    print(f"all-pairs shortest paths, {len(scans)} train houses ({min(sizes)}-{max(sizes)} viewpoints): "
          f"{solve:.2f} s (once per house)")

    every = sample_augmentation_paths(d["viewpoints"], d["edges"], train, None, args.seed, graph=graph,
                                      exclude_paths=val_seen)
    print(f"candidate pairs (4-7 steps, not a train or val_seen start/end): {len(every)}")
    n = min(args.n, len(every))
    best = float("inf")
    for _ in range(args.repeat):
        t = time.perf_counter()
        out = sample_augmentation_paths(d["viewpoints"], d["edges"], train, n, args.seed, graph=graph,
                                        exclude_paths=val_seen)
        best = min(best, time.perf_counter() - t)
    print(f"sample {n} paths (graphs warm): best of {args.repeat} {best:.3f} s = {n / best:,.0f} paths/s")
    print(f"end to end incl. all-pairs solve: {n / (best + solve):,.0f} paths/s")
    print("stats:", {k: round(v, 3) if isinstance(v, float) else v for k, v in augmentation_stats(out).items()})

    gens = {int(p): ["walk forward and stop."] for p in out["path_id"]}
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        f = export_r2r_json(out, gens, Path(tmp) / "R2R_aug.json")
        dt = time.perf_counter() - t
        print(f"export_r2r_json {n} paths: {dt:.2f} s ({f.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()

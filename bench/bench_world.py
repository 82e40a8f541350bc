"""Embedded-world generation speed: houses/s for generate + paths + instructions, and with writing.

    .venv/bin/python bench/bench_world.py [--large] [--repeat 3]

Prints one line per measurement (best of --repeat). The render benchmark is
bench/bench_render.py.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.world.generate import WorldConfig, generate_house, house_rng, random_scan_id  # noqa: E402
from pipeline.world.write import build_world, write_world  # noqa: E402
from timing import best  # noqa: E402  (bench/timing.py: the script's folder is on sys.path)



def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--large", action="store_true", help="WorldConfig.large() instead of the default")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    cfg = WorldConfig.large(args.seed) if args.large else WorldConfig(seed=args.seed)
    n = len(cfg.house_plan())

    def houses_only():
        for group, i in cfg.house_plan():
            rng = house_rng(cfg, group, i, 0)
            generate_house(rng, random_scan_id(rng), cfg)

    t_gen, _ = best(houses_only, args.repeat)
    t_build, (houses, records) = best(lambda: build_world(cfg), args.repeat)
    with tempfile.TemporaryDirectory() as d:
        t_write, summary = best(lambda: write_world(cfg, Path(d)), args.repeat)
    name = "large" if args.large else "default"
    print(f"config: {name} ({n} houses, {summary['viewpoints']} viewpoints, {summary['objects']} objects, "
          f"{sum(summary['paths'].values())} paths, {sum(summary['instructions'].values())} instructions)")
    print(f"houses only (layout, furniture, graph): {n / t_gen:8.1f} houses/s  ({t_gen:.2f} s)")
    print(f"+ paths and instructions:               {n / t_build:8.1f} houses/s  ({t_build:.2f} s)")
    print(f"+ writing every file (write_world):     {n / t_write:8.1f} houses/s  ({t_write:.2f} s)")


if __name__ == "__main__":
    main()

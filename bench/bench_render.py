"""Render throughput of the embedded world: views/s at 160x120 and 320x240.

Usage: .venv/bin/python bench/bench_render.py [--viewpoints 30] [--sizes 160x120 320x240] [--repeat 2]

Uses `pipeline.world.generate.generate_house` when it is there (and yields a house),
else a hand-built 3 x 2-room house with ~30 viewpoints and ~8 objects per room. Prints,
per size, the best time over the repeats for (a) ray casting + shading only
(`HouseRenderer.render_viewpoint`) and (b) the whole `render_house` including gzip HDF5
writes, as views/s (36 views per viewpoint) and MB of HDF5 per viewpoint.
"""
from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np

from pipeline.world.house import CAMERA_HEIGHT, WALL_HEIGHT, Box, Door, House, Obj, Room, Viewpoint
from pipeline.world.render import HouseRenderer, render_house
from timing import best  # noqa: E402  (bench/timing.py: the script's folder is on sys.path)

CLASSES = ["chair", "table", "bed", "lamp", "sofa", "cabinet", "plant", "tv", "desk", "shelf"]


def hand_built_house(rng: np.random.Generator, n_viewpoints: int) -> House:
    """3 x 2 grid of 4 x 4 m rooms, doors between neighbours, random objects and viewpoints."""
    rooms, walls, doors, objects, vps = [], [], [], [], []
    nx, ny, s, t = 3, 2, 4.0, 0.1
    for j in range(ny):
        for i in range(nx):
            rooms.append(Room(len(rooms), "room", i * s, j * s, (i + 1) * s, (j + 1) * s))
    # outer walls
    X, Y = nx * s, ny * s
    walls += [Box((X / 2, -t / 2, WALL_HEIGHT / 2), (X + 2 * t, t, WALL_HEIGHT)),
              Box((X / 2, Y + t / 2, WALL_HEIGHT / 2), (X + 2 * t, t, WALL_HEIGHT)),
              Box((-t / 2, Y / 2, WALL_HEIGHT / 2), (t, Y + 2 * t, WALL_HEIGHT)),
              Box((X + t / 2, Y / 2, WALL_HEIGHT / 2), (t, Y + 2 * t, WALL_HEIGHT))]
    dw = 1.0  # inner walls with a 1 m door gap in the middle of each room side
    for i in range(1, nx):
        for j in range(ny):
            y0, y1 = j * s, (j + 1) * s
            half = (s - dw) / 2
            walls += [Box((i * s, y0 + half / 2, WALL_HEIGHT / 2), (t, half, WALL_HEIGHT)),
                      Box((i * s, y1 - half / 2, WALL_HEIGHT / 2), (t, half, WALL_HEIGHT))]
            doors.append(Door(len(doors), j * nx + i - 1, j * nx + i, i * s, (y0 + y1) / 2, dw, "y"))
    for j in range(1, ny):
        for i in range(nx):
            x0, x1 = i * s, (i + 1) * s
            half = (s - dw) / 2
            walls += [Box((x0 + half / 2, j * s, WALL_HEIGHT / 2), (half, t, WALL_HEIGHT)),
                      Box((x1 - half / 2, j * s, WALL_HEIGHT / 2), (half, t, WALL_HEIGHT))]
            doors.append(Door(len(doors), (j - 1) * nx + i, j * nx + i, (x0 + x1) / 2, j * s, dw, "x"))
    for r in rooms:
        for _ in range(8):
            ext = rng.uniform(0.3, 1.2, 3)
            c = (rng.uniform(r.x0 + 0.3 + ext[0] / 2, r.x1 - 0.3 - ext[0] / 2),
                 rng.uniform(r.y0 + 0.3 + ext[1] / 2, r.y1 - 0.3 - ext[1] / 2), ext[2] / 2)
            objects.append(Obj(len(objects) + 1, CLASSES[int(rng.integers(len(CLASSES)))], r.room_id,
                               Box(c, tuple(ext)), tuple(int(v) for v in rng.integers(0, 256, 3))))
    for k in range(n_viewpoints):
        r = rooms[k % len(rooms)]
        vps.append(Viewpoint(f"{k:032x}", float(rng.uniform(r.x0 + 0.5, r.x1 - 0.5)),
                             float(rng.uniform(r.y0 + 0.5, r.y1 - 0.5)), CAMERA_HEIGHT, r.room_id))
    return House("benchhouse1", rooms, doors, walls, objects, vps)


def generated_house(rng: np.random.Generator) -> House | None:
    """A house from the project's generator with its default config, if the module exists."""
    try:
        from pipeline.world.generate import WorldConfig, generate_house  # noqa: PLC0415
    except ImportError:
        return None
    return generate_house(rng, "benchhouse1", WorldConfig())



def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--viewpoints", type=int, default=30)
    ap.add_argument("--sizes", nargs="+", default=["160x120", "320x240"])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    house, source = None, "hand-built"
    try:
        house = generated_house(np.random.default_rng(args.seed))
        source = "pipeline.world.generate"
    except Exception as e:  # the generator is another stage's code: fall back rather than fail
        print(f"generate_house failed ({type(e).__name__}: {e}); using the hand-built house")
        house = None
    if house is None or not house.viewpoints:
        house, source = hand_built_house(np.random.default_rng(args.seed), args.viewpoints), "hand-built"
    n_vp = len(house.viewpoints)
    print(f"house {house.scan} ({source}): {len(house.rooms)} rooms, {len(house.objects)} objects, "
          f"{len(house.structure_boxes())} structure boxes, {n_vp} viewpoints; {os.cpu_count()} CPUs")

    t_build, renderer = best(lambda: HouseRenderer(house), args.repeat)
    print(f"scene build: {t_build * 1e3:.1f} ms")
    for size in args.sizes:
        w, h = (int(v) for v in size.lower().split("x"))
        renderer.render_viewpoint(0, w, h)  # warm the ray-direction cache and the BVH
        t_r, _ = best(lambda: [renderer.render_viewpoint(i, w, h) for i in range(n_vp)], args.repeat)
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / f"{house.scan}.h5"
            t_w, _ = best(lambda: render_house(house, path, w, h), args.repeat)
            mb = path.stat().st_size / 1e6
        views = 36 * n_vp
        print(f"{w}x{h}: render {views / t_r:8.0f} views/s ({t_r / n_vp * 1e3:6.1f} ms/viewpoint) | "
              f"render_house+HDF5 {views / t_w:8.0f} views/s ({t_w:.2f} s/house, {mb / n_vp:.2f} MB/viewpoint)")


if __name__ == "__main__":
    main()

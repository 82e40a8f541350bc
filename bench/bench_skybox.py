"""Skybox -> 36 R2R views throughput (pipeline/perception/skybox.py): views/s, RGB + depth.

Usage: .venv/bin/python bench/bench_skybox.py [--width 640 --height 480] [--threads 2]
       [--face 512] [--depth-face 512] [--repeat 5] [--device cpu|cuda] [--backends numba torch]
       [--quality-faces 128 192 256 --quality-size 160x120]

The panorama is one of the embedded world's viewpoints, ray-cast as a Matterport-sized
skybox (six ``--face`` RGB faces, MatterSim's ``--depth-face`` depth strip) with a tilted pose,
written as JPEG/PNG in Matterport's layout. Printed per backend, best of ``--repeat``:

- render: ``SkyboxRenderer.render`` on a decoded skybox (the 36 views, RGB uint8 + z-depth);
- read + render: decoding the six JPEG faces and the depth PNG too (what RenderViews pays per
  viewpoint, less the HDF5 write).

``--threads`` sets both numba's and torch's CPU threads (2 = this machine's cores; the stage
default is 1 per shard with ``--workers 2``). ``--device cuda`` runs the torch backend on the GPU.
``--quality-faces`` first prints how close skybox views are to the direct ray-cast renders
(PSNR, median relative depth error away from depth edges) for those face sizes.

The load average is printed with the figures: on a shared machine the wall-clock figure
scales with it, so the CPU time of the same run is printed too; 36 x threads / CPU seconds is
the rate on that many cores the process had to itself (torch's CUDA runs: wall only).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def _best(fn, repeat: int) -> tuple[float, float]:
    """(best wall seconds, CPU seconds of that run) over ``repeat`` calls after a warm-up."""
    fn()  # warm-up: numba compile / CUDA context / allocator
    runs = []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        runs.append((time.perf_counter() - t0, time.process_time() - c0))
    return min(runs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--face", type=int, default=512, help="RGB face size (MatterSim's strip: 512; Matterport: 1024)")
    ap.add_argument("--depth-face", type=int, default=512, help="depth face size (MatterSim: 512)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--backends", nargs="+", default=None, help="default: numba on cpu, torch on cuda")
    ap.add_argument("--quality-faces", type=int, nargs="*", default=[],
                    help="also print PSNR / depth error against the direct renders for these face sizes")
    ap.add_argument("--quality-size", default="160x120", help="view size of the quality comparison")
    args = ap.parse_args()

    import numba
    import torch

    from pipeline.perception import skybox as sb
    from pipeline.world import write
    from pipeline.world.generate import WorldConfig, generate_house, house_rng, random_scan_id

    torch.set_num_threads(args.threads)
    numba.set_num_threads(min(args.threads, numba.config.NUMBA_NUM_THREADS))
    cfg = WorldConfig(seed=0, n_train_houses=1, n_unseen_houses=0, n_test_houses=0, rooms_per_house=(3, 3),
                      viewpoints_per_house=(5, 6))
    rng = house_rng(cfg, "seen", 0, 0)
    house = generate_house(rng, random_scan_id(rng), cfg)
    recs = write.connectivity_records(house, np.random.default_rng(0))
    poses = {r["image_id"]: np.asarray(r["pose"]).reshape(4, 4) for r in recs}
    if args.quality_faces:
        quality(dataclasses.replace(house, viewpoints=house.viewpoints[:3], edges=[]), poses, args.quality_faces,
                args.quality_size)
    house = dataclasses.replace(house, viewpoints=house.viewpoints[:1], edges=[])
    pano = house.viewpoints[0].viewpoint
    R = poses[pano][:3, :3]
    backends = args.backends or (["numba"] if args.device == "cpu" else ["torch"])
    dev = args.device
    gpu = torch.cuda.get_device_name(0) if dev.startswith("cuda") else None
    print(f"skybox -> 36 views at {args.width}x{args.height} (RGB bilinear + z-depth, bilinear in inverse depth within a surface); "
          f"faces {args.face}, depth faces {args.depth_face}; device {dev}{f' ({gpu})' if gpu else ''}; "
          f"threads {args.threads}; best of {args.repeat}; load average {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        write.write_skyboxes(house, poses, Path(tmp), face_size=args.face, depth_size=args.depth_face)
        print(f"  (skybox ray-cast and written in {time.perf_counter() - t0:.1f} s)")
        sky = sb.read_skybox(tmp, house.scan, pano)
        bufs: dict = {}
        for be in backends:
            r = sb.SkyboxRenderer(args.width, args.height, device=dev if be == "torch" else "cpu", backend=be,
                                  threads=args.threads)

            def render():
                out = r.render(sky, R, out=bufs.get(be))
                bufs[be] = out
                if dev.startswith("cuda"):
                    torch.cuda.synchronize()
                return out

            def read_render():
                return r.render(sb.read_skybox(tmp, house.scan, pano), R, out=bufs.get(be))

            for what, fn in (("render", render), ("read + render", read_render)):
                wall, cpu = _best(fn, args.repeat)
                # CPU seconds / threads = the wall time this would take with the cores to itself
                print(f"  {be:6s} {what:14s} {wall * 1e3:7.1f} ms / viewpoint = {36 / wall:6.1f} views/s wall; "
                      f"{cpu * 1e3:7.1f} ms CPU = {36 * args.threads / max(cpu, 1e-9):6.1f} views/s on "
                      f"{args.threads} idle cores")


def quality(house, poses, faces: list[int], size: str) -> None:
    """PSNR and depth error of skybox views against the direct ray cast, per face size."""
    from pipeline.perception import skybox as sb
    from pipeline.world import write
    from pipeline.world.render import HouseRenderer

    w, h = (int(v) for v in size.split("x"))
    hr = HouseRenderer(house)
    print(f"skybox views vs direct renders at {w}x{h} ({len(house.viewpoints)} viewpoints, JPEG q95 faces, "
          "depth faces = RGB faces; depth error away from depth edges):")
    for n in faces:
        with tempfile.TemporaryDirectory() as tmp:
            write.write_skyboxes(house, poses, Path(tmp), face_size=n, depth_size=n)
            r = sb.SkyboxRenderer(w, h)
            q = [sb.compare_views(r.render(sb.read_skybox(tmp, house.scan, v.viewpoint), poses[v.viewpoint][:3, :3]),
                                  hr.render_viewpoint(v, w, h)) for v in house.viewpoints]
        print(f"  faces {n:5d}: PSNR mean {np.mean([x['psnr'] for x in q]):5.2f} dB (min {min(x['psnr'] for x in q):5.2f}); "
              f"depth median relative error {100 * np.median([x['depth_rel_median'] for x in q]):.3f} %")


if __name__ == "__main__":
    main()

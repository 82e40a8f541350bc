"""What one Matterport3D scan costs on the imagery path: ResNet-152 view features and a
COCO-sized detector on 640x480 R2R views, per view and per scan.

Usage: .venv/bin/python bench/bench_real_views.py [--views 4] [--threads 1] [--device cpu|cuda]
       [--viewpoints-per-scan 117.4]

The networks are torchvision's ``resnet152`` (``ViewFeatures backend = resnet152``: views
resized to 224 on the short side, batches of 36) and ``fasterrcnn_resnet50_fpn_v2`` with 91
COCO classes (``PrecomputeBoxes`` with a COCO checkpoint; torchvision resizes to 800 on the
short side), both with random weights: the cost of a forward pass does not depend on the
values, and no weights can be downloaded here. The views are random 640x480 images. Skybox
rendering is ``bench/bench_skybox.py``'s. Printed: wall and CPU milliseconds per view, and
the extrapolation to a scan of ``--viewpoints-per-scan`` x 36 views (R2R: 10,567 viewpoints
in 90 scans, 117.4 per scan).
"""
from __future__ import annotations

import argparse
import os

import numpy as np

from bench_skybox import _best as _timed  # best wall time of repeated calls, with its CPU time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--views", type=int, default=4, help="views per timed call (the stage batches 36)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--viewpoints-per-scan", type=float, default=10567 / 90)
    ap.add_argument("--skip-detector", action="store_true")
    args = ap.parse_args()

    import torch
    import torch.nn.functional as F
    import torchvision

    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    rgb = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (args.views, 480, 640, 3), dtype=np.uint8))
    x = rgb.permute(0, 3, 1, 2).float().div(255)
    views_per_scan = 36 * args.viewpoints_per_scan
    print(f"{args.views} views of 640x480 per call, device {args.device}, torch threads {args.threads}, "
          f"load average {os.getloadavg()[0]:.1f}; a scan = {views_per_scan:,.0f} views")

    def report(name: str, wall: float, cpu: float) -> None:
        per_view, per_view_cpu = wall / args.views, cpu / args.views
        scan_h = per_view * views_per_scan / 3600
        print(f"  {name:28s} {1000 * per_view:8.1f} ms / view wall, {1000 * per_view_cpu:8.1f} ms CPU"
              f"  -> {scan_h:6.2f} h per scan on this {'GPU' if dev.type == 'cuda' else f'{args.threads}-thread CPU'}")

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize()

    with torch.inference_mode():
        net = torchvision.models.resnet152(weights=None)
        net.fc = torch.nn.Identity()
        net = net.eval().to(dev)
        xr = F.interpolate(x, size=(224, round(640 * 224 / 480)), mode="bilinear", align_corners=False).to(dev)

        def resnet():
            net(xr)
            sync()
        report("ResNet-152 features", *_timed(resnet, args.repeat))
        del net
        if not args.skip_detector:
            det = torchvision.models.detection.fasterrcnn_resnet50_fpn_v2(weights=None, weights_backbone=None,
                                                                          num_classes=91).eval().to(dev)
            imgs = [v.to(dev) for v in x]

            def detect():
                det(imgs)
                sync()
            report("Faster R-CNN R50-FPN v2", *_timed(detect, args.repeat))


if __name__ == "__main__":
    main()

"""A small from-scratch backbone for Faster R-CNN on the embedded world's 160x120 renders.

The renders are flat-shaded boxes whose classes differ mostly by base colour and a
procedural texture, 5..100 px across: ImageNet-sized backbones (mobilenet_v3 FPN, 4.3M
backbone parameters, five feature maps down to stride 64) spend most of a CPU second per
image on capacity these images do not need and cannot be trained in a few CPU minutes from
random weights. This one is seven 3x3 conv + BatchNorm + ReLU layers (0.2M parameters at
width 24) with a two-level top-down merge (stride 8 and 16, FPN-style), so torchvision's
``FasterRCNN`` (RPN + RoIHeads, unchanged) runs on it with anchors sized for the objects'
pixel sizes, a light RPN head and 5x5 ROI pooling. Width 24 / 5x5 pooling cost 32 % less
per training iteration than width 32 / 7x7 and, given the same CPU time (2000 instead of
1600 iterations of 4), detected slightly better (val_unseen mAP 0.38 vs 0.36).
"""
from __future__ import annotations

import math
from collections import OrderedDict

import torch
from torch import nn
from torch.nn import functional as F
from torchvision.ops import MultiScaleRoIAlign

# Anchor sizes (pixels at a 120-px-high model input) per feature map: stride 8 takes the
# small objects, stride 16 the large ones (box sqrt-areas of the default world: 5 %
# 7 px, median 25 px, 95 % 73 px; full-view walls of furniture up to ~160 px).
TINY_ANCHOR_SIZES = ((8, 16, 32), (48, 80, 128))
TINY_ASPECT_RATIOS = (0.4, 1.0, 2.5)  # h / w; boxes span 0.2..3.4 (5 %..95 %)


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class TinyBackbone(nn.Module):
    """Conv stem to stride 4, a stage to stride 8 and one to stride 16; returns
    ``OrderedDict(("0", stride-8 map), ("1", stride-16 map))``, both ``out_channels`` wide
    (the stride-16 map is upsampled and added into the stride-8 one, so small-object
    features see the large receptive field too). ``width`` scales every layer."""

    def __init__(self, width: int = 24, out_channels: int = 96):
        super().__init__()
        c1, c2, c3 = width, 2 * width, 4 * width
        self.stem = nn.Sequential(_conv(3, c1, 2), _conv(c1, c2, 2))  # stride 4
        self.stage8 = nn.Sequential(_conv(c2, c3, 2), _conv(c3, c3))  # stride 8
        self.stage16 = nn.Sequential(_conv(c3, c3, 2), _conv(c3, c3), _conv(c3, c3))  # stride 16
        self.lat8 = nn.Conv2d(c3, out_channels, 1)
        self.lat16 = nn.Conv2d(c3, out_channels, 1)
        self.out_channels = int(out_channels)

    def forward(self, x: torch.Tensor) -> "OrderedDict[str, torch.Tensor]":
        f8 = self.stage8(self.stem(x))
        f16 = self.stage16(f8)
        p16 = self.lat16(f16)
        p8 = self.lat8(f8) + F.interpolate(p16, size=f8.shape[-2:], mode="nearest")
        return OrderedDict([("0", p8), ("1", p16)])


class LightRPNHead(nn.Module):
    """torchvision's ``RPNHead`` interface (per-level objectness and box deltas) with a
    narrower shared 3x3 conv: at these sizes the default head (a 3x3 conv as wide as the
    features) costs as much as the backbone."""

    def __init__(self, in_channels: int, num_anchors: int, hidden: int = 64):
        super().__init__()
        self.conv = nn.Sequential(nn.Conv2d(in_channels, hidden, 3, padding=1), nn.ReLU(inplace=True))
        self.cls_logits = nn.Conv2d(hidden, num_anchors, 1)
        self.bbox_pred = nn.Conv2d(hidden, num_anchors * 4, 1)
        for layer in (self.cls_logits, self.bbox_pred):
            nn.init.normal_(layer.weight, std=0.01)
            nn.init.constant_(layer.bias, 0)

    def forward(self, x: list[torch.Tensor]) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        logits, reg = [], []
        for f in x:
            t = self.conv(f)
            logits.append(self.cls_logits(t))
            reg.append(self.bbox_pred(t))
        return logits, reg


class FastRoIAlign(MultiScaleRoIAlign):
    """``MultiScaleRoIAlign`` for one feature map, computed as a weighted gather.

    Same numbers as ``torchvision.ops.roi_align(aligned=False, sampling_ratio=S)`` (and the
    same spatial-scale inference as ``MultiScaleRoIAlign``) for boxes inside the image:
    each output bin averages S x S bilinear samples, i.e. a fixed weighted sum of 4 S^2
    feature pixels, which ``F.embedding_bag`` computes over channels-last features.
    torchvision's CPU ``roi_align`` backward is a scalar loop that recomputes the bilinear
    weights per channel: it took 40 % of a training iteration; this takes a third of its
    time forward + backward and half of it forward. (Samples past the map's edge are
    clamped to it, where roi_align zeroes samples more than one pixel outside: boxes are
    clipped to the image, so this never happens for proposals or detections.)
    """

    def __init__(self, featmap_name: str = "0", output_size: int = 7, sampling_ratio: int = 2):
        if output_size < 1 or sampling_ratio < 1:
            raise ValueError(f"need output_size, sampling_ratio >= 1, got {output_size}, {sampling_ratio}")
        super().__init__([featmap_name], int(output_size), int(sampling_ratio))
        self.featmap_name, self.size = featmap_name, int(output_size)

    def _taps(self, boxes: list[torch.Tensor], scale: float, h: int, w: int, dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat pixel indices into the (B * h * w) channels-last map and their weights,
        (sum R * P * P, 4 * S * S) each, in (roi, py, px) row order."""
        p, s = self.size, self.sampling_ratio
        t = (torch.arange(p * s, dtype=dtype, device=boxes[0].device) + 0.5) / (p * s)
        idx, wts = [], []
        for i, b in enumerate(boxes):
            r = len(b)
            b = b.to(dtype) * scale
            bw = (b[:, 2] - b[:, 0]).clamp(min=1.0)  # roi_align(aligned=False) floors sizes at 1
            bh = (b[:, 3] - b[:, 1]).clamp(min=1.0)
            xs = (b[:, :1] + bw[:, None] * t).clamp(0, w - 1)  # (r, P*S) sample positions
            ys = (b[:, 1:2] + bh[:, None] * t).clamp(0, h - 1)
            x0, y0 = xs.floor().clamp(max=max(w - 2, 0)), ys.floor().clamp(max=max(h - 2, 0))
            fx, fy = (xs - x0).view(r, p, s), (ys - y0).view(r, p, s)
            x0, y0 = x0.long().view(r, p, s), y0.long().view(r, p, s)
            x1, y1 = (x0 + 1).clamp(max=w - 1), (y0 + 1).clamp(max=h - 1)
            # axes (roi, py, px, sy, sx, corner)
            ry = torch.stack([y0, y0, y1, y1], -1)[:, :, None, :, None, :]
            rx = torch.stack([x0, x1, x0, x1], -1)[:, None, :, None, :, :]
            wy = torch.stack([1 - fy, 1 - fy, fy, fy], -1)[:, :, None, :, None, :]
            wx = torch.stack([1 - fx, fx, 1 - fx, fx], -1)[:, None, :, None, :, :]
            idx.append((i * h * w + ry * w + rx).reshape(r * p * p, 4 * s * s))
            wts.append((wy * wx).reshape(r * p * p, 4 * s * s) / (s * s))
        return torch.cat(idx), torch.cat(wts)

    def forward(self, x: "OrderedDict[str, torch.Tensor]", boxes: list[torch.Tensor],
                image_shapes: list[tuple[int, int]]) -> torch.Tensor:
        feat = x[self.featmap_name]
        n, c, h, w = feat.shape
        p = self.size
        if sum(len(b) for b in boxes) == 0:
            return feat.new_zeros((0, c, p, p))
        # MultiScaleRoIAlign's scale: the power of two nearest to map size / largest image size
        scale = 2.0 ** round(math.log2(h / max(s[0] for s in image_shapes)))
        with torch.no_grad():
            idx, wts = self._taps(boxes, scale, h, w, feat.dtype)
        flat = feat.permute(0, 2, 3, 1).reshape(n * h * w, c)
        out = F.embedding_bag(idx, flat, per_sample_weights=wts, mode="sum")
        return out.view(-1, p, p, c).permute(0, 3, 1, 2)


def tiny_parts(num_classes: int, anchor_scale: float, representation_size: int, width: int = 24,
               out_channels: int = 96, pool_size: int = 5) -> dict:
    """The ``FasterRCNN`` constructor arguments that make the tiny detector: backbone,
    anchor generator, RPN head, ROI pooling (stride-8 map only: nearly every box is under
    the level mapper's stride-16 threshold anyway) and a two-layer box head."""
    from torchvision.models.detection.anchor_utils import AnchorGenerator  # noqa: PLC0415
    from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead  # noqa: PLC0415

    backbone = TinyBackbone(width, out_channels)
    sizes = tuple(tuple(max(1, int(round(s * anchor_scale))) for s in lvl) for lvl in TINY_ANCHOR_SIZES)
    anchors = AnchorGenerator(sizes, (TINY_ASPECT_RATIOS,) * len(sizes))
    return dict(
        backbone=backbone, num_classes=None, rpn_anchor_generator=anchors,
        rpn_head=LightRPNHead(out_channels, anchors.num_anchors_per_location()[0]),
        box_roi_pool=FastRoIAlign("0", pool_size, 2),
        box_head=TwoMLPHead(out_channels * pool_size ** 2, representation_size),
        box_predictor=FastRCNNPredictor(representation_size, num_classes),
    )

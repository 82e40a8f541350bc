"""Per-view visual features f_c: (36, D) float32 per viewpoint, keyed ``{scan}_{viewpoint}``.

Backends (chosen by the ViewFeatures stage):
- ``resnet152``: torchvision ResNet-152 (ImageNet weights from a *user file*, never a hub
  download), global-average-pooled 2048-d, over rendered or imported views;
- ``tsv``: the standard R2R ``ResNet-152-imagenet.tsv`` (tab-separated scanId, viewpointId,
  image_w, image_h, vfov, features = base64 of float32[36 * 2048]);
- ``h5``: an HDF5 file with one (36, D) dataset per ``{scan}_{viewpoint}``;
- ``descriptor``: for the embedded world without weights, a cheap deterministic image
  descriptor computed from the render: per view, a 4x4 grid of cells, each with a 12-bin
  joint colour histogram (4 hue x 3 value bins) and an 8-bin gradient-orientation histogram
  (HOG-like, magnitude-weighted), plus per-cell mean depth. 16 x (12 + 8 + 1) = 336 values,
  L2-normalised per block. It carries colour, layout, edges and depth of the view, i.e.
  real visual information, but no learnt semantics.
"""
from __future__ import annotations

import base64
import csv
import sys
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from pipeline.atomic import replacing
from pipeline.perception import camera
from pipeline.errors import InputError

TSV_FIELDS = ["scanId", "viewpointId", "image_w", "image_h", "vfov", "features"]
GRID = 4


def key(scan: str, viewpoint: str) -> str:
    return f"{scan}_{viewpoint}"


# ----------------------------------------------------------------------------- TSV / HDF5 import

def read_tsv(path, n_views: int = 36, dim: int = 2048) -> Iterator[tuple[str, str, np.ndarray]]:
    """Yield (scan, viewpoint, (36, dim) float32) from an R2R features TSV."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: features TSV not found")
    csv.field_size_limit(sys.maxsize)
    with open(path, newline="") as f:
        for n, row in enumerate(csv.DictReader(f, delimiter="\t", fieldnames=TSV_FIELDS), 1):
            if row.get("features") is None or None in row:
                raise InputError(str(path), f"line {n}", "columns", f"{len(TSV_FIELDS)} tab-separated fields "
                                 f"{TSV_FIELDS}", len([v for v in row.values() if v is not None]))
            try:
                raw = base64.b64decode(row["features"], validate=True)
            except ValueError:
                raise InputError(str(path), f"line {n} ({row['scanId']}_{row['viewpointId']})", "features",
                                 "base64 float32 data", "undecodable text") from None
            if len(raw) != n_views * dim * 4:
                raise InputError(str(path), f"line {n} ({row['scanId']}_{row['viewpointId']})", "features",
                                 f"{n_views}x{dim} float32 = {n_views * dim * 4} bytes", len(raw))
            a = np.frombuffer(raw, np.float32).reshape(n_views, dim)
            if not np.isfinite(a).all():
                raise InputError(str(path), f"line {n} ({row['scanId']}_{row['viewpointId']})", "features",
                                 "finite float32 values", f"{int((~np.isfinite(a)).sum())} NaN/inf values")
            yield row["scanId"], row["viewpointId"], a


def _check_views(scan: str, vp: str, feats, dim: int | None) -> np.ndarray:
    a = np.ascontiguousarray(feats, np.float32)
    if a.ndim != 2 or a.shape[0] != camera.N_VIEWS or (dim is not None and a.shape[1] != dim):
        want = f"({camera.N_VIEWS}, {dim if dim is not None else 'D'})"
        raise ValueError(f"features of {key(scan, vp)}: expected {want} float32, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"features of {key(scan, vp)}: {int((~np.isfinite(a)).sum())} NaN/inf values")
    return a


def write_tsv(path, items: Iterable[tuple[str, str, np.ndarray]], image_w=640, image_h=480, vfov=60) -> None:
    """Write the R2R TSV format (no header; scanId, viewpointId, image_w, image_h, vfov, base64
    float32 (36, D)), which :func:`read_tsv` and the R2R codebases read. Every row must have the
    same D. Written to a temporary file and renamed: a failure leaves no partial TSV."""
    dim = None
    with replacing(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, delimiter="\t", fieldnames=TSV_FIELDS)
        for scan, vp, feats in items:
            a = _check_views(scan, vp, feats, dim)
            dim = a.shape[1]
            w.writerow({"scanId": scan, "viewpointId": vp, "image_w": image_w, "image_h": image_h, "vfov": vfov,
                        "features": base64.b64encode(a.tobytes()).decode()})


def write_h5(path, items: Iterable[tuple[str, str, np.ndarray]], image_w=640, image_h=480, vfov=60,
             compression: str | None = "gzip") -> int:
    """Write the HDF5 layout of HAMT / DUET feature files: one float32 (36, D) dataset per
    viewpoint at the root, key ``{scan}_{viewpoint}``, attrs scanId, viewpointId, image_w,
    image_h, vfov; :func:`read_h5` (and ``f[key][...]`` in those codebases) reads it. Every row
    must have the same D. Atomic like :func:`write_tsv`; returns the number of datasets."""
    import h5py  # noqa: PLC0415

    dim, n = None, 0
    with replacing(path) as tmp, h5py.File(tmp, "w") as f:
        for scan, vp, feats in items:
            a = _check_views(scan, vp, feats, dim)
            dim = a.shape[1]
            k = key(scan, vp)
            if k in f:
                raise ValueError(f"features of {k}: written twice")
            d = f.create_dataset(k, data=a, compression=compression, track_times=False)
            d.attrs.update({"scanId": scan, "viewpointId": vp, "image_w": image_w, "image_h": image_h,
                            "vfov": vfov})
            n += 1
    return n


def read_h5(path) -> Iterator[tuple[str, np.ndarray]]:
    """Yield (key, (36, D)) from an HDF5 feature file keyed {scan}_{viewpoint}."""
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as e:  # truncated, or not HDF5 at all
        raise InputError(str(path), None, None, "an HDF5 file", str(e).splitlines()[0]) from None
    dim = None
    with f:
        for k in sorted(f.keys()):
            if not isinstance(f[k], h5py.Dataset):
                raise InputError(str(path), k, None, f"a ({camera.N_VIEWS}, D) dataset", "a group")
            a = f[k][()]
            if a.ndim != 2 or a.shape[0] != camera.N_VIEWS:
                raise InputError(str(path), k, "shape", f"({camera.N_VIEWS}, D)", a.shape)
            # every viewpoint must have the same D: the model's view_dim is one number
            dim = a.shape[1] if dim is None else dim
            if a.shape[1] != dim:
                raise InputError(str(path), k, "shape", f"({camera.N_VIEWS}, {dim}) like the first dataset", a.shape)
            a = a.astype(np.float32)
            if not np.isfinite(a).all():
                raise InputError(str(path), k, "features", "finite values", f"{int((~np.isfinite(a)).sum())} NaN/inf values")
            yield k, a


# ----------------------------------------------------------------------------- descriptor

def descriptor(rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """(V,H,W,3) uint8 + (V,H,W) depth -> (V, 336) float32 (see module docstring). Vectorised."""
    V, H, W, _ = rgb.shape
    x = rgb.astype(np.float32) / 255.0
    mx, mn = x.max(-1), x.min(-1)
    delta = mx - mn + 1e-6
    r, g, b = x[..., 0], x[..., 1], x[..., 2]
    hue = np.where(mx == r, (g - b) / delta % 6, np.where(mx == g, (b - r) / delta + 2, (r - g) / delta + 4)) / 6
    hbin = np.minimum((hue * 4).astype(np.int64), 3)
    vbin = np.minimum((mx * 3).astype(np.int64), 2)
    colour = hbin * 3 + vbin  # 0..11
    gray = x.mean(-1)
    gx = np.zeros_like(gray)
    gy = np.zeros_like(gray)
    gx[:, :, 1:-1] = gray[:, :, 2:] - gray[:, :, :-2]
    gy[:, 1:-1, :] = gray[:, 2:, :] - gray[:, :-2, :]
    mag = np.hypot(gx, gy)
    obin = np.minimum(((np.arctan2(gy, gx) % np.pi) / np.pi * 8).astype(np.int64), 7)
    cy = np.minimum(np.arange(H) * GRID // H, GRID - 1)
    cx = np.minimum(np.arange(W) * GRID // W, GRID - 1)
    cell = (cy[:, None] * GRID + cx[None, :])[None].repeat(V, 0)  # (V,H,W)
    vidx = np.arange(V)[:, None, None] * GRID * GRID + cell
    nc = V * GRID * GRID
    col_h = np.bincount((vidx * 12 + colour).ravel(), minlength=nc * 12).reshape(V, GRID * GRID, 12)
    ori_h = np.bincount((vidx * 8 + obin).ravel(), weights=mag.ravel(), minlength=nc * 8).reshape(V, GRID * GRID, 8)
    cnt = np.bincount(vidx.ravel(), minlength=nc).reshape(V, GRID * GRID)
    dep = np.bincount(vidx.ravel(), weights=np.nan_to_num(depth, nan=0.0).ravel(), minlength=nc).reshape(V, -1)
    col_h = col_h / np.maximum(cnt[..., None], 1)
    ori_h = ori_h / (np.linalg.norm(ori_h, axis=-1, keepdims=True) + 1e-6)
    dep = (dep / np.maximum(cnt, 1))[..., None] / 5.0  # metres / 5: O(1) for rooms
    out = np.concatenate([col_h, ori_h, dep], -1).reshape(V, -1)
    return out.astype(np.float32)


DESCRIPTOR_DIM = GRID * GRID * (12 + 8 + 1)


# ----------------------------------------------------------------------------- ResNet-152

# torchvision's ImageNet checkpoints of resnet152 (IMAGENET1K_V1, IMAGENET1K_V2): the names
# ``torchvision.models.resnet152(weights=...)`` would fetch into the torch hub cache.
RESNET152_FILES = ("resnet152-394f9c45.pth", "resnet152-f82ba261.pth")
RESNET152_URL = "https://download.pytorch.org/models/"


def resnet152_weights(path=None) -> Path:
    """The ResNet-152 ImageNet state dict to load: ``path`` when given, else torchvision's file
    in the torch hub cache (``$TORCH_HOME/hub/checkpoints``, default ~/.cache/torch/hub).
    Never downloads: a FileNotFoundError says which file to put where."""
    import torch  # noqa: PLC0415

    if path:
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(
                f"ViewFeatures backend 'resnet152': ImageNet weights file {str(path)!r} not found. Download "
                f"{RESNET152_URL}{RESNET152_FILES[0]} on a machine with internet and point [ViewFeatures] "
                "resnet_weights at it; this pipeline never downloads from a hub.")
        return p
    cache = Path(torch.hub.get_dir()) / "checkpoints"
    for name in RESNET152_FILES:
        if (cache / name).is_file():
            return cache / name
    raise FileNotFoundError(
        f"ViewFeatures backend 'resnet152' needs torchvision's ImageNet weights and found none in the torch cache "
        f"{cache}: put {RESNET152_FILES[0]} (IMAGENET1K_V1, {RESNET152_URL}{RESNET152_FILES[0]}) or "
        f"{RESNET152_FILES[1]} (IMAGENET1K_V2) there, or set [ViewFeatures] resnet_weights = <file>; this pipeline "
        "never downloads from a hub.")


class ResNetFeatures:
    """torchvision ResNet-152 pooled features from ImageNet weights in a user file or the
    torch cache (:func:`resnet152_weights`)."""

    def __init__(self, weights_path=None, device: str = "cpu", batch_size: int = 36):
        import torch
        import torchvision

        p = resnet152_weights(weights_path)
        net = torchvision.models.resnet152(weights=None)
        state = torch.load(p, map_location="cpu", weights_only=True)
        try:
            missing, unexpected = net.load_state_dict(state, strict=False)
        except RuntimeError as exc:  # same keys, other shapes (e.g. a resnet18/50 file)
            raise InputError(str(p), "state_dict", "shapes", "a torchvision resnet152 state dict",
                             str(exc).splitlines()[1] if "\n" in str(exc) else str(exc)) from exc
        if [m for m in missing if not m.startswith("fc.")] or unexpected:
            raise InputError(str(p), "state_dict", "keys", "a torchvision resnet152 state dict",
                             f"missing {missing[:3]}, unexpected {unexpected[:3]}")
        net.fc = torch.nn.Identity()
        self.net = net.eval().to(device)
        self.device, self.batch_size = device, batch_size
        self.mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
        self.std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        """(V,H,W,3) uint8 -> (V, 2048) float32 (images resized to 224 on the short side)."""
        import torch
        import torch.nn.functional as F

        outs = []
        with torch.inference_mode():
            for i in range(0, len(rgb), self.batch_size):
                x = torch.from_numpy(rgb[i:i + self.batch_size]).permute(0, 3, 1, 2).float() / 255
                h, w = x.shape[-2:]
                s = 224 / min(h, w)
                x = F.interpolate(x, size=(round(h * s), round(w * s)), mode="bilinear", align_corners=False)
                x = ((x - self.mean) / self.std).to(self.device)
                outs.append(self.net(x).float().cpu().numpy())
        return np.concatenate(outs).astype(np.float32)


def angle_features(dim: int = 128) -> np.ndarray:
    """(36, dim) R2R angle features [sin h, cos h, sin e, cos e] repeated dim/4 times."""
    h, e = camera.view_angles()
    base = np.stack([np.sin(h), np.cos(h), np.sin(e), np.cos(e)], 1)
    return np.tile(base, (1, dim // 4)).astype(np.float32)


def navigability_features(viewpoints, edges) -> dict[str, np.ndarray]:
    """Blind features from the graph alone (no imagery): per view, whether a navigable
    neighbour lies in that view's 30-degree heading sector and elevation band, the distance
    to the nearest one and how many: (36, 3) per viewpoint, keyed {scan}_{viewpoint}.

    This is what a speaker can "see" on R2R when the licensed Matterport images/features are
    not available: where one can go from here, not what is there.
    """
    import pandas as pd

    h, e = edges["heading"].to_numpy(), edges["elevation"].to_numpy()
    step = np.round(h / np.deg2rad(camera.HEADING_STEP_DEG)).astype(int) % camera.N_HEADINGS
    row = np.digitize(e, np.deg2rad([-15.0, 15.0]))  # -30 / 0 / +30 bands
    df = pd.DataFrame({"k": edges["scan"].astype(str) + "_" + edges["src"].astype(str),
                       "view": row * camera.N_HEADINGS + step, "d": edges["distance"].to_numpy()})
    keys = (viewpoints["scan"].astype(str) + "_" + viewpoints["viewpoint"].astype(str)).tolist()
    out = {k: np.zeros((camera.N_VIEWS, 3), np.float32) for k in keys}
    agg = df.groupby(["k", "view"])["d"].agg(["min", "size"]).reset_index()
    for k, v, dmin, n in agg.itertuples(index=False):
        if k in out:
            out[k][v] = (1.0, dmin / 3.0, n)
    return out

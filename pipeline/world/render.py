"""Ray-cast renderer for the embedded world: 36-view RGB-D + instance panoramas.

Every box of a :class:`~pipeline.world.house.House` becomes 12 triangles of ONE open3d
``RaycastingScene``; a viewpoint's 36 views are cast in a single batched ``cast_rays``
call. Camera, view-index and depth conventions are those of :mod:`pipeline.perception.camera`
(Matterport3D's): z-depth in metres, 0 where nothing is hit.

Per pixel outputs:
- ``depth``: z-depth (float32, metres), 0 for a miss;
- ``instance``: ``Obj.object_id`` of the hit object, 0 for structure (floor, ceiling,
  walls), -1 for a miss (only possible where the house is open to the outside);
- ``rgb``: flat-shaded colour = base colour x (ambient + three Lambertian lights on the face
  normal) x a deterministic procedural texture (a pattern in face coordinates chosen per
  class), so the images carry edges and texture a detector can use, not just flat colour.
"""
from __future__ import annotations

import contextlib
import os
import zlib
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd

from pipeline.atomic import replacing
from pipeline.perception import camera
from pipeline.errors import InputError
from pipeline.perception.open3d_loader import import_open3d
from pipeline.world.house import Box, House, Viewpoint

FORMAT_VERSION = 1
DEFAULT_WIDTH, DEFAULT_HEIGHT = 160, 120  # 4:3 like Matterport's 640x480, small for CPU runs

FLOOR_COLOR = (150, 118, 88)
CEILING_COLOR = (232, 230, 224)
WALL_COLOR = (196, 190, 178)

# Fixed directional lights (a key light from above, a weaker fill from the opposite side,
# light bounced up from the floor so the ceiling is not just ambient) so that faces of
# different orientation get visibly different brightness.
_AMBIENT = 0.38
_LIGHTS = (
    (np.array([0.35, 0.55, 0.76]), 0.50),
    (np.array([-0.6, -0.35, 0.4]), 0.22),
    (np.array([0.0, 0.0, -1.0]), 0.30),
)

# Texture kinds: pattern over a face's two in-plane coordinates (p, q).
_TEX_NONE, _TEX_CHECKER, _TEX_STRIPES_P, _TEX_STRIPES_Q, _TEX_DIAGONAL = range(5)

# Cube template: corner k has x = hi if k & 1, y = hi if k & 2, z = hi if k & 4.
_CORNER_BITS = np.array([[(k >> a) & 1 for a in range(3)] for k in range(8)], dtype=float)


class RenderError(InputError):
    """Bad input to the renderer; ``file`` is the house (``house <scan>``) or the HDF5 path."""


def _cube_template() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(12, 3) triangle corner indices with outward winding, (12, 3) outward normals,
    (12, 2) the two in-plane axes of each triangle's face."""
    tris, normals, plane = [], [], []
    for axis in range(3):
        b, c = [a for a in range(3) if a != axis]
        for side in (0, 1):
            quad = []
            for pb, pc in ((0, 0), (1, 0), (1, 1), (0, 1)):
                bits = [0, 0, 0]
                bits[axis], bits[b], bits[c] = side, pb, pc
                quad.append(bits[0] | bits[1] << 1 | bits[2] << 2)
            n = np.zeros(3)
            n[axis] = 1.0 if side else -1.0
            for t in ((quad[0], quad[1], quad[2]), (quad[0], quad[2], quad[3])):
                p0, p1, p2 = _CORNER_BITS[list(t)]
                if np.dot(np.cross(p1 - p0, p2 - p0), n) < 0:  # make the winding outward
                    t = (t[0], t[2], t[1])
                tris.append(t)
                normals.append(n)
                # vertical faces: p = the horizontal in-plane axis, q = z; floor-like: p = x, q = y
                plane.append((b, c))
    return np.array(tris), np.array(normals), np.array(plane)


_TRIS, _NORMALS, _PLANE_AXES = _cube_template()


def _class_texture(name: str) -> tuple[int, float, float]:
    """Deterministic (kind, period m, amplitude) for an object class (crc32, not hash(),
    which is salted per process)."""
    h = zlib.crc32(name.encode("utf-8"))
    kind = (_TEX_CHECKER, _TEX_STRIPES_P, _TEX_STRIPES_Q, _TEX_DIAGONAL)[h % 4]
    period = (0.04, 0.07, 0.11, 0.16)[(h >> 4) % 4]
    amp = (0.18, 0.26, 0.34)[(h >> 8) % 3]
    return kind, period, amp


def _check_box(b: Box, scan: str, what: str) -> None:
    c, e = np.asarray(b.center, dtype=float), np.asarray(b.extent, dtype=float)
    if c.shape != (3,) or e.shape != (3,) or not (np.isfinite(c).all() and np.isfinite(e).all()):
        raise RenderError(f"house {scan}", what, "box", "center and extent of 3 finite numbers each", b)
    if (e <= 0).any():
        raise RenderError(f"house {scan}", what, "box.extent", "> 0 on every axis", b.extent)


def _lambert(normals: np.ndarray) -> np.ndarray:
    shade = np.full(len(normals), _AMBIENT)
    for d, w in _LIGHTS:
        shade += w * np.clip(normals @ (d / np.linalg.norm(d)), 0.0, None)
    return np.clip(shade, 0.0, 1.0)


class HouseRenderer:
    """One ray-casting scene per house; :meth:`render_viewpoint` renders 36 views."""

    def __init__(self, house: House):
        self.house = house
        o3d = import_open3d()
        self._o3d = o3d
        structure = house.structure_boxes()  # [floor, ceiling, *walls]
        boxes, colors, inst, tex = [], [], [], []
        for i, b in enumerate(structure):
            what = "floor" if i == 0 else "ceiling" if i == 1 else f"walls[{i - 2}]"
            _check_box(b, house.scan, what)
            boxes.append(b)
            inst.append(0)
            if i == 0:
                colors.append(FLOOR_COLOR)
                tex.append((_TEX_CHECKER, 0.5, 0.12))  # floor tiles
            elif i == 1:
                colors.append(CEILING_COLOR)
                tex.append((_TEX_CHECKER, 1.2, 0.05))  # faint ceiling panels
            else:
                colors.append(WALL_COLOR)
                tex.append((_TEX_STRIPES_P, 0.25, 0.08))  # wallpaper stripes
        seen: set[int] = set()
        for j, ob in enumerate(house.objects):
            what = f"objects[{j}] (object_id={ob.object_id}, {ob.class_name!r})"
            if int(ob.object_id) < 1:
                raise RenderError(f"house {house.scan}", what, "object_id", "an int >= 1 (0 is structure)", ob.object_id)
            if ob.object_id in seen:
                raise RenderError(f"house {house.scan}", what, "object_id", "unique object ids", ob.object_id)
            seen.add(ob.object_id)
            col = np.asarray(ob.color)
            if col.shape != (3,) or ((col < 0) | (col > 255)).any():
                raise RenderError(f"house {house.scan}", what, "color", "3 ints in 0..255", ob.color)
            _check_box(ob.box, house.scan, what)
            boxes.append(ob.box)
            inst.append(int(ob.object_id))
            colors.append(tuple(col))
            tex.append(_class_texture(ob.class_name))

        n = len(boxes)
        lo = np.array([b.lo for b in boxes], dtype=float)
        hi = np.array([b.hi for b in boxes], dtype=float)
        verts = lo[:, None, :] + _CORNER_BITS[None] * (hi - lo)[:, None, :]  # (n, 8, 3)
        tris = _TRIS[None] + 8 * np.arange(n)[:, None, None]  # (n, 12, 3)

        # Per-triangle attributes, indexed by the primitive id cast_rays returns.
        rep = lambda a: np.repeat(np.asarray(a), 12, axis=0)  # noqa: E731
        self.tri_instance = rep(np.array(inst, dtype=np.int32))
        self.tri_normal = np.tile(_NORMALS, (n, 1)).astype(np.float32)
        # The texture bit of a hit point x is (floor(alpha.x) XOR floor(beta.x)) & 1 with
        # per-triangle alpha, beta: one form for checker (alpha, beta = in-plane axes /
        # period), stripes (beta = 0) and diagonals (alpha = (e_p + e_q) / period).
        tex = np.array(tex, dtype=float)
        kind, period, amp = rep(tex[:, 0].astype(int)), rep(tex[:, 1]), rep(tex[:, 2])
        plane = np.tile(_PLANE_AXES, (n, 1))
        e_p = np.eye(3)[plane[:, 0]] / period[:, None]
        e_q = np.eye(3)[plane[:, 1]] / period[:, None]
        zero = np.zeros_like(e_p)
        k = kind[:, None]
        alpha = np.select([k == _TEX_CHECKER, k == _TEX_STRIPES_P, k == _TEX_STRIPES_Q, k == _TEX_DIAGONAL],
                          [e_p, e_p, e_q, e_p + e_q], zero)
        beta = np.where(k == _TEX_CHECKER, e_q, zero)
        self.tri_tex = np.stack([alpha, beta], axis=1).astype(np.float32)  # (T, 2, 3)
        base = rep(np.array(colors, dtype=float)) * _lambert(self.tri_normal)[:, None]
        # Both texture states' final colours, so shading a pixel is one uint8 gather.
        shades = np.stack([np.ones_like(amp), 1.0 - amp], axis=1)  # (T, 2)
        self.tri_rgb = np.clip(np.rint(base[:, None, :] * shades[:, :, None]), 0, 255).astype(np.uint8)

        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(verts.reshape(-1, 3).astype(np.float32)),
            o3d.core.Tensor(tris.reshape(-1, 3).astype(np.uint32)),
        )
        self._dirs: dict[tuple[int, int, float], np.ndarray] = {}

    # -- rays -------------------------------------------------------------------
    def view_directions(self, width: int, height: int, vfov_deg: float = camera.VFOV_DEG) -> np.ndarray:
        """(36, H, W, 3) float32 world ray directions with unit z in camera frame, so the
        ray parameter of a hit equals its z-depth. Same for every viewpoint: cached."""
        key = (int(width), int(height), float(vfov_deg))
        if key not in self._dirs:
            K = camera.intrinsics(width, height, vfov_deg)
            rays_cam = camera.pixel_rays(width, height, K)  # (H, W, 3)
            R = camera.view_rotations()  # (36, 3, 3)
            self._dirs[key] = np.einsum("vij,hwj->vhwi", R, rays_cam).astype(np.float32)
        return self._dirs[key]

    def _viewpoint(self, vp: int | str | Viewpoint) -> Viewpoint:
        vps = self.house.viewpoints
        if isinstance(vp, Viewpoint):
            return vp
        if isinstance(vp, (int, np.integer)):
            if not 0 <= vp < len(vps):
                raise RenderError(f"house {self.house.scan}", f"viewpoint index {vp}", None,
                                  f"an index in 0..{len(vps) - 1}", vp)
            return vps[vp]
        for v in vps:
            if v.viewpoint == vp:
                return v
        raise RenderError(f"house {self.house.scan}", None, "viewpoint", "the id of one of its viewpoints", vp)

    # -- rendering --------------------------------------------------------------
    def render_viewpoint(self, vp: int | str | Viewpoint, width: int = DEFAULT_WIDTH,
                         height: int = DEFAULT_HEIGHT, vfov_deg: float = camera.VFOV_DEG) -> dict:
        """Render the 36 views of a viewpoint (index into ``house.viewpoints``, its id, or a
        Viewpoint). Returns dict(rgb=(36,H,W,3) uint8, depth=(36,H,W) float32,
        instance=(36,H,W) int32)."""
        v = self._viewpoint(vp)
        out = self.cast(self._origin(v), self.view_directions(width, height, vfov_deg))
        del out["t"]
        return out

    def _origin(self, v: Viewpoint) -> np.ndarray:
        origin = np.array([v.x, v.y, v.z], dtype=np.float32)
        if not np.isfinite(origin).all():
            raise RenderError(f"house {self.house.scan}", f"viewpoint {v.viewpoint}", "x/y/z", "finite numbers",
                              (v.x, v.y, v.z))
        return origin

    def cast(self, origin: np.ndarray, dirs: np.ndarray) -> dict:
        """Cast rays ``origin + t * dirs`` (dirs (..., 3) float32, any length) and shade the hits.
        Returns dict(rgb (..., 3) uint8, depth (...) float32 = t of the hit in units of the ray
        length, 0 for a miss, instance (...) int32, t = the same as depth)."""
        origin = np.asarray(origin, dtype=np.float32)
        dirs = np.asarray(dirs, dtype=np.float32)
        rays = np.empty(dirs.shape[:-1] + (6,), dtype=np.float32)
        rays[..., :3] = origin
        rays[..., 3:] = dirs
        out = self.scene.cast_rays(self._o3d.core.Tensor(rays))
        shape = dirs.shape[:-1]
        t = out["t_hit"].numpy().reshape(-1)
        hit = np.isfinite(t)
        # Work on all rays (misses are rare) and blank misses at the end: cheaper than
        # boolean-indexing every per-ray array.
        pid = np.where(hit, out["primitive_ids"].numpy().reshape(-1), 0).astype(np.intp)
        depth = np.where(hit, t, np.float32(0.0))
        pts = dirs.reshape(-1, 3) * depth[:, None]
        pts += origin
        tex = self.tri_tex[pid]  # (N, 2, 3)
        s = np.einsum("nj,nkj->nk", pts, tex)
        bit = (np.floor(s).astype(np.int32) & 1)
        bit = bit[:, 0] ^ bit[:, 1]
        rgb = self.tri_rgb[pid, bit]
        instance = self.tri_instance[pid]
        if not hit.all():
            rgb[~hit] = 0
            instance = np.where(hit, instance, np.int32(-1))
        depth = depth.astype(np.float32).reshape(shape)
        return {"rgb": rgb.reshape(shape + (3,)), "depth": depth, "instance": instance.reshape(shape), "t": depth}

    def render_skybox(self, vp: int | str | Viewpoint, rotation: np.ndarray, face_size: int,
                      depth_size: int | None = None, supersample: int = 1) -> dict:
        """The viewpoint's Matterport-style skybox in the pose frame of ``rotation`` (3x3,
        skybox frame -> world; see :mod:`pipeline.perception.skybox`).

        Returns dict(faces=(6, N, N, 3) uint8 in face order, depth=(Nd, 6 Nd) uint16 strip of
        Euclidean range in 0.25 mm, 0 = miss, clipped at 65535 = 16.4 m). ``supersample`` s
        averages s x s rays per face pixel (a camera's pixels integrate light; the point-sampled
        faces would alias); depth is always the ray through the pixel centre, as a depth
        camera's nearest warp gives.
        """
        from pipeline.perception import skybox as sb  # noqa: PLC0415 - geometry shared with the reader

        v = self._viewpoint(vp)
        origin = self._origin(v)
        R = np.asarray(rotation, dtype=np.float64)
        if R.shape != (3, 3):
            raise ValueError(f"rotation must be 3x3, got {R.shape}")
        n, s = int(face_size), int(supersample)
        if n < 1 or s < 1:
            raise ValueError(f"face_size and supersample must be >= 1, got {face_size}, {supersample}")
        fine = sb.face_rays(n * s)  # (6, ns, ns, 3), pose frame
        shaded = self.cast(origin, (fine.reshape(-1, 3) @ R.T).astype(np.float32).reshape(fine.shape))
        if s > 1:
            faces = np.clip(np.rint(shaded["rgb"].reshape(6, n, s, n, s, 3).mean(axis=(2, 4))), 0, 255).astype(np.uint8)
        else:
            faces = shaded["rgb"]
        nd = int(depth_size or n)
        if nd == n and s == 1:
            t = shaded["t"]
        else:
            rays_d = sb.face_rays(nd)
            t = self.cast(origin, (rays_d.reshape(-1, 3) @ R.T).astype(np.float32).reshape(rays_d.shape))["t"]
        rng = t * sb.face_ray_lengths(nd)  # t is in units of the (unnormalised) ray
        units = np.minimum(np.rint(rng * sb.DEPTH_UNITS_PER_M), 65535).astype(np.uint16)
        return {"faces": faces, "depth": np.concatenate(list(units), axis=1)}


# -- HDF5 ------------------------------------------------------------------------

def _check_ids(house: House) -> None:
    ids = [v.viewpoint for v in house.viewpoints]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise RenderError(f"house {house.scan}", f"viewpoint {dup[0]}", "viewpoint", "unique viewpoint ids", dup[:5])
    for i, vid in enumerate(ids):
        if not isinstance(vid, str) or not vid or "/" in vid:
            raise RenderError(f"house {house.scan}", f"viewpoints[{i}]", "viewpoint", "a non-empty id without '/'", vid)


class ViewsWriter:
    """Writes the per-scan views HDF5 (the layout :func:`render_house` documents) atomically:
    into a temporary file beside the target (:func:`pipeline.atomic.replacing`), renamed onto
    it on a clean exit, deleted on an error, so a failure never leaves a file that looks
    complete. Used by the direct renderer and by the skybox importer
    (:mod:`pipeline.perception.skybox`), so both write the same file.

    ``attrs`` are extra root attributes (e.g. ``source``). ``rows`` is the manifest (one row per
    dataset: scan, viewpoint, dataset, key, shape, dtype)."""

    def __init__(self, h5_path: str | os.PathLike, scan: str, width: int, height: int,
                 vfov_deg: float = camera.VFOV_DEG, compression: str = "gzip",
                 compression_opts: int | None = 1, attrs: dict | None = None):
        if compression not in ("gzip", "lzf", "none"):
            raise ValueError(f"compression must be 'gzip', 'lzf' or 'none', got {compression!r}")
        self.comp = None if compression == "none" else compression
        self.opts = compression_opts if compression == "gzip" else None
        self.h5_path = Path(h5_path)
        self.scan, self.width, self.height, self.vfov_deg = scan, int(width), int(height), float(vfov_deg)
        self.attrs = dict(attrs or {})
        self._stack = None
        self.rows: list[tuple] = []
        self._f = None

    def __enter__(self) -> "ViewsWriter":
        import h5py  # noqa: PLC0415 - only the writer needs it

        # the file is closed, then renamed into place (or removed on an error) on exit; a
        # failure below unwinds both at once
        with contextlib.ExitStack() as stack:
            tmp = stack.enter_context(replacing(self.h5_path))
            # track_times=False (below) and no libver timestamps: identical input -> identical bytes.
            f = self._f = stack.enter_context(h5py.File(tmp, "w"))
            self._write_root_attrs(f)
            self._stack = stack.pop_all()
        return self

    def _write_root_attrs(self, f) -> None:
        f.attrs["scan"] = self.scan
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["width"] = self.width
        f.attrs["height"] = self.height
        f.attrs["vfov_deg"] = self.vfov_deg
        f.attrs["n_views"] = camera.N_VIEWS
        f.attrs["K"] = camera.intrinsics(self.width, self.height, self.vfov_deg)
        for k, val in camera.CONVENTIONS.items():
            f.attrs[f"convention_{k}"] = val
        f.attrs["instance_ids"] = "Obj.object_id of the hit object; 0 = floor/ceiling/walls; -1 = miss"
        for k, val in self.attrs.items():
            f.attrs[k] = val

    def add(self, viewpoint: str, views: dict, attrs: dict) -> None:
        """One viewpoint: ``views`` rgb (36,H,W,3) uint8, depth (36,H,W) float32, instance
        (36,H,W) int32; ``attrs`` x, y, z, room_id, ..."""
        want = (camera.N_VIEWS, self.height, self.width)
        g = self._f.create_group(viewpoint, track_order=False)
        for k, val in attrs.items():
            g.attrs[k] = val
        for name, dtype in (("rgb", np.uint8), ("depth", np.float32), ("instance", np.int32)):
            arr = views[name]
            if arr.shape[:3] != want or arr.dtype != dtype:
                raise ValueError(f"{name} of viewpoint {viewpoint}: expected {want} {np.dtype(dtype)}, "
                                 f"got {arr.shape} {arr.dtype}")
            g.create_dataset(name, data=arr, chunks=(1,) + arr.shape[1:], compression=self.comp,
                             compression_opts=self.opts, shuffle=self.comp is not None, track_times=False)
            self.rows.append((self.scan, viewpoint, name, f"{viewpoint}/{name}", list(arr.shape), str(arr.dtype)))

    def __exit__(self, exc_type, exc, tb) -> bool:
        stack, self._stack = self._stack, None
        return stack.__exit__(exc_type, exc, tb)

    def manifest(self) -> pd.DataFrame:
        return pd.DataFrame(self.rows, columns=["scan", "viewpoint", "dataset", "key", "shape", "dtype"])


def render_house(house: House, h5_path: str | os.PathLike, width: int = DEFAULT_WIDTH,
                 height: int = DEFAULT_HEIGHT, progress: Callable[[int, int], None] | None = None,
                 vfov_deg: float = camera.VFOV_DEG, compression: str = "gzip",
                 compression_opts: int | None = 1) -> pd.DataFrame:
    """Render every viewpoint of ``house`` into one HDF5 file at ``h5_path``.

    Layout: root attributes (scan, width, height, vfov_deg, K, conventions, format_version);
    one group per viewpoint id with datasets ``rgb`` (36,H,W,3) uint8, ``depth`` (36,H,W)
    float32, ``instance`` (36,H,W) int32, chunked one view per chunk, and attributes
    x, y, z, room_id. Written to a temporary file beside the target, then renamed onto it
    so a failure never leaves a file that looks complete. ``progress(done, total)`` is
    called after each viewpoint. Returns the manifest (one row per dataset): scan,
    viewpoint, dataset, key (HDF5 path), shape (list), dtype.
    """
    _check_ids(house)
    writer = ViewsWriter(h5_path, house.scan, width, height, vfov_deg, compression, compression_opts)
    renderer = HouseRenderer(house)
    total = len(house.viewpoints)
    with writer:
        for i, v in enumerate(house.viewpoints):
            views = renderer.render_viewpoint(v, width, height, vfov_deg)
            writer.add(v.viewpoint, views, {"x": float(v.x), "y": float(v.y), "z": float(v.z),
                                            "room_id": int(v.room_id)})
            if progress is not None:
                progress(i + 1, total)
    return writer.manifest()


def _py(v):
    """HDF5 attribute -> plain Python (lists for arrays, int/float/str for scalars)."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v.item() if isinstance(v, np.generic) else v


def read_views(h5_path: str | os.PathLike, viewpoint: str) -> dict:
    """Load one viewpoint's views: dict(rgb, depth, instance) arrays plus ``attrs`` (the
    file's camera attributes and the viewpoint's position)."""
    import h5py  # noqa: PLC0415

    h5_path = Path(h5_path)
    if not h5_path.is_file():
        raise RenderError(h5_path, None, None, "an existing rendered-views HDF5 file")
    with h5py.File(h5_path, "r") as f:
        if viewpoint not in f:
            raise RenderError(h5_path, f"viewpoint {viewpoint}", None, f"a group for this viewpoint (the file has {len(f)} viewpoints)")
        g = f[viewpoint]
        out = {}
        for name in ("rgb", "depth", "instance"):
            if name not in g:
                raise RenderError(h5_path, f"viewpoint {viewpoint}", name, "a dataset rgb/depth/instance", "missing")
            out[name] = g[name][()]
        attrs = {k: _py(v) for k, v in f.attrs.items()}
        attrs.update({k: _py(v) for k, v in g.attrs.items()})
        out["attrs"] = attrs
    return out


# -- ground-truth boxes ---------------------------------------------------------------

def gt_boxes_table(instance: np.ndarray, min_pixels: int = 1) -> pd.DataFrame:
    """Ground-truth 2-D boxes of every object in a stack of instance images.

    ``instance`` is (V, H, W) (or (H, W), treated as one view). Returns a DataFrame with
    columns view, object_id, x1, y1, x2, y2, n_pixels, one row per (view, object) with at
    least ``min_pixels`` visible pixels, sorted by view then object_id. Boxes are in pixel
    units with the [u, u+1) pixel convention: x1, y1 = min column/row, x2, y2 = max + 1
    (torchvision's xyxy). Structure (0) and misses (< 0) are skipped.
    """
    inst = np.asarray(instance)
    if inst.ndim == 2:
        inst = inst[None]
    if inst.ndim != 3 or inst.dtype.kind not in "iu":
        raise ValueError(f"instance must be an integer (V, H, W) or (H, W) array, got {inst.dtype} {inst.shape}")
    cols = ["view", "object_id", "x1", "y1", "x2", "y2", "n_pixels"]
    v_idx, rows, cols_ = np.nonzero(inst > 0)
    if v_idx.size == 0:
        return pd.DataFrame({c: np.zeros(0, dtype=np.int64) for c in cols})
    ids = inst[v_idx, rows, cols_].astype(np.int64)
    key = v_idx.astype(np.int64) * (int(ids.max()) + 1) + ids
    order = np.argsort(key, kind="stable")
    key, rows, cols_ = key[order], rows[order], cols_[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    n = np.diff(np.r_[starts, key.size])
    ukey = key[starts]
    df = pd.DataFrame({
        "view": ukey // (int(ids.max()) + 1),
        "object_id": ukey % (int(ids.max()) + 1),
        "x1": np.minimum.reduceat(cols_, starts),
        "y1": np.minimum.reduceat(rows, starts),
        "x2": np.maximum.reduceat(cols_, starts) + 1,
        "y2": np.maximum.reduceat(rows, starts) + 1,
        "n_pixels": n,
    }).astype(np.int64)
    return df[df["n_pixels"] >= min_pixels].reset_index(drop=True)


def gt_boxes_from_instance(instance_view: np.ndarray, min_pixels: int = 1) -> list[tuple[int, int, int, int, int, int]]:
    """Boxes of one (H, W) instance image: list of (object_id, x1, y1, x2, y2, n_pixels),
    sorted by object_id; see :func:`gt_boxes_table` for the conventions."""
    inst = np.asarray(instance_view)
    if inst.ndim != 2:
        raise ValueError(f"instance_view must be (H, W), got shape {inst.shape}")
    df = gt_boxes_table(inst, min_pixels)
    return [tuple(int(x) for x in r) for r in df[["object_id", "x1", "y1", "x2", "y2", "n_pixels"]].to_numpy()]

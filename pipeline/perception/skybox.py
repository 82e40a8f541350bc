"""The 36 R2R views of a panorama from Matterport3D skybox files, without MatterSim.

Input (a user's Matterport3D download, ``<skybox_dir>/<scan>/matterport_skybox_images/``):

- ``<pano>_skybox<k>_sami.jpg``, k = 0..5: the six cube faces (1024 x 1024 in the release), or
  ``<pano>_skybox_small.jpg``: the six faces side by side in face order (3072 x 512, what MatterSim
  loads); when both are there the six full-size faces are used (``rgb="auto"``);
- ``<pano>_skybox_depth_small.png``: six depth faces side by side (3072 x 512), single-channel
  uint16, Euclidean range from the camera centre in 0.25 mm (0 = no reading), made by
  MatterSim's ``depth_to_skybox.py``; Matterport ships none, so depth is optional
  (``require_depth=False`` writes depth 0 = no reading);
- ``<scan>_connectivity.json`` ``pose``: the row-major 4x4 skybox-frame-to-world transform.

Geometry (``docs`` in shared/docs/matterport-formats.md, sections 1-4): the *pose frame* is a
camera frame (x right, y down, z forward) looking at the centre of face 3; face k's pixel
(column c, row r) of N x N looks along ``FACE_AXES[k] @ (u, v, 1)`` with u = 2(c+0.5)/N - 1,
v = 2(r+0.5)/N - 1. A view ray is built in the world frame (heading clockwise from +y,
:mod:`pipeline.perception.camera`), taken to the pose frame by ``q = R.T @ d``, and looked up in
the face of q's major axis: RGB bilinear with the coordinates clamped to the face (GL
CLAMP_TO_EDGE); depth in metres of z-depth, bilinear in inverse face z-depth where the 2x2
texels are one surface (inverse depths within ``DEPTH_BLEND_REL``), nearest across depth edges
and misses (the texel's range x cos(angle to the optical axis)). Inverse face z-depth is affine
in the face coordinates on a plane, so flat surfaces come out exact; the nearest texel alone
gives each pixel the range of a ray up to half a texel off its own, a staircase whose second
differences LiftBoxes reads as creases (docs/DECISIONS.md "Skybox depth sampling").

Two backends give the same images (RGB within 1 grey level from rounding, depth equal to
float32 rounding except at exact texel boundaries):

- ``torch``: per-resolution camera rays, one 3x3 matrix per view (``R.T @ view_rotation``), face
  selection on the whole (36, H, W) ray block and ONE batched ``grid_sample`` over all 36 views
  (RGB) plus a gather (depth); runs on CPU or CUDA (``device``);
- ``numba``: the same arithmetic fused into one parallel CPU loop over the pixels, which
  touches each output pixel once instead of ~30 whole-array passes (3x faster than the torch
  path on a CPU in bench/bench_skybox.py). ``backend="auto"`` picks numba on CPU, torch on CUDA.
"""
from __future__ import annotations

import functools
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from pipeline.errors import InputError
from pipeline.perception import camera

SKYBOX_SUBDIR = "matterport_skybox_images"
FACE_FILE = "{pano}_skybox{k}_sami.jpg"
SMALL_FILE = "{pano}_skybox_small.jpg"
DEPTH_FILE = "{pano}_skybox_depth_small.png"
N_FACES = 6
DEPTH_UNITS_PER_M = 4000.0  # 0.25 mm per unit
DEPTH_BLEND_REL = 0.05  # 2x2 depth texels whose inverse depths spread more: a depth edge, nearest there
DEFAULT_WIDTH, DEFAULT_HEIGHT = 640, 480

# FACE_AXES[k] = columns (u direction, v direction, face centre) in the pose frame, so that
# face k's pixel (u, v) looks along FACE_AXES[k] @ (u, v, 1). Each is a rotation (det +1).
FACE_AXES = np.array([
    [[-1, 0, 0], [0, 0, -1], [0, -1, 0]],  # 0: up        ray (-u, -1, -v)
    [[-1, 0, 0], [0, 1, 0], [0, 0, -1]],   # 1: back      ray (-u,  v, -1)
    [[0, 0, -1], [0, 1, 0], [1, 0, 0]],    # 2: left      ray (-1,  v,  u)
    [[1, 0, 0], [0, 1, 0], [0, 0, 1]],     # 3: front     ray ( u,  v,  1)
    [[0, 0, 1], [0, 1, 0], [-1, 0, 0]],    # 4: right     ray ( 1,  v, -u)
    [[-1, 0, 0], [0, 0, 1], [0, 1, 0]],    # 5: down      ray (-u,  1,  v)
], dtype=np.float64)


class SkyboxError(InputError):
    """A skybox file that is missing or not what Matterport3D / MatterSim write."""


# ----------------------------------------------------------------------------- geometry

@functools.lru_cache(maxsize=8)
def face_rays(n: int) -> np.ndarray:
    """(6, n, n, 3) pose-frame rays through the pixel centres of the six faces (unnormalised:
    their face-frame z is 1, so a ray parameter along them is the face's z-depth). Cached per
    size; read-only."""
    t = (np.arange(n) + 0.5) * (2.0 / n) - 1.0
    u, v = np.meshgrid(t, t)  # (row, column): u varies along columns
    uv1 = np.stack([u, v, np.ones_like(u)], axis=-1).reshape(-1, 3)
    rays = np.stack([uv1 @ A.T for A in FACE_AXES]).reshape(N_FACES, n, n, 3)
    rays.setflags(write=False)
    return rays


@functools.lru_cache(maxsize=8)
def face_ray_lengths(n: int) -> np.ndarray:
    """(6, n, n) |face_rays(n)|: range = face z-depth x this. Cached per size; read-only."""
    lengths = np.linalg.norm(face_rays(n), axis=-1)
    lengths.setflags(write=False)
    return lengths


@functools.lru_cache(maxsize=8)
def _face_length_strip(n: int) -> np.ndarray:
    """(n, 6n) float64 |face ray| of every texel of a strip of n px faces. Read-only."""
    strip = np.concatenate(list(face_ray_lengths(n)), axis=1)
    strip.setflags(write=False)
    return strip


def inverse_depth_strip(depth_strip: np.ndarray) -> np.ndarray:
    """(n, 6n) float32 inverse face z-depth (|face ray| / range, per 0.25 mm unit; 0 = no
    reading) of a uint16 range strip: the quantity that is affine across a plane."""
    dep = np.asarray(depth_strip)
    L = _face_length_strip(dep.shape[0])
    out = np.zeros(dep.shape, np.float32)
    np.divide(L, dep, out=out, where=dep > 0, casting="unsafe")
    return out


def lookup(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(face, u, v) of pose-frame rays q (..., 3): the face of the major axis and the face
    coordinates in [-1, 1] (reference implementation in numpy; the backends inline it)."""
    q = np.asarray(q, dtype=np.float64)
    best = np.abs(q).argmax(-1)
    sign = np.take_along_axis(q, best[..., None], -1)[..., 0] > 0
    face = np.array([[2, 4], [0, 5], [1, 3]])[best, sign.astype(int)]
    p = np.einsum("...ji,...j->...i", FACE_AXES[face], q)  # A^T q = t (u, v, 1)
    return face, p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]


def view_pose_matrices(rotation: np.ndarray) -> np.ndarray:
    """(36, 3, 3): camera-frame ray -> pose-frame ray, ``R.T @ view_rotation`` per view."""
    R = np.asarray(rotation, dtype=np.float64)
    return np.einsum("ji,vjk->vik", R, camera.view_rotations())


# ----------------------------------------------------------------------------- files

def scan_skybox_dir(skybox_dir, scan: str) -> Path:
    return Path(skybox_dir) / scan / SKYBOX_SUBDIR


def skybox_paths(skybox_dir, scan: str, pano: str) -> dict:
    """The file names Matterport3D (faces) and MatterSim (small strip, depth) use."""
    d = scan_skybox_dir(skybox_dir, scan)
    return {"faces": [d / FACE_FILE.format(pano=pano, k=k) for k in range(N_FACES)],
            "small": d / SMALL_FILE.format(pano=pano), "depth": d / DEPTH_FILE.format(pano=pano)}


@dataclass
class Skybox:
    """One panorama: ``rgb`` (N, 6N, 3) uint8, the faces side by side in face order;
    ``depth`` (Nd, 6Nd) uint16 range in 0.25 mm, or None; ``files`` it was read from."""

    rgb: np.ndarray
    depth: np.ndarray | None
    files: tuple[str, ...] = ()

    @property
    def face_size(self) -> int:
        return int(self.rgb.shape[0])


def _open_image(path: Path, record: str):
    from PIL import Image  # noqa: PLC0415

    try:
        im = Image.open(path)
        im.load()
    except FileNotFoundError:
        raise SkyboxError(path, record, None, "an existing skybox image", "missing") from None
    except OSError as e:
        raise SkyboxError(path, record, None, "a readable image", str(e)) from None
    return im


def _read_rgb(path: Path, record: str) -> np.ndarray:
    im = _open_image(path, record)
    if im.mode != "RGB":
        raise SkyboxError(path, record, "mode", "a 3-channel RGB JPEG", im.mode)
    return np.asarray(im, dtype=np.uint8)


def read_depth_strip(path: Path, record: str = "") -> np.ndarray:
    """(N, 6N) uint16 range strip; SkyboxError for another dtype, channel count or width."""
    im = _open_image(path, record)
    # PIL opens a 16-bit greyscale PNG as 'I;16' (or 'I' on some builds): anything else is
    # 8-bit or colour, i.e. not MatterSim's 0.25 mm range.
    if im.mode not in ("I;16", "I;16B", "I;16L", "I"):
        raise SkyboxError(path, record, "mode", "a single-channel 16-bit PNG (uint16 range in 0.25 mm)", im.mode)
    a = np.asarray(im)
    if a.dtype != np.uint16:
        if a.dtype.kind in "iu" and a.size and (a.min() < 0 or a.max() > 65535):
            raise SkyboxError(path, record, "dtype", "uint16 values", f"{a.dtype} in [{a.min()}, {a.max()}]")
        a = a.astype(np.uint16)
    h, w = a.shape
    if w != N_FACES * h:
        raise SkyboxError(path, record, "size", f"six square faces side by side: width = 6 x height "
                          f"(3072 x 512 for MatterSim)", f"{w} x {h}")
    return a


def read_skybox(skybox_dir, scan: str, pano: str, rgb: str = "auto", depth: bool = True,
                face_size: int | None = None) -> Skybox:
    """Read one panorama's skybox files (see the module docstring for the layout).

    ``rgb``: ``faces`` (the six ``_sami`` faces), ``small`` (the strip) or ``auto`` (faces when
    any is there, else the strip). ``depth``: also read the depth strip (SkyboxError when it is
    missing). ``face_size``: the RGB face size every file must have (None: any square size, the
    same for all six). Raises SkyboxError naming the file for a missing face, a face of another
    size or mode, a strip whose width is not 6 x its height, a depth strip that is not uint16.
    """
    if rgb not in ("auto", "faces", "small"):
        raise ValueError(f"rgb must be 'auto', 'faces' or 'small', got {rgb!r}")
    p = skybox_paths(skybox_dir, scan, pano)
    record = f"{scan}/{pano}"
    have_faces = [f.is_file() for f in p["faces"]]
    use = rgb
    if rgb == "auto":
        if any(have_faces):
            use = "faces"
        elif p["small"].is_file():
            use = "small"
        else:
            raise SkyboxError(scan_skybox_dir(skybox_dir, scan), record, None,
                              f"skybox images of viewpoint {pano}: {FACE_FILE.format(pano=pano, k='<0..5>')} "
                              f"or {SMALL_FILE.format(pano=pano)}", "none")
    files: list[Path] = []
    if use == "faces":
        faces = []
        for k, f in enumerate(p["faces"]):
            if not have_faces[k]:
                raise SkyboxError(f, record, None, f"skybox face {k} of 6", "missing")
            a = _read_rgb(f, record)
            want = face_size or (faces[0].shape[0] if faces else a.shape[0])
            if a.shape[:2] != (want, want):
                what = f"{want} x {want} (the size of face 0)" if faces and not face_size else f"{want} x {want}"
                raise SkyboxError(f, record, "size", f"a square face of {what}", f"{a.shape[1]} x {a.shape[0]}")
            faces.append(a)
            files.append(f)
        strip = np.concatenate(faces, axis=1)
    else:
        f = p["small"]
        if not f.is_file():
            raise SkyboxError(f, record, None, "the skybox strip (six faces side by side)", "missing")
        strip = _read_rgb(f, record)
        h, w = strip.shape[:2]
        if w != N_FACES * h or (face_size and h != face_size):
            want = f"{N_FACES * face_size} x {face_size}" if face_size else "width = 6 x height (3072 x 512)"
            raise SkyboxError(f, record, "size", f"six square faces side by side: {want}", f"{w} x {h}")
        files.append(f)
    d = None
    if depth:
        if not p["depth"].is_file():
            raise SkyboxError(p["depth"], record, None, "the depth skybox (MatterSim's depth_to_skybox.py output)",
                              "missing")
        d = read_depth_strip(p["depth"], record)
        files.append(p["depth"])
    return Skybox(np.ascontiguousarray(strip), d, tuple(str(f) for f in files))


def load_poses(conn_file) -> dict[str, np.ndarray]:
    """``image_id`` -> (4, 4) pose of the *included* viewpoints of a connectivity file
    (Matterport3D simulator format), each checked to be a rigid transform."""
    conn_file = Path(conn_file)
    try:
        recs = json.loads(conn_file.read_bytes())
    except FileNotFoundError:
        raise InputError(conn_file, None, None, "a connectivity graph file", "missing") from None
    except json.JSONDecodeError as e:
        raise InputError(conn_file, f"line {e.lineno} column {e.colno}", None, "valid JSON", e.msg) from None
    if not isinstance(recs, list):
        raise InputError(conn_file, None, None, "a JSON list of viewpoint records", type(recs).__name__)
    out = {}
    for i, r in enumerate(recs):
        rid = r.get("image_id", f"#{i}") if isinstance(r, dict) else f"#{i}"
        if not isinstance(r, dict) or not isinstance(r.get("image_id"), str):
            raise InputError(conn_file, rid, "image_id", "a record with a string image_id", r)
        if not r.get("included", True):
            continue
        try:
            m = np.asarray(r.get("pose"), dtype=np.float64).reshape(4, 4)
        except (TypeError, ValueError):
            raise InputError(conn_file, rid, "pose", "16 numbers (4x4 row-major)", r.get("pose")) from None
        rot = m[:3, :3]
        if (not np.isfinite(m).all() or np.abs(rot @ rot.T - np.eye(3)).max() > 1e-3
                or np.linalg.det(rot) < 0 or np.abs(m[3] - [0, 0, 0, 1]).max() > 1e-3):
            raise InputError(conn_file, rid, "pose", "a rigid transform (orthonormal rotation, det +1, last row "
                             "0 0 0 1)", r["pose"])
        out[r["image_id"]] = m
    return out


# ----------------------------------------------------------------------------- rendering

def _numba_kernel():
    """Compile (once per process, cached on disk where possible) the fused CPU kernel."""
    global _KERNEL
    if _KERNEL is not None:
        return _KERNEL
    import numba  # noqa: PLC0415

    # numba tries TBB first and warns when the installed one is too old; OpenMP or its own
    # work queue run this loop as well
    if numba.config.THREADING_LAYER == "default":
        numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]

    def kernel(M, x, y, tex, dep_strip, inv_strip, zf, rgb_out, depth_out, with_depth, blend):
        # float32 throughout (mixing in Python ints and floats makes numba promote to float64).
        # ``tex`` is the RGB strip as float32: a quarter faster than converting four uint8 texels
        # per channel at every pixel, with the same bits out
        V, H, W = rgb_out.shape[0], y.shape[0], x.shape[0]
        N = tex.shape[0]
        Nd = dep_strip.shape[0]
        fN, fNd, nm1 = np.float32(N), np.float32(Nd), np.float32(N - 1)
        half, zero, one = np.float32(0.5), np.float32(0.0), np.float32(1.0)
        per_m = np.float32(1.0 / DEPTH_UNITS_PER_M)
        for vr in numba.prange(V * H):
            v = vr // H
            r = vr - v * H
            yy = y[r]
            b0 = yy * M[v, 0, 1] + M[v, 0, 2]
            b1 = yy * M[v, 1, 1] + M[v, 1, 2]
            b2 = yy * M[v, 2, 1] + M[v, 2, 2]
            m00, m10, m20 = M[v, 0, 0], M[v, 1, 0], M[v, 2, 0]
            orow, drow, zrow = rgb_out[v, r], depth_out[v, r], zf[r]
            for c in range(W):
                xx = x[c]
                qx = xx * m00 + b0
                qy = xx * m10 + b1
                qz = xx * m20 + b2
                ax, ay, az = abs(qx), abs(qy), abs(qz)
                # major axis -> face, (nu, nv) = t * (u, v) with t = |q_major| (FACE_AXES inverted)
                if ax >= ay and ax >= az:
                    t = ax
                    if qx > 0:
                        face, nu = 4, -qz
                    else:
                        face, nu = 2, qz
                    nv = qy
                elif ay >= az:
                    t = ay
                    nu = -qx
                    if qy > 0:
                        face, nv = 5, qz
                    else:
                        face, nv = 0, -qz
                else:
                    t = az
                    nv = qy
                    if qz > 0:
                        face, nu = 3, qx
                    else:
                        face, nu = 1, -qx
                inv = half / t
                su = nu * inv + half  # texture coordinates in [0, 1]
                sv = nv * inv + half
                fu = min(max(su * fN - half, zero), nm1)  # texel-centre coordinates, clamped to the face
                fv = min(max(sv * fN - half, zero), nm1)
                i0 = np.int32(fu)
                j0 = np.int32(fv)
                i1 = min(i0 + 1, N - 1)
                j1 = min(j0 + 1, N - 1)
                wu = fu - np.float32(i0)
                wv = fv - np.float32(j0)
                w00 = (one - wu) * (one - wv)
                w01 = wu * (one - wv)
                w10 = (one - wu) * wv
                w11 = wu * wv
                o = face * N
                t00, t01, t10, t11 = tex[j0, o + i0], tex[j0, o + i1], tex[j1, o + i0], tex[j1, o + i1]
                for ch in range(3):
                    p = w00 * t00[ch] + w01 * t01[ch] + w10 * t10[ch] + w11 * t11[ch]
                    orow[c, ch] = np.uint8(p + half)
                if with_depth:
                    # bilinear in inverse face z-depth over the 2x2 texels around the ray,
                    # extrapolated over a face's outer half texel (exact on planes up to the
                    # border). The camera z-depth is then 1 / (t * inverse face z-depth): the
                    # point lambda * q has face z-depth lambda * t, and lambda is the z-depth of
                    # the camera ray (x, y, 1)
                    gu = su * fNd - half
                    gv = sv * fNd - half
                    k0 = min(max(np.int32(np.floor(gu)), 0), Nd - 2)
                    l0 = min(max(np.int32(np.floor(gv)), 0), Nd - 2)
                    od = face * Nd + k0
                    s00, s01 = inv_strip[l0, od], inv_strip[l0, od + 1]
                    s10, s11 = inv_strip[l0 + 1, od], inv_strip[l0 + 1, od + 1]
                    slo = min(min(s00, s01), min(s10, s11))
                    shi = max(max(s00, s01), max(s10, s11))
                    if slo > zero and shi <= slo * blend:
                        au = gu - np.float32(k0)
                        av = gv - np.float32(l0)
                        iz = (one - av) * ((one - au) * s00 + au * s01) + av * ((one - au) * s10 + au * s11)
                        drow[c] = per_m / (t * iz)
                    else:  # a depth edge or a miss: the nearest texel, never a blend of two surfaces
                        di = min(np.int32(su * fNd), Nd - 1)
                        dj = min(np.int32(sv * fNd), Nd - 1)
                        drow[c] = np.float32(dep_strip[dj, face * Nd + di]) * zrow[c]

    try:
        _KERNEL = numba.njit(parallel=True, cache=True)(kernel)
    except RuntimeError:  # no writable cache location
        _KERNEL = numba.njit(parallel=True)(kernel)
    return _KERNEL


_KERNEL = None


class SkyboxRenderer:
    """Render the 36 R2R views of panoramas from their skyboxes at one resolution.

    ``render(skybox, rotation)`` -> dict(rgb=(36, H, W, 3) uint8, depth=(36, H, W) float32
    z-depth in metres, 0 = no reading). ``rotation`` is the pose's 3x3 (skybox frame -> world).
    Camera rays are computed once per renderer (per resolution). ``threads``: CPU threads of
    the numba loop (None: numba's default, all cores); the torch backend uses torch's setting.
    """

    def __init__(self, width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT,
                 vfov_deg: float = camera.VFOV_DEG, device: str = "cpu", backend: str = "auto",
                 threads: int | None = None):
        if backend not in ("auto", "torch", "numba"):
            raise ValueError(f"backend must be 'auto', 'torch' or 'numba', got {backend!r}")
        self.width, self.height, self.vfov_deg = int(width), int(height), float(vfov_deg)
        K = camera.intrinsics(self.width, self.height, self.vfov_deg)
        self.K = K
        self.device = str(device)
        if backend == "auto":
            backend = "numba" if self.device == "cpu" else "torch"
        if backend == "numba" and self.device != "cpu":
            raise ValueError(f"the numba backend runs on the CPU, not on {self.device!r}")
        self.backend = backend
        self.threads = threads
        self._tex = None  # float32 RGB strip of the numba backend, reused between viewpoints
        # per-resolution rays: camera-frame x of each column and y of each row (z = 1), and the
        # range -> z-depth factor 1 / |(x, y, 1)| (with the 0.25 mm unit folded in)
        self._x = ((np.arange(self.width) + 0.5 - K[0, 2]) / K[0, 0]).astype(np.float32)
        self._y = ((np.arange(self.height) + 0.5 - K[1, 2]) / K[1, 1]).astype(np.float32)
        self._zf = (1.0 / np.sqrt(self._x[None, :] ** 2 + self._y[:, None] ** 2 + 1.0)
                    / DEPTH_UNITS_PER_M).astype(np.float32)
        if backend == "torch":
            import torch  # noqa: PLC0415

            dev = torch.device(self.device)
            self._tx = torch.from_numpy(self._x).to(dev)
            self._ty = torch.from_numpy(self._y).to(dev)
            self._tzf = torch.from_numpy(self._zf).to(dev)
        else:
            _numba_kernel()

    def render(self, skybox: Skybox, rotation: np.ndarray, out: dict | None = None) -> dict:
        """``out``: arrays of an earlier call to write into (numba backend), which saves the
        page faults of 77 MB of fresh output per 640x480 viewpoint; None = new arrays."""
        rgb_strip = np.asarray(skybox.rgb)
        if rgb_strip.ndim != 3 or rgb_strip.shape[1] != N_FACES * rgb_strip.shape[0] or rgb_strip.shape[2] != 3:
            raise ValueError(f"skybox rgb must be (N, 6N, 3), got {rgb_strip.shape}")
        M = view_pose_matrices(rotation).astype(np.float32)
        if self.backend == "numba":
            return self._render_numba(rgb_strip, skybox.depth, M, out)
        return self._render_torch(rgb_strip, skybox.depth, M)

    def _render_numba(self, rgb_strip, dep, M, out) -> dict:
        V, H, W = camera.N_VIEWS, self.height, self.width
        with_depth = dep is not None
        if out is not None and out["rgb"].shape == (V, H, W, 3) and out["depth"].shape == (V, H, W):
            rgb, depth = out["rgb"], out["depth"]
            if not with_depth:
                depth[...] = 0
        else:
            rgb = np.empty((V, H, W, 3), np.uint8)
            depth = np.empty((V, H, W), np.float32) if with_depth else np.zeros((V, H, W), np.float32)
        dstrip = np.ascontiguousarray(dep) if with_depth else np.zeros((2, 12), np.uint16)
        inv = inverse_depth_strip(dstrip)
        if self.threads:
            import numba  # noqa: PLC0415

            numba.set_num_threads(max(1, min(int(self.threads), numba.config.NUMBA_NUM_THREADS)))
        # the float32 texture goes into a buffer kept between calls rather than a fresh 75 MB
        # array per 1024 px viewpoint (allocation and first-touch page faults every call)
        if self._tex is None or self._tex.shape != rgb_strip.shape:
            self._tex = np.empty(rgb_strip.shape, np.float32)
        np.copyto(self._tex, rgb_strip, casting="unsafe")
        _numba_kernel()(M, self._x, self._y, self._tex, dstrip, inv, self._zf, rgb, depth, with_depth,
                        np.float32(1.0 + DEPTH_BLEND_REL))
        return {"rgb": rgb, "depth": depth}

    def _render_torch(self, rgb_strip, dep, M) -> dict:
        import torch  # noqa: PLC0415
        import torch.nn.functional as F  # noqa: PLC0415

        dev = torch.device(self.device)
        V, H, W = camera.N_VIEWS, self.height, self.width
        with torch.inference_mode():
            Mt = torch.from_numpy(M).to(dev)
            x, y = self._tx, self._ty
            # q = x * M[:, :, 0] + y * M[:, :, 1] + M[:, :, 2]: (36, H, W) per component
            q = [x[None, None, :] * Mt[:, i, 0, None, None] + (y[None, :, None] * Mt[:, i, 1, None, None]
                                                                 + Mt[:, i, 2, None, None]) for i in range(3)]
            qx, qy, qz = q
            ax, ay, az = qx.abs(), qy.abs(), qz.abs()
            isx = (ax >= ay) & (ax >= az)
            isy = ~isx & (ay >= az)
            posx, posy, posz = qx > 0, qy > 0, qz > 0
            t = torch.where(isx, ax, torch.where(isy, ay, az))
            nu = torch.where(isx, torch.where(posx, -qz, qz), torch.where(isy, -qx, torch.where(posz, qx, -qx)))
            nv = torch.where(isy, torch.where(posy, qz, -qz), qy)
            face = torch.where(isx, torch.where(posx, 4, 2), torch.where(isy, torch.where(posy, 5, 0),
                                                                         torch.where(posz, 3, 1)))
            half = 0.5 / t
            su = nu * half + 0.5
            sv = nv * half + 0.5
            del q, qx, qy, qz, ax, ay, az, isx, isy, nu, nv, half
            N = rgb_strip.shape[0]
            fu = (su * N - 0.5).clamp_(0, N - 1)
            fv = (sv * N - 0.5).clamp_(0, N - 1)
            # align_corners=True: -1 / +1 are the centres of the first / last texel of the strip
            grid = torch.stack([(face * N + fu) * (2.0 / (N_FACES * N - 1)) - 1.0,
                                fv * (2.0 / (N - 1)) - 1.0], dim=-1).view(1, V * H, W, 2)
            del fu, fv
            src = torch.from_numpy(rgb_strip).to(dev).permute(2, 0, 1)[None].float()
            out = F.grid_sample(src, grid, mode="bilinear", padding_mode="border", align_corners=True)
            rgb = (out[0].view(3, V, H, W).permute(1, 2, 3, 0) + 0.5).clamp_(0, 255).to(torch.uint8)
            if dep is not None:
                # the numba kernel's rule: bilinear in inverse face z-depth within a surface,
                # nearest texel across depth edges and misses
                Nd = dep.shape[0]
                di = (su * Nd).long().clamp_(0, Nd - 1)
                dj = (sv * Nd).long().clamp_(0, Nd - 1)
                dflat = torch.from_numpy(np.ascontiguousarray(dep).astype(np.int32)).to(dev).view(-1)
                nearest = dflat[dj * (N_FACES * Nd) + face * Nd + di].float() * self._tzf
                del di, dj
                inv = torch.from_numpy(inverse_depth_strip(dep)).to(dev).view(-1)
                gu, gv = su * Nd - 0.5, sv * Nd - 0.5
                k0 = gu.floor().clamp_(0, Nd - 2)
                l0 = gv.floor().clamp_(0, Nd - 2)
                base = l0.long() * (N_FACES * Nd) + face * Nd + k0.long()
                s00, s01 = inv[base], inv[base + 1]
                s10, s11 = inv[base + N_FACES * Nd], inv[base + N_FACES * Nd + 1]
                au, av = gu - k0, gv - l0
                iz = (1 - av) * ((1 - au) * s00 + au * s01) + av * ((1 - au) * s10 + au * s11)
                slo = torch.minimum(torch.minimum(s00, s01), torch.minimum(s10, s11))
                shi = torch.maximum(torch.maximum(s00, s01), torch.maximum(s10, s11))
                one_surface = (slo > 0) & (shi <= slo * (1.0 + DEPTH_BLEND_REL))
                depth = torch.where(one_surface, (1.0 / DEPTH_UNITS_PER_M) / (t * iz.clamp(min=1e-30)), nearest)
            else:
                depth = torch.zeros((V, H, W), dtype=torch.float32, device=dev)
            return {"rgb": rgb.cpu().numpy(), "depth": depth.cpu().numpy()}


# ----------------------------------------------------------------------------- a scan

def check_scan_files(skybox_dir, scan: str, panos: Iterable[str], rgb: str = "auto",
                     require_depth: bool = True) -> tuple[list[str], list[str]]:
    """(panos with skybox images, panos with none), checking by file name only. A pano with
    *some* but not all six faces (``rgb`` faces/auto, no strip) or without its depth strip
    (``require_depth``) raises SkyboxError naming the first missing file: that is a broken
    download, not an absent viewpoint."""
    have, none = [], []
    for pano in panos:
        p = skybox_paths(skybox_dir, scan, pano)
        faces = [f.is_file() for f in p["faces"]]
        small = p["small"].is_file()
        if rgb == "small":
            present = small
        elif rgb == "faces":
            present = any(faces)
        else:
            present = any(faces) or small
        if not present and not p["depth"].is_file():
            none.append(pano)
            continue
        if rgb != "small" and any(faces) and not all(faces):
            k = faces.index(False)
            raise SkyboxError(p["faces"][k], f"{scan}/{pano}", None, f"skybox face {k} of 6", "missing")
        if not present:
            want = p["small"] if rgb == "small" else p["faces"][0]
            raise SkyboxError(want, f"{scan}/{pano}", None, "the skybox images beside its depth strip", "missing")
        if require_depth and not p["depth"].is_file():
            raise SkyboxError(p["depth"], f"{scan}/{pano}", None,
                              "the depth skybox (MatterSim's depth_to_skybox.py output)", "missing")
        have.append(pano)
    return have, none


def render_scan(skybox_dir, scan: str, poses: dict[str, np.ndarray], h5_path, width: int = DEFAULT_WIDTH,
                height: int = DEFAULT_HEIGHT, vfov_deg: float = camera.VFOV_DEG, device: str = "cpu",
                backend: str = "auto", rgb: str = "auto", require_depth: bool = True, missing: str = "error",
                instance: Callable[[str], np.ndarray] | None = None, attrs: dict | None = None,
                viewpoint_attrs: dict[str, dict] | None = None, threads: int | None = None,
                progress: Callable[[int, int], None] | None = None, compression: str = "gzip") -> tuple:
    """Render the 36 views of every viewpoint of ``poses`` (image_id -> 4x4, the connectivity
    file's included viewpoints) from its skybox into the views HDF5 the direct renderer writes
    (:class:`pipeline.world.render.ViewsWriter`), so every downstream stage reads it unchanged.

    ``missing``: ``error`` (SkyboxError naming the viewpoint's skybox folder) or ``skip``
    (the viewpoint is left out of the file and counted in the stats). ``instance(pano)`` gives
    the (36, H, W) int32 instance ids where a ground truth exists (the embedded world); else
    -1 (unknown) everywhere; ``viewpoint_attrs[pano]`` are stored with the viewpoint (room_id is
    -1 unless given there). Every file is checked by name before anything is rendered, and the
    HDF5 is written to a temporary file that replaces ``h5_path`` only when every viewpoint is
    done: an error leaves nothing. Returns (manifest DataFrame, stats dict: viewpoints,
    rendered, skipped (ids), no_depth, seconds).
    """
    import time  # noqa: PLC0415

    from pipeline.world.render import ViewsWriter  # noqa: PLC0415

    if missing not in ("error", "skip"):
        raise ValueError(f"missing must be 'error' or 'skip', got {missing!r}")
    t0 = time.perf_counter()
    panos = sorted(poses)
    have, none = check_scan_files(skybox_dir, scan, panos, rgb, require_depth)
    if none and missing == "error":
        raise SkyboxError(scan_skybox_dir(skybox_dir, scan), f"{scan}/{none[0]}", None,
                          f"skybox files of viewpoint {none[0]} ({len(none)} of {len(panos)} viewpoints have none; "
                          "missing = skip leaves them out)", "none")
    renderer = SkyboxRenderer(width, height, vfov_deg, device=device, backend=backend, threads=threads)
    no_depth = 0
    shape = (camera.N_VIEWS, int(height), int(width))
    file_attrs = {"source": "skybox", "skybox_dir": str(skybox_dir),
                  "depth_source": "MatterSim depth skybox: range x cos(ray angle) -> z-depth, nearest"}
    if instance is None:
        file_attrs["instance_ids"] = "no ground truth: -1 everywhere"
    file_attrs.update(attrs or {})
    writer = ViewsWriter(h5_path, scan, width, height, vfov_deg, compression, attrs=file_attrs)
    buf = None
    with writer:
        for i, pano in enumerate(have):
            want_depth = require_depth or skybox_paths(skybox_dir, scan, pano)["depth"].is_file()
            sky = read_skybox(skybox_dir, scan, pano, rgb=rgb, depth=want_depth)
            no_depth += sky.depth is None
            pose = np.asarray(poses[pano], dtype=np.float64)
            # the writer copies into the file: one set of output arrays serves every viewpoint
            views = buf = renderer.render(sky, pose[:3, :3], out=buf)
            inst = instance(pano) if instance is not None else np.full(shape, -1, np.int32)
            views["instance"] = np.asarray(inst, dtype=np.int32)
            vattrs = {"x": float(pose[0, 3]), "y": float(pose[1, 3]), "z": float(pose[2, 3]), "room_id": -1,
                      "has_depth": sky.depth is not None}
            vattrs.update((viewpoint_attrs or {}).get(pano, {}))
            writer.add(pano, views, vattrs)
            if progress is not None:
                progress(i + 1, len(have))
    stats = {"viewpoints": len(panos), "rendered": len(have), "skipped": none, "no_depth": int(no_depth),
             "seconds": round(time.perf_counter() - t0, 3), "backend": renderer.backend, "device": renderer.device}
    return writer.manifest(), stats


def depth_edges(depth: np.ndarray, rel: float = 0.05) -> np.ndarray:
    """(V, H, W) bool: pixels whose 3x3 neighbourhood spans more than ``rel`` x their depth (or
    touches a miss): where a one-pixel shift changes the depth a lot, so resampled and
    direct depth may differ by a whole surface."""
    z = np.asarray(depth, dtype=np.float32)
    p = np.pad(z, ((0, 0), (1, 1), (1, 1)), mode="edge")
    h, w = z.shape[-2:]
    win = np.stack([p[:, 1 + a:1 + a + h, 1 + b:1 + b + w] for a in (-1, 0, 1) for b in (-1, 0, 1)])
    lo, hi = win.min(0), win.max(0)
    return (hi - lo > rel * z) | (lo <= 0)


def compare_views(test: dict, ref: dict, edge_rel: float = 0.05) -> dict:
    """How close views ``test`` are to ``ref`` (dicts with rgb (V,H,W,3) and depth (V,H,W)):
    ``psnr`` in dB over all RGB values, ``depth_rel_median`` / ``depth_rel_p90`` = relative
    z-depth error |test - ref| / ref over the pixels away from depth edges (:func:`depth_edges`)
    where both have a reading, and ``depth_pixels`` = the share of pixels that counted."""
    a = np.asarray(test["rgb"], dtype=np.float64)
    b = np.asarray(ref["rgb"], dtype=np.float64)
    mse = float(((a - b) ** 2).mean())
    psnr = float("inf") if mse == 0 else 10.0 * np.log10(255.0 ** 2 / mse)
    zt, zr = np.asarray(test["depth"], np.float64), np.asarray(ref["depth"], np.float64)
    m = ~depth_edges(zr, edge_rel) & (zt > 0) & (zr > 0)
    rel = np.abs(zt[m] - zr[m]) / zr[m]
    return {"psnr": psnr, "depth_rel_median": float(np.median(rel)) if rel.size else float("nan"),
            "depth_rel_p90": float(np.quantile(rel, 0.9)) if rel.size else float("nan"),
            "depth_pixels": float(m.mean())}

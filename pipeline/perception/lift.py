"""LiftBoxes: detected 2-D boxes + depth -> 3-D position, distance, extent and size.

**Back-projection.** The pixels a box is measured from are back-projected with the view's
pinhole intrinsics (VFOV 60 at the view's resolution) by open3d
(``PointCloud.create_from_depth_image``, one call per viewpoint); a numpy back-projection
(depth x cached ray directions) gives the same points to float32 rounding and is the
benchmark twin (``backend``). Points are rotated into the **agent's egocentric frame** at
the viewpoint: x right, y forward, z up, levelled, with y along the panorama's heading 0,
origin at the camera. That frame is shared by the 36 views of a viewpoint (they have one
optical centre), so boxes of different views are comparable; on Matterport data it is
world-axis aligned like the houses.

**Which pixels of a box are the object** (:func:`lift_viewpoint`). A box also holds
background: the wall behind a thin object, the floor or the counter it stands on, the
neighbour it touches. Measured on the embedded world's val_unseen houses (instance buffers as
the reference), a range-only rule (keep pixels near the median range of the box centre)
keeps ~9 % foreign pixels in the median box, and a single foreign pixel can double a box's
volume. Rules, in order:

1. *Background flood from outside the box.* A detector's box is (nearly) tight, so what
   lies ``RING`` px outside it is background, and a background surface that shows inside the
   box continues into it from the outside. A pixel is background when a straight path along
   its row or column from a ring pixel reaches it without crossing a *blocking* pixel.
   Blocking = an invalid depth, or a concave crease / the far side of a depth edge, found
   from the signed second difference of inverse depth (1/z is affine in the image on any
   plane, so it is exactly 0 on flat faces): ``w[i-1] + w[i+1] - 2 w[i] > CREASE * w[i]``.
   Convex creases (the edges of a solid seen from outside) do not block, so the flood
   crosses a neighbouring cabinet's front-to-top edge, but it never crosses an object's
   silhouette (an occlusion edge seen from behind) or its contact line with the wall,
   floor or support (a concave crease). Evaluated per box row / column (the first blocking
   pixel from either end), no connected components.
1b. *Ring planes.* The flood only follows straight lines, so a wall beyond a room corner or
   a neighbour's face behind its own edges stays; pixels lying on a plane that also shows in
   the box's ring (local planes of 1/z, clustered, at least ``PLANE_SUPPORT`` of the ring)
   are background too. Measured on val_unseen (ground-truth boxes, before the fallback
   below): boxes with any foreign pixel 38 % -> 23 %, median size error 36 % -> 24 %.
   If background removal leaves less than ``KEEP_MIN`` of the box, it removed the object itself
   (a neighbour flush with it continues its faces into the ring: side-by-side cabinets, the
   steps of a staircase), and the box falls back to all its pixels and rules 2-3
   (``whole_box`` = True; fusion prefers the other views of the same object). This keeps
   ~300 more val_unseen boxes valid (matched-but-invalid 391 -> 93) at +3 points of error.
2. *Depth gate.* Points farther than a tolerance from the seed range (mean range of the
   box's central window) are dropped: tolerance = ``TOL_SCALE`` x the box's larger metric
   side, clipped to [``TOL_MIN``, ``TOL_MAX``] (objects are about as deep as they are wide).
3. *Gap rejection per axis.* Along each agent axis the points are binned at the gap size;
   the kept set is the run of occupied bins around the fullest bin, so stray points
   separated from the object by more than ~2 x (``GAP_MIN`` m or ``GAP_PX`` pixel footprints,
   larger for faces seen at grazing angles) go.
   Extents are then the full min..max of what is left (trimmed quantiles shrink every
   face: on the reference masks they cost 17 points of median volume error).

Distance = |centre| (camera to the centre of the points' bounding box), size = that box's
volume (m^3). ``valid = False`` with a ``reason`` when depth is missing/NaN over the box
(``no_depth``), fewer than ``min_points`` points remain (``too_few_points``), or the box is
degenerate/outside the image (``bad_box``). ``truncated`` marks boxes that touch the image
border (65 % of boxes at 160x120): their single-view extent is a lower bound.

**Across views** (:mod:`pipeline.perception.lift_fusion`): detections of one viewpoint's views
that are one object are fused, with amodal completion; quality against ground truth is
:mod:`pipeline.perception.lift_quality`.

**Speed.** The rules run as numba kernels over each box's own pixels, about 8x the vectorised
numpy version they replaced, with the same results (bit-identical with the numpy backend; the
open3d one back-projects a differently packed image, equal to float32 rounding).
``tests/lift_reference.py`` keeps that version as the tests' oracle and ``bench/bench_lift.py``
times both. The compiled code is cached next to this file; the first process after a change of
this file compiles it (~20 s on the shared 2-core machine; 0.5 s from the cache).
"""
from __future__ import annotations

import numba
import numpy as np
import pandas as pd

from pipeline.perception import camera

CREASE = 2e-3      # relative 2nd difference of 1/z that blocks the flood (exact renderer depth; noisy sensors need more)
RING = 2           # px outside the box where the background flood starts
PLANE_EPS = 5e-3   # |z / z_plane - 1| below which a pixel lies on a plane seen in the box's ring
PLANE_SUPPORT, PLANE_K = 0.1, 6  # a ring plane needs this fraction of the ring's pixels; at most K per box
PLANES = True      # also drop pixels on the ring's planes (rule 1b); False: flood only (for comparison)
KEEP_MIN = 0.1    # background removal leaving less of the box than this undid the object itself: undone
CENTRAL = 0.4      # central window fraction (per axis) used for the seed range
TOL_MIN, TOL_MAX, TOL_SCALE = 0.25, 1.5, 0.75
GAP_MIN, GAP_PX = 0.05, 2.0  # gaps below max(GAP_MIN m, GAP_PX pixel footprints) never split a box's points
GRAZE_MIN = 0.2   # the gap grows up to 1 / GRAZE_MIN for faces seen at grazing angles
_GAP_BINS = 256    # histogram bins per box and axis for the gap test
OUT_COLUMNS = ["cx", "cy", "pos_x", "pos_y", "pos_z", "distance", "size", "extent_x", "extent_y", "extent_z",
               "n_points", "valid", "reason", "truncated", "whole_box"]


def view_points(depth: np.ndarray, K: np.ndarray, backend: str = "open3d") -> np.ndarray:
    """(H, W) or (V, H, W) z-depth -> (..., H, W, 3) camera-frame points (OpenCV axes), NaN where
    depth <= 0 / NaN.

    open3d backend: all V views go through ONE ``create_from_depth_image`` call on the views
    stacked into a (V*H, W) image; a pixel of view k then sits k*H rows below its own row, so
    its y comes out k*H*z/f too large and is corrected exactly afterwards.
    """
    d = np.ascontiguousarray(depth, np.float32)
    single = d.ndim == 2
    if single:
        d = d[None]
    V, h, w = d.shape
    bad = ~np.isfinite(d) | (d <= 0)
    d0 = np.where(bad, 0, d).astype(np.float32)
    if backend == "open3d":
        from pipeline.perception.open3d_loader import import_open3d

        o3d = import_open3d()
        # open3d puts pixel centres at integer coordinates: shift the principal point by half a pixel
        intr = o3d.camera.PinholeCameraIntrinsic(w, V * h, K[0, 0], K[1, 1], K[0, 2] - 0.5, K[1, 2] - 0.5)
        pcd = o3d.geometry.PointCloud.create_from_depth_image(
            o3d.geometry.Image(d0.reshape(V * h, w)), intr, depth_scale=1.0, depth_trunc=1e6, stride=1,
            project_valid_depth_only=False)
        pts = np.asarray(pcd.points, dtype=np.float32).reshape(V, h, w, 3)
        pts[..., 1] -= (np.arange(V, dtype=np.float32) * h)[:, None, None] * d0 / np.float32(K[1, 1])
    elif backend == "numpy":
        pts = camera.backproject(d0, K).reshape(V, h, w, 3).astype(np.float32)
    else:
        raise ValueError(f"backend must be 'open3d' or 'numpy', got {backend!r}")
    pts[bad] = np.nan
    return pts[0] if single else pts


def to_agent_frame(pts_cam: np.ndarray, heading, elevation) -> np.ndarray:
    """Camera-frame points -> agent frame (x right, y forward, z up at panorama heading 0).
    Scalars: one view (..., 3); arrays of V angles: (V, H, W, 3) points."""
    R = camera.camera_rotation(heading, elevation).astype(np.float32)  # world-from-camera
    if R.ndim == 2:
        return pts_cam @ R.T
    V = len(R)
    # batched matmul (einsum without optimisation is ~10x slower here)
    return np.matmul(pts_cam.reshape(V, -1, 3), R.transpose(0, 2, 1)).reshape(pts_cam.shape)


def njit_cached(fn):
    """``numba.njit`` with the compiled code cached on disk (this package's __pycache__, else numba's
    user cache dir), so only the first process of a checkout pays the compile (see
    bench/bench_lift.py). Where no cache location is writable numba cannot cache at all: the kernels
    are then compiled in memory by every process. ``error_model='numpy'``: x / 0 is inf/NaN like in
    numpy (the rules below rely on it), not a ZeroDivisionError."""
    try:
        return numba.njit(cache=True, error_model="numpy")(fn)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return numba.njit(error_model="numpy")(fn)


# The kernels below replicate the float32 / float64 arithmetic of the rules (and of the numpy
# implementation they replaced, operation by operation, so that the results are bit-identical): the
# float32 constants and the evaluation order are deliberate. Tunables are passed as arguments
# (numba freezes module globals at compile time).

@njit_cached
def _blocking_region(z, v, r0, r1, c0, c1, crease):
    """Rows r0..r1 x columns c0..c1 of view v: the blocking pixels (see blocking_pixels), and the
    inverse depth (float32, 0 where invalid or outside the image) of that window grown by 1 px,
    with its offset. Computed once per box, so the per-pixel loops below touch plain buffers;
    branch-free so that the compiler vectorises it."""
    h, w = z.shape[1], z.shape[2]
    one, two, zero = np.float32(1.0), np.float32(2.0), np.float32(0.0)
    R0, C0 = r0 - 1, c0 - 1
    inv = np.zeros((r1 - r0 + 3, c1 - c0 + 3), np.float32)
    for y in range(max(R0, 0), min(r1 + 1, h - 1) + 1):
        for x in range(max(C0, 0), min(c1 + 1, w - 1) + 1):
            zz = z[v, y, x]
            inv[y - R0, x - C0] = one / zz if (zz > 0) & (zz < np.inf) else zero
    blk = np.empty((r1 - r0 + 1, c1 - c0 + 1), np.bool_)
    for y in range(r0, r1 + 1):
        iy = y - R0
        in_col = (y >= 1) & (y <= h - 2)
        for x in range(c0, c1 + 1):
            ix = x - C0
            zz = z[v, y, x]
            wc = inv[iy, ix]
            thr = crease * wc
            # w[i-1] + w[i+1] - 2 w[i] > CREASE w[i]: the pixel lies behind the chord of its neighbours
            d_row = (inv[iy, ix + 1] + inv[iy, ix - 1]) - two * wc
            d_col = (inv[iy + 1, ix] + inv[iy - 1, ix]) - two * wc
            blk[y - r0, x - c0] = (not ((zz > 0) & (zz < np.inf))) | ((x >= 1) & (x <= w - 2) & (d_row > thr)) | \
                (in_col & (d_col > thr))
    return blk, inv, R0, C0


@njit_cached
def _blocking_map(z, crease):
    V, h, w = z.shape
    out = np.empty((V, h, w), np.bool_)
    for v in range(V):
        out[v] = _blocking_region(z, v, 0, h - 1, 0, w - 1, crease)[0]
    return out


def blocking_pixels(depth: np.ndarray) -> np.ndarray:
    """(V, H, W) z-depth -> bool: pixels the background flood cannot pass (see the module doc):
    invalid depth, or a concave crease / far side of a depth edge along the row or the column.
    (The lifting kernels evaluate the same rule per box; this is the whole-image view of it.)"""
    z = np.ascontiguousarray(depth, np.float32)
    return _blocking_map(z.reshape((-1,) + z.shape[-2:]), np.float32(CREASE)).reshape(z.shape)


@njit_cached
def _ring_planes(h, w, blk, r0, c0, inv, R0, C0, x1, y1, x2, y2, ring, fx, fy, cx, cy, crease, support, plane_k):
    """The planes that show in box (x1, y1, x2, y2)'s ring (the ``ring``-px frame around it):
    (n_planes, 3) float32 plane vectors m (camera frame, m . p = 1 on the plane), most supported first.
    A ring pixel contributes its local plane (central differences of 1/z, which is affine on a plane)
    where it is smooth both ways; the planes are clustered by quantised normal and log-distance, and a
    cluster counts when it holds ``support`` of the ring's pixels. ``blk``: blocking pixels of the
    box's neighbourhood, offset (r0, c0); ``inv`` its inverse depth, offset (R0, C0); (h, w) the
    image size."""
    two = np.float32(2.0)
    f32 = np.float32(fx)
    xs, xe, ys, ye = x1 - ring, x2 - 1 + ring, y1 - ring, y2 - 1 + ring
    rects = ((ys, y1, xs, xe + 1), (y2, ye + 1, xs, xe + 1), (y1, y2, xs, x1), (y1, y2, x2, xe + 1))
    ring_n = 0
    for ya, yb, xa, xb in rects:
        ring_n += max(min(max(yb, 0), h) - min(max(ya, 0), h), 0) * max(min(max(xb, 0), w) - min(max(xa, 0), w), 0)
    # clusters (in order of first appearance) found through an open-addressing hash table on the key;
    # members are summed in ring order
    size = 1
    while size < 2 * ring_n:
        size *= 2
    table = np.full(size, -1, np.int64)
    ckey = np.empty(ring_n, np.int64)
    ccnt = np.zeros(ring_n, np.int64)
    csum = np.zeros((ring_n, 3))
    nc = 0
    for ya, yb, xa, xb in rects:
        for y in range(max(ya, 1), min(yb, h - 1)):
            for x in range(max(xa, 1), min(xb, w - 1)):
                by, bx = y - r0, x - c0  # (the 5 pixels not blocking: all have valid depth)
                if blk[by, bx] or blk[by, bx - 1] or blk[by, bx + 1] or blk[by - 1, bx] or blk[by + 1, bx]:
                    continue
                iy, ix = y - R0, x - C0
                wc, wl, wr, wu, wd = inv[iy, ix], inv[iy, ix - 1], inv[iy, ix + 1], inv[iy - 1, ix], inv[iy + 1, ix]
                if not (abs((wl + wr) - two * wc) <= crease * wc and abs((wu + wd) - two * wc) <= crease * wc):
                    continue
                gx = np.float64((wr - wl) / two * f32)  # d(1/z) / d(normalised image coordinate)
                gy = np.float64((wd - wu) / two * f32)
                xt, yt = ((x + 0.5) - cx) / fx, ((y + 0.5) - cy) / fy
                m2 = (np.float64(wc) - xt * gx) - yt * gy
                norm = np.sqrt((gx * gx + gy * gy) + m2 * m2)
                q0 = np.int64(np.rint(gx / norm / 0.05)) + 20
                q1 = np.int64(np.rint(gy / norm / 0.05)) + 20
                q2 = np.int64(np.rint(m2 / norm / 0.05)) + 20
                key = ((q0 * 41 + q1) * 41 + q2) * 4096 + (np.int64(np.rint(np.log(1 / norm) / 0.02)) + 2048)
                slot = (np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(40)
                slot = np.int64(slot) & (size - 1)
                while table[slot] >= 0 and ckey[table[slot]] != key:
                    slot = (slot + 1) & (size - 1)
                c = table[slot]
                if c < 0:
                    c = table[slot] = nc
                    ckey[nc] = key
                    nc += 1
                ccnt[c] += 1
                csum[c, 0] += gx
                csum[c, 1] += gy
                csum[c, 2] += m2
    # the supported clusters, most pixels first, ties by ascending key
    need = max(3.0, support * ring_n)
    out = np.empty((plane_k, 3), np.float32)
    npl = 0
    while npl < plane_k:
        best = -1
        for c in range(nc):
            if ccnt[c] >= need and (best < 0 or ccnt[c] > ccnt[best]
                                    or (ccnt[c] == ccnt[best] and ckey[c] < ckey[best])):
                best = c
        if best < 0:
            break
        for a in range(3):
            out[npl, a] = np.float32(csum[best, a] / ccnt[best])
        ccnt[best] = -1
        npl += 1
    return out[:npl]



@njit_cached
def _flood_limits(line, off, lo, hi, start, end, size):
    """One image row or column of the flood (rule 1): ``line`` holds its blocking flags at
    index ``coordinate - off``; the box spans [lo, hi), its ring starts at ``start`` / ``end``.
    Returns (a, b): the first blocking coordinate met scanning from ``start`` towards ``hi``
    (``hi - 1`` when none: the whole line was reached; ``lo - 1`` when the ring is outside the
    image, so no flood from that side) and likewise from ``end`` towards ``lo`` (``lo`` when
    none; ``hi`` when outside). Pixels in (a, b) were not reached."""
    a, b = lo - 1, hi
    if start >= 0:
        a = hi - 1
        for k in range(start, hi):
            if line[k - off]:
                a = k
                break
    if end < size:
        b = lo
        for k in range(end, lo - 1, -1):
            if line[k - off]:
                b = k
                break
    return a, b

@njit_cached
def _select_pixels(z, views, x1, y1, x2, y2, good, fx, fy, cx, cy, crease, ring, plane_eps, support, plane_k,
                   planes_on, keep_min):
    """Rule 1 (flood), 1b (ring planes) and the whole-box fallback for every box: the kept pixels
    (y, x) with their depth, box-major and row-major within a box (without gaps), each box's start
    and count, and whether the box fell back to all its pixels."""
    V, h, w = z.shape
    n = len(x1)
    total = 0
    for i in range(n):
        if good[i]:
            total += (x2[i] - x1[i]) * (y2[i] - y1[i])
    out_y = np.empty(total, np.int32)
    out_z = np.empty(total, np.float32)
    out_x = np.empty(total, np.int32)
    start = np.zeros(n, np.int64)
    count = np.zeros(n, np.int64)
    undo = np.zeros(n, np.bool_)
    one = np.float32(1.0)
    xt_col = np.empty(w, np.float32)  # normalised image x of each column's pixel centres
    for x in range(w):
        xt_col[x] = np.float32(((x + 0.5) - cx) / fx)
    pos = 0
    for i in range(n):
        start[i] = pos
        if not good[i]:
            continue
        v, bx1, by1, bx2, by2 = views[i], x1[i], y1[i], x2[i], y2[i]
        xs, xe, ys, ye = bx1 - ring, bx2 - 1 + ring, by1 - ring, by2 - 1 + ring
        r0, r1 = max(ys - 1, 0), min(ye + 1, h - 1)
        c0, c1 = max(xs - 1, 0), min(xe + 1, w - 1)
        blk, inv, R0, C0 = _blocking_region(z, v, r0, r1, c0, c1, crease)
        # 1. flood per box row: the first blocking pixel L from the left ring start, the last one R
        # from the right; pixels in (L, R) were not reached. Same per box column (U, D). A scan that
        # meets no blocking pixel inside the box reached the whole line.
        nh, nw = by2 - by1, bx2 - bx1
        L = np.empty(nh, np.int64)
        R = np.empty(nh, np.int64)
        for y in range(by1, by2):
            L[y - by1], R[y - by1] = _flood_limits(blk[y - r0], c0, bx1, bx2, xs, xe, w)
        U = np.empty(nw, np.int64)
        D = np.empty(nw, np.int64)
        for x in range(bx1, bx2):
            U[x - bx1], D[x - bx1] = _flood_limits(blk[:, x - c0], r0, by1, by2, ys, ye, h)
        if planes_on:
            planes = _ring_planes(h, w, blk, r0, c0, inv, R0, C0, bx1, by1, bx2, by2, ring, fx, fy, cx, cy, crease,
                                  support, plane_k)
        else:
            planes = np.empty((0, 3), np.float32)
        # 1b. drop candidates on a ring plane
        for y in range(by1, by2):
            yt = np.float32(((y + 0.5) - cy) / fy)
            for x in range(max(L[y - by1] + 1, bx1), min(R[y - by1], bx2)):
                if not (U[x - bx1] < y < D[x - bx1]):
                    continue
                zp = z[v, y, x]
                xt = xt_col[x]
                on = False
                for k in range(planes.shape[0]):
                    if abs(zp * ((planes[k, 0] * xt + planes[k, 1] * yt) + planes[k, 2]) - one) < plane_eps:
                        on = True
                        break
                if not on:
                    out_y[pos], out_x[pos], out_z[pos] = y, x, zp
                    pos += 1
        if pos - start[i] < keep_min * nw * nh:  # background removal undid the object: all pixels
            undo[i] = True
            pos = start[i]
            for y in range(by1, by2):
                for x in range(bx1, bx2):
                    out_y[pos], out_x[pos], out_z[pos] = y, x, z[v, y, x]
                    pos += 1
        count[i] = pos - start[i]
    return out_y[:pos], out_x[:pos], out_z[:pos], start, count, undo


@njit_cached
def _any_depth(z, v, y1, y2, x1, x2):
    for y in range(y1, y2):
        for x in range(x1, x2):
            if np.isfinite(z[v, y, x]) and z[v, y, x] > 0:
                return True
    return False


@njit_cached
def _gap_run(counts, nbins):
    """The empty bins closest to the fullest one on either side (-1 / nbins: none)."""
    mode = np.argmax(counts)
    left, right = -1, nbins
    for b in range(mode - 1, -1, -1):
        if counts[b] == 0:
            left = b
            break
    for b in range(mode + 1, nbins):
        if counts[b] == 0:
            right = b
            break
    return left, right


@njit_cached
def _measure(z, views, x1, y1, x2, y2, good, start, count, py, px, pz, rays, cam, R, fx, fy, central, tol_scale,
             tol_min, tol_max, gap_min, gap_px, graze_min, nbins, min_points):
    """Back-projection of the selected pixels (y, x, depth = py, px, pz), rules 2-3 and the extents of
    every box. Points (agent frame, float32): numpy backend (``cam`` empty), depth x the cached ray
    ``rays``; open3d backend, from ``cam``, open3d's camera-frame points of the pz image (see
    :func:`_open3d_camera_points`), rotated by the view's world-from-camera ``R``. Returns res
    (n, 8) = centre xyz, distance, size, extent xyz (NaN unless valid), the number of points kept,
    a status per good box (0 ok, 1 no_depth, 2 too_few_points) and the per-point keep mask."""
    h, w = z.shape[1], z.shape[2]
    n, m = len(x1), len(py)
    from_cam = len(cam) > 0
    res = np.full((n, 8), np.nan)
    n_pts = np.zeros(n, np.int64)
    status = np.zeros(n, np.int64)
    keep = np.zeros(m, np.bool_)
    # per-box work buffers (reused: they stay in cache), indexed j - s
    size = max(count.max(), 1) if n else 1
    p = np.empty((size, 3), np.float32)
    r = np.empty(size, np.float32)
    bins = np.empty((size, 3), np.int16)
    k = 0  # open3d point of the next valid pixel
    cnt0 = np.empty(nbins, np.int64)
    cnt1 = np.empty(nbins, np.int64)
    cnt2 = np.empty(nbins, np.int64)
    for i in range(n):
        if not good[i]:
            continue
        s, e = start[i], start[i] + count[i]
        bx1, by1 = x1[i], y1[i]
        bw, bh = x2[i] - bx1, y2[i] - by1
        mx, my = np.int64(bw * (1 - central) / 2), np.int64(bh * (1 - central) / 2)
        cx0, cx1, cy0, cy1 = bx1 + mx, bx1 + bw - mx, by1 + my, by1 + bh - my
        # back-projection, and the seed range for rule 2: the mean range of the box's central window
        n_a = n_c = 0
        s_a = s_c = 0.0
        v = views[i]
        row, col = s // w, s % w  # pixel j's place in the (rows, w) image given to open3d
        for j in range(s, e):
            zz = pz[j]
            if not (np.isfinite(zz) and zz > 0):
                p[j - s, 0] = p[j - s, 1] = p[j - s, 2] = np.nan
            elif from_cam:
                # open3d put the pixel at (row, col) instead of its own (y, x): its x is off by
                # (x - col) z / fx, its y by (y - row) z / fy
                zc = cam[k, 2]
                xc = cam[k, 0] + (px[j] - col) * zc / fx
                yc = cam[k, 1] + (py[j] - row) * zc / fy
                for a in range(3):
                    p[j - s, a] = (R[v, a, 0] * xc + R[v, a, 1] * yc) + R[v, a, 2] * zc
                k += 1
            else:
                q = (v * h + py[j]) * w + px[j]
                p[j - s, 0], p[j - s, 1], p[j - s, 2] = zz * rays[q, 0], zz * rays[q, 1], zz * rays[q, 2]
            col += 1
            if col == w:
                row, col = row + 1, 0
            p0, p1, p2 = p[j - s, 0], p[j - s, 1], p[j - s, 2]
            if not np.isfinite(p0):
                continue
            rr = np.sqrt((p0 * p0 + p1 * p1) + p2 * p2)
            r[j - s] = rr
            n_a += 1
            s_a += rr
            if cx0 <= px[j] < cx1 and cy0 <= py[j] < cy1:
                n_c += 1
                s_c += rr
        if n_a == 0:  # no depth at all (not just none left after the flood) is "no_depth"
            status[i] = 2 if _any_depth(z, views[i], y1[i], y2[i], x1[i], x2[i]) else 1
            continue
        # 2. depth gate around the seed range (of all points where the central window has none)
        seed = s_c / n_c if n_c > 0 else s_a / n_a
        tol = min(max(tol_scale * max(bw, bh) * seed / fy, tol_min), tol_max)
        n_g = 0
        s_z = 0.0
        lo0 = lo1 = lo2 = np.float32(np.inf)
        for j in range(s, e):
            p0 = p[j - s, 0]
            gated = np.isfinite(p0) and abs(r[j - s] - seed) < tol
            keep[j] = gated
            if gated:
                p1, p2 = p[j - s, 1], p[j - s, 2]
                n_g += 1
                s_z += p2
                lo0 = min(lo0, p0)
                lo1 = min(lo1, p1)
                lo2 = min(lo2, p2)
        # 3. gap test per axis on the gated points: bins of the gap size from each axis' minimum; the
        # run of occupied bins around the fullest one stays. The gap grows for faces seen at grazing
        # angles.
        sin_a = abs(s_z / max(n_g, 1)) / seed
        sin_a = 0.0 if np.isnan(sin_a) else min(max(sin_a, 0.0), 1.0)
        step = gap_px * seed / fy
        gh = max(gap_min, step / max(sin_a, graze_min))
        gv = max(gap_min, step / max(np.sqrt(1 - sin_a * sin_a), graze_min))
        l0, l1, l2 = np.float64(lo0), np.float64(lo1), np.float64(lo2)
        cnt0[:] = 0
        cnt1[:] = 0
        cnt2[:] = 0
        top = nbins - 1
        for j in range(s, e):
            if keep[j]:
                b0 = min(np.int64((np.float64(p[j - s, 0]) - l0) / gh), top)
                b1 = min(np.int64((np.float64(p[j - s, 1]) - l1) / gh), top)
                b2 = min(np.int64((np.float64(p[j - s, 2]) - l2) / gv), top)
                bins[j - s, 0], bins[j - s, 1], bins[j - s, 2] = b0, b1, b2
                cnt0[b0] += 1
                cnt1[b1] += 1
                cnt2[b2] += 1
        a0, z0 = _gap_run(cnt0, nbins)
        a1, z1 = _gap_run(cnt1, nbins)
        a2, z2 = _gap_run(cnt2, nbins)
        # extents: the full min..max of what is left
        mn0 = mn1 = mn2 = np.float32(np.inf)
        mx0 = mx1 = mx2 = np.float32(-np.inf)
        kept = 0
        for j in range(s, e):
            if not keep[j]:
                continue
            b0, b1, b2 = bins[j - s, 0], bins[j - s, 1], bins[j - s, 2]
            if not (a0 < b0 < z0 and a1 < b1 < z1 and a2 < b2 < z2):
                keep[j] = False
                continue
            kept += 1
            q0, q1, q2 = p[j - s, 0], p[j - s, 1], p[j - s, 2]
            mn0, mx0 = min(mn0, q0), max(mx0, q0)
            mn1, mx1 = min(mn1, q1), max(mx1, q1)
            mn2, mx2 = min(mn2, q2), max(mx2, q2)
        n_pts[i] = kept
        if kept < min_points:
            status[i] = 2
            continue
        lo0_, lo1_, lo2_ = np.float64(mn0), np.float64(mn1), np.float64(mn2)
        hi0_, hi1_, hi2_ = np.float64(mx0), np.float64(mx1), np.float64(mx2)
        c0, c1, c2 = (lo0_ + hi0_) / 2, (lo1_ + hi1_) / 2, (lo2_ + hi2_) / 2
        e0, e1, e2 = max(hi0_ - lo0_, 1e-3), max(hi1_ - lo1_, 1e-3), max(hi2_ - lo2_, 1e-3)
        res[i, 0], res[i, 1], res[i, 2] = c0, c1, c2
        res[i, 3] = np.sqrt((c0 * c0 + c1 * c1) + c2 * c2)
        res[i, 4] = (e0 * e1) * e2
        res[i, 5], res[i, 6], res[i, 7] = e0, e1, e2
    return res, n_pts, status, keep


_CACHE: dict = {}


def _cached(kind: str, key, make):
    """Memo of the last value of each kind: the 36 views of every viewpoint share one geometry,
    and keeping one entry bounds the memory."""
    hit = _CACHE.get(kind)
    if hit is None or hit[0] != key:
        hit = _CACHE[kind] = (key, make())
    return hit[1]


def _rotations(headings, elevations) -> np.ndarray:
    """(V, 3, 3) world-from-camera rotations of the views."""
    key = (tuple(np.round(headings, 9)), tuple(np.round(elevations, 9)))
    return _cached("R", key, lambda: camera.camera_rotation(np.asarray(headings, float),
                                                             np.asarray(elevations, float)).reshape(-1, 3, 3))


def _agent_rays(h: int, w: int, K: np.ndarray, headings, elevations) -> np.ndarray:
    """(V*H*W, 3) float32 agent-frame directions through the pixel centres of V views, scaled so
    that depth * direction is the point (camera z = 1)."""
    key = (h, w, tuple(np.round(K.ravel(), 9)), tuple(np.round(headings, 9)), tuple(np.round(elevations, 9)))
    rays = camera.pixel_rays(w, h, K).reshape(-1, 3) if _CACHE.get("rays", (None,))[0] != key else None
    return _cached("rays", key, lambda: np.concatenate([rays @ r.T for r in _rotations(headings, elevations)])
                   .astype(np.float32))


@njit_cached
def _open3d_image(pz, w):
    """The selected pixels' depths laid row-major into a (rows, w) image, 0 where invalid or padding."""
    img = np.zeros(max((len(pz) + w - 1) // w, 1) * w, np.float32)
    for j in range(len(pz)):
        if np.isfinite(pz[j]) and pz[j] > 0:
            img[j] = pz[j]
    return img.reshape(-1, w)


def _open3d_camera_points(pz: np.ndarray, K: np.ndarray, w: int) -> np.ndarray:
    """open3d back-projection of the selected pixels: ONE ``create_from_depth_image`` call on their
    depths ``pz`` laid row-major into an image of the views' width (zero padded). open3d returns
    the valid ones (z > 0, finite) in row-major order, camera frame (OpenCV axes), float64;
    :func:`_measure` corrects each pixel's place in that image to its own and rotates."""
    from pipeline.perception.open3d_loader import import_open3d

    o3d = import_open3d()
    img = _open3d_image(pz, w)
    intr = o3d.camera.PinholeCameraIntrinsic(w, img.shape[0], K[0, 0], K[1, 1], K[0, 2] - 0.5, K[1, 2] - 0.5)
    pcd = o3d.geometry.PointCloud.create_from_depth_image(
        o3d.geometry.Image(img), intr, depth_scale=1.0, depth_trunc=float(np.finfo(np.float32).max), stride=1,
        project_valid_depth_only=True)
    cam = np.asarray(pcd.points)
    n_valid = int(np.count_nonzero(img > 0))
    if cam.shape != (n_valid, 3):
        raise RuntimeError(f"open3d returned {cam.shape} points for {n_valid} valid pixels")
    return np.ascontiguousarray(cam, np.float64)


def lift_viewpoint(depth: np.ndarray, boxes: np.ndarray, views: np.ndarray, K: np.ndarray,
                   headings=None, elevations=None, camera_height: float = 1.5, min_points: int = 20,
                   backend: str = "open3d", return_pixels: bool = False):
    """Lift every box of one viewpoint: depth (V, H, W) of its views, boxes (N, 4) xyxy pixels
    with ``views`` (N,) the view of each box. Angles default to the 36-view convention.
    Returns one row per box (OUT_COLUMNS), in input order; with ``return_pixels`` also a
    DataFrame (box, view, y, x) of the pixels each box was measured from (for inspection/tests).

    Two compiled passes over each box's own pixels (no whole-image work): :func:`_select_pixels`
    (rules 1, 1b and the whole-box fallback) gives the pixels to measure, the backend
    back-projects only those, and :func:`_measure` applies rules 2-3 and takes the extents.
    Depth is used as float32. ``camera_height`` is kept for the API (the floor is removed by the
    flood, not by a height cut: a 2 cm rug would not survive one).
    """
    if backend not in ("open3d", "numpy"):
        raise ValueError(f"backend must be 'open3d' or 'numpy', got {backend!r}")
    if min_points < 1:
        raise ValueError(f"min_points must be >= 1, got {min_points}")
    depth = np.ascontiguousarray(depth, np.float32)
    if depth.ndim != 3:
        raise ValueError(f"depth must be (V, H, W), got shape {depth.shape}")
    V, h, w = depth.shape
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    views = np.asarray(views, dtype=np.int64).reshape(-1)
    n = len(boxes)
    if len(views) != n:
        raise ValueError(f"views must have one entry per box: {len(views)} views for {n} boxes")
    if n and (views.min() < 0 or views.max() >= V):
        raise ValueError(f"views must index the {V} depth images, got {views.min()}..{views.max()}")
    if headings is None:
        headings, elevations = camera.view_angles()
    x1 = np.clip(np.floor(boxes[:, 0]), 0, w).astype(np.int64)
    y1 = np.clip(np.floor(boxes[:, 1]), 0, h).astype(np.int64)
    x2 = np.clip(np.ceil(boxes[:, 2]), 0, w).astype(np.int64)
    y2 = np.clip(np.ceil(boxes[:, 3]), 0, h).astype(np.int64)
    good = (x2 > x1) & (y2 > y1)
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    py, px, pz, start, count, undo = _select_pixels(
        depth, views, x1, y1, x2, y2, good, fx, fy, cx, cy, np.float32(CREASE), RING, np.float32(PLANE_EPS),
        PLANE_SUPPORT, PLANE_K, PLANES, KEEP_MIN)
    R = _rotations(headings, elevations)
    if backend == "numpy":
        rays, cam = _agent_rays(h, w, K, headings, elevations), np.zeros((0, 3))
    else:
        rays, cam = np.zeros((0, 3), np.float32), _open3d_camera_points(pz, K, w)
    res, n_pts, status, keep = _measure(
        depth, views, x1, y1, x2, y2, good, start, count, py, px, pz, rays, cam, R, fx, fy, CENTRAL, TOL_SCALE,
        TOL_MIN, TOL_MAX, GAP_MIN, GAP_PX, GRAZE_MIN, _GAP_BINS, min_points)
    reason = np.array(["ok", "no_depth", "too_few_points"], dtype=object)[status]
    reason[~good] = "bad_box"
    cols = {"cx": (boxes[:, 0] + boxes[:, 2]) / 2 / w, "cy": (boxes[:, 1] + boxes[:, 3]) / 2 / h}
    cols.update({c: res[:, k] for k, c in enumerate(OUT_COLUMNS[2:10])})
    cols.update({"n_points": n_pts, "valid": reason == "ok", "reason": reason,
                 "truncated": good & ((x1 <= 0) | (y1 <= 0) | (x2 >= w) | (y2 >= h)), "whole_box": undo})
    df = pd.DataFrame(cols)
    if return_pixels:
        box = np.repeat(np.arange(n), count)[keep]
        pix = pd.DataFrame({"box": box, "view": views[box], "y": py[keep].astype(np.int64),
                            "x": px[keep].astype(np.int64)})
        return df, pix
    return df


def lift_view(depth: np.ndarray, boxes: np.ndarray, K: np.ndarray, heading: float, elevation: float,
              camera_height: float = 1.5, min_points: int = 20, backend: str = "open3d") -> pd.DataFrame:
    """Lift the (N, 4) xyxy pixel boxes of one view (see :func:`lift_viewpoint`)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return lift_viewpoint(np.asarray(depth)[None], boxes, np.zeros(len(boxes), np.int64), K, [heading], [elevation],
                          camera_height, min_points, backend)

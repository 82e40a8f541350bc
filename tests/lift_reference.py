"""Frozen oracle for tests: the vectorised numpy implementation of LiftBoxes that the numba kernels
of pipeline/perception/lift.py replace, kept verbatim except for the imports. tests/test_lift.py checks that the kernels give the same results (bit-identical with the
numpy backend; within float32 rounding with open3d, whose packing of the pixels differs).

It reads the tunables (CREASE, RING, ...) from pipeline.perception.lift, so retuning them keeps the oracle
valid; a deliberate change of a *rule* in pipeline/perception/lift.py needs the same change here (or the
equivalence tests retired).
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from pipeline.perception import camera
from pipeline.perception.lift import (_GAP_BINS, CENTRAL, CREASE, GAP_MIN, GAP_PX, GRAZE_MIN, KEEP_MIN, OUT_COLUMNS,
                                      PLANE_EPS, PLANE_K, PLANE_SUPPORT, PLANES, RING, TOL_MAX, TOL_MIN, TOL_SCALE)
from pipeline.perception.lift_fusion import _EXT, _POS, FUSE_MARGIN, FUSE_OVERLAP


def blocking_pixels(depth: np.ndarray) -> np.ndarray:
    """(V, H, W) z-depth -> bool: pixels the background flood cannot pass (see the module doc):
    invalid depth, or a concave crease / far side of a depth edge along the row or the column."""
    z = np.asarray(depth, np.float32)
    valid = np.isfinite(z) & (z > 0)
    w = np.zeros_like(z)
    np.divide(1.0, z, out=w, where=valid)
    blocked = ~valid
    thr = np.float32(CREASE) * w
    # w[i-1] + w[i+1] - 2 w[i] > 0: the pixel lies behind the chord of its neighbours
    blocked[..., 1:-1] |= (w[..., 2:] + w[..., :-2] - 2 * w[..., 1:-1]) > thr[..., 1:-1]
    blocked[..., 1:-1, :] |= (w[..., 2:, :] + w[..., :-2, :] - 2 * w[..., 1:-1, :]) > thr[..., 1:-1, :]
    return blocked


class _BlockLines:
    """First / last blocking pixel on a line segment, for many (line, position) queries at once.
    ``blocked`` is (lines, length); built once per viewpoint from the sorted flat positions of
    the blocking pixels, each query batch is one searchsorted (no per-pixel tables)."""

    def __init__(self, blocked: np.ndarray):
        self.m = blocked.shape[1]
        self.pos = np.flatnonzero(blocked)

    def first_at_or_after(self, line: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Smallest position >= j that is blocking, else the line length."""
        q = line * self.m + j
        k = np.searchsorted(self.pos, q)
        hit = np.append(self.pos, np.iinfo(np.int64).max)[k]
        return np.where(hit < (line + 1) * self.m, hit - line * self.m, self.m)

    def last_at_or_before(self, line: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Largest position <= j that is blocking, else -1."""
        q = line * self.m + j
        k = np.searchsorted(self.pos, q, side="right") - 1
        hit = np.where(k >= 0, self.pos[np.maximum(k, 0)] if len(self.pos) else -1, -1)
        return np.where(hit >= line * self.m, hit - line * self.m, -1)


def _segment_reduce(values: np.ndarray, seg: np.ndarray, n: int, ufunc) -> np.ndarray:
    """ufunc.reduceat over the runs of equal, ascending ``seg`` ids; NaN for ids without values."""
    out = np.full((n,) + values.shape[1:], np.nan, dtype=np.float64)
    if len(values):
        starts = np.flatnonzero(np.r_[True, seg[1:] != seg[:-1]])
        out[seg[starts]] = ufunc.reduceat(values, starts, axis=0)
    return out


def _gap_inliers(p: np.ndarray, seg: np.ndarray, n: int, gap: np.ndarray) -> np.ndarray:
    """Per segment and axis: keep the points in the run of occupied histogram bins (width = gap)
    around the fullest bin: clusters separated by more than 2 x gap are always dropped, points
    closer than gap to their neighbours never. ``gap`` is (n, 3), per segment and axis.
    Vectorised over all segments (no sort): one bincount per axis on (segment, bin)."""
    keep = np.ones(len(p), bool)
    if not len(p):
        return keep
    rows = np.arange(n)
    idx = np.arange(_GAP_BINS)
    for a in range(3):
        width = gap[:, a][seg]
        lo = _segment_reduce(p[:, a], seg, n, np.minimum)
        b = np.minimum(((p[:, a] - lo[seg]) / width).astype(np.int64), _GAP_BINS - 1)  # float32 p is fine
        counts = np.bincount(seg * _GAP_BINS + b, minlength=n * _GAP_BINS).reshape(n, _GAP_BINS)
        mode = counts.argmax(1)
        empty = counts == 0
        left = np.maximum.accumulate(np.where(empty, idx, -1), axis=1)[rows, mode]
        right = np.minimum.accumulate(np.where(empty, idx, _GAP_BINS)[:, ::-1], axis=1)[:, ::-1][rows, mode]
        keep &= (b > left[seg]) & (b < right[seg])
    return keep


def _rect_pixels(ids, ya, yb, xa, xb, h: int, w: int):
    """(id, y, x) of every pixel of the rectangles [ya, yb) x [xa, xb) (clipped to the image)."""
    ya, yb = np.clip(ya, 0, h), np.clip(yb, 0, h)
    xa, xb = np.clip(xa, 0, w), np.clip(xb, 0, w)
    rh, rw = np.maximum(yb - ya, 0), np.maximum(xb - xa, 0)
    npx = rh * rw
    r = np.repeat(np.arange(len(ids)), npx)
    k = np.arange(len(r)) - np.repeat(np.cumsum(npx) - npx, npx)
    rwr = rw[r]
    return ids[r], ya[r] + k // rwr, xa[r] + k % rwr


def _ring_planes(z: np.ndarray, blocked: np.ndarray, K: np.ndarray, slot: np.ndarray, bid, ys, ye, xs, xe, x1, x2,
                 y1, y2, n: int):
    """The planes that show in each box's ring (the RING-px frame around it): (n, PLANE_K, 3) plane
    vectors m (camera frame, m . p = 1 on the plane; NaN padding). A ring pixel contributes its local
    plane (central differences of 1/z, which is affine on a plane) where it is smooth both ways; the
    planes are clustered by quantised normal and log-distance, and a cluster counts when it holds
    PLANE_SUPPORT of the ring. ``z`` is (V, H, W); box i (ids ``bid``) is in view ``slot[i]``."""
    V, h, w = z.shape
    parts = [_rect_pixels(bid, ys, y1, xs, xe + 1, h, w), _rect_pixels(bid, y2, ye + 1, xs, xe + 1, h, w),
             _rect_pixels(bid, y1, y2, xs, x1, h, w), _rect_pixels(bid, y1, y2, x2, xe + 1, h, w)]
    box = np.concatenate([q[0] for q in parts])
    ry = np.concatenate([q[1] for q in parts])
    rx = np.concatenate([q[2] for q in parts])
    ring_n = np.bincount(box, minlength=n)
    inner = (ry > 0) & (ry < h - 1) & (rx > 0) & (rx < w - 1)
    box, ry, rx = box[inner], ry[inner], rx[inner]
    out = np.full((n, PLANE_K, 3), np.nan)
    if not len(box):
        return out
    f = float(K[0, 0])
    flat = (slot[box] * h + ry) * w + rx
    zf, bf = z.reshape(-1), blocked.reshape(-1)
    zc, zl, zr, zu, zd = zf[flat], zf[flat - 1], zf[flat + 1], zf[flat - w], zf[flat + w]
    with np.errstate(invalid="ignore", divide="ignore"):
        wc, wl, wr, wu, wd = 1 / zc, 1 / zl, 1 / zr, 1 / zu, 1 / zd
        smooth = (np.abs(wl + wr - 2 * wc) <= CREASE * wc) & (np.abs(wu + wd - 2 * wc) <= CREASE * wc)
    smooth &= ~bf[flat] & ~bf[flat - 1] & ~bf[flat + 1] & ~bf[flat - w] & ~bf[flat + w]
    smooth &= np.isfinite(wl + wr + wu + wd + wc) & (zc > 0)
    box, ry, rx, wc = box[smooth], ry[smooth], rx[smooth], wc[smooth]
    if not len(box):
        return out
    gx, gy = (wr - wl)[smooth] / 2 * f, (wd - wu)[smooth] / 2 * f  # d(1/z) / d(normalised image coordinate)
    xt, yt = (rx + 0.5 - K[0, 2]) / f, (ry + 0.5 - K[1, 2]) / K[1, 1]
    m = np.stack([gx, gy, wc - xt * gx - yt * gy], 1)
    norm = np.linalg.norm(m, axis=1)
    q = np.round(m / norm[:, None] / 0.05).astype(np.int64) + 20
    key = ((box * 41 + q[:, 0]) * 41 + q[:, 1]) * 41 + q[:, 2]
    key = key * 4096 + (np.round(np.log(1 / norm) / 0.02).astype(np.int64) + 2048)
    uk, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    cbox = uk // (4096 * 41 ** 3)
    mean = np.stack([np.bincount(inv, m[:, k]) for k in range(3)], 1) / cnt[:, None]
    okc = cnt >= np.maximum(3, PLANE_SUPPORT * ring_n[cbox])
    order = np.lexsort((-cnt, cbox))
    order = order[okc[order]]
    cb = cbox[order]
    rank = np.arange(len(cb)) - np.searchsorted(cb, cb)
    top = rank < PLANE_K
    out[cb[top], rank[top]] = mean[order[top]]
    return out


_RAYS: dict = {}


def _rotate(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Row-wise R[i] @ p[i] for (n, 3, 3) R and (n, 3) p (nine multiply-adds: einsum and batched
    matmul are several times slower for 3x3 blocks)."""
    return np.stack([R[:, k, 0] * p[:, 0] + R[:, k, 1] * p[:, 1] + R[:, k, 2] * p[:, 2] for k in range(3)], 1)


def _agent_rays(h: int, w: int, K: np.ndarray, headings, elevations) -> np.ndarray:
    """(V*H*W, 3) float32 agent-frame directions through the pixel centres of V views, scaled so
    that depth * direction is the point (camera z = 1); cached per geometry (the 36 views of
    every viewpoint share it)."""
    key = (h, w, tuple(np.round(K.ravel(), 9)), tuple(np.round(headings, 9)), tuple(np.round(elevations, 9)))
    if key not in _RAYS:
        rays = camera.pixel_rays(w, h, K).reshape(-1, 3)
        R = camera.camera_rotation(np.asarray(headings, float), np.asarray(elevations, float)).reshape(-1, 3, 3)
        _RAYS.clear()  # one geometry at a time is the normal case; keep memory bounded
        _RAYS[key] = np.concatenate([rays @ r.T for r in R]).astype(np.float32)
    return _RAYS[key]


def _pixel_points(depth: np.ndarray, flat: np.ndarray, K: np.ndarray, headings, elevations,
                  backend: str) -> np.ndarray:
    """Agent-frame points (n, 3) of the pixels ``flat`` (indices into the (V, H, W) stack), NaN where
    depth is missing. Only these pixels are back-projected: with open3d, ONE
    ``create_from_depth_image`` call on the image rows that hold them, stacked, with every other
    pixel's depth set to 0 (``project_valid_depth_only`` then returns the wanted pixels in
    row-major order); the numpy twin multiplies the depth by cached ray directions."""
    V, h, w = depth.shape
    z = depth.reshape(-1)
    zf = z[flat]
    ok = np.isfinite(zf) & (zf > 0)
    out = np.full((len(flat), 3), np.nan, np.float32)
    if backend == "numpy":
        out[ok] = zf[ok, None] * _agent_rays(h, w, K, headings, elevations)[flat[ok]]
        return out
    if backend != "open3d":
        raise ValueError(f"backend must be 'open3d' or 'numpy', got {backend!r}")
    from pipeline.perception.open3d_loader import import_open3d

    o3d = import_open3d()
    # only the image rows holding wanted pixels go to open3d, stacked: a pixel of stacked row i that
    # is row v of its view comes out with y too large by (i - v) z / f, corrected exactly afterwards
    fo = flat[ok]
    grow = fo // w                                    # global row (view * h + row) of each pixel
    rowmask = np.zeros(V * h, bool)
    rowmask[grow] = True
    rows = np.flatnonzero(rowmask)
    stacked = np.cumsum(rowmask) - 1                  # stacked row index of each global row
    d0 = np.zeros((len(rows), w), np.float32)
    d0[stacked[grow], fo % w] = zf[ok]
    intr = o3d.camera.PinholeCameraIntrinsic(w, len(rows), K[0, 0], K[1, 1], K[0, 2] - 0.5, K[1, 2] - 0.5)
    pcd = o3d.geometry.PointCloud.create_from_depth_image(
        o3d.geometry.Image(d0), intr, depth_scale=1.0, depth_trunc=1e9, stride=1, project_valid_depth_only=True)
    cam = np.asarray(pcd.points)
    want = d0.reshape(-1) > 0
    if len(cam) != int(want.sum()):
        raise RuntimeError(f"open3d returned {len(cam)} points for {int(want.sum())} valid pixels")
    order = np.cumsum(want) - 1  # row-major rank of each wanted pixel in open3d's output
    p = cam[order[stacked[grow] * w + fo % w]]
    view = fo // (h * w)
    p[:, 1] -= (stacked[grow] - grow % h) * p[:, 2] / K[1, 1]
    R = camera.camera_rotation(np.asarray(headings, float), np.asarray(elevations, float)).reshape(-1, 3, 3)
    out[ok] = _rotate(R[view], p)
    return out


def lift_viewpoint(depth: np.ndarray, boxes: np.ndarray, views: np.ndarray, K: np.ndarray,
                   headings=None, elevations=None, camera_height: float = 1.5, min_points: int = 20,
                   backend: str = "open3d", return_pixels: bool = False):
    """Lift every box of one viewpoint: depth (V, H, W) of its views, boxes (N, 4) xyxy pixels
    with ``views`` (N,) the view of each box. Angles default to the 36-view convention.
    Returns one row per box (OUT_COLUMNS), in input order; with ``return_pixels`` also a
    DataFrame (box, view, y, x) of the pixels each box was measured from (for inspection/tests).

    All boxes are processed together: the flood is evaluated per box row / column from
    per-view "next blocking pixel" tables, then the surviving pixels of all boxes are
    enumerated into one flat list (box-major) and every later step is a gather, a bincount or
    a reduceat over that list. ``camera_height`` is kept for the API (the floor is removed by
    the flood, not by a height cut: a 2 cm rug would not survive one).
    """
    depth = np.asarray(depth)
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
    f = float(K[1, 1])
    x1 = np.clip(np.floor(boxes[:, 0]), 0, w).astype(np.int64)
    y1 = np.clip(np.floor(boxes[:, 1]), 0, h).astype(np.int64)
    x2 = np.clip(np.ceil(boxes[:, 2]), 0, w).astype(np.int64)
    y2 = np.clip(np.ceil(boxes[:, 3]), 0, h).astype(np.int64)
    good = (x2 > x1) & (y2 > y1)
    bw, bh = np.where(good, x2 - x1, 0), np.where(good, y2 - y1, 0)
    out = np.full((n, 10), np.nan)
    out[:, 0] = (boxes[:, 0] + boxes[:, 2]) / 2 / w
    out[:, 1] = (boxes[:, 1] + boxes[:, 3]) / 2 / h
    n_pts = np.zeros(n, np.int64)
    reason = np.where(good, "ok", "bad_box").astype(object)
    truncated = good & ((x1 <= 0) | (y1 <= 0) | (x2 >= w) | (y2 >= h))
    undo = np.zeros(n, bool)
    if good.any():
        used = np.unique(views[good])
        slot = np.searchsorted(used, views)
        d_used = depth[used]
        blocked = blocking_pixels(d_used)
        rows = _BlockLines(blocked.reshape(-1, w))                      # lines = (view, row)
        cols = _BlockLines(blocked.transpose(0, 2, 1).reshape(-1, h))   # lines = (view, column)
        xs, xe, ys, ye = x1 - RING, x2 - 1 + RING, y1 - RING, y2 - 1 + RING

        # 1. background flood, per box row: pixels x <= L are reached from the left ring start
        # (no blocking pixel in [xs, x-1]), pixels x >= R from the right one. Same per box column.
        rb = np.repeat(np.arange(n), bh)                      # box of each box row
        ry = y1[rb] + np.arange(len(rb)) - np.repeat(np.cumsum(bh) - bh, bh)
        line = slot[rb] * h + ry
        L = np.where(xs[rb] >= 0, rows.first_at_or_after(line, np.maximum(xs[rb], 0)), x1[rb] - 1)
        R = np.where(xe[rb] < w, rows.last_at_or_before(line, np.minimum(xe[rb], w - 1)), x2[rb])
        cb = np.repeat(np.arange(n), bw)                      # box of each box column
        cx_ = x1[cb] + np.arange(len(cb)) - np.repeat(np.cumsum(bw) - bw, bw)
        line = slot[cb] * w + cx_
        U = np.where(ys[cb] >= 0, cols.first_at_or_after(line, np.maximum(ys[cb], 0)), y1[cb] - 1)
        D = np.where(ye[cb] < h, cols.last_at_or_before(line, np.minimum(ye[cb], h - 1)), y2[cb])
        # candidate pixels: inside the row interval (L, R), enumerated row by row
        a = np.maximum(L + 1, x1[rb]).astype(np.int64)
        length = np.maximum(np.minimum(R, x2[rb]).astype(np.int64) - a, 0)
        pr = np.repeat(np.arange(len(rb)), length)           # box row of each candidate
        px = a[pr] + np.arange(len(pr)) - np.repeat(np.cumsum(length) - length, length)
        pb, py = rb[pr], ry[pr]
        ci = (np.cumsum(bw) - bw)[pb] + px - x1[pb]          # box column of each candidate
        cand = (U[ci] < py) & (py < D[ci])
        pb, px, py = pb[cand], px[cand], py[cand]
        if PLANES:
            # 1b. pixels on a plane that also shows in the ring: the same wall, floor or neighbour
            # continuing into the box where the straight-line flood could not reach (a room corner,
            # the neighbour's own edges are in the way)
            planes = _ring_planes(d_used, blocked, K, slot, np.flatnonzero(good), ys[good], ye[good], xs[good], xe[good],
                                  x1[good], x2[good], y1[good], y2[good], n)
            zp = d_used[slot[pb], py, px]
            xt = ((px + 0.5 - K[0, 2]) / K[0, 0]).astype(np.float32)
            yt = ((py + 0.5 - K[1, 2]) / K[1, 1]).astype(np.float32)
            off = np.ones(len(pb), bool)
            for k in range(PLANE_K):  # most boxes have 1-3 ring planes: test slot k only where it exists
                has = np.isfinite(planes[:, k, 0])
                if not has.any():
                    break
                i = np.flatnonzero(has[pb] & off)
                m = planes[pb[i], k].astype(np.float32)
                with np.errstate(invalid="ignore"):
                    on = np.abs(zp[i] * (m[:, 0] * xt[i] + m[:, 1] * yt[i] + m[:, 2]) - 1) < PLANE_EPS
                off[i[on]] = False
            pb, px, py = pb[off], px[off], py[off]
        # A box holds its object, so background removal that leaves under KEEP_MIN of the box took the
        # object for background: a neighbour flush with it (side-by-side cabinets, the next step of a
        # staircase) continues its faces into the ring. Those boxes fall back to all their pixels,
        # cleaned by the depth gate and the gap test only.
        undo = good & (np.bincount(pb, minlength=n) < KEEP_MIN * bw * bh)
        if undo.any():
            uid, uy, ux = _rect_pixels(np.flatnonzero(undo), y1[undo], y2[undo], x1[undo], x2[undo], h, w)
            keep_b = ~undo[pb]
            pb, px, py = np.concatenate([pb[keep_b], uid]), np.concatenate([px[keep_b], ux]), np.concatenate([py[keep_b], uy])
            order = np.argsort(pb, kind="stable")  # keep the list box-major
            pb, px, py = pb[order], px[order], py[order]
        p = _pixel_points(depth, (views[pb] * h + py) * w + px, K, headings, elevations, backend)
        fin = np.isfinite(p[:, 0])
        n_valid = np.bincount(pb[fin], minlength=n)
        # a box with no valid depth at all (not just none left after the flood) is "no_depth"
        empty = np.flatnonzero(good & (n_valid == 0))
        no_depth = np.zeros(n, bool)
        no_depth[empty] = [not (np.isfinite(zb) & (zb > 0)).any()
                           for zb in (d_used[slot[i], y1[i]:y2[i], x1[i]:x2[i]] for i in empty)]
        sel = np.flatnonzero(fin)
        p, kb = p[sel], pb[sel]
        r = np.sqrt(np.einsum("ij,ij->i", p, p))

        # 2. depth gate around the seed range (mean range of the kept central window, else of all kept)
        mx, my = (bw * (1 - CENTRAL) / 2).astype(np.int64), (bh * (1 - CENTRAL) / 2).astype(np.int64)
        qx, qy = px[sel] - x1[kb], py[sel] - y1[kb]
        cen = (qx >= mx[kb]) & (qx < (bw - mx)[kb]) & (qy >= my[kb]) & (qy < (bh - my)[kb])
        cnt_c = np.bincount(kb, cen, minlength=n)
        cnt_a = np.bincount(kb, minlength=n)
        with np.errstate(invalid="ignore", divide="ignore"):
            seed = np.where(cnt_c > 0, np.bincount(kb, r * cen, minlength=n) / cnt_c,
                            np.bincount(kb, r, minlength=n) / cnt_a)
        tol = np.clip(TOL_SCALE * np.maximum(bw, bh) * seed / f, TOL_MIN, TOL_MAX)
        g1 = np.abs(r - seed[kb]) < tol[kb]
        sel, p, kb = sel[g1], p[g1], kb[g1]

        # 3. gap rejection per axis, then the full extent of what is left. Neighbouring pixels are
        # r/f apart on a face seen head-on but r/(f sin a) on a face seen at a grazing angle a: a
        # table top seen from 1.5 m has rows ~10 cm apart along the line of sight. The gap per axis
        # therefore scales with the ray's depression angle a to the box (horizontal axes: 1/sin a,
        # vertical: 1/cos a), up to 1 / GRAZE_MIN.
        seed = np.nan_to_num(seed, nan=1.0)
        cnt = np.bincount(kb, minlength=n)
        with np.errstate(invalid="ignore", divide="ignore"):
            sin_a = np.abs(np.bincount(kb, p[:, 2], minlength=n) / np.maximum(cnt, 1)) / seed
        sin_a = np.clip(np.nan_to_num(sin_a), 0, 1)
        step = GAP_PX * seed / f
        gap = np.maximum(GAP_MIN, np.stack([step / np.maximum(sin_a, GRAZE_MIN)] * 2 +
                                           [step / np.maximum(np.sqrt(1 - sin_a ** 2), GRAZE_MIN)], 1))
        g2 = _gap_inliers(p, kb, n, gap)
        sel, p, kb = sel[g2], p[g2], kb[g2]
        n_pts = np.bincount(kb, minlength=n)
        lo = _segment_reduce(p, kb, n, np.minimum)
        hi = _segment_reduce(p, kb, n, np.maximum)
        ok = good & (n_pts >= min_points)
        reason[good & no_depth] = "no_depth"
        reason[good & ~no_depth & (n_pts < min_points)] = "too_few_points"
        c, ext = (lo + hi) / 2, np.maximum(hi - lo, 1e-3)
        out[ok, 2:5] = c[ok]
        out[ok, 5] = np.linalg.norm(c[ok], axis=1)
        out[ok, 6] = ext[ok].prod(1)
        out[ok, 7:10] = ext[ok]
    df = pd.DataFrame(out, columns=OUT_COLUMNS[:10])
    df["n_points"] = n_pts
    df["valid"] = reason == "ok"
    df["reason"] = reason
    df["truncated"] = truncated
    df["whole_box"] = undo
    if return_pixels:
        if good.any():
            pix = pd.DataFrame({"box": kb, "view": views[kb], "y": py[sel], "x": px[sel]})
        else:
            pix = pd.DataFrame({"box": [], "view": [], "y": [], "x": []}, dtype=np.int64)
        return df, pix
    return df


def _associate(lo: np.ndarray, hi: np.ndarray, cls: np.ndarray, view: np.ndarray, margin: float,
               min_overlap: float) -> np.ndarray:
    """Group labels (0..G-1): greedy merging of same-class boxes of different views by decreasing
    3-D overlap, never putting two boxes of one view in a group."""
    a, b = lo - margin, hi + margin
    inter = np.clip(np.minimum(b[:, None], b[None]) - np.maximum(a[:, None], a[None]), 0, None).prod(-1)
    vol = (b - a).prod(-1)
    ov = inter / np.minimum(vol[:, None], vol[None])
    i, j = np.nonzero(np.triu((cls[:, None] == cls[None]) & (view[:, None] != view[None]) & (ov >= min_overlap), 1))
    parent = np.arange(len(lo))
    members = {k: {int(view[k])} for k in range(len(lo))}

    def root(k):
        while parent[k] != k:
            k = parent[k]
        return k

    for k in np.argsort(-ov[i, j], kind="stable"):
        ra, rb = root(i[k]), root(j[k])
        if ra == rb or members[ra] & members[rb]:
            continue
        ra, rb = min(ra, rb), max(ra, rb)
        parent[rb] = ra
        members[ra] |= members.pop(rb)
    return np.unique([root(k) for k in range(len(lo))], return_inverse=True)[1]


def fuse_viewpoint(obj: pd.DataFrame, camera_height: float = 1.5, floor_classes=(),
                   margin: float = FUSE_MARGIN, min_overlap: float = FUSE_OVERLAP) -> pd.DataFrame:
    """Fuse the detections of one viewpoint that are the same physical object seen in
    neighbouring views, with optional amodal floor completion (see the module doc).

    Needs ``valid``, ``class_id``, ``view``, ``pos_*``, ``extent_*`` (and ``class_name`` with
    ``floor_classes``). Every valid member of a group gets the union box: ``pos_*``, ``extent_*``,
    ``distance``, ``size`` are replaced by the fused (and completed) values; ``size_view`` /
    ``distance_view`` keep the single-view values, ``size_measured`` / ``distance_measured`` the
    fused values without completion, ``amodal_floor`` marks boxes extended down to the floor, and
    ``object_group`` numbers the fused objects within the viewpoint. Invalid rows are
    left alone (group -1).
    """
    valid = obj["valid"].to_numpy(bool)
    size, dist = obj["size"].to_numpy(float), obj["distance"].to_numpy(float)
    pos, ext = obj[_POS].to_numpy(float, copy=True), obj[_EXT].to_numpy(float, copy=True)
    cols = {"size_view": size, "distance_view": dist, "size_measured": size.copy(), "distance_measured": dist.copy(),
            "object_group": np.full(len(obj), -1, np.int64), "amodal_floor": np.zeros(len(obj), bool)}
    v = np.flatnonzero(valid)
    size, dist = size.copy(), dist.copy()
    if len(v):
        lo, hi = pos[v] - ext[v] / 2, pos[v] + ext[v] / 2
        lo_c = lo.copy()
        if len(floor_classes):
            if "class_name" not in obj:
                raise ValueError("fuse_viewpoint: floor_classes needs a class_name column")
            names = obj["class_name"].to_numpy(object)[v]
            on_floor = pd.Index(list(floor_classes)).get_indexer(names) >= 0
            on_floor &= lo[:, 2] > -camera_height
            lo_c[on_floor, 2] = -camera_height
            cols["amodal_floor"][v[on_floor]] = True
        group = _associate(lo_c, hi, obj["class_id"].to_numpy()[v], obj["view"].to_numpy()[v], margin, min_overlap)
        # a whole-box member (background removal undone, see lift_viewpoint) is the least reliable
        # measurement: it joins the union only where its object has no other member
        weak = obj["whole_box"].to_numpy(bool)[v] if "whole_box" in obj else np.zeros(len(v), bool)
        strong_group = np.bincount(group, ~weak) > 0
        use = ~weak | ~strong_group[group]
        fused = {}
        for name, low in (("measured", lo), ("completed", lo_c)):
            g_lo = np.full((group.max() + 1, 3), np.inf)
            g_hi = np.full((group.max() + 1, 3), -np.inf)
            np.minimum.at(g_lo, group[use], low[use])
            np.maximum.at(g_hi, group[use], hi[use])
            fused[name] = ((g_lo + g_hi)[group] / 2, (g_hi - g_lo)[group])
        fc, fe = fused["completed"]
        pos[v], ext[v] = fc, fe
        dist[v], size[v] = np.linalg.norm(fc, axis=1), fe.prod(1)
        mc, me = fused["measured"]
        cols["distance_measured"][v] = np.linalg.norm(mc, axis=1)
        cols["size_measured"][v] = me.prod(1)
        cols["object_group"][v] = group
    cols.update({"distance": dist, "size": size})
    cols.update({c: pos[:, k] for k, c in enumerate(_POS)})
    cols.update({c: ext[:, k] for k, c in enumerate(_EXT)})
    new = pd.DataFrame(cols, index=obj.index)
    return pd.concat([obj.drop(columns=[c for c in cols if c in obj]), new], axis=1)[
        list(obj.columns) + [c for c in cols if c not in obj]]

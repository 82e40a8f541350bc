"""Furnishing the embedded world's rooms (:func:`furnish`, called by
:func:`pipeline.world.generate.generate_house`).

Each room takes the items of its ``catalogue.ROOM_TEMPLATES`` entry in order: objects that
stand on the floor, against a wall (backing onto it), on another object (``supported_by``),
hang on a wall or from the ceiling; nothing overlaps, doorways keep ``DOOR_CLEARANCE`` free on
both sides. Geometry is snapped to millimetres (extents to 2 mm), every draw comes from the
generator passed in.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.world.catalogue import CLASS_COLORS, CLASSES, ROOM_TEMPLATES, Item
from pipeline.world.house import WALL_HEIGHT, Box, Door, Obj, Room, snap_extent, snap_mm

DOOR_CLEARANCE = 0.9      # m kept free of furniture on both sides of a doorway


@dataclass
class _P:
    """An object while the room is being furnished: mm-snapped lo/hi corners."""

    cls: str
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    side: str | None      # wall it backs onto ("S", "N", "W", "E") or None
    parent: int | None    # index in the room's placed list
    place: str


class _Furnisher:
    def __init__(self, rng, room: Room, doors: list[Door], exterior: set[str], t: float):
        self.rng = rng
        self.room = room
        self.ix0, self.iy0 = snap_mm(room.x0 + t / 2), snap_mm(room.y0 + t / 2)
        self.ix1, self.iy1 = snap_mm(room.x1 - t / 2), snap_mm(room.y1 - t / 2)
        self.exterior = exterior
        self.placed: list[_P] = []
        self.clear = []  # door clearance rectangles (x0, y0, x1, y1)
        for d in doors:
            a, b = d.width / 2 + 0.15, DOOR_CLEARANCE
            self.clear.append((d.x - a, d.y - b, d.x + a, d.y + b) if d.axis == "x" else
                              (d.x - b, d.y - a, d.x + b, d.y + a))

    # --- geometry helpers
    def side_span(self, s):
        return (self.ix0, self.ix1) if s in ("S", "N") else (self.iy0, self.iy1)

    def wall_rect(self, s, u, w, d):
        """Footprint of a (w along the wall, d deep) object centred at u on side s."""
        if s == "S":
            return (u - w / 2, self.iy0, u + w / 2, self.iy0 + d)
        if s == "N":
            return (u - w / 2, self.iy1 - d, u + w / 2, self.iy1)
        if s == "W":
            return (self.ix0, u - w / 2, self.ix0 + d, u + w / 2)
        return (self.ix1 - d, u - w / 2, self.ix1, u + w / 2)

    def size(self, cls):
        w, d, h = CLASSES[cls].size
        j = self.rng.uniform(0.92, 1.08, 3)
        return snap_extent(w * j[0]), snap_extent(d * j[1]), snap_extent(h * j[2])

    def ok(self, rect, z0, z1, place, ignore_clear=False) -> bool:
        x0, y0, x1, y1 = rect
        eps = 1e-6
        if x0 < self.ix0 - eps or y0 < self.iy0 - eps or x1 > self.ix1 + eps or y1 > self.iy1 + eps:
            return False
        if z1 > WALL_HEIGHT + eps:
            return False
        if not ignore_clear and place != "ceiling":
            for c in self.clear:
                if x0 < c[2] - eps and c[0] < x1 - eps and y0 < c[3] - eps and c[1] < y1 - eps:
                    return False
        for p in self.placed:
            if (x0 < p.hi[0] - eps and p.lo[0] < x1 - eps and y0 < p.hi[1] - eps and p.lo[1] < y1 - eps
                    and z0 < p.hi[2] - eps and p.lo[2] < z1 - eps):
                return False
        return True

    def add(self, cls, rect, z0, h, side, parent, place) -> int:
        lo = (snap_mm(rect[0]), snap_mm(rect[1]), snap_mm(z0))
        hi = (snap_mm(lo[0] + snap_extent(rect[2] - rect[0])), snap_mm(lo[1] + snap_extent(rect[3] - rect[1])), snap_mm(lo[2] + h))
        self.placed.append(_P(cls, lo, hi, side, parent, place))
        return len(self.placed) - 1

    def snap_rect(self, rect):
        """Snap a footprint to mm corners with 2 mm extents (what `add` will store)."""
        x0, y0 = snap_mm(rect[0]), snap_mm(rect[1])
        return (x0, y0, snap_mm(x0 + snap_extent(rect[2] - rect[0])), snap_mm(y0 + snap_extent(rect[3] - rect[1])))

    def try_place(self, cls, cands, z0, h, parent, place, ignore_clear=False):
        for rect, side in cands:
            rect = self.snap_rect(rect)
            if self.ok(rect, z0, z0 + h, place, ignore_clear):
                return self.add(cls, rect, z0, h, side, parent, place)
        return None

    # --- placements
    def sides(self, exterior_only=False):
        s = [x for x in ("S", "N", "W", "E") if not exterior_only or x in self.exterior]
        return [s[i] for i in self.rng.permutation(len(s))]

    def place_item(self, it: Item) -> list[int]:
        rng, out = self.rng, []
        spec = CLASSES[it.cls]
        if it.parent is None:
            if rng.random() >= it.prob:
                return out
            n = int(rng.integers(it.count[0], it.count[1] + 1))
            for _ in range(n):
                k = self.place_root(it, spec)
                if k is not None:
                    out.extend(k if isinstance(k, list) else [k])
            return out
        parents = [k for k, p in enumerate(self.placed) if p.cls == it.parent and p.place != "flight"]
        for pk in parents:
            if rng.random() >= it.prob:
                continue
            n = int(rng.integers(it.count[0], it.count[1] + 1))
            if it.place == "around":
                out.extend(self.place_around(it, pk, n))
                continue
            for _ in range(n):
                k = self.place_related(it, pk)
                if k is not None:
                    out.append(k)
        return out

    def place_root(self, it: Item, spec):
        rng = self.rng
        w, d, h = self.size(it.cls)
        if it.place == "flight":
            return self.place_flight()
        cands = []
        if it.place in ("wall", "corner", "hung"):
            z0 = 0.0
            if it.place == "hung":
                zc = rng.uniform(*(spec.hang_z or (1.5, 1.8)))
                z0 = snap_mm(zc - h / 2)
            for s in self.sides(exterior_only=it.exterior):
                a, b = self.side_span(s)
                if b - a < w:
                    continue
                if it.place == "corner":
                    us = [a + w / 2, b - w / 2]
                    us = [us[i] for i in rng.permutation(2)]
                else:
                    us = list(rng.uniform(a + w / 2, b - w / 2, 8))
                cands.extend((self.wall_rect(s, u, w, d), s) for u in us)
            return self.try_place(it.cls, cands, z0, h, None, it.place)
        if it.place in ("floor", "ceiling"):
            cx, cy = (self.ix0 + self.ix1) / 2, (self.iy0 + self.iy1) / 2
            hx, hy = (self.ix1 - self.ix0) / 2, (self.iy1 - self.iy0) / 2
            spread = 0.15 if it.place == "ceiling" else 0.35
            for _ in range(16):
                ww, dd = (w, d) if rng.random() < 0.5 else (d, w)
                if hx > hy and ww < dd or hy > hx and dd < ww:  # long side along the room's long side
                    ww, dd = dd, ww
                x = cx + rng.uniform(-spread, spread) * hx
                y = cy + rng.uniform(-spread, spread) * hy
                cands.append(((x - ww / 2, y - dd / 2, x + ww / 2, y + dd / 2), None))
            z0 = snap_mm(WALL_HEIGHT - h) if it.place == "ceiling" else 0.0
            return self.try_place(it.cls, cands, z0, h, None, it.place)
        raise ValueError(f"room template item {it}: unknown placement {it.place!r}")

    def place_flight(self):
        """A straight staircase along a wall: one `stairs` box per step, each from the floor up."""
        rng = self.rng
        run, width = 0.28, snap_extent(rng.uniform(0.9, 1.1))
        for s in self.sides():
            a, b = self.side_span(s)
            n = min(10, int((b - a - 0.3) / run))
            if n < 6:
                continue
            rise = 2.34 / n
            start = a if rng.random() < 0.5 else b - n * run
            rects = [self.snap_rect(self.wall_rect(s, start + (k + 0.5) * run, run, width)) for k in range(n)]
            hs = [snap_extent((k + 1) * rise) for k in range(n)]
            if all(self.ok(r, 0.0, hk, "flight") for r, hk in zip(rects, hs)):
                return [self.add("stairs", r, 0.0, hk, s, None, "flight") for r, hk in zip(rects, hs)]
        return None

    def place_related(self, it: Item, pk: int):
        rng, p = self.rng, self.placed[pk]
        w, d, h = self.size(it.cls)
        side = p.side
        if it.place == "on":
            z0 = p.hi[2]
            px0, py0, px1, py1 = p.lo[0], p.lo[1], p.hi[0], p.hi[1]
            along_x = side in ("S", "N") if side else rng.random() < 0.5
            ww, dd = (w, d) if along_x else (d, w)
            cands = []
            for _ in range(10):
                if px1 - px0 < ww or py1 - py0 < dd:
                    break
                x = rng.uniform(px0 + ww / 2, px1 - ww / 2)
                y = rng.uniform(py0 + dd / 2, py1 - dd / 2)
                if side and it.anchor in ("back", "front"):
                    back = it.anchor == "back"
                    if side == "S":
                        y = py0 + dd / 2 if back else py1 - dd / 2
                    elif side == "N":
                        y = py1 - dd / 2 if back else py0 + dd / 2
                    elif side == "W":
                        x = px0 + ww / 2 if back else px1 - ww / 2
                    else:
                        x = px1 - ww / 2 if back else px0 + ww / 2
                cands.append(((x - ww / 2, y - dd / 2, x + ww / 2, y + dd / 2), side))
            return self.try_place(it.cls, cands, z0, h, pk, "on", ignore_clear=True)
        if side is None:
            return None
        a0, a1 = (p.lo[0], p.hi[0]) if side in ("S", "N") else (p.lo[1], p.hi[1])
        pu = (a0 + a1) / 2
        if it.place == "beside":
            gap = rng.uniform(0.03, 0.1)
            us = [a0 - gap - w / 2, a1 + gap + w / 2]
            us = [us[i] for i in rng.permutation(2)]
            return self.try_place(it.cls, [(self.wall_rect(side, u, w, d), side) for u in us], 0.0, h, None, "beside")
        if it.place == "opposite":
            opp = {"S": "N", "N": "S", "W": "E", "E": "W"}[side]
            a, b = self.side_span(opp)
            if b - a < w:
                return None
            us = [pu] + list(pu + rng.normal(0, 0.4, 4)) + list(rng.uniform(a + w / 2, b - w / 2, 6))
            us = [min(max(u, a + w / 2), b - w / 2) for u in us]
            return self.try_place(it.cls, [(self.wall_rect(opp, u, w, d), opp) for u in us], 0.0, h, None, "opposite")
        if it.place == "front":
            gap = 0.12 if it.cls == "rug" else rng.uniform(0.3, 0.5)
            depth = (p.hi[1] - p.lo[1]) if side in ("S", "N") else (p.hi[0] - p.lo[0])
            off = depth + gap  # from the wall face to the near edge of the new object
            cands = []
            for du in (0.0, *rng.normal(0, 0.15, 3)):
                u = pu + du
                if side == "S":
                    r = (u - w / 2, self.iy0 + off, u + w / 2, self.iy0 + off + d)
                elif side == "N":
                    r = (u - w / 2, self.iy1 - off - d, u + w / 2, self.iy1 - off)
                elif side == "W":
                    r = (self.ix0 + off, u - w / 2, self.ix0 + off + d, u + w / 2)
                else:
                    r = (self.ix1 - off - d, u - w / 2, self.ix1 - off, u + w / 2)
                cands.append((r, side))
            k = self.try_place(it.cls, cands, 0.0, h, None, "front")
            if k is not None:
                self.placed[k].side = side  # children anchor "back" towards the same wall
            return k
        raise ValueError(f"room template item {it}: unknown placement {it.place!r}")

    def place_around(self, it: Item, pk: int, n: int) -> list[int]:
        """Chairs around a table: slots along each edge, a small gap away from it."""
        rng, p = self.rng, self.placed[pk]
        w, d, h = self.size(it.cls)
        gap = 0.06
        slots = []
        x0, y0, x1, y1 = p.lo[0], p.lo[1], p.hi[0], p.hi[1]
        for edge in ("S", "N", "W", "E"):
            a, b = (x0, x1) if edge in ("S", "N") else (y0, y1)
            m = int((b - a) // 0.62)
            for q in range(m):
                u = a + (q + 0.5) * (b - a) / m
                if edge == "S":
                    slots.append((u - w / 2, y0 - gap - d, u + w / 2, y0 - gap))
                elif edge == "N":
                    slots.append((u - w / 2, y1 + gap, u + w / 2, y1 + gap + d))
                elif edge == "W":
                    slots.append((x0 - gap - d, u - w / 2, x0 - gap, u + w / 2))
                else:
                    slots.append((x1 + gap, u - w / 2, x1 + gap + d, u + w / 2))
        out = []
        for i in rng.permutation(len(slots)):
            if len(out) >= n:
                break
            k = self.try_place(it.cls, [(slots[i], None)], 0.0, h, None, "around")
            if k is not None:
                out.append(k)
        return out


def furnish(rng, rooms: list[Room], doors: list[Door], footprint, t, jitter) -> list[Obj] | None:
    """The objects of every room from its template (``footprint``: the house's x0, y0, x1, y1;
    ``t``: wall thickness; ``jitter``: colour jitter), or None when a room's first, certain item
    (a bedroom's bed) does not fit: the caller then tries another layout."""
    objs: list[Obj] = []
    fx0, fy0, fx1, fy1 = footprint
    for room in rooms:
        ext = {s for s, on in (("S", abs(room.y0 - fy0) < 1e-6), ("N", abs(room.y1 - fy1) < 1e-6),
                               ("W", abs(room.x0 - fx0) < 1e-6), ("E", abs(room.x1 - fx1) < 1e-6)) if on}
        mine = [d for d in doors if room.room_id in (d.room_a, d.room_b)]
        f = _Furnisher(rng, room, mine, ext, t)
        template = ROOM_TEMPLATES[room.type]
        for n, it in enumerate(template):
            got = f.place_item(it)
            if n == 0 and it.prob >= 1.0 and not got:
                return None  # a bedroom without a bed is no bedroom: try another layout
        base = len(objs) + 1
        for k, p in enumerate(f.placed):
            c = np.array(CLASS_COLORS[p.cls]) + rng.integers(-jitter, jitter + 1, 3)
            color = tuple(int(v) for v in np.clip(c, 0, 255))
            box = Box(tuple(snap_mm((a + b) / 2) for a, b in zip(p.lo, p.hi)),
                      tuple(snap_mm(b - a) for a, b in zip(p.lo, p.hi)))
            sup = base + p.parent if p.parent is not None else None
            objs.append(Obj(base + k, p.cls, room.room_id, box, color, sup))
    return objs

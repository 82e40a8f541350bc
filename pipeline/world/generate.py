"""Procedural houses for the embedded world: rooms, doors, walls, furniture, a navigation graph.

A house is a rectangle cut into rooms by binary space partition (optionally with a
corridor through the middle), so rooms share walls; doorways join adjacent rooms along a
random spanning tree plus a few extra doors, which keeps the house connected. Rooms are
furnished from `catalogue.ROOM_TEMPLATES` (:mod:`pipeline.world.furnish`). Viewpoints are
spread over each room's free floor (farthest-point sampling) plus one in every doorway; edges
join viewpoints within `max_edge_distance` whose straight walk is clear of walls and
furniture, and the graph is repaired until it is connected.

All geometry is snapped to millimetres (extents to 2 mm) so that "rests on" and "touches"
are exact after the JSON round trip. Every random draw comes from the generator passed in.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.config import Config
from pipeline.world.catalogue import FLAT_HEIGHT
from pipeline.world.furnish import furnish
from pipeline.world.house import CAMERA_HEIGHT, WALL_HEIGHT, Box, Door, House, Room, Viewpoint, snap_extent, snap_mm

SPLITS = ("train", "val_seen", "val_unseen", "test")
SCAN_ALPHABET = "0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz"

MIN_ROOM_SIDE = 2.4       # m; leaves >= 1.3 m of floor for viewpoints after the 0.55 m margin
VIEW_WALL_MARGIN = 0.5    # viewpoints keep this far from wall faces
VIEW_OBJ_MARGIN = 0.3     # ... and from furniture footprints
WALK_OBJ_MARGIN = 0.1     # an edge passes furniture at least this far (body half-width)
BLOCK_HEIGHT = 0.3        # furniture lower than this can be stepped over (rugs, shoes)
TALL_HEIGHT = 1.2         # "tall" furniture: still blocks an edge when the graph is repaired
LINTEL_Z = 2.1
OPEN_PLAN = {frozenset(p) for p in [("living room", "dining room"), ("kitchen", "dining room"),
                                    ("living room", "kitchen")]}
# Preferred size rank of room types (0 = largest room); noise makes the assignment vary.
SIZE_RANK = {"living room": 0.0, "dining room": 1.0, "kitchen": 1.6, "bedroom": 2.5, "office": 3.5,
             "stairs": 3.5, "laundry room": 5.5, "bathroom": 6.0}
EXTRA_ROOM_WEIGHTS = {"bedroom": 3.0, "bathroom": 1.5, "dining room": 2.0, "office": 1.5,
                      "laundry room": 1.0, "stairs": 1.0}


class WorldConfigError(ValueError):
    """A WorldConfig field out of range; the message names the field and what was expected."""


@dataclass(frozen=True)
class WorldConfig(Config):
    config_error = WorldConfigError

    seed: int = 0
    n_train_houses: int = 6          # houses of train and val_seen
    n_unseen_houses: int = 2         # houses of val_unseen
    n_test_houses: int = 2
    rooms_per_house: tuple[int, int] = (5, 8)
    viewpoints_per_house: tuple[int, int] = (25, 35)  # target; graph repair may add a few
    train_paths_per_house: int = 60
    val_seen_paths_per_house: int = 10
    val_unseen_paths_per_house: int = 40
    test_paths_per_house: int = 40
    instructions_per_path: int = 3
    path_viewpoints: tuple[int, int] = (4, 7)
    path_distance: tuple[float, float] = (5.0, 20.0)
    max_edge_distance: float = 3.0
    wall_thickness: float = 0.1
    room_area: tuple[float, float] = (10.0, 16.0)  # m^2 per room: sets the footprint size
    hallway_prob: float = 0.6
    extra_door_prob: float = 0.3
    color_jitter: int = 10           # +- per RGB channel around the class colour
    max_attempts: int = 40           # layouts tried per house before giving up

    def __post_init__(self):
        def need(ok, name, expected):
            if not ok:
                raise WorldConfigError(f"WorldConfig.{name}: expected {expected}, got {getattr(self, name)!r}")

        for name in ("n_train_houses", "n_unseen_houses", "n_test_houses", "train_paths_per_house",
                     "val_seen_paths_per_house", "val_unseen_paths_per_house", "test_paths_per_house",
                     "color_jitter"):
            need(isinstance(getattr(self, name), int) and getattr(self, name) >= 0, name, "an integer >= 0")
        need(isinstance(self.seed, int) and self.seed >= 0, "seed", "an integer >= 0")
        need(self.instructions_per_path >= 1, "instructions_per_path", "an integer >= 1")
        need(self.max_attempts >= 1, "max_attempts", "an integer >= 1")
        for name, lo in (("rooms_per_house", 2), ("viewpoints_per_house", 4), ("path_viewpoints", 2),
                         ("path_distance", 0.0), ("room_area", MIN_ROOM_SIDE ** 2)):
            v = getattr(self, name)
            need(len(v) == 2 and lo <= v[0] <= v[1], name, f"a (low, high) pair with {lo} <= low <= high")
        need(0.5 <= self.max_edge_distance <= 10, "max_edge_distance", "metres in [0.5, 10]")
        need(0.02 <= self.wall_thickness <= 0.3, "wall_thickness", "metres in [0.02, 0.3]")
        need(0.0 <= self.hallway_prob <= 1.0, "hallway_prob", "a probability")
        need(0.0 <= self.extra_door_prob <= 1.0, "extra_door_prob", "a probability")

    @classmethod
    def large(cls, seed: int = 0) -> "WorldConfig":
        """R2R-sized: 61 train, 11 val_unseen and 18 test houses of 60-90 viewpoints."""
        return cls(seed=seed, n_train_houses=61, n_unseen_houses=11, n_test_houses=18,
                   rooms_per_house=(8, 13), viewpoints_per_house=(60, 90), train_paths_per_house=75,
                   val_seen_paths_per_house=6, val_unseen_paths_per_house=70, test_paths_per_house=100)

    def house_plan(self) -> list[tuple[str, int]]:
        """(group, index) per house: group "seen" (train + val_seen), "val_unseen" or "test"."""
        return ([("seen", i) for i in range(self.n_train_houses)]
                + [("val_unseen", i) for i in range(self.n_unseen_houses)]
                + [("test", i) for i in range(self.n_test_houses)])

    def paths_per_house(self, group: str) -> dict[str, int]:
        if group == "seen":
            return {"train": self.train_paths_per_house, "val_seen": self.val_seen_paths_per_house}
        return {group: self.val_unseen_paths_per_house if group == "val_unseen" else self.test_paths_per_house}


_GROUP_CODE = {"seen": 1, "val_unseen": 2, "test": 3}


def house_rng(config: WorldConfig, group: str, index: int, stream: int) -> np.random.Generator:
    """Independent stream per (house, purpose): a house does not change when others are added."""
    return np.random.default_rng([config.seed, _GROUP_CODE[group], index, stream])


def random_scan_id(rng: np.random.Generator) -> str:
    return "".join(SCAN_ALPHABET[i] for i in rng.integers(0, len(SCAN_ALPHABET), 11))


def random_viewpoint_id(rng: np.random.Generator) -> str:
    return rng.bytes(16).hex()


def heading_of(dx, dy):
    """Matterport heading of a direction: clockwise from +y, in [0, 2*pi)."""
    return np.mod(np.arctan2(dx, dy), 2 * np.pi)


# ----------------------------------------------------------------------------- layout

def _split_rects(rng, rects: list[tuple], k: int, step: float = 0.05) -> list[tuple]:
    """BSP: split the largest splittable rectangle until there are k (or none can be split)."""
    rects = list(rects)
    while len(rects) < k:
        order = sorted(range(len(rects)), key=lambda i: -(rects[i][2] - rects[i][0]) * (rects[i][3] - rects[i][1]))
        for i in order:
            x0, y0, x1, y1 = rects[i]
            w, h = x1 - x0, y1 - y0
            axes = [a for a in ("x", "y") if (w if a == "x" else h) >= 2 * MIN_ROOM_SIDE]
            if not axes:
                continue
            long_axis = "x" if w >= h else "y"
            if len(axes) == 1:
                axis = axes[0]
            else:  # mostly across the long side, so rooms stay compact
                axis = long_axis if rng.random() < 0.8 else ("y" if long_axis == "x" else "x")
            lo, hi = (x0, x1) if axis == "x" else (y0, y1)
            f = rng.uniform(0.35, 0.65)
            cut = round((lo + f * (hi - lo)) / step) * step
            cut = min(max(cut, lo + MIN_ROOM_SIDE), hi - MIN_ROOM_SIDE)
            cut = round(cut, 3)
            a, b = ((x0, y0, cut, y1), (cut, y0, x1, y1)) if axis == "x" else ((x0, y0, x1, cut), (x0, cut, x1, y1))
            rects[i:i + 1] = [a, b]
            break
        else:
            break
    return rects


def _layout(rng, n_rooms: int, cfg: WorldConfig) -> tuple[list[tuple], int | None]:
    """Room rectangles (x0, y0, x1, y1) and the index of the corridor (or None)."""
    area = n_rooms * rng.uniform(*cfg.room_area)
    aspect = rng.uniform(1.0, 1.6)
    W = round(math.sqrt(area * aspect) / 0.05) * 0.05
    D = round(area / W / 0.05) * 0.05
    W, D = max(W, 2 * MIN_ROOM_SIDE), max(D, 2 * MIN_ROOM_SIDE)
    ox = round(rng.uniform(-8, 8) / 0.05) * 0.05
    oy = round(rng.uniform(-8, 8) / 0.05) * 0.05
    hall = None
    hw = round(rng.uniform(1.5, 2.0) / 0.05) * 0.05
    if n_rooms >= 5 and rng.random() < cfg.hallway_prob and D >= 2 * MIN_ROOM_SIDE + hw:
        c = round(rng.uniform(MIN_ROOM_SIDE + hw / 2, D - MIN_ROOM_SIDE - hw / 2) / 0.05) * 0.05
        south, north = (0.0, 0.0, W, c - hw / 2), (0.0, c + hw / 2, W, D)
        rest = n_rooms - 1
        share = (c - hw / 2) / (D - hw)
        ks = max(1, min(rest - 1, int(round(rest * share))))
        rects = _split_rects(rng, [south], ks) + _split_rects(rng, [north], rest - ks)
        rects.append((0.0, c - hw / 2, W, c + hw / 2))
        hall = len(rects) - 1
    else:
        rects = _split_rects(rng, [(0.0, 0.0, W, D)], n_rooms)
    rects = [tuple(round(v + o, 3) for v, o in zip(r, (ox, oy, ox, oy))) for r in rects]
    return rects, hall


def _room_types(rng, rects, hall) -> list[str]:
    others = [i for i in range(len(rects)) if i != hall]
    n = len(others)
    types = ["living room", "kitchen", "bedroom", "bathroom"][:n]
    pool = list(EXTRA_ROOM_WEIGHTS)
    w = np.array([EXTRA_ROOM_WEIGHTS[t] for t in pool])
    for _ in range(n - len(types)):
        types.append(pool[rng.choice(len(pool), p=w / w.sum())])
    score = np.array([SIZE_RANK[t] for t in types]) + rng.normal(0, 0.8, len(types))
    types = [types[i] for i in np.argsort(score, kind="stable")]
    area = np.array([(rects[i][2] - rects[i][0]) * (rects[i][3] - rects[i][1]) for i in others])
    out = [""] * len(rects)
    for rank, j in enumerate(np.argsort(-area, kind="stable")):
        out[others[j]] = types[rank]
    if hall is not None:
        out[hall] = "hallway"
    # A long thin room reads as a hallway whatever the draw said.
    for i, r in enumerate(rects):
        w, h = r[2] - r[0], r[3] - r[1]
        if out[i] not in ("hallway", "living room", "kitchen") and min(w, h) < 2.0 and max(w, h) / min(w, h) > 2.2:
            out[i] = "hallway"
    return out


def _shared_walls(rects) -> list[tuple]:
    """(i, j, axis, coord, lo, hi): rooms i < j share the wall segment; axis as Door.axis."""
    out = []
    for i in range(len(rects)):
        a = rects[i]
        for j in range(i + 1, len(rects)):
            b = rects[j]
            for c_a, c_b, lo, hi, axis in ((a[2], b[0], max(a[1], b[1]), min(a[3], b[3]), "y"),
                                            (b[2], a[0], max(a[1], b[1]), min(a[3], b[3]), "y"),
                                            (a[3], b[1], max(a[0], b[0]), min(a[2], b[2]), "x"),
                                            (b[3], a[1], max(a[0], b[0]), min(a[2], b[2]), "x")):
                if abs(c_a - c_b) < 1e-6 and hi - lo > 1e-6:
                    out.append((i, j, axis, round(c_a, 3), lo, hi))
    return out


def _doors(rng, rects, types, cfg) -> list[Door] | None:
    cands = [s for s in _shared_walls(rects) if s[5] - s[4] >= 0.85 + 0.6]
    weights = []
    for i, j, *_ in cands:
        ti, tj = types[i], types[j]
        w = rng.random()
        if "hallway" in (ti, tj):
            w *= 0.3
        if "bathroom" in (ti, tj):
            w *= 0.5 if {ti, tj} & {"hallway", "bedroom"} else 3.0
        if frozenset((ti, tj)) in OPEN_PLAN:
            w *= 0.5
        weights.append(w)
    parent = list(range(len(rects)))

    def find(u):
        while parent[u] != u:
            parent[u] = parent[parent[u]]
            u = parent[u]
        return u

    # Bathrooms are leaves (one door, never a room one walks through): join the other
    # rooms first, then hang each bathroom on its cheapest non-bathroom neighbour.
    leaf = [t == "bathroom" for t in types]
    chosen = []
    for k in np.argsort(weights, kind="stable"):
        i, j = cands[k][:2]
        if leaf[i] or leaf[j]:
            continue
        ri, rj = find(i), find(j)
        if ri != rj:
            parent[ri] = rj
            chosen.append(k)
    for u in range(len(rects)):
        if leaf[u]:
            opts = [k for k, c in enumerate(cands) if u in c[:2] and not leaf[c[0] + c[1] - u]]
            if not opts:
                return None
            k = min(opts, key=lambda k: (weights[k], k))
            parent[find(u)] = find(cands[k][0] + cands[k][1] - u)
            chosen.append(k)
    if len({find(u) for u in range(len(rects))}) != 1:
        return None
    tree = set(chosen)
    for k, (i, j, *_) in enumerate(cands):
        if k not in tree and "bathroom" not in (types[i], types[j]) and rng.random() < cfg.extra_door_prob:
            chosen.append(k)
    doors = []
    for k in sorted(chosen):
        i, j, axis, c, lo, hi = cands[k]
        avail = hi - lo - 0.6
        if frozenset((types[i], types[j])) in OPEN_PLAN and avail >= 1.3:
            width = rng.uniform(1.2, min(2.2, avail))
        else:
            width = rng.uniform(0.85, min(1.0, avail))
        width = snap_extent(min(round(width / 0.05) * 0.05, avail))
        u_lo, u_hi = lo + 0.3 + width / 2, hi - 0.3 - width / 2
        if u_hi - u_lo > 0.05:
            u = min(max(round(rng.uniform(u_lo, u_hi) / 0.05) * 0.05, u_lo), u_hi)
        else:
            u = (lo + hi) / 2
        u = snap_mm(u)
        x, y = (c, u) if axis == "y" else (u, c)
        doors.append(Door(len(doors), i, j, snap_mm(x), snap_mm(y), width, axis))
    return doors


def _walls(rects, doors, t: float) -> list[Box]:
    """Wall boxes on every room edge (shared edges once), with the door gaps cut out."""
    lines: dict[tuple[str, float], list[tuple[float, float]]] = {}
    for x0, y0, x1, y1 in rects:
        for key, seg in ((("x", y0), (x0, x1)), (("x", y1), (x0, x1)), (("y", x0), (y0, y1)), (("y", x1), (y0, y1))):
            lines.setdefault((key[0], round(key[1], 3)), []).append(seg)
    boxes = []
    for (axis, c) in sorted(lines):
        segs = sorted(lines[(axis, c)])
        merged = [list(segs[0])]
        for lo, hi in segs[1:]:
            if lo <= merged[-1][1] + 1e-6:
                merged[-1][1] = max(merged[-1][1], hi)
            else:
                merged.append([lo, hi])
        gaps = sorted((d.y if axis == "y" else d.x, d.width) for d in doors
                      if d.axis == axis and abs((d.x if axis == "y" else d.y) - c) < 1e-6)
        for lo, hi in merged:
            pieces, start, start_end = [], lo, True
            for u, w in gaps:
                if lo < u < hi:
                    pieces.append((start, u - w / 2, start_end, False))
                    start, start_end = u + w / 2, False
            pieces.append((start, hi, start_end, True))
            for a, b, ext_a, ext_b in pieces:
                # Outer ends grow by half a thickness so corners close; door jambs do not.
                a2, b2 = a - (t / 2 if ext_a else 0), b + (t / 2 if ext_b else 0)
                if b2 - a2 <= 1e-6:
                    continue
                boxes.append(_wall_box(axis, c, a2, b2, 0.0, WALL_HEIGHT, t))
        for u, w in gaps:
            boxes.append(_wall_box(axis, c, u - w / 2, u + w / 2, LINTEL_Z if w < 1.2 else 2.3, WALL_HEIGHT, t))
    return boxes


def _wall_box(axis, c, a, b, z0, z1, t) -> Box:
    a, b, z0, z1 = snap_mm(a), snap_mm(b), snap_mm(z0), snap_mm(z1)
    if axis == "x":  # runs along x at y = c
        return Box((snap_mm((a + b) / 2), c, snap_mm((z0 + z1) / 2)), (snap_mm(b - a), t, snap_mm(z1 - z0)))
    return Box((c, snap_mm((a + b) / 2), snap_mm((z0 + z1) / 2)), (t, snap_mm(b - a), snap_mm(z1 - z0)))


# ----------------------------------------------------------------------------- navigation graph

def segments_blocked(p: np.ndarray, q: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """Whether each 2-D segment p[i] -> q[i] passes through the interior of any rectangle.

    rects: (R, 4) x0, y0, x1, y1. Slab test, vectorised over segments x rectangles; a
    segment that only touches a rectangle's boundary is not blocked.
    """
    p, q = np.asarray(p, float), np.asarray(q, float)
    if len(p) == 0 or len(rects) == 0:
        return np.zeros(len(p), bool)
    d = (q - p)[:, None, :]                       # (S, 1, 2)
    lo, hi = rects[None, :, 0:2], rects[None, :, 2:4]
    pp = p[:, None, :]
    par = np.abs(d) < 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - pp) / d, (hi - pp) / d
    inside = (pp > lo) & (pp < hi)
    tmin_ax = np.where(par, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    tmax_ax = np.where(par, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    tmin = np.maximum(tmin_ax[..., 0], tmin_ax[..., 1])
    tmax = np.minimum(tmax_ax[..., 0], tmax_ax[..., 1])
    tmin, tmax = np.maximum(tmin, 0.0), np.minimum(tmax, 1.0)
    return ((tmax - tmin) > 1e-9).any(axis=1)


def _rects(boxes, grow=0.0) -> np.ndarray:
    if not boxes:
        return np.zeros((0, 4))
    return np.array([(b.lo[0] - grow, b.lo[1] - grow, b.hi[0] + grow, b.hi[1] + grow) for b in boxes])


@dataclass
class Obstacles:
    """2-D footprints that matter for walking and seeing, derived from a house."""

    walls: np.ndarray     # walls that reach below head height (lintels excluded)
    furniture: np.ndarray  # floor-standing objects one cannot step over, grown by WALK_OBJ_MARGIN
    tall: np.ndarray      # floor-standing objects above TALL_HEIGHT
    occluders: np.ndarray  # floor-standing objects above the camera
    stand: np.ndarray     # everything a viewpoint must keep VIEW_OBJ_MARGIN from

    @classmethod
    def of(cls, house: House) -> "Obstacles":
        walls = [w for w in house.walls if w.lo[2] < 1.8]
        floor = [o.box for o in house.objects if o.supported_by is None and o.box.lo[2] < 0.01]
        return cls(
            walls=_rects(walls),
            furniture=_rects([b for b in floor if b.extent[2] >= BLOCK_HEIGHT], WALK_OBJ_MARGIN),
            tall=_rects([b for b in floor if b.hi[2] >= TALL_HEIGHT]),
            occluders=_rects([b for b in floor if b.hi[2] > CAMERA_HEIGHT]),
            stand=_rects([o.box for o in house.objects if o.box.extent[2] > FLAT_HEIGHT
                          and o.box.lo[2] < CAMERA_HEIGHT + 0.3], VIEW_OBJ_MARGIN),
        )


def points_free(pts: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """Points (N, 2) strictly outside every rectangle."""
    if len(rects) == 0:
        return np.ones(len(pts), bool)
    x, y = pts[:, None, 0], pts[:, None, 1]
    inside = (x > rects[None, :, 0]) & (x < rects[None, :, 2]) & (y > rects[None, :, 1]) & (y < rects[None, :, 3])
    return ~inside.any(axis=1)


def _free_grid(rng, room: Room, obs: Obstacles, t: float, step: float = 0.1) -> np.ndarray:
    m = t / 2 + VIEW_WALL_MARGIN
    x0, x1, y0, y1 = room.x0 + m, room.x1 - m, room.y0 + m, room.y1 - m
    if x1 < x0 or y1 < y0:
        return np.zeros((0, 2))
    ox, oy = rng.uniform(0, step, 2)
    xs = np.arange(x0 + min(ox, x1 - x0), x1 + 1e-9, step)
    ys = np.arange(y0 + min(oy, y1 - y0), y1 + 1e-9, step)
    g = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    return g[points_free(g, obs.stand)]


def _farthest_points(rng, pts: np.ndarray, k: int, cover: float, k_max: int) -> np.ndarray:
    """Farthest-point sampling: k points, more (up to k_max) until every free spot is within `cover`."""
    if len(pts) == 0:
        return pts
    chosen = [int(rng.integers(len(pts)))]
    dmin = np.hypot(*(pts - pts[chosen[0]]).T)
    while len(chosen) < min(k_max, len(pts)):
        if len(chosen) >= k and dmin.max() <= cover:
            break
        j = int(np.argmax(dmin))
        if dmin[j] < 0.9:
            break
        chosen.append(j)
        dmin = np.minimum(dmin, np.hypot(*(pts - pts[j]).T))
    return pts[chosen]


def edges_of(xy: np.ndarray, obs: Obstacles, max_dist: float, blockers: str = "furniture") -> set[tuple[int, int]]:
    """Pairs i < j within max_dist whose straight line is clear of walls and `blockers`."""
    n = len(xy)
    i, j = np.triu_indices(n, 1)
    d = np.hypot(*(xy[i] - xy[j]).T)
    keep = d <= max_dist
    i, j = i[keep], j[keep]
    rects = np.concatenate([obs.walls, getattr(obs, blockers)])
    ok = ~segments_blocked(xy[i], xy[j], rects)
    return {(int(a), int(b)) for a, b in zip(i[ok], j[ok])}


def _room_at(rooms: list[Room], x: float, y: float) -> int | None:
    for r in rooms:
        if r.contains(x, y):
            return r.room_id
    return None


def _viewpoints(rng, house: House, cfg: WorldConfig) -> bool:
    """Place viewpoints and edges on `house` (in place); False when the graph cannot be connected."""
    import networkx as nx

    t = cfg.wall_thickness
    obs = Obstacles.of(house)
    target = int(rng.integers(cfg.viewpoints_per_house[0], cfg.viewpoints_per_house[1] + 1))
    budget = max(len(house.rooms), target - len(house.doors))
    grids = [_free_grid(rng, r, obs, t) for r in house.rooms]
    free_area = np.array([len(g) for g in grids], float)
    if free_area.sum() == 0:
        return False
    share = free_area / free_area.sum()
    pts, rooms_of, kinds = [], [], []
    for r, g, s in zip(house.rooms, grids, share):
        k = max(1, int(round(budget * s))) if len(g) else 0
        chosen = _farthest_points(rng, g, k, cover=0.45 * cfg.max_edge_distance, k_max=2 * k + 1)
        pts.extend(chosen.tolist())
        rooms_of.extend([r.room_id] * len(chosen))
        kinds.extend(["room"] * len(chosen))
    for d in house.doors:
        ra, rb = house.room(d.room_a), house.room(d.room_b)
        # The doorway viewpoint belongs to the room on its +x (wall along y) or +y side.
        plus = rb if (ra.x1 <= d.x + 1e-6 if d.axis == "y" else ra.y1 <= d.y + 1e-6) else ra
        pts.append([d.x, d.y])
        rooms_of.append(plus.room_id)
        kinds.append("door")
    xy = np.round(np.array(pts, float), 3)
    edges = edges_of(xy, obs, cfg.max_edge_distance)

    # Repair: join components along the shortest clear line between them, through new
    # viewpoints on free floor where the gap is longer than an edge may be.
    stand_walls = np.concatenate([obs.stand, _rects([w for w in house.walls if w.lo[2] < 1.8], VIEW_WALL_MARGIN)])
    for _ in range(4 * len(xy) + 10):
        g = nx.Graph()
        g.add_nodes_from(range(len(xy)))
        g.add_edges_from(sorted(edges))
        comps = sorted((sorted(c) for c in nx.connected_components(g)), key=lambda c: c[0])
        if len(comps) == 1:
            break
        label = np.empty(len(xy), int)
        for c_i, c in enumerate(comps):
            label[c] = c_i
        i, j = np.triu_indices(len(xy), 1)
        m = label[i] != label[j]
        i, j = i[m], j[m]
        d = np.hypot(*(xy[i] - xy[j]).T)
        clear = ~segments_blocked(xy[i], xy[j], np.concatenate([obs.walls, obs.tall]))
        i, j, d = i[clear], j[clear], d[clear]
        fixed = False
        for k in np.lexsort((j, i, d))[:60]:
            a, b, dist = int(i[k]), int(j[k]), float(d[k])
            if dist <= cfg.max_edge_distance:
                edges.add((a, b))
                fixed = True
                break
            chain = _bridge(xy[a], xy[b], cfg.max_edge_distance, stand_walls)
            if chain is None:
                continue
            base = len(xy)
            new = np.round(np.array(chain), 3)
            for x, y in new:
                rid = _room_at(house.rooms, x, y)
                if rid is None:
                    break
                rooms_of.append(rid)
                kinds.append("room")
            else:
                xy = np.concatenate([xy, new])
                ids = [a, *range(base, base + len(new)), b]
                edges.update((min(u, v), max(u, v)) for u, v in zip(ids, ids[1:]))
                # new viewpoints also get their ordinary edges
                edges |= {e for e in edges_of(xy, obs, cfg.max_edge_distance) if max(e) >= base}
                fixed = True
                break
            del rooms_of[base:], kinds[base:]
        if not fixed:
            return False
    else:
        return False
    house.viewpoints = [Viewpoint(random_viewpoint_id(rng), float(x), float(y), CAMERA_HEIGHT, int(rid), kind)
                        for (x, y), rid, kind in zip(xy, rooms_of, kinds)]
    if len({v.viewpoint for v in house.viewpoints}) != len(house.viewpoints):
        return False
    house.edges = sorted(edges)
    return True


def _bridge(p, q, max_edge, blocked: np.ndarray):
    """Viewpoints on free floor along p -> q so that no hop is longer than max_edge, or None."""
    dist = float(np.hypot(*(q - p)))
    ts = np.linspace(0, 1, max(2, int(dist / 0.1) + 1))
    cand = p[None] + ts[:, None] * (q - p)[None]
    free = points_free(cand, blocked)
    out, cur = [], 0.0
    while (1.0 - cur) * dist > max_edge:
        reach = (ts > cur) & (ts <= cur + 0.95 * max_edge / dist) & free
        if not reach.any():
            return None
        cur = float(ts[np.nonzero(reach)[0][-1]])
        out.append(p + cur * (q - p))
    return out


# ----------------------------------------------------------------------------- house

def generate_house(rng: np.random.Generator, scan_id: str, config: WorldConfig) -> House:
    """One furnished, connected house; raises RuntimeError after config.max_attempts failed layouts."""
    t = config.wall_thickness
    for _ in range(config.max_attempts):
        n_rooms = int(rng.integers(config.rooms_per_house[0], config.rooms_per_house[1] + 1))
        rects, hall = _layout(rng, n_rooms, config)
        if len(rects) < config.rooms_per_house[0]:
            continue  # the footprint could not be cut into enough rooms
        types = _room_types(rng, rects, hall)
        doors = _doors(rng, rects, types, config)
        if doors is None:
            continue
        rooms = [Room(i, types[i], *r) for i, r in enumerate(rects)]
        footprint = (min(r[0] for r in rects), min(r[1] for r in rects),
                     max(r[2] for r in rects), max(r[3] for r in rects))
        objects = furnish(rng, rooms, doors, footprint, t, config.color_jitter)
        if objects is None:
            continue
        house = House(scan_id, rooms, doors, _walls(rects, doors, t), objects, [])
        if _viewpoints(rng, house, config):
            return house
    raise RuntimeError(f"house {scan_id}: no connected layout in {config.max_attempts} attempts "
                       f"(rooms_per_house={config.rooms_per_house}, room_area={config.room_area})")


# ----------------------------------------------------------------------------- paths

def house_graph(house: House) -> "nx.Graph":
    import networkx as nx  # here, not at the top: the DAG imports this module to plan, not to build

    g = nx.Graph()
    g.add_nodes_from(range(len(house.viewpoints)))
    for a, b in house.edges:
        va, vb = house.viewpoints[a], house.viewpoints[b]
        g.add_edge(a, b, weight=math.hypot(va.x - vb.x, va.y - vb.y))
    return g


@dataclass(frozen=True)
class PathSpec:
    path: list[int]     # viewpoint indices into house.viewpoints
    distance: float     # metres along the path
    heading: float      # initial heading (rad, Matterport convention)


def sample_paths(rng, house: House, counts: dict[str, int], config: WorldConfig) -> dict[str, list[PathSpec]]:
    """Shortest paths of 4-7 viewpoints and 5-20 m (config), per split, disjoint across splits.

    Disjoint means no two splits use the same pair of endpoints in either direction. When
    a house has fewer qualifying pairs than asked for, later splits get fewer paths.
    """
    import networkx as nx

    g = house_graph(house)
    lo_n, hi_n = config.path_viewpoints
    lo_d, hi_d = config.path_distance
    pool = []
    for src, (dist, paths) in sorted(nx.all_pairs_dijkstra(g, weight="weight")):
        for dst in sorted(paths):
            if dst > src and lo_n <= len(paths[dst]) <= hi_n and lo_d <= dist[dst] <= hi_d:
                pool.append((paths[dst], dist[dst]))
    # R2R paths are mostly 5-7 viewpoints; uniform pairs would favour the shortest.
    hops = np.array([len(p) for p, _ in pool])
    w = np.interp(hops, [lo_n, lo_n + 1, hi_n], [1.0, 2.0, 2.5])
    order = rng.choice(len(pool), len(pool), replace=False, p=w / w.sum()) if pool else np.zeros(0, int)
    out, k = {}, 0
    for split, n in counts.items():
        picked = []
        for idx in order[k:k + n]:
            path, dist = pool[idx]
            if rng.random() < 0.5:
                path = path[::-1]
            heading = round(float(rng.uniform(0, 2 * math.pi)), 3) % round(2 * math.pi, 3)
            picked.append(PathSpec(list(path), float(dist), heading))
        out[split] = picked
        k += n
    return out

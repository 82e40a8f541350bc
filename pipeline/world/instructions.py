"""R2R-style navigation instructions for embedded-world paths, with FGR2R sub-instructions.

A stochastic grammar over what a person walking the path would see: the turn at each
viewpoint (from the Matterport headings of consecutive edges, and of the first edge
against the path's initial heading), the rooms left and entered, furniture passed on the
left or right or walked towards, the doorway taken (named by the furniture beside it) and
the object where the walk ends. None of it can be said correctly without the geometry,
so a speaker has to look.

The path is cut at room changes and sharp turns into pieces; pieces are grouped into
sub-instructions, each with its gold 1-based viewpoint span (`chunk_view`, FGR2R style:
consecutive spans share their boundary viewpoint; a separate "stop" chunk spans just the
last viewpoint). Tokens are lower-case words; `tokenize(text)` of the rendered
instruction equals the concatenated sub-instruction tokens.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from pipeline.world.generate import heading_of
from pipeline.world.house import House
from pipeline.world.catalogue import CLASSES, ROOM_WORDS

SLIGHT, TURN, AROUND = math.radians(20), math.radians(55), math.radians(135)
BREAK_TURN = math.radians(50)   # a turn this sharp always starts a new piece of the path
PASS_DIST = 1.3                 # furniture this close to the walked line is "passed"
STOP_DIST = 1.6                 # ... this close to the last viewpoint can name the stop
DOOR_LANDMARK_DIST = 1.3
SAMPLE_STEP = 0.2

_WORD = re.compile(r"[a-z0-9]+")


def tokenize(text: str) -> list[str]:
    """Lower-case word tokens of an instruction (punctuation dropped)."""
    return _WORD.findall(text.lower())


@dataclass(frozen=True)
class Instruction:
    text: str
    sub_instructions: list[list[str]]   # tokens per sub-instruction
    chunk_view: list[list[int]]         # 1-based [start, end] viewpoint span per sub-instruction


def wrap(a):
    """Angle to (-pi, pi]."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclass
class _Group:
    """All objects of one class in one room: what a person means by "the chairs"."""

    cls: str
    room_id: int
    rects: np.ndarray    # (k, 4) footprints
    center: np.ndarray   # (2,)

    @property
    def spec(self):
        return CLASSES[self.cls]


def _dist_to_rects(pts: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """(P, R) distance from points to axis-aligned rectangles (0 inside)."""
    dx = np.maximum(np.maximum(rects[None, :, 0] - pts[:, None, 0], 0), pts[:, None, 0] - rects[None, :, 2])
    dy = np.maximum(np.maximum(rects[None, :, 1] - pts[:, None, 1], 0), pts[:, None, 1] - rects[None, :, 3])
    return np.hypot(dx, dy)


class InstructionWriter:
    """Writes instructions for paths of one house (geometry indexed once per house)."""

    def __init__(self, house: House):
        self.house = house
        self.xy = np.array([(v.x, v.y) for v in house.viewpoints], float)
        self.kind = [v.kind for v in house.viewpoints]
        self.room_type = {r.room_id: r.type for r in house.rooms}
        self.rooms = house.rooms
        self.door_at = {}
        for i, v in enumerate(house.viewpoints):
            if v.kind == "door":
                self.door_at[i] = min(house.doors, key=lambda d: math.hypot(d.x - v.x, d.y - v.y))
        by_key: dict[tuple[int, str], list] = {}
        for o in house.objects:
            # objects on the ceiling or hidden on top of others are rarely named as landmarks
            if o.box.lo[2] > 2.0 or CLASSES[o.class_name].salience < 0.35:
                continue
            by_key.setdefault((o.room_id, o.class_name), []).append(o)
        self.groups: list[_Group] = []
        for (rid, cls), objs in sorted(by_key.items()):
            rects = np.array([(o.box.lo[0], o.box.lo[1], o.box.hi[0], o.box.hi[1]) for o in objs])
            center = np.array([np.mean([o.box.center[0] for o in objs]), np.mean([o.box.center[1] for o in objs])])
            self.groups.append(_Group(cls, rid, rects, center))
        self.group_room = np.array([g.room_id for g in self.groups], int)
        self.group_rects = np.concatenate([g.rects for g in self.groups]) if self.groups else np.zeros((0, 4))
        # groups' rectangles are contiguous blocks of group_rects: reduceat takes the group minimum
        self.group_start = np.cumsum([0] + [len(g.rects) for g in self.groups[:-1]]).astype(int)
        self.group_center = np.array([g.center for g in self.groups]).reshape(-1, 2)
        self.n_room_ids = max([r.room_id for r in house.rooms] + [0]) + 1
        self.room_box = np.array([(r.x0, r.y0, r.x1, r.y1) for r in house.rooms], float)
        self.room_ids = np.array([r.room_id for r in house.rooms], int)

    # ------------------------------------------------------------------ geometry queries
    def rooms_at(self, pts: np.ndarray) -> list[int | None]:
        """Room of each point (first room containing it, as Room.contains), or None."""
        b = self.room_box
        inside = ((pts[:, None, 0] >= b[None, :, 0]) & (pts[:, None, 0] <= b[None, :, 2])
                  & (pts[:, None, 1] >= b[None, :, 1]) & (pts[:, None, 1] <= b[None, :, 3]))
        first = inside.argmax(axis=1)
        return [int(self.room_ids[f]) if ok else None for f, ok in zip(first, inside.any(axis=1))]

    def group_distances(self, pts: np.ndarray) -> np.ndarray:
        """(P, G) distance from points to the nearest member of each group."""
        if not self.groups:
            return np.zeros((len(pts), 0))
        return np.minimum.reduceat(_dist_to_rects(pts, self.group_rects), self.group_start, axis=1)

    def room_mask(self, rooms) -> np.ndarray:
        m = np.zeros(self.n_room_ids, bool)
        m[[r for r in rooms if r is not None]] = True
        return m[self.group_room]

    # ------------------------------------------------------------------ path analysis
    def analyse(self, path: list[int], heading: float) -> dict:
        """Turns, pieces (with rooms, landmarks passed / ahead, doorways) and the stop of a path."""
        xy = self.xy[path]
        n = len(path)
        d = np.diff(xy, axis=0)
        h = heading_of(d[:, 0], d[:, 1])
        turns = np.empty(n - 1)
        turns[0] = wrap(h[0] - heading)
        turns[1:] = wrap(h[1:] - h[:-1])
        edge_room = self.rooms_at((xy[1:] + xy[:-1]) / 2)
        vroom = [None if self.kind[i] == "door" else self.house.viewpoints[i].room_id for i in path]
        breaks = {0, n - 1}
        for k in range(1, n - 1):
            if edge_room[k] != edge_room[k - 1] or abs(turns[k]) >= BREAK_TURN:
                breaks.add(k)
            elif vroom[k] is not None and vroom[k] != edge_room[k - 1]:
                breaks.add(k)
        # samples along the whole path every ~SAMPLE_STEP m, with their edge and direction
        lens = np.hypot(d[:, 0], d[:, 1])
        m = np.maximum(1, np.ceil(lens / SAMPLE_STEP).astype(int))
        edge = np.repeat(np.arange(n - 1), m)
        t = np.arange(len(edge)) - np.repeat(np.cumsum(m) - m, m)
        t = t / m[edge]
        pts = np.concatenate([xy[edge] + t[:, None] * d[edge], xy[-1:]])
        unit = d / np.maximum(lens, 1e-9)[:, None]
        dirs = np.concatenate([unit[edge], unit[-1:]])
        along = np.concatenate([np.cumsum(lens) - lens, [lens.sum()]])  # distance at each vertex
        pos = np.concatenate([along[edge] + t * lens[edge], [lens.sum()]])
        edge = np.append(edge, n - 1)  # the final vertex as its own "edge" index
        dist = self.group_distances(pts)
        cuts = sorted(breaks)
        pieces = []
        for s, e in zip(cuts, cuts[1:]):
            seq = []
            for r in [vroom[s], *edge_room[s:e], vroom[e]]:
                if r is not None and (not seq or seq[-1] != r):
                    seq.append(r)
            rows = (pos >= along[s] - 1e-9) & (pos <= along[e] + 1e-9)
            pieces.append(self._piece(path, xy, s, e, seq, h, pts[rows], dirs[rows],
                                      (pos[rows] - along[s]) / max(along[e] - along[s], 1e-9), dist[rows],
                                      float(along[e] - along[s])))
        return {"n": n, "xy": xy, "h": h, "turns": turns, "pieces": pieces,
                "stop": self._stop(path, xy, h, edge_room[-1], dist[-1])}

    def _piece(self, path, xy, s, e, seq, h, pts, dirs, frac, dist, total) -> dict:
        passed, ahead = [], []
        if self.groups:
            in_rooms = self.room_mask(seq)
            dmin = dist.min(axis=0)
            # where along the line one is abreast of the landmark: closest to its centre
            # (footprint distances tie all along a long bed)
            c = self.group_center
            j = np.argmin(np.hypot(pts[:, None, 0] - c[None, :, 0], pts[:, None, 1] - c[None, :, 1]), axis=0)
            v = c - pts[j]
            cross = dirs[j, 0] * v[:, 1] - dirs[j, 1] * v[:, 0]
            f = frac[j]
            for g in np.nonzero(in_rooms & (dmin <= PASS_DIST) & (f > 0.1) & (f < 0.9))[0]:
                passed.append((int(g), float(dmin[g]), "left" if cross[g] > 0 else "right"))
            # walked towards: near the end of the piece and in front of the last heading
            dend = dist[-1]
            v = c - xy[e]
            front = np.abs(wrap(heading_of(v[:, 0], v[:, 1]) - h[e - 1])) < math.radians(45)
            for g in np.nonzero(in_rooms & (dend <= 1.2) & front & (np.hypot(v[:, 0], v[:, 1]) > 0.2))[0]:
                ahead.append((int(g), float(dend[g])))
        doors = [self.door_at[path[k]] for k in range(s, e + 1) if path[k] in self.door_at]
        door_mark = None
        if doors and self.groups:
            dd = doors[-1]
            near = self.group_distances(np.array([[dd.x, dd.y]]))[0]
            ok = np.nonzero(self.room_mask((dd.room_a, dd.room_b)) & (near <= DOOR_LANDMARK_DIST))[0]
            if len(ok):
                door_mark = int(ok[np.argmin(near[ok])])
        return {"s": s, "e": e, "seq": seq, "length": total, "passed": passed, "ahead": ahead,
                "starts_at_door": path[s] in self.door_at, "ends_at_door": path[e] in self.door_at,
                "door_mark": door_mark}

    def _stop(self, path, xy, h, last_room, dist) -> dict:
        end, hd = xy[-1], h[-1]
        out = {"door": path[-1] in self.door_at, "near": []}
        # the room one stops in: the last viewpoint's, unless it is a doorway
        out["room"] = last_room if out["door"] else self.house.viewpoints[path[-1]].room_id
        if out["door"]:
            d = self.door_at[path[-1]]
            out["beyond"] = d.room_b if d.room_a == last_room else d.room_a
        if self.groups:
            rooms = {last_room} | ({self.house.viewpoints[path[-1]].room_id} if not out["door"] else set())
            v = self.group_center - end
            front = np.abs(wrap(heading_of(v[:, 0], v[:, 1]) - hd)) < math.radians(40)
            for g in np.nonzero(self.room_mask(rooms) & (dist <= STOP_DIST))[0]:
                out["near"].append((int(g), float(dist[g]), bool(front[g])))
        return out

    # ------------------------------------------------------------------ writing
    def describe(self, rng: np.random.Generator, path: list[int], heading: float, n: int = 3,
                 tries: int = 12) -> list[Instruction]:
        """n different instructions for one path (different phrasing, order and chunking)."""
        info = self.analyse(path, heading)
        out, seen = [], set()
        for _ in range(n):
            for _ in range(tries):
                ins = _Writer(self, info, rng).write()
                if ins.text not in seen:
                    break
            seen.add(ins.text)
            out.append(ins)
        return out


def _pick(rng, options):
    # rng.random() is several times cheaper than rng.integers() for one draw
    return options[int(rng.random() * len(options))]


class _Writer:
    """One draw from the grammar for an analysed path."""

    def __init__(self, w: InstructionWriter, info: dict, rng):
        self.w, self.info, self.rng = w, info, rng
        self.used: set[int] = set()   # groups already named: a landmark is named once
        self.last: int | None = None  # the group named most recently ("stop next to it")

    # --- words
    def room(self, rid) -> str:
        return _pick(self.rng, ROOM_WORDS[self.w.room_type[rid]])

    def thing(self, g: int) -> str:
        self.used.add(g)
        self.last = g
        grp = self.w.groups[g]
        spec = grp.spec
        if len(grp.rects) > 1 and not spec.mass:
            return "the " + spec.plural_form
        return "the " + _pick(self.rng, spec.forms)

    def turn(self, a: float) -> str | None:
        side = "right" if a > 0 else "left"
        m = abs(a)
        if m < SLIGHT:
            return None
        if m < TURN:
            return _pick(self.rng, [f"turn slightly {side}", f"bear {side}", f"veer {side}",
                                    f"turn slightly to the {side}", f"turn a little to your {side}"])
        if m < AROUND:
            return _pick(self.rng, [f"turn {side}", f"make a {side}", f"take a {side}", f"turn to your {side}",
                                    f"make a {side} turn", f"go {side}"])
        return _pick(self.rng, ["turn around", "turn all the way around", "turn back around"])

    def verb(self) -> str:
        return _pick(self.rng, ["walk", "go", "head", "move", "continue"])

    # --- phrases for one piece of the path
    def piece(self, p: dict, lead_turn: str | None) -> str:
        rng = self.rng
        seq = p["seq"]
        passed = sorted((x for x in p["passed"] if x[0] not in self.used), key=lambda x: x[1])
        ahead = [x for x in p["ahead"] if x[0] not in self.used]
        door_mark = p["door_mark"] if p["door_mark"] not in self.used else None
        core = None
        if len(seq) >= 2:
            a, b = seq[0], seq[-1]
            mid = seq[1:-1]
            via = f" through the {self.room(mid[0])}" if mid and rng.random() < 0.7 else ""
            opts = [f"exit the {self.room(a)} and enter the {self.room(b)}",
                    f"walk out of the {self.room(a)}{via} into the {self.room(b)}",
                    f"leave the {self.room(a)} and go{via} into the {self.room(b)}",
                    f"{self.verb()}{via} into the {self.room(b)}",
                    f"enter the {self.room(b)}"]
            if door_mark is not None and rng.random() < 0.5:
                opts = [f"go through the doorway next to {self.thing(door_mark)} into the {self.room(b)}",
                        f"walk through the door by {self.thing(door_mark)} into the {self.room(b)}"]
            else:
                opts.append(f"go through the doorway into the {self.room(b)}")
            core = _pick(rng, opts)
        else:
            r = seq[0] if seq else None
            hall = r is not None and self.w.room_type[r] == "hallway"
            rname = self.room(r) if r is not None else "room"
            if p["starts_at_door"] and p["ends_at_door"]:
                core = _pick(rng, [f"walk across the {rname}", f"cross the {rname}", f"go through the {rname}",
                                   f"walk down the {rname}" if hall else f"walk through the {rname}"])
            elif p["starts_at_door"] and rng.random() < 0.75:
                core = _pick(rng, [f"enter the {rname}", f"walk into the {rname}", f"go into the {rname}",
                                   f"step into the {rname}", f"head into the {rname}"])
            elif p["ends_at_door"] and rng.random() < 0.85:
                if door_mark is not None and rng.random() < 0.6:
                    thing = self.thing(door_mark)
                    core = _pick(rng, [f"walk to the doorway next to {thing}", f"head towards the door by {thing}",
                                       f"exit the {rname} through the door next to {thing}"])
                else:
                    core = _pick(rng, [f"exit the {rname}", f"walk out of the {rname}", f"leave the {rname}",
                                       f"head out of the {rname}", "walk to the doorway", "go to the door"])
            elif passed and rng.random() < 0.75:
                g, _, side = passed[0] if rng.random() < 0.7 else passed[int(rng.integers(len(passed)))]
                other = [x for x in passed if x[2] != side and x[0] != g]
                if other and rng.random() < 0.4:
                    core = f"{_pick(rng, ['walk', 'go', 'pass'])} between {self.thing(g)} and {self.thing(other[0][0])}"
                else:
                    where = f" on your {side}" if rng.random() < 0.5 else ""
                    core = _pick(rng, [f"walk past {self.thing(g)}{where}", f"go past {self.thing(g)}{where}",
                                       f"pass {self.thing(g)}{where}", f"walk by {self.thing(g)}{where}"])
            elif ahead and rng.random() < 0.7:
                g = min(ahead, key=lambda x: x[1])[0]
                core = _pick(rng, [f"walk towards {self.thing(g)}", f"head towards {self.thing(g)}",
                                   f"walk to {self.thing(g)}", f"go towards {self.thing(g)}"])
            elif hall and rng.random() < 0.7:
                core = _pick(rng, [f"walk down the {rname}", f"go down the {rname}", f"walk along the {rname}",
                                   f"continue down the {rname}"])
            elif p["length"] < 2.5:
                core = _pick(rng, ["walk forward a few steps", "take a few steps forward", "move forward slightly"])
            elif r is not None and rng.random() < 0.4:
                core = _pick(rng, [f"walk across the {rname}", f"walk through the {rname}", f"cross the {rname}"])
            else:
                core = _pick(rng, ["walk straight", "walk forward", "go straight ahead", "walk ahead",
                                   "continue forward", "keep walking straight", "go straight"])
            # a passed landmark can still ride along with a room or door phrase
            passed = [x for x in passed if x[0] not in self.used]
            if passed and "past" not in core and "between" not in core and rng.random() < 0.3:
                core += f" past {self.thing(passed[0][0])}"
        if lead_turn:
            core = _pick(self.rng, [f"{lead_turn} and {core}", f"{lead_turn} then {core}"]) \
                if not core.startswith(("turn", "make", "take")) else f"{lead_turn} and {core}"
        return core

    def stop(self) -> str:
        rng, st = self.rng, self.info["stop"]
        verb = _pick(rng, ["stop", "wait", "stand", "stop and wait"])
        if st["door"] and rng.random() < 0.7:
            return _pick(rng, [f"{verb} in the doorway", f"{verb} at the door",
                               f"{verb} in the doorway of the {self.room(st['beyond'])}",
                               f"{verb} at the entrance to the {self.room(st['beyond'])}"])
        near = sorted(st["near"], key=lambda x: x[1] / (0.5 + self.w.groups[x[0]].spec.salience))
        fresh = [x for x in near if x[0] not in self.used]
        if near and not fresh and near[0][0] == self.last and rng.random() < 0.8:
            grp = self.w.groups[near[0][0]]
            it = "them" if len(grp.rects) > 1 and not grp.spec.mass else "it"
            return _pick(rng, [f"{verb} next to {it}", f"{verb} there", f"{verb} in front of {it}"]
                         if near[0][2] else [f"{verb} next to {it}", f"{verb} there", f"{verb} beside {it}"])
        if fresh and rng.random() < 0.9:
            g, _, front = fresh[0] if rng.random() < 0.75 else fresh[int(rng.integers(len(fresh)))]
            thing = self.thing(g)
            if self.w.groups[g].cls == "stairs" and rng.random() < 0.6:
                return _pick(rng, [f"{verb} at the bottom of the stairs", f"{verb} by the stairs"])
            rel = ["next to", "by", "near", "beside"] + (["in front of"] * 3 if front else [])
            opts = [f"{verb} {_pick(rng, rel)} {thing}", f"stop when you reach {thing}",
                    f"stop once you get to {thing}", f"{verb} {_pick(rng, rel)} {thing}"]
            return _pick(rng, opts)
        if st["door"]:
            return _pick(rng, [f"{verb} in the doorway", f"{verb} at the door", f"{verb} in the doorway there"])
        if st["room"] is not None and rng.random() < 0.7:
            r = self.room(st["room"])
            return _pick(rng, [f"{verb} in the {r}", f"{verb} in the middle of the {r}", f"{verb} inside the {r}"])
        return _pick(rng, ["stop there", "wait there", "stop", "stop and wait there"])

    # --- the whole instruction
    def write(self) -> Instruction:
        rng, info = self.rng, self.info
        pieces, turns, n = info["pieces"], info["turns"], info["n"]
        # each piece's leading turn: at its first viewpoint (the initial one for piece 0);
        # sometimes said at the end of the previous piece instead ("... and turn left")
        lead = [self.turn(turns[p["s"]]) for p in pieces]
        tail = [None] * len(pieces)
        for k in range(1, len(pieces)):
            if lead[k] and rng.random() < 0.25:
                tail[k - 1], lead[k] = lead[k], None
        phrases = []
        for k, p in enumerate(pieces):
            ph = self.piece(p, lead[k])
            if tail[k]:
                ph += f" and {tail[k]}"
            phrases.append(ph)
        # group consecutive pieces into 1..4 movement chunks
        m = len(pieces)
        w = np.array([1.0, 3.0, 3.0, 2.0, 1.0])[:min(m, 5)]
        n_chunks = 1 + int(rng.choice(len(w), p=w / w.sum()))
        cuts = sorted(rng.choice(np.arange(1, m), n_chunks - 1, replace=False).tolist()) if n_chunks > 1 else []
        bounds = [0, *cuts, m]
        chunks, views = [], []
        for a, b in zip(bounds, bounds[1:]):
            joined = phrases[a]
            for ph in phrases[a + 1:b]:
                joined += _pick(rng, [" and ", " then ", " and then ", ", then ", ", ", ", and "]) + ph
            chunks.append(joined)
            views.append([pieces[a]["s"] + 1, pieces[b - 1]["e"] + 1])
        stop = self.stop()
        if len(chunks) == 1 or rng.random() < 0.5:
            chunks.append(stop)
            views.append([n, n])
        else:
            chunks[-1] += " and " + stop
        # render: chunks become clauses or sentences; connectors are part of the tokens
        text = ""
        for k, c in enumerate(chunks):
            if k == 0:
                text = c[0].upper() + c[1:]
                continue
            sep = _pick(rng, [". ", ", ", ", then ", ". then ", ". ", " and "])
            if sep.startswith(". "):
                rest = sep[2:] + c
                text += ". " + rest[0].upper() + rest[1:]
                chunks[k] = rest
            else:
                chunks[k] = sep.lstrip(", ") + c
                text += sep + c
        text += "."
        subs = [tokenize(c) for c in chunks]
        return Instruction(text, subs, views)

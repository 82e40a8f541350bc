"""The embedded world's scene description: the one data structure shared by the house
generator (`generate.py`), the renderer (`render.py`) and the writers (`write.py`).

Conventions (same as Matterport3D, so that everything downstream is dataset-agnostic):
- world frame: metres, z up, the floor at z = 0;
- a viewpoint's (x, y, z) is the *camera* position; camera height above the floor is
  `CAMERA_HEIGHT` (1.5 m), stored as the connectivity `height`;
- heading is measured clockwise from +y (heading 0 looks along +y, pi/2 along +x),
  elevation is positive looking up: the Matterport3D simulator's convention.

Everything is an axis-aligned box (walls, floor, ceiling, objects). That keeps ray casting,
ground-truth boxes and 3-D extents exact and trivially comparable.
"""
from __future__ import annotations

from dataclasses import dataclass, field

CAMERA_HEIGHT = 1.5
WALL_HEIGHT = 2.6


def snap_mm(v: float) -> float:
    """A coordinate on the millimetre grid (exact "rests on" / "touches" after a JSON round trip)."""
    return round(float(v), 3)


def snap_extent(v: float) -> float:
    """Extents snap to 2 mm so that half extents (centre <-> faces) stay on the mm grid."""
    return round(round(float(v) / 0.002) * 0.002, 3)


@dataclass(frozen=True)
class Box:
    """Axis-aligned box by centre and full extents (metres)."""

    center: tuple[float, float, float]
    extent: tuple[float, float, float]

    @property
    def lo(self) -> tuple[float, float, float]:
        return tuple(c - e / 2 for c, e in zip(self.center, self.extent))

    @property
    def hi(self) -> tuple[float, float, float]:
        return tuple(c + e / 2 for c, e in zip(self.center, self.extent))


@dataclass(frozen=True)
class Room:
    room_id: int
    type: str  # "bedroom", "kitchen", "living room", ... (lower case, may contain spaces)
    x0: float
    y0: float
    x1: float
    y1: float

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        return self.x0 + margin <= x <= self.x1 - margin and self.y0 + margin <= y <= self.y1 - margin


@dataclass(frozen=True)
class Door:
    """A doorway: a gap in the wall between two rooms, centred at (x, y)."""

    door_id: int
    room_a: int
    room_b: int
    x: float
    y: float
    width: float
    axis: str  # "x" if the wall it sits in runs along x, else "y"


@dataclass(frozen=True)
class Obj:
    object_id: int  # >= 1; the renderer's instance id for this object
    class_name: str  # a Visual Genome object name (objects_vocab.txt)
    room_id: int
    box: Box
    color: tuple[int, int, int]  # base RGB 0..255
    supported_by: int | None = None  # object_id it stands on (lamp on nightstand), else floor


@dataclass(frozen=True)
class Viewpoint:
    viewpoint: str  # 32 hex characters, like Matterport3D pano ids
    x: float
    y: float
    z: float  # camera z = floor + CAMERA_HEIGHT
    room_id: int  # room it is in (a doorway viewpoint belongs to the room on its +x/+y side)
    kind: str = "room"  # "room" or "door"


@dataclass
class House:
    scan: str  # 11 alphanumeric characters, like Matterport3D scan ids
    rooms: list[Room]
    doors: list[Door]
    walls: list[Box]  # wall segments (with door gaps already cut out)
    objects: list[Obj]
    viewpoints: list[Viewpoint]
    # undirected navigation edges between viewpoint indices (line of sight clear, <= ~3 m)
    edges: list[tuple[int, int]] = field(default_factory=list)

    def structure_boxes(self) -> list[Box]:
        """Floor, ceiling and walls: everything that is not an object (instance id 0)."""
        xs = [r.x0 for r in self.rooms] + [r.x1 for r in self.rooms]
        ys = [r.y0 for r in self.rooms] + [r.y1 for r in self.rooms]
        x0, x1, y0, y1 = min(xs) - 0.5, max(xs) + 0.5, min(ys) - 0.5, max(ys) + 0.5
        cx, cy, ex, ey = (x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0
        floor = Box((cx, cy, -0.05), (ex, ey, 0.1))
        ceiling = Box((cx, cy, WALL_HEIGHT + 0.05), (ex, ey, 0.1))
        return [floor, ceiling, *self.walls]

    def room(self, room_id: int) -> Room:
        return next(r for r in self.rooms if r.room_id == room_id)


# --- serialisation: the world writes one JSON per house so later stages (rendering,
# ground-truth measurement) can reload the exact scene without regenerating it.

def house_to_dict(h: House) -> dict:
    def box(b: Box) -> dict:
        return {"center": list(b.center), "extent": list(b.extent)}

    return {
        "scan": h.scan,
        "rooms": [vars(r) for r in h.rooms],
        "doors": [vars(d) for d in h.doors],
        "walls": [box(w) for w in h.walls],
        "objects": [
            {"object_id": o.object_id, "class_name": o.class_name, "room_id": o.room_id,
             "box": box(o.box), "color": list(o.color), "supported_by": o.supported_by}
            for o in h.objects
        ],
        "viewpoints": [vars(v) for v in h.viewpoints],
        "edges": [list(e) for e in h.edges],
    }


def house_from_dict(d: dict) -> House:
    def box(b: dict) -> Box:
        return Box(tuple(b["center"]), tuple(b["extent"]))

    return House(
        scan=d["scan"],
        rooms=[Room(**r) for r in d["rooms"]],
        doors=[Door(**x) for x in d["doors"]],
        walls=[box(w) for w in d["walls"]],
        objects=[
            Obj(o["object_id"], o["class_name"], o["room_id"], box(o["box"]),
                tuple(o["color"]), o["supported_by"])
            for o in d["objects"]
        ],
        viewpoints=[Viewpoint(**v) for v in d["viewpoints"]],
        edges=[tuple(e) for e in d["edges"]],
    )

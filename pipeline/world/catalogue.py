"""What the embedded world furnishes its rooms with: object classes and room templates.

Every class name is a Visual Genome object name (the first synonym of a line of the
bottom-up-attention `objects_vocab.txt`), so a detector trained on Visual Genome labels
and the world's ground truth share one label space. `check_vocab` verifies that against
the file; the generator itself needs no data file (the world is the offline default).

Sizes are (along the wall, away from the wall, height) in metres, the nominal size of a
real piece of furniture; the generator scales each instance by a few per cent.
"""
from __future__ import annotations

import colorsys
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import InputError


@dataclass(frozen=True)
class ClassSpec:
    name: str                       # Visual Genome object name
    size: tuple[float, float, float]
    salience: float                 # how likely a person names it as a landmark (0..1)
    words: tuple[str, ...] = ()     # surface forms for instructions (default: the name)
    plural: str | None = None       # plural surface form (default: name + "s")
    mass: bool = False              # referred to as a whole ("the stairs"), never counted
    hang_z: tuple[float, float] | None = None  # centre height range of a wall-hung class

    @property
    def forms(self) -> tuple[str, ...]:
        return self.words or (self.name,)

    @property
    def plural_form(self) -> str:
        if self.mass:
            return self.forms[0]
        if self.plural:
            return self.plural
        w = self.forms[0]
        return w + ("es" if w.endswith(("s", "sh", "ch", "x")) else "s")


def _c(name, size, salience, words=(), plural=None, mass=False, hang_z=None) -> ClassSpec:
    return ClassSpec(name, size, salience, tuple(words), plural, mass, hang_z)


# Order matters only for the class colours (golden-ratio hue sequence over this order).
CLASSES: dict[str, ClassSpec] = {c.name: c for c in [
    _c("bed", (1.6, 2.0, 0.55), 1.0, ("bed",)),
    _c("pillow", (0.6, 0.4, 0.16), 0.3, ("pillow",)),
    _c("blanket", (1.4, 0.9, 0.06), 0.2, ("blanket",)),
    _c("nightstand", (0.5, 0.45, 0.56), 0.6, ("nightstand", "night stand", "bedside table")),
    _c("lamp", (0.3, 0.3, 0.5), 0.5, ("lamp",)),
    _c("dresser", (1.2, 0.5, 0.86), 0.8, ("dresser", "chest of drawers")),
    _c("closet", (1.4, 0.6, 2.2), 0.7, ("closet", "wardrobe")),
    _c("mirror", (0.7, 0.04, 0.9), 0.6, ("mirror",), hang_z=(1.35, 1.6)),
    _c("picture", (0.8, 0.04, 0.6), 0.6, ("picture", "painting", "framed picture"), hang_z=(1.45, 1.7)),
    _c("window", (1.1, 0.04, 1.1), 0.5, ("window",), hang_z=(1.35, 1.55)),
    _c("clock", (0.36, 0.04, 0.36), 0.4, ("clock", "wall clock"), hang_z=(1.9, 2.1)),
    _c("toilet", (0.42, 0.7, 0.76), 1.0, ("toilet",)),
    _c("sink", (0.6, 0.5, 0.86), 0.9, ("sink",)),
    _c("bathtub", (1.7, 0.76, 0.56), 1.0, ("bathtub", "tub", "bath tub")),
    _c("shower", (0.9, 0.9, 2.1), 0.9, ("shower",)),
    _c("towel", (0.5, 0.06, 0.7), 0.4, ("towel",), hang_z=(1.0, 1.25)),
    _c("toilet paper", (0.14, 0.12, 0.14), 0.1, ("toilet paper",), mass=True, hang_z=(0.65, 0.75)),
    _c("trash can", (0.3, 0.3, 0.4), 0.3, ("trash can", "garbage can", "bin")),
    _c("cabinet", (0.9, 0.45, 0.9), 0.6, ("cabinet", "cupboard")),
    _c("refrigerator", (0.8, 0.74, 1.8), 1.0, ("fridge", "refrigerator")),
    _c("oven", (0.76, 0.64, 0.9), 0.9, ("oven",)),
    _c("stove", (0.72, 0.58, 0.04), 0.8, ("stove", "stovetop", "cooktop")),
    _c("pot", (0.28, 0.28, 0.18), 0.2, ("pot",)),
    _c("counter", (2.0, 0.62, 0.92), 0.9, ("counter", "kitchen counter", "countertop")),
    _c("microwave", (0.5, 0.36, 0.3), 0.6, ("microwave",)),
    _c("kettle", (0.22, 0.18, 0.26), 0.2, ("kettle",)),
    _c("toaster", (0.3, 0.2, 0.2), 0.2, ("toaster",)),
    _c("dishwasher", (0.6, 0.6, 0.86), 0.5, ("dishwasher",)),
    _c("island", (1.6, 0.9, 0.92), 1.0, ("island", "kitchen island")),
    _c("stool", (0.4, 0.4, 0.66), 0.4, ("stool", "bar stool")),
    _c("couch", (2.0, 0.9, 0.84), 1.0, ("couch", "sofa")),
    _c("cushion", (0.44, 0.16, 0.4), 0.2, ("cushion",)),
    _c("coffee table", (1.1, 0.6, 0.44), 0.8, ("coffee table",)),
    _c("rug", (2.0, 1.4, 0.02), 0.3, ("rug", "carpet")),
    _c("tv stand", (1.4, 0.44, 0.5), 0.6, ("tv stand", "tv cabinet")),
    _c("television", (1.1, 0.12, 0.66), 0.9, ("tv", "television")),
    _c("armchair", (0.86, 0.86, 0.9), 0.8, ("armchair", "easy chair")),
    _c("end table", (0.5, 0.5, 0.56), 0.5, ("end table", "side table")),
    _c("bookshelf", (0.9, 0.36, 1.9), 0.9, ("bookshelf", "bookcase", "shelves"), plural="bookshelves"),
    _c("books", (0.3, 0.2, 0.22), 0.2, ("books",), mass=True),
    _c("fireplace", (1.4, 0.5, 1.1), 1.0, ("fireplace",)),
    _c("plant", (0.5, 0.5, 1.1), 0.7, ("plant", "potted plant")),
    _c("vase", (0.2, 0.2, 0.34), 0.3, ("vase",)),
    _c("table", (1.6, 0.9, 0.76), 1.0, ("table", "dining table")),
    _c("chair", (0.46, 0.46, 0.9), 0.6, ("chair",)),
    _c("chandelier", (0.7, 0.7, 0.5), 0.6, ("chandelier",)),
    _c("ceiling fan", (1.1, 1.1, 0.26), 0.4, ("ceiling fan", "fan")),
    _c("bowl", (0.3, 0.3, 0.12), 0.2, ("bowl",)),
    _c("candle", (0.08, 0.08, 0.22), 0.1, ("candle",)),
    _c("desk", (1.4, 0.7, 0.76), 1.0, ("desk",)),
    _c("monitor", (0.56, 0.2, 0.42), 0.5, ("monitor", "computer screen")),
    _c("keyboard", (0.44, 0.16, 0.04), 0.2, ("keyboard",)),
    _c("computer", (0.2, 0.46, 0.46), 0.5, ("computer",)),
    _c("laptop", (0.34, 0.24, 0.03), 0.3, ("laptop",)),
    _c("office chair", (0.6, 0.6, 1.0), 0.6, ("office chair", "desk chair")),
    _c("printer", (0.46, 0.4, 0.24), 0.3, ("printer",)),
    _c("washer", (0.6, 0.62, 0.86), 1.0, ("washer", "washing machine")),
    _c("basket", (0.46, 0.34, 0.34), 0.3, ("basket", "laundry basket")),
    _c("shelf", (1.0, 0.4, 1.8), 0.6, ("shelf", "shelving unit"), plural="shelves"),
    _c("towels", (0.36, 0.26, 0.16), 0.2, ("towels",), mass=True),
    _c("bench", (1.2, 0.4, 0.46), 0.7, ("bench",)),
    _c("shoes", (0.32, 0.28, 0.12), 0.2, ("shoes",), mass=True),
    _c("coat", (0.5, 0.14, 0.9), 0.3, ("coat",), hang_z=(1.25, 1.4)),
    _c("stairs", (1.0, 0.28, 0.26), 1.0, ("stairs", "staircase", "steps"), mass=True),
]}

FLAT_HEIGHT = 0.05  # objects this thin (rugs) never block walking or standing


def class_colors(names=None) -> dict[str, tuple[int, int, int]]:
    """Base RGB per class, fixed by the class's position in CLASSES (independent of the seed).

    Hues walk the golden-ratio sequence so neighbours in the list are far apart on the
    colour wheel; saturation and value alternate so classes with close hues still differ.
    Saturation stays >= 0.5 so no class looks like the (grey/beige) walls and floor.
    """
    out = {}
    for i, name in enumerate(CLASSES):
        h = (0.07 + i * 0.6180339887) % 1.0
        s = (0.55, 0.85, 0.7)[i % 3]
        v = (0.9, 0.6, 0.75)[(i // 3) % 3]
        r, g, b = colorsys.hsv_to_rgb(h, s, v)
        out[name] = (int(round(r * 255)), int(round(g * 255)), int(round(b * 255)))
    return out if names is None else {n: out[n] for n in names}


CLASS_COLORS = class_colors()


@dataclass(frozen=True)
class Item:
    """One line of a room template.

    place: "wall" (back against a wall), "corner", "floor" (free standing), "hung" (on a
    wall, above the floor), "ceiling", "flight" (a staircase along a wall), or a relation to
    an already placed `parent` class: "on" (stands on its top), "beside" (next to it along
    the same wall), "front" (in front of it, facing it), "opposite" (against the facing
    wall), "around" (chairs around a table). For relations, `prob` and `count` are per
    parent instance.
    """

    cls: str
    place: str
    prob: float = 1.0
    count: tuple[int, int] = (1, 1)
    parent: str | None = None
    anchor: str = "any"  # for "on": "back" (wall side of the parent), "front", "any"
    exterior: bool = False  # "hung" only on outside walls (windows)


def _i(cls, place, prob=1.0, count=(1, 1), parent=None, anchor="any", exterior=False) -> Item:
    return Item(cls, place, prob, count, parent, anchor, exterior)


ROOM_TEMPLATES: dict[str, list[Item]] = {
    "bedroom": [
        _i("bed", "wall"),
        _i("pillow", "on", 0.9, (1, 2), "bed", "back"),
        _i("blanket", "on", 0.5, parent="bed", anchor="front"),
        _i("nightstand", "beside", 0.85, (1, 2), "bed"),
        _i("lamp", "on", 0.75, parent="nightstand"),
        _i("dresser", "wall", 0.7),
        _i("mirror", "hung", 0.35),
        _i("closet", "wall", 0.45),
        _i("picture", "hung", 0.6, (1, 2)),
        _i("window", "hung", 0.7, exterior=True),
        _i("clock", "hung", 0.2),
        _i("chair", "corner", 0.3),
        _i("rug", "floor", 0.25),
        _i("ceiling fan", "ceiling", 0.3),
    ],
    "bathroom": [
        _i("toilet", "wall"),
        _i("sink", "wall"),
        _i("mirror", "hung", 0.8),
        _i("bathtub", "corner", 0.65),
        _i("shower", "corner", 0.4),
        _i("towel", "hung", 0.7, (1, 2)),
        _i("toilet paper", "hung", 0.4),
        _i("trash can", "corner", 0.4),
        _i("cabinet", "wall", 0.25),
        _i("window", "hung", 0.3, exterior=True),
    ],
    "kitchen": [
        _i("counter", "wall", 1.0, (1, 2)),
        _i("refrigerator", "wall"),
        _i("oven", "wall", 0.9),
        _i("stove", "on", 0.85, parent="oven"),
        _i("pot", "on", 0.4, parent="stove"),
        _i("microwave", "on", 0.8, parent="counter", anchor="back"),
        _i("kettle", "on", 0.4, parent="counter", anchor="back"),
        _i("toaster", "on", 0.3, parent="counter", anchor="back"),
        _i("dishwasher", "wall", 0.5),
        _i("cabinet", "hung", 0.5, (1, 2)),
        _i("island", "floor", 0.35),
        _i("stool", "front", 0.6, (1, 1), "island"),
        _i("window", "hung", 0.4, exterior=True),
        _i("clock", "hung", 0.25),
        _i("trash can", "corner", 0.4),
    ],
    "living room": [
        _i("couch", "wall"),
        _i("cushion", "on", 0.6, (1, 2), "couch", "back"),
        _i("rug", "front", 0.55, parent="couch"),
        _i("coffee table", "on", 0.9, parent="rug"),
        _i("coffee table", "front", 0.7, parent="couch"),
        _i("vase", "on", 0.35, parent="coffee table"),
        _i("books", "on", 0.3, parent="coffee table"),
        _i("tv stand", "opposite", 0.8, parent="couch"),
        _i("television", "on", 0.9, parent="tv stand", anchor="back"),
        _i("end table", "beside", 0.5, parent="couch"),
        _i("lamp", "on", 0.6, parent="end table"),
        _i("armchair", "wall", 0.6, (1, 2)),
        _i("bookshelf", "wall", 0.4),
        _i("fireplace", "wall", 0.3),
        _i("plant", "corner", 0.6),
        _i("picture", "hung", 0.8, (1, 2)),
        _i("window", "hung", 0.6, (1, 2), exterior=True),
        _i("ceiling fan", "ceiling", 0.3),
    ],
    "dining room": [
        _i("table", "floor"),
        _i("chair", "around", 1.0, (4, 6), "table"),
        _i("vase", "on", 0.45, parent="table"),
        _i("bowl", "on", 0.4, parent="table"),
        _i("candle", "on", 0.2, parent="table"),
        _i("chandelier", "ceiling", 0.6),
        _i("cabinet", "wall", 0.5),
        _i("picture", "hung", 0.6, (1, 2)),
        _i("plant", "corner", 0.4),
        _i("window", "hung", 0.5, exterior=True),
    ],
    "office": [
        _i("desk", "wall"),
        _i("monitor", "on", 0.8, parent="desk", anchor="back"),
        _i("keyboard", "on", 0.7, parent="desk", anchor="front"),
        _i("laptop", "on", 0.3, parent="desk"),
        _i("lamp", "on", 0.4, parent="desk", anchor="back"),
        _i("office chair", "front", 0.9, parent="desk"),
        _i("computer", "beside", 0.5, parent="desk"),
        _i("bookshelf", "wall", 0.8),
        _i("books", "on", 0.3, parent="bookshelf"),
        _i("cabinet", "wall", 0.4),
        _i("printer", "on", 0.5, parent="cabinet"),
        _i("plant", "corner", 0.4),
        _i("picture", "hung", 0.4),
        _i("window", "hung", 0.5, exterior=True),
        _i("clock", "hung", 0.3),
    ],
    "laundry room": [
        _i("washer", "wall", 1.0, (1, 2)),
        _i("basket", "on", 0.4, parent="washer"),
        _i("towels", "on", 0.3, parent="washer"),
        _i("shelf", "wall", 0.6),
        _i("sink", "wall", 0.5),
        _i("cabinet", "hung", 0.4),
        _i("basket", "corner", 0.3),
        _i("trash can", "corner", 0.3),
    ],
    "hallway": [
        _i("picture", "hung", 0.8, (1, 3)),
        _i("bench", "wall", 0.35),
        _i("shoes", "beside", 0.4, parent="bench"),
        _i("table", "wall", 0.3),
        _i("vase", "on", 0.5, parent="table"),
        _i("lamp", "on", 0.3, parent="table"),
        _i("plant", "corner", 0.4),
        _i("coat", "hung", 0.3),
        _i("rug", "floor", 0.3),
    ],
    "stairs": [
        _i("stairs", "flight"),
        _i("picture", "hung", 0.6),
        _i("plant", "corner", 0.4),
        _i("window", "hung", 0.4, exterior=True),
    ],
}

ROOM_TYPES = tuple(ROOM_TEMPLATES)

# Surface forms of room names in instructions.
ROOM_WORDS: dict[str, tuple[str, ...]] = {
    "bedroom": ("bedroom",),
    "bathroom": ("bathroom", "restroom"),
    "kitchen": ("kitchen",),
    "living room": ("living room", "lounge", "family room"),
    "dining room": ("dining room", "dining area"),
    "office": ("office", "study"),
    "laundry room": ("laundry room", "laundry"),
    "hallway": ("hallway", "hall", "corridor"),
    "stairs": ("stairwell", "landing"),
}


def vocab_names(path) -> list[str]:
    """First name of every line of a Visual Genome `objects_vocab.txt`."""
    path = Path(path)
    names = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        first = line.split(",")[0].strip()
        if not first:
            raise InputError(path, f"line {lineno}", None, "a comma-separated list of object names", line)
        names.append(first)
    return names


def check_vocab(path) -> None:
    """Raise InputError if a class of CLASSES is not a first name in `objects_vocab.txt`."""
    known = set(vocab_names(path))
    missing = [n for n in CLASSES if n not in known]
    if missing:
        raise InputError(path, None, None, "every embedded-world class as a first name of a line",
                         f"missing {missing}")

"""Knowledge triples per view (obj_i - rel_j - obj_k) and per viewpoint (obj - in - room),
and their GloVe encodings: the paper's semantic encoding E_sm.

Input: ``objects`` = detections joined with lifted boxes (LiftBoxes' ``objects3d``), one row
per (scan, viewpoint, view, det) with class_name, score, valid, and the box in the agent's
egocentric frame (``pos_x`` right, ``pos_y`` forward, ``pos_z`` up at the panorama's heading 0,
metres from the camera; extents ``extent_x/y/z`` along the same axes). Relations are judged
as seen *in the view*: positions are first rotated by the view's heading (its bounding-box
extents with them, as the box's extent along the rotated axes).

Geometric relations between two valid boxes A, B of one view (thresholds in metres; the
values are chosen for room-scale objects and documented here, not tuned):
- ``on top of``  A's bottom within ``TOUCH`` = 0.15 of B's top, footprints overlap in x and y;
  the inverse pair gets ``under``.
- ``next to``    horizontal gap between the boxes < ``NEAR`` = 0.6, vertical ranges overlap.
- ``in front of`` A's far face is nearer than B's near face (gap > ``MARGIN`` = 0.2) and their x
  ranges overlap (A occludes/precedes B); the inverse pair gets ``behind``.
- ``left of`` / ``right of``: A's x range lies left/right of B's by > ``MARGIN`` and their depths
  differ by < ``SAME_DEPTH`` = 1.0 (side by side as seen from the viewpoint).
A pair may hold several relations; ``on top of``/``under`` win over the rest.

Objects whose size is only estimated (``size_estimated``, REVERIE's objects on real R2R: a
published centre, no extent) get relations from their 3-D **centres** alone, in the view's
frame (thresholds in metres, chosen for room-scale objects, not tuned):
- ``above``   A's centre is more than ``C_VERT`` = 0.3 higher than B's and their horizontal
  centre distance is below ``C_STACK`` = 0.75 (a picture over a sofa, a lamp on a table); the
  inverse pair gets ``below``.
- ``left of`` / ``right of``: A's centre lies more than ``C_SIDE`` = 0.3 left/right of B's across
  the view, their depths along the view differ by less than ``SAME_DEPTH`` = 1.0, and neither is
  above the other.
- ``near``    none of those holds and the centres are less than ``C_NEAR`` = 1.0 apart.
Their weight is the pair's confidence over (1 + centre distance): the closest pair of a view
is the one selected, where the relation is best defined.
ConceptNet relations (AtLocation, LocatedNear, UsedFor, PartOf, HasA, RelatedTo) join any two
detected classes of a view that the knowledge table relates; a class the table does not
name is looked up by its head noun (the last word: 'dining chair' -> 'chair', 'kitchen
cabinet' -> 'cabinet'), as real Matterport categories are often compounds.

Weight = detection confidence of the pair (product of scores; for ConceptNet also times the
normalised edge weight). As in the paper, the triple of highest weight per view is the one
encoded (``selected``); all triples stay in the table for inspection.
Room triples: the viewpoint's room label (where known) with the most confident valid object
at the viewpoint that ConceptNet places AtLocation that room type, else the most confident
object overall (ties: the nearest); view = -1.
"""
from __future__ import annotations

import re

import numpy as np
import pandas as pd

TOUCH, NEAR, MARGIN, SAME_DEPTH = 0.15, 0.6, 0.2, 1.0
C_VERT, C_STACK, C_SIDE, C_NEAR = 0.3, 0.75, 0.3, 1.0
KEY = ["scan", "viewpoint", "view"]
COLUMNS = ["scan", "viewpoint", "view", "k", "subj", "rel", "obj", "source", "weight", "selected"]
GEOMETRY_RELATIONS = ("on top of", "under", "next to", "in front of", "behind", "left of", "right of")
CENTRE_RELATIONS = ("above", "below", "left of", "right of", "near")


def to_view_frame(objects: pd.DataFrame) -> pd.DataFrame:
    """Agent frame (heading 0) -> the levelled frame of each row's view (x right, y forward)."""
    h = np.deg2rad((objects["view"].to_numpy() % 12) * 30.0)
    c, s = np.cos(h), np.sin(h)
    x, y = objects["pos_x"].to_numpy(), objects["pos_y"].to_numpy()
    ex, ey = objects["extent_x"].to_numpy(), objects["extent_y"].to_numpy()
    return objects.assign(pos_x=x * c - y * s, pos_y=x * s + y * c,
                          extent_x=np.abs(c) * ex + np.abs(s) * ey, extent_y=np.abs(s) * ex + np.abs(c) * ey)


def _pairs(objects: pd.DataFrame) -> pd.DataFrame:
    """All ordered pairs (A, B), A != B, of valid objects in the same view (vectorised self-merge),
    in the view's frame."""
    o = to_view_frame(objects[objects["valid"]])
    cols = KEY + ["det", "class_name", "score", "pos_x", "pos_y", "pos_z", "extent_x", "extent_y", "extent_z"]
    o = o[cols]
    p = o.merge(o, on=KEY, suffixes=("_a", "_b"))
    return p[p["det_a"] != p["det_b"]].reset_index(drop=True)


def _estimated(objects: pd.DataFrame) -> np.ndarray:
    if "size_estimated" not in objects.columns:
        return np.zeros(len(objects), bool)
    return objects["size_estimated"].fillna(False).to_numpy(bool)


def geometry_triples(objects: pd.DataFrame) -> pd.DataFrame:
    """Box relations for measured objects, centre relations for estimated ones (module docstring)."""
    est = _estimated(objects)
    if est.any():
        return _finish([t for t in (_box_triples(objects[~est]), centre_triples(objects[est])) if len(t)])
    return _box_triples(objects)


def centre_triples(objects: pd.DataFrame) -> pd.DataFrame:
    """above / below / left of / right of / near from the 3-D centres, in each view's frame."""
    p = _pairs(objects)
    if p.empty:
        return _empty()
    dx = p["pos_x_a"].to_numpy() - p["pos_x_b"].to_numpy()
    dy = p["pos_y_a"].to_numpy() - p["pos_y_b"].to_numpy()
    dz = p["pos_z_a"].to_numpy() - p["pos_z_b"].to_numpy()
    horiz = np.hypot(dx, dy)
    dist = np.sqrt(horiz ** 2 + dz ** 2)
    above = (dz > C_VERT) & (horiz < C_STACK)
    below = (dz < -C_VERT) & (horiz < C_STACK)
    side = ~(above | below) & (np.abs(dy) < SAME_DEPTH)
    left, right = side & (dx < -C_SIDE), side & (dx > C_SIDE)
    near = ~(above | below | left | right) & (dist < C_NEAR)
    weight = p["score_a"].to_numpy() * p["score_b"].to_numpy() / (1.0 + dist)
    frames = []
    for rel, mask in zip(CENTRE_RELATIONS, (above, below, left, right, near)):
        if mask.any():
            q = p.loc[mask, KEY + ["class_name_a", "class_name_b"]]
            frames.append(q.assign(rel=rel, weight=weight[mask], source="geometry"))
    return _finish(frames)


def _box_triples(objects: pd.DataFrame) -> pd.DataFrame:
    p = _pairs(objects)
    if p.empty:
        return _empty()
    lo = {ax: p[f"pos_{ax}_a"].to_numpy() - p[f"extent_{ax}_a"].to_numpy() / 2 for ax in "xyz"}
    hi = {ax: p[f"pos_{ax}_a"].to_numpy() + p[f"extent_{ax}_a"].to_numpy() / 2 for ax in "xyz"}
    lob = {ax: p[f"pos_{ax}_b"].to_numpy() - p[f"extent_{ax}_b"].to_numpy() / 2 for ax in "xyz"}
    hib = {ax: p[f"pos_{ax}_b"].to_numpy() + p[f"extent_{ax}_b"].to_numpy() / 2 for ax in "xyz"}
    overlap = {ax: (lo[ax] < hib[ax]) & (lob[ax] < hi[ax]) for ax in "xyz"}
    gap = {ax: np.maximum(lob[ax] - hi[ax], lo[ax] - hib[ax]) for ax in "xyz"}  # <0 when overlapping

    on_top = (np.abs(lo["z"] - hib["z"]) < TOUCH) & overlap["x"] & overlap["y"]
    under = (np.abs(hi["z"] - lob["z"]) < TOUCH) & overlap["x"] & overlap["y"]
    stacked = on_top | under
    horiz_gap = np.maximum(np.maximum(gap["x"], gap["y"]), 0.0)
    next_to = ~stacked & (horiz_gap < NEAR) & overlap["z"]
    front = ~stacked & (lob["y"] - hi["y"] > MARGIN) & overlap["x"]
    behind = ~stacked & (lo["y"] - hib["y"] > MARGIN) & overlap["x"]
    same_depth = np.abs(p["pos_y_a"].to_numpy() - p["pos_y_b"].to_numpy()) < SAME_DEPTH
    left = ~stacked & (lob["x"] - hi["x"] > MARGIN) & same_depth
    right = ~stacked & (lo["x"] - hib["x"] > MARGIN) & same_depth

    weight = p["score_a"].to_numpy() * p["score_b"].to_numpy()
    frames = []
    for rel, mask in zip(GEOMETRY_RELATIONS, (on_top, under, next_to, front, behind, left, right)):
        if mask.any():
            q = p.loc[mask, KEY + ["class_name_a", "class_name_b"]]
            frames.append(q.assign(rel=rel, weight=weight[mask], source="geometry"))
    return _finish(frames)


def conceptnet_triples(objects: pd.DataFrame, knowledge: pd.DataFrame) -> pd.DataFrame:
    p = _pairs(objects)
    if p.empty or knowledge.empty:
        return _empty()
    k = knowledge.assign(kw=knowledge["weight"] / knowledge["weight"].max())
    concepts = set(k["subj"]) | set(k["obj"])
    p = p.assign(concept_a=knowledge_names(p["class_name_a"], concepts),
                 concept_b=knowledge_names(p["class_name_b"], concepts))
    m = p[KEY + ["class_name_a", "class_name_b", "concept_a", "concept_b", "score_a", "score_b"]].merge(
        k.rename(columns={"subj": "concept_a", "obj": "concept_b"})[["concept_a", "concept_b", "rel", "kw"]],
        on=["concept_a", "concept_b"])
    if m.empty:
        return _empty()
    m = m.assign(weight=m["score_a"] * m["score_b"] * m["kw"], source="conceptnet")
    return _finish([m[KEY + ["class_name_a", "class_name_b", "rel", "weight", "source"]]])


def knowledge_names(names: pd.Series, concepts: set[str]) -> np.ndarray:
    """The knowledge concept of each class name: itself when the table names it, else its head
    noun (last word) when that is named, else itself (no match)."""
    uniq = pd.unique(names.astype(str))
    look = {n: n if n in concepts or n.split(" ")[-1] not in concepts else n.split(" ")[-1] for n in uniq}
    return names.astype(str).map(look).to_numpy(dtype=object)


def room_triples(objects: pd.DataFrame, rooms: pd.DataFrame, knowledge: pd.DataFrame) -> pd.DataFrame:
    """One obj-in-room triple per viewpoint with a known room. rooms: (scan, viewpoint, room)."""
    cols = ["scan", "viewpoint", "class_name", "score"] + (["distance"] if "distance" in objects.columns else [])
    o = objects[objects["valid"]][cols]
    if "distance" not in o.columns:
        o = o.assign(distance=0.0)
    r = rooms.dropna(subset=["room"])[["scan", "viewpoint", "room"]]
    m = o.merge(r, on=["scan", "viewpoint"])
    if m.empty:
        return _empty()
    at = knowledge[knowledge["rel"] == "AtLocation"][["subj", "obj"]].drop_duplicates()
    at = at.rename(columns={"subj": "concept", "obj": "room"}).assign(prior=1.0)
    m = m.assign(concept=knowledge_names(m["class_name"], set(at["concept"])))
    m = m.merge(at, on=["concept", "room"], how="left").fillna({"prior": 0.0})
    # rank: ConceptNet-consistent objects first, then by confidence, then the nearest
    m = m.sort_values(["scan", "viewpoint", "prior", "score", "distance", "class_name"],
                      ascending=[True, True, False, False, True, True], kind="stable")
    m = m.drop_duplicates(["scan", "viewpoint"])
    out = pd.DataFrame({"scan": m["scan"], "viewpoint": m["viewpoint"], "view": -1, "k": 0,
                        "subj": m["class_name"], "rel": "in", "obj": m["room"], "source": "room",
                        "weight": m["score"], "selected": True})
    return out[COLUMNS].reset_index(drop=True)


def _finish(frames: list[pd.DataFrame]) -> pd.DataFrame:
    frames = [f for f in frames if len(f)]
    if not frames:
        return _empty()
    t = pd.concat(frames, ignore_index=True).rename(columns={"class_name_a": "subj", "class_name_b": "obj"})
    t = t.sort_values(KEY + ["weight", "source", "rel", "subj", "obj"],
                      ascending=[True, True, True, False, True, True, True, True], kind="stable")
    t["k"] = t.groupby(KEY).cumcount()
    t["selected"] = t["k"] == 0
    return t[COLUMNS].reset_index(drop=True)


def all_triples(objects, knowledge, rooms) -> pd.DataFrame:
    """Geometry + ConceptNet triples per view (re-ranked together) and room triples per viewpoint."""
    if objects.empty:
        return _empty()
    views = pd.concat([geometry_triples(objects), conceptnet_triples(objects, knowledge)], ignore_index=True)
    if len(views):
        views = _finish([views.rename(columns={"subj": "class_name_a", "obj": "class_name_b"})
                         .drop(columns=["k", "selected"])])
    parts = [t for t in (views, room_triples(objects, rooms, knowledge)) if len(t)]
    return pd.concat(parts, ignore_index=True) if parts else _empty()


def encode_triples(triples: pd.DataFrame, glove) -> pd.DataFrame:
    """Selected triples -> their encoding G(subj); G(rel); G(obj) as a (3D,) float32 per row."""
    sel = triples[triples["selected"]].reset_index(drop=True)
    rel_words = [relation_words(r) for r in sel["rel"]]
    enc = np.concatenate([glove.encode(sel["subj"].tolist()), glove.encode(rel_words),
                          glove.encode(sel["obj"].tolist())], axis=1)
    sel = sel.copy()
    sel["encoding"] = list(enc)
    return sel


def relation_words(rel: str) -> str:
    """'AtLocation' -> 'at location' (GloVe has the words, not ConceptNet's CamelCase)."""
    return re.sub(r"(?<=[a-z])(?=[A-Z])", " ", rel).lower()


def _empty() -> pd.DataFrame:
    return pd.DataFrame({c: pd.Series(dtype=t) for c, t in zip(
        COLUMNS, ["object", "object", "int64", "int64", "object", "object", "object", "object", "float64", "bool"])})

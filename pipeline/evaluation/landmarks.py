"""Landmark grounding: does a generated instruction name objects that are actually there?

The objects *visible along a path* are the classes seen from its viewpoints:
- embedded world: the ground-truth classes in the renders of its viewpoints (instance
  buffers, at least ``min_pixels`` pixels; :func:`visible_classes`);
- real R2R: the classes of REVERIE's boxes at its viewpoints (``boxes/detections.parquet``;
  :func:`reverie_vocabulary`, :func:`visible_keys`).

A mention is a landmark name (one to three words, a plural last word folded to its singular)
found in the instruction's R2R tokens, longest name first. Per model and split:
- ``landmark_precision``: mentions that are visible along the path / all mentions;
- ``landmark_recall``: distinct visible classes named / distinct visible classes that the
  human references of the path name (the ones worth naming);
- ``landmark_ref_precision``: mentions of a class that some human reference of the path
  names / all mentions. Visibility alone rewards naming the commonest objects (a speaker
  that always says "the doorway next to the pictures" is right wherever pictures hang
  along the path); this one asks whether a person describing the walk named it too;
- ``mentions_per_instruction``.

The human ceiling (:func:`human_landmark_scores`): every human reference scored like a
generation, its "references" being the *other* references of its path (leave one out), so a
person is held to what the others named, as a model is held to what all of them named. It is a
ceiling in practice, not by construction: a speaker naming only what every reference names can
exceed the humans' ``landmark_ref_precision``, since people disagree about what to name.

Real-data vocabulary (:func:`reverie_vocabulary`). A REVERIE class is a clean Matterport
category (``category_mapping.tsv``). Names: every category and every raw label of the mapping
(the raw labels are the synonyms annotators wrote: "couch" -> sofa, "painting" -> picture,
"fridge" -> refrigerator). Categories are compared through a *key*: the category's mpcat40
class where that class is specific ("dining chair", "armchair" -> chair; "doorway", "archway"
-> door; "staircase", "steps" -> stairs), else (mpcat40 objects / misc / furniture / appliances
/ void / unlabeled, and the surfaces wall / floor / ceiling, whose mpcat40 lumps rugs with
floors) the category itself, or the key of its last word where that is a category with a
specific key ("wall tv" -> tv_monitor). Left out of the vocabulary: names that are not things
in R2R's use (room and place words, which the room grounding scores; direction and part nouns;
words R2R writes mostly as verbs or numbers: :data:`NOT_LANDMARKS`), keys REVERIE does not
annotate (``EXCLUDED_MPCAT40``: walls, floors with their rugs, ceilings, doors; SOURCES.md),
and keys no box of the detections table has (a mention of them could never be checked).
"""
from __future__ import annotations

from typing import Iterable, Mapping

import numpy as np
import pandas as pd

from pipeline.language.nlp import r2r_tokenize
from pipeline.language.referral import NON_LANDMARKS, ROOM_NAMES

MAX_WORDS = 3
# mpcat40 classes too broad (or, for surfaces, too mixed) to stand for what a person names
GENERIC_MPCAT40 = frozenset({"objects", "misc", "furniture", "appliances", "void", "unlabeled",
                             "wall", "floor", "ceiling"})
# REVERIE leaves out walls, floors (rugs and carpets are mpcat40 floor), ceilings and most doors
# (SOURCES.md): a mention of them can almost never be checked (measured on R2R val_unseen: 4 % of
# the humans' 1,565 door mentions and 3 % of their rug/carpet ones are visible along the path)
EXCLUDED_MPCAT40 = ("wall", "floor", "ceiling", "door")
STAIR_WORDS = frozenset({"stairs", "stair", "staircase", "stairway", "steps"})
# raw Matterport labels that R2R instructions use mostly as verbs, numbers, places or parts
NOT_LANDMARKS = frozenset(
    (ROOM_NAMES - STAIR_WORDS) | NON_LANDMARKS
    | {"stand", "cross", "can", "step", "three", "base", "case", "edge", "wood", "stone", "open", "room",
       "entry", "exit", "way", "hall", "object", "objects", "thing", "stuff", "unknown", "clutter",
       "decoration", "decor", "item", "pool", "sitting area", "seating area"})


def _names(classes: Iterable[str], terms: Mapping[str, str | None] | None) -> dict[tuple[str, ...], str | None]:
    """token tuple -> class; ``terms`` (name -> class, or None for a name that is matched so its
    words are not read as a shorter name, but counts as no landmark) where given, else every
    class names itself."""
    src = terms if terms is not None else {c: c for c in classes}
    return {tuple(n.split()): c for n, c in src.items() if 0 < len(n.split()) <= MAX_WORDS}


def _mentions(tokens: list[str], names: dict[tuple[str, ...], str]) -> list[str]:
    out, i = [], 0
    lengths = sorted({len(k) for k in names}, reverse=True) or [1]
    while i < len(tokens):
        for n in lengths:
            key = tuple(tokens[i:i + n])
            if len(key) < n:
                continue
            if key not in names and key[-1].endswith("s"):
                folded = key[:-1] + (key[-1][:-1],)
                key = folded if folded in names else key
            if key in names:
                if names[key] is not None:  # None: a name that is no landmark, its words consumed
                    out.append(names[key])
                i += n
                break
        else:
            i += 1
    return out


def reference_mentions(references: pd.DataFrame, classes: list[str], terms: Mapping[str, str] | None = None) -> dict:
    """path_id -> classes its human references name (what :func:`landmark_scores` recalls
    against); compute once per split and pass as ``ref_named`` when scoring several models."""
    names = _names(classes, terms)
    out: dict = {}
    for pid, t in zip(references.path_id, references.text):
        out.setdefault(pid, set()).update(_mentions(r2r_tokenize(t), names))
    return out


def text_mentions(texts: Iterable[str], classes: Iterable[str],
                  terms: Mapping[str, str | None] | None = None) -> list[list[str]]:
    """The landmark classes each text names, in order (R2R tokenisation, longest name first)."""
    names = _names(classes, terms)
    return [_mentions(r2r_tokenize(str(t)), names) for t in texts]


def path_visible(paths: pd.DataFrame, visible: dict) -> dict:
    """path_id -> the classes visible at any viewpoint of the path (``visible``: (scan, viewpoint) -> classes)."""
    return {pid: set().union(*[visible.get((scan, v), set()) for v in path])
            for pid, scan, path in zip(paths.path_id, paths.scan, paths.path)}


def _aggregate(pids, mention_lists, vis_path: dict, named_of) -> dict:
    """The four scores from per-text mentions; ``named_of(i, pid)``: the classes the references
    that text ``i`` is held to name."""
    n_ment = n_ok = n_ref = rec_num = rec_den = 0
    for i, (pid, m) in enumerate(zip(pids, mention_lists)):
        vis = vis_path.get(pid, set())
        named = named_of(i, pid)
        n_ment += len(m)
        n_ok += sum(x in vis for x in m)
        n_ref += sum(x in named for x in m)
        worth = named & vis
        rec_den += len(worth)
        rec_num += len(worth & set(m))
    return {"landmark_precision": n_ok / n_ment if n_ment else float("nan"),
            "landmark_recall": rec_num / rec_den if rec_den else float("nan"),
            "landmark_ref_precision": n_ref / n_ment if n_ment else float("nan"),
            "mentions_per_instruction": n_ment / max(len(pids), 1), "n": int(len(pids))}


def landmark_scores(texts: pd.DataFrame, paths: pd.DataFrame, visible: dict[tuple[str, str], set[str]],
                    classes: list[str], references: pd.DataFrame | None = None, ref_named: dict | None = None,
                    terms: Mapping[str, str] | None = None) -> dict:
    """texts: (path_id, text) one per path; paths: (path_id, scan, path); visible: (scan, vp) -> classes;
    references: (path_id, text) human instructions (for recall), or ``ref_named`` from
    :func:`reference_mentions`; terms: name -> class (synonyms; default: the class names)."""
    names = _names(classes, terms)
    if ref_named is None:
        ref_named = reference_mentions(references, classes, terms) if references is not None else {}
    seen: dict = {}  # greedy speakers repeat texts: find the mentions of each once
    ments = []
    for t in texts.text:
        t = str(t)
        if t not in seen:
            seen[t] = _mentions(r2r_tokenize(t), names)
        ments.append(seen[t])
    r = _aggregate(list(texts.path_id), ments, path_visible(paths, visible), lambda i, pid: ref_named.get(pid, set()))
    if not ref_named:
        r["landmark_ref_precision"] = float("nan")
    return r


def human_landmark_scores(references: pd.DataFrame, paths: pd.DataFrame, visible: dict, classes: list[str],
                          terms: Mapping[str, str] | None = None) -> dict:
    """The humans' own figures (module docstring): each reference against the other references
    of its path. Paths with a single reference have nothing to be held to and are left out."""
    names = _names(classes, terms)
    refs = references[references.groupby("path_id")["path_id"].transform("size") > 1]
    pids = list(refs.path_id)
    ments = [_mentions(r2r_tokenize(str(t)), names) for t in refs.text]
    by_path: dict = {}
    for i, pid in enumerate(pids):
        by_path.setdefault(pid, []).append(i)

    def others(i, pid):
        return set().union(*[set(ments[j]) for j in by_path[pid] if j != i])

    return _aggregate(pids, ments, path_visible(paths, visible), others)


def visible_classes(gt_boxes: pd.DataFrame, class_names: dict[int, str], min_pixels: int = 20) -> dict:
    """(scan, viewpoint) -> set of class names visible in any of its 36 views."""
    g = gt_boxes[gt_boxes["n_pixels"] >= min_pixels]
    out: dict = {}
    for (s, v), cls in g.groupby(["scan", "viewpoint"])["class_id"]:
        out[(s, v)] = {class_names[int(c)] for c in np.unique(cls) if int(c) in class_names}
    return out


# ----------------------------------------------------------------------------- real data (REVERIE)

def category_mpcat40(mapping: pd.DataFrame) -> dict[str, str]:
    """category -> its mpcat40 class; a category whose raw labels disagree takes the class most of
    them have (then the first by name)."""
    m = mapping[["category", "mpcat40"]].astype(str)
    n = m.groupby(["category", "mpcat40"]).size().rename("n").reset_index()
    n = n.sort_values(["category", "n", "mpcat40"], ascending=[True, False, True], kind="stable")
    n = n.drop_duplicates("category")
    return dict(zip(n["category"], n["mpcat40"]))


def category_keys(mapping: pd.DataFrame) -> dict[str, str]:
    """category -> comparison key (module docstring). ``mapping``: as read by
    ``pipeline.perception.reverie.read_category_mapping`` (category, mpcat40 per raw label)."""
    mp = category_mpcat40(mapping)
    specific = {c: m for c, m in mp.items() if m not in GENERIC_MPCAT40}
    keys = {}
    for c in mp:
        if c in specific:
            keys[c] = specific[c]
        else:
            head = c.split()[-1] if c.split() else c
            keys[c] = specific.get(head, c) if head != c else c
    return keys


def reverie_vocabulary(mapping: pd.DataFrame, detections: pd.DataFrame,
                       exclude_mpcat40: Iterable[str] = EXCLUDED_MPCAT40
                       ) -> tuple[list[str], dict[str, str | None], dict[str, str]]:
    """(classes = the keys, terms = name -> key or None, key_of = category -> key) for real R2R
    (module docstring). Names of left-out things map to None: "glass doors" is read as one
    name and does not count as "glass"."""
    key_of = category_keys(mapping)
    excluded = set(exclude_mpcat40)
    cat_mp = category_mpcat40(mapping)
    present = {key_of.get(str(c), str(c)) for c in detections["class_name"].unique()}
    terms: dict[str, str | None] = {}
    raw = [(str(r), str(c)) for r, c in zip(mapping.index, mapping["category"])]
    # raw labels first (what annotators called the object: "painting" is a picture), then categories
    for name, c in raw + [(c, c) for c in key_of]:
        name = " ".join(name.lower().replace("#", " ").split())
        if not name or name in terms or not all(w.isalpha() for w in name.split()):
            continue  # '/', '?', digits: annotation notes, never written in an instruction
        k = key_of.get(c, c)
        if name in NOT_LANDMARKS or k in excluded or cat_mp.get(c) in excluded or k not in present:
            terms[name] = None
        else:
            terms[name] = k
    return sorted({k for k in terms.values() if k is not None}), terms, key_of


def visible_keys(detections: pd.DataFrame, key_of: Mapping[str, str]) -> dict[tuple[str, str], set[str]]:
    """(scan, viewpoint) -> keys of the classes of its boxes (any of its 36 views)."""
    d = detections[["scan", "viewpoint", "class_name"]].drop_duplicates()
    k = d["class_name"].astype(str).map(lambda c: key_of.get(c, c))
    out: dict = {}
    for s, v, key in zip(d["scan"], d["viewpoint"], k):
        out.setdefault((s, v), set()).add(key)
    return out

"""Detector class vocabularies (Visual Genome's ``objects_vocab.txt`` and compact ones).

A vocabulary is a list of class names whose index is the detector's class id; index 0 is
always the background, as torchvision and bottom-up-attention both require. In
``objects_vocab.txt`` line i (0-based) lists comma-separated synonyms of class i + 1; the
first synonym is the display name (bottom-up-attention does the same).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

from pipeline.errors import InputError

BACKGROUND = "__background__"


def _read_lines(path: str | os.PathLike) -> list[list[str]]:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, None, None, "an existing vocabulary file (one class a line, comma-separated synonyms)")
    out = []
    for i, line in enumerate(path.read_text(encoding="utf-8").splitlines()):
        syn = [s.strip().lower() for s in line.split(",") if s.strip()]
        if not syn:
            raise InputError(path, f"line {i + 1}", None, "at least one class name", line)
        out.append(syn)
    if not out:
        raise InputError(path, None, None, "at least one class line", "an empty file")
    return out


def load_vocab(path: str | os.PathLike) -> list[str]:
    """Class names by class id: ``[BACKGROUND, first synonym of line 1, ...]``."""
    return [BACKGROUND] + [syn[0] for syn in _read_lines(path)]


def load_vocab_synonyms(path: str | os.PathLike) -> dict[str, int]:
    """Every synonym (lower case) -> class id. A synonym listed on two lines keeps the
    first, so lookups are stable."""
    out: dict[str, int] = {}
    for i, syn in enumerate(_read_lines(path)):
        for s in syn:
            out.setdefault(s, i + 1)
    return out


def compact_vocab(names: Iterable[str]) -> list[str]:
    """A small vocabulary ``[BACKGROUND, *sorted(unique names)]`` (for a world that uses a
    few classes: a 1601-way head costs CPU time for classes that never occur)."""
    uniq = sorted({str(n).strip().lower() for n in names})
    if BACKGROUND in uniq:
        raise ValueError(f"{BACKGROUND!r} is reserved for class id 0")
    return [BACKGROUND] + uniq


def class_of_objects(houses, synonyms: dict[str, int] | list[str]) -> dict[tuple[str, int], int]:
    """``(scan, object_id) -> class id`` for every object of the given houses.

    ``synonyms`` is a name -> id dict (:func:`load_vocab_synonyms`) or a vocabulary list
    (:func:`load_vocab` / :func:`compact_vocab`). An object whose class is not in it raises.
    """
    lookup = synonyms if isinstance(synonyms, dict) else {n: i for i, n in enumerate(synonyms) if i > 0}
    out = {}
    for h in houses:
        for j, ob in enumerate(h.objects):
            cid = lookup.get(str(ob.class_name).strip().lower())
            if cid is None:
                raise InputError(f"house {h.scan}", f"objects[{j}] (object_id={ob.object_id})", "class_name",
                                 f"a class of the detector vocabulary ({len(lookup)} names)", ob.class_name)
            out[(h.scan, int(ob.object_id))] = int(cid)
    return out

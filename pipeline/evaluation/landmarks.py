"""Landmark grounding: does a generated instruction name objects that are actually there?

For the embedded world (objects matter by construction) the objects *visible along a path*
are the ground-truth classes seen in the renders of its viewpoints (instance buffers, at
least ``min_pixels`` pixels). A mention is a class name (one or two words, plurals folded)
found in the instruction's R2R tokens. Per model and split:
- ``landmark_precision``: mentions that are visible along the path / all mentions;
- ``landmark_recall``: distinct visible classes named / distinct visible classes that the
  human references of the path name (the ones worth naming);
- ``landmark_ref_precision``: mentions of a class that some human reference of the path
  names / all mentions. Visibility alone rewards naming the commonest objects (a speaker
  that always says "the doorway next to the pictures" is right wherever pictures hang
  along the path); this one asks whether a person describing the walk named it too;
- ``mentions_per_instruction``.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from pipeline.language.nlp import r2r_tokenize


def _mentions(tokens: list[str], names: dict[tuple[str, ...], str]) -> list[str]:
    out, i = [], 0
    while i < len(tokens):
        for n in (2, 1):
            key = tuple(t[:-1] if n == 1 and t.endswith("s") and tuple([t[:-1]]) in names else t
                        for t in tokens[i:i + n])
            if len(key) == n and key in names:
                out.append(names[key])
                i += n
                break
        else:
            i += 1
    return out


def reference_mentions(references: pd.DataFrame, classes: list[str]) -> dict:
    """path_id -> classes its human references name (what :func:`landmark_scores` recalls
    against); compute once per split and pass as ``ref_named`` when scoring several models."""
    names = {tuple(c.split()): c for c in classes}
    out: dict = {}
    for pid, t in zip(references.path_id, references.text):
        out.setdefault(pid, set()).update(_mentions(r2r_tokenize(t), names))
    return out


def landmark_scores(texts: pd.DataFrame, paths: pd.DataFrame, visible: dict[tuple[str, str], set[str]],
                    classes: list[str], references: pd.DataFrame | None = None, ref_named: dict | None = None) -> dict:
    """texts: (path_id, text) one per path; paths: (path_id, scan, path); visible: (scan, vp) -> classes;
    references: (path_id, text) human instructions (for recall), or ``ref_named`` from
    :func:`reference_mentions`."""
    names = {tuple(c.split()): c for c in classes}
    vis_path = {pid: set().union(*[visible.get((scan, v), set()) for v in path])
                for pid, scan, path in zip(paths.path_id, paths.scan, paths.path)}
    n_ment = n_ok = n_ref = 0
    rec_num = rec_den = 0
    if ref_named is None:
        ref_named = reference_mentions(references, classes) if references is not None else {}
    seen: dict = {}  # greedy speakers repeat texts: find the mentions of each once
    for pid, t in zip(texts.path_id, texts.text):
        t = str(t)
        m = seen.get(t)
        if m is None:
            m = seen[t] = _mentions(r2r_tokenize(t), names)
        vis = vis_path.get(pid, set())
        n_ment += len(m)
        n_ok += sum(x in vis for x in m)
        n_ref += sum(x in ref_named.get(pid, ()) for x in m)
        worth = ref_named.get(pid, set()) & vis
        rec_den += len(worth)
        rec_num += len(worth & set(m))
    return {"landmark_precision": n_ok / n_ment if n_ment else float("nan"),
            "landmark_recall": rec_num / rec_den if rec_den else float("nan"),
            "landmark_ref_precision": n_ref / n_ment if n_ment and ref_named else float("nan"),
            "mentions_per_instruction": n_ment / max(len(texts), 1), "n": int(len(texts))}


def visible_classes(gt_boxes: pd.DataFrame, class_names: dict[int, str], min_pixels: int = 20) -> dict:
    """(scan, viewpoint) -> set of class names visible in any of its 36 views."""
    g = gt_boxes[gt_boxes["n_pixels"] >= min_pixels]
    out: dict = {}
    for (s, v), cls in g.groupby(["scan", "viewpoint"])["class_id"]:
        out[(s, v)] = {class_names[int(c)] for c in np.unique(cls) if int(c) in class_names}
    return out

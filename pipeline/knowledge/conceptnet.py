"""ConceptNet 5 relations between object and room classes.

Readers:
- the assertions CSV (``conceptnet-assertions-5.7.0.csv[.gz]``): tab-separated
  ``uri, relation, start, end, info-json``; streamed line by line (the full file is ~10 GB),
  English-only (both ends ``/c/en/``), only household-relevant relations are kept;
- the JSON edge format of ``../shared/data/conceptnet/`` (``{head: [{start: {@id}, end: {@id},
  weight, ...}]}``; relation = the edge's ``rel`` if present, else the file's, AtLocation);
- the project's own small household knowledge file ``pipeline/knowledge/data/household_knowledge.csv``
  (same CSV format, written for the embedded world's classes and rooms).

Concepts are normalised to plain names: ``/c/en/coffee_table/n`` -> ``coffee table``.
"""
from __future__ import annotations

import gzip
import json
import math
from pathlib import Path

import pandas as pd

from pipeline.errors import InputError

HOUSEHOLD_RELATIONS = ("AtLocation", "UsedFor", "PartOf", "HasA", "LocatedNear", "RelatedTo")
SHIPPED = Path(__file__).parent / "data" / "household_knowledge.csv"
COLUMNS = ["subj", "rel", "obj", "weight"]


def concept_name(uri: str) -> str | None:
    """'/c/en/coffee_table/n/...' -> 'coffee table'; None for non-English concepts."""
    parts = uri.split("/")
    if len(parts) < 4 or parts[1] != "c" or parts[2] != "en":
        return None
    return parts[3].replace("_", " ")


def read_assertions_csv(path, relations=HOUSEHOLD_RELATIONS, vocab: set[str] | None = None) -> pd.DataFrame:
    """Stream a ConceptNet assertions CSV -> DataFrame(subj, rel, obj, weight).

    Lines with the wrong column count or unparsable info are counted, not fatal
    (``df.attrs['skipped_lines']``: a 10 GB download may hold a garbled line); a file where
    *no* line parses raises, and so does a well-formed line whose weight is not a finite
    number (NaN would poison every triple weight it enters).
    ``vocab`` keeps only edges whose both ends are in it.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: ConceptNet assertions file not found")
    rels = {f"/r/{r}": r for r in relations}
    opener = gzip.open if path.suffix == ".gz" else open
    rows, bad, seen, first_bad = [], 0, 0, None
    with opener(path, "rt", encoding="utf8") as f:
        for n, line in enumerate(f, 1):
            seen += 1
            if "/c/en/" not in line:  # cheap pre-filter: most lines are other languages
                continue
            parts = line.rstrip("\n").split("\t")
            if len(parts) != 5:
                bad += 1
                first_bad = first_bad or (n, line)
                continue
            rel = rels.get(parts[1])
            if rel is None:
                continue
            s, o = concept_name(parts[2]), concept_name(parts[3])
            if s is None or o is None or s == o:
                continue
            if vocab is not None and (s not in vocab or o not in vocab):
                continue
            try:
                info = json.loads(parts[4])
                raw_w = info.get("weight", 1.0)
            except (json.JSONDecodeError, AttributeError):
                bad += 1
                first_bad = first_bad or (n, line)
                continue
            w = _weight(raw_w)
            if w is None:  # a well-formed line whose weight is not a number: corrupt, not skippable
                raise InputError(str(path), f"line {n}", "weight", "a finite number", raw_w)
            rows.append((s, rel, o, w))
    if seen and bad == seen:
        raise InputError(str(path), f"line {first_bad[0]}", "columns",
                         "5 tab-separated columns (uri, rel, start, end, info JSON); no line of the file has them",
                         first_bad[1].rstrip("\n")[:80])
    df = _frame(rows)
    df.attrs["skipped_lines"] = bad
    df.attrs["source"] = str(path)
    return df


def read_edges_json(path, relation: str = "AtLocation", vocab: set[str] | None = None) -> pd.DataFrame:
    """The JSON edge-list format of ``shared/data/conceptnet`` -> DataFrame(subj, rel, obj, weight)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InputError(str(path), f"line {e.lineno}", "json", "valid JSON", e.msg) from None
    if not isinstance(data, dict):
        raise InputError(str(path), "top level", "json", "an object {head: [edges]}", type(data).__name__)
    rows = []
    for head, edges in data.items():
        if not isinstance(edges, list):
            raise InputError(str(path), head, None, "a list of ConceptNet edge objects", type(edges).__name__)
        for i, e in enumerate(edges):
            try:
                s, o = concept_name(e["start"]["@id"]), concept_name(e["end"]["@id"])
            except (KeyError, TypeError, AttributeError):
                raise InputError(str(path), f"{head}[{i}]", "start/end/@id", "ConceptNet edge objects", e) from None
            w = _weight(e.get("weight", 1.0))
            if w is None:
                raise InputError(str(path), f"{head}[{i}]", "weight", "a finite number", e.get("weight"))
            rel = e.get("rel", {}).get("@id", f"/r/{relation}").split("/")[-1] if isinstance(e.get("rel"), dict) \
                else relation
            if s is None or o is None or s == o:
                continue
            if vocab is not None and (s not in vocab or o not in vocab):
                continue
            rows.append((s, rel, o, w))
    df = _frame(rows)
    df.attrs["source"] = str(path)
    return df


def load_knowledge(sources: list[str], vocab: set[str] | None = None) -> pd.DataFrame:
    """Union of several sources ('shipped', a .csv/.csv.gz assertions file, a .json edge file).
    Duplicate (subj, rel, obj) keep the highest weight."""
    frames = []
    for src in sources:
        if src == "shipped":
            frames.append(read_assertions_csv(SHIPPED, vocab=vocab))
        elif str(src).endswith(".json"):
            frames.append(read_edges_json(src, vocab=vocab))
        else:
            frames.append(read_assertions_csv(src, vocab=vocab))
    if not frames:
        return _frame([])
    df = pd.concat(frames, ignore_index=True)
    df = df.sort_values("weight", ascending=False).drop_duplicates(["subj", "rel", "obj"])
    return df.sort_values(["subj", "rel", "obj"]).reset_index(drop=True)


def _weight(v) -> float | None:
    """An edge weight as a finite float, None when it is not one (text, NaN, inf, a list)."""
    if isinstance(v, bool):
        return None
    try:
        w = float(v)
    except (TypeError, ValueError):
        return None
    return w if math.isfinite(w) else None


def _frame(rows) -> pd.DataFrame:
    df = pd.DataFrame(rows, columns=COLUMNS)
    df["weight"] = df["weight"].astype("float64")
    return df

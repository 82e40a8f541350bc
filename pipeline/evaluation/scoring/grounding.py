"""Does a generated instruction get the walk right? Turns, rooms and the stop word, against
the human references of the same path.

n-gram metrics mix three things a speaker can get wrong: the actions ("turn left"), the
places ("into the kitchen") and the style. These checks separate the first two, per model:

- ``first_turn``: the first turn phrase (left / right / slightly left / slightly right /
  around) equals the first turn phrase of at least one reference;
- ``turn_sequence``: the whole sequence of turn phrases equals one reference's;
- ``room_precision`` / ``room_recall``: room categories named (synonyms folded: "restroom"
  is a bathroom) that some reference names / reference room categories named, averaged
  over paths;
- ``final_room``: the last room named is the last room some reference names;
- ``stop_word``: the last word equals some reference's last word (in R2R style
  instructions that is the stop landmark: "... stop at the sink").

All counts are over R2R tokens (``pipeline.language.nlp.r2r_tokenize``), one generation per path.
They need no imagery, so they work on real R2R as well as on the embedded world.
"""
from __future__ import annotations

import functools

import pandas as pd

from pipeline.language.nlp import r2r_tokenize

# Room categories and the words people use for them (R2R vocabulary; the embedded world's
# instruction grammar uses a subset, pipeline/world/catalogue.py ROOM_WORDS).
ROOMS: dict[str, tuple[str, ...]] = {
    "bedroom": ("bedroom",),
    "bathroom": ("bathroom", "restroom", "toilet", "washroom"),
    "kitchen": ("kitchen",),
    "living room": ("living room", "lounge", "family room", "tv room"),
    "dining room": ("dining room", "dining area"),
    "office": ("office", "study"),
    "laundry room": ("laundry room", "laundry"),
    "hallway": ("hallway", "hall", "corridor"),
    "stairs": ("stairwell", "landing", "staircase", "stairs"),
    "closet": ("closet",),
    "garage": ("garage",),
    "porch": ("porch", "patio", "balcony"),
}
METRICS = ("first_turn", "turn_sequence", "room_precision", "room_recall", "final_room", "stop_word")


def _lexicon(rooms: dict[str, tuple[str, ...]]) -> dict[str, list[tuple[tuple[str, ...], str]]]:
    """{first word: [(word tuple, category), ...]}, longest first so "laundry room" wins over
    "laundry"; keyed by the first word so each token costs one lookup, not a lexicon scan."""
    out = sorted(((tuple(w.split()), cat) for cat, ws in rooms.items() for w in ws), key=lambda x: -len(x[0]))
    index: dict[str, list[tuple[tuple[str, ...], str]]] = {}
    for words, cat in out:
        index.setdefault(words[0], []).append((words, cat))
    return index


def turns(tokens: list[str]) -> list[str]:
    """Turn phrases in order: "left" / "right", prefixed "slight_" when "slightly" is among
    the three words before, and "around" (turn around, all the way around)."""
    out = []
    for i, w in enumerate(tokens):
        if w in ("left", "right"):
            out.append(("slight_" if "slightly" in tokens[max(0, i - 3):i] else "") + w)
        elif w == "around":
            out.append("around")
    return out


def rooms(tokens: list[str], lexicon) -> list[str]:
    """Room categories named, in order of mention."""
    out, i = [], 0
    while i < len(tokens):
        for words, cat in lexicon.get(tokens[i], ()):
            if tuple(tokens[i:i + len(words)]) == words:
                out.append(cat)
                i += len(words)
                break
        else:
            i += 1
    return out


def _analyse(text: str, lex) -> tuple[list[str], list[str], list[str]]:
    """(turns, rooms, last token) of one instruction."""
    tok = r2r_tokenize(text)
    return turns(tok), rooms(tok, lex), tok[-1:]


_DEFAULT_LEXICON = _lexicon(ROOMS)


@functools.lru_cache(maxsize=200_000)
def _analysed(text: str) -> tuple[list[str], list[str], list[str]]:
    # Score asks about the same references once per model, seed and split: analyse each once
    return _analyse(text, _DEFAULT_LEXICON)


def grounding_scores(texts: pd.DataFrame, references: pd.DataFrame,
                     room_words: dict[str, tuple[str, ...]] | None = None) -> dict[str, float]:
    """texts: (path_id, text), one per path; references: (path_id, text), every human
    instruction. Returns the :data:`METRICS` (fractions of paths) and ``n`` (paths scored)."""
    for name, df in (("texts", texts), ("references", references)):
        missing = {"path_id", "text"} - set(df.columns)
        if missing:
            raise ValueError(f"grounding_scores: {name} lacks columns {sorted(missing)} (have {list(df.columns)})")
    lex = _DEFAULT_LEXICON if room_words is None else _lexicon(room_words)
    refs: dict = {}
    for pid, t in zip(references.path_id, references.text):
        refs.setdefault(pid, []).append(_analysed(str(t)) if room_words is None else _analyse(str(t), lex))
    sums = dict.fromkeys(METRICS, 0.0)
    n = n_rp = n_rr = 0
    for pid, t in zip(texts.path_id, texts.text):
        if pid not in refs:
            raise ValueError(f"grounding_scores: path {pid!r} has a generation but no reference")
        ht, hr, hl = _analyse(str(t), lex)
        rt = [r[0] for r in refs[pid]]
        sums["first_turn"] += bool(ht) and any(x[:1] == ht[:1] for x in rt)
        sums["turn_sequence"] += any(x == ht for x in rt)
        ref_rooms = set().union(*[set(r[1]) for r in refs[pid]])
        if hr:
            sums["room_precision"] += len(set(hr) & ref_rooms) / len(set(hr))
            n_rp += 1
        if ref_rooms:
            sums["room_recall"] += len(set(hr) & ref_rooms) / len(ref_rooms)
            n_rr += 1
        sums["final_room"] += bool(hr) and hr[-1] in {r[1][-1] for r in refs[pid] if r[1]}
        sums["stop_word"] += bool(hl) and hl in [r[2] for r in refs[pid]]
        n += 1
    out = {k: v / max(n, 1) for k, v in sums.items()}
    out["room_precision"] = sums["room_precision"] / n_rp if n_rp else float("nan")
    out["room_recall"] = sums["room_recall"] / n_rr if n_rr else float("nan")
    out["n"] = n
    return out

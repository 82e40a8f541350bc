"""Referral counts for the paper's "Spatial and Semantic effectiveness" analysis.

Per instruction: how many objects/landmarks it names (nouns in an object + room
vocabulary), how many action/direction phrases it has (Algorithm 2, see
:mod:`pipeline.language.actions`, without the NOUN-led pairs), how many non-stopwords and tokens.
One spaCy pass serves all four counts.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from spacy import symbols as S

from pipeline.language.actions import KINDS, _require, extract_phrases, parse_table
from pipeline.errors import InputError

# Matterport3D region names (as R2R instructions write them) and other common rooms.
ROOM_NAMES = frozenset((
    "bedroom", "bathroom", "kitchen", "hallway", "hall", "corridor", "stairs", "stair",
    "staircase", "stairway", "steps", "landing", "living room", "dining room", "family room",
    "laundry room", "utility room", "tv room", "game room", "office", "lounge", "entryway",
    "entrance", "foyer", "lobby", "porch", "patio", "balcony", "deck", "terrace", "garage",
    "closet", "pantry", "basement", "attic", "den", "study", "library", "gym", "spa", "sauna",
    "toilet", "restroom", "washroom", "bar", "workshop", "yard", "courtyard", "garden",
    "nursery", "playroom",
))
# Words of the Visual Genome list that name a part of space, not a thing one can refer to
# as a landmark ("the end of the hall", "the front of the bed"), and direction nouns.
NON_LANDMARKS = frozenset(
    """end front top half bottom back background side middle left right way part edge
    line shadow area center centre distance view spot place""".split()
)
COUNT_COLUMNS = ["instr_id", "n_objects", "n_actions", "n_nonstop", "n_tokens"]


def default_objects_vocab_path() -> Path:
    """``../shared/data/genome/objects_vocab.txt`` relative to the repository root."""
    return Path(__file__).resolve().parents[3] / "shared" / "data" / "genome" / \
        "objects_vocab.txt"


def load_vocab(objects_path=None, rooms=None, exclude=NON_LANDMARKS) -> frozenset[str]:
    """Object + room vocabulary (lower-case, single or multi-word names).

    ``objects_path``: a Visual Genome ``objects_vocab.txt`` (one class per line,
    comma-separated synonyms; default :func:`default_objects_vocab_path`). Every synonym of
    a line is a name of that object (so "tv" counts like "television"). ``rooms``: room
    names to add (default the built-in list of Matterport region names and common rooms).
    ``exclude``: words that are not landmarks (default :data:`NON_LANDMARKS`).
    """
    path = Path(objects_path) if objects_path is not None else default_objects_vocab_path()
    if not path.is_file():
        raise InputError(path, expected="a Visual Genome objects_vocab.txt (one class per line)",
                         got="no such file")
    names = set()
    for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        syns = [s.strip().lower() for s in line.split(",") if s.strip()]
        if not syns and line.strip():
            raise InputError(path, record=f"line {lineno}", expected="comma-separated names",
                             got=line)
        names.update(syns)
    names.update(ROOM_NAMES if rooms is None else (r.lower() for r in rooms))
    return frozenset(n for n in names if n not in set(exclude))


def _singular(word: str) -> list[str]:
    # Without the lemmatizer (dropped for speed): try the form and its plural-stripped forms.
    out = [word]
    if word.endswith("ies") and len(word) > 4:
        out.append(word[:-3] + "y")
    if word.endswith("es") and len(word) > 3:
        out.append(word[:-2])
    if word.endswith("s") and not word.endswith("ss") and len(word) > 3:
        out.append(word[:-1])
    return out


def _pair_key(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # One uint64 per ordered word pair (wrapping multiply-xor; collisions are negligible).
    with np.errstate(over="ignore"):
        return (a * np.uint64(0x9E3779B97F4A7C15)) ^ b


def referral_counts(df: pd.DataFrame, nlp, vocab=None, batch_size: int = 256,
                    n_process: int = 1) -> pd.DataFrame:
    """Per-instruction referral counts.

    ``df``: columns ``instr_id``, ``text`` (one row per instruction). ``vocab``: names from
    :func:`load_vocab` (loaded with defaults when None). Returns ``instr_id, n_objects,
    n_actions, n_nonstop, n_tokens`` in input order:

    * ``n_objects`` - noun tokens (NOUN/PROPN) whose word, or singular, is a vocabulary name;
      a two-word name ("living room", "coffee table") ending on the noun counts once;
    * ``n_actions`` - Algorithm 2 phrases led by a verb plus direction words
      (:func:`pipeline.language.actions.extract_phrases` with ``nouns=False``);
    * ``n_nonstop`` - tokens that are not punctuation, space or in spaCy's stop list;
    * ``n_tokens``  - tokens that are not punctuation or space.

    Empty texts count 0 everywhere; non-English texts get <NA> (nullable Int64).
    ``attrs["skipped"]`` counts both.
    """
    source = df.attrs.get("source", "referral_counts input") if isinstance(
        df, pd.DataFrame) else "referral_counts input"
    _require(df, ["instr_id", "text"], source)
    vocab = load_vocab() if vocab is None else frozenset(v.lower() for v in vocab)
    tt = parse_table(df["text"], nlp, keys=df["instr_id"].tolist(), source=source,
                     batch_size=batch_size, n_process=n_process)
    n_docs = len(tt.lens)
    doc_of_tok = tt.doc_of_tok

    # Vocabulary tests once per distinct word; each word has up to 4 candidate forms
    # (itself and the -ies/-es/-s stripped ones), kept as string hashes so tokens test in numpy.
    strings = nlp.vocab.strings
    uniq, inv = np.unique(tt.lower, return_inverse=True)
    forms = np.zeros((len(uniq), 4), dtype=np.uint64)
    for i, h in enumerate(uniq):
        f = _singular(strings[int(h)])
        forms[i, :len(f)] = [strings.add(x) for x in f]
    tok_forms = forms[inv] if len(uniq) else np.zeros((0, 4), np.uint64)
    single = np.array([strings.add(v) for v in vocab if " " not in v], dtype=np.uint64)
    in_vocab = np.isin(tok_forms, single).any(axis=1)
    # Two-word names: (previous word, this word or its singular) is a vocabulary name.
    multi = [v.split() for v in vocab if v.count(" ") == 1]
    multi_keys = _pair_key(np.array([strings.add(a) for a, _ in multi], dtype=np.uint64),
                           np.array([strings.add(b) for _, b in multi], dtype=np.uint64))
    prev = np.roll(tt.lower, 1)[:, None]
    pairs_in = (np.isin(_pair_key(prev, tok_forms), multi_keys).any(axis=1)
                & (tok_forms[:, 0] != 0) & ~tt.first_in_doc)
    noun = np.isin(tt.pos, [S.NOUN, S.PROPN])
    obj_tok = noun & (in_vocab | pairs_in)
    # "bathroom sink": the first noun of a matched pair is part of the same name.
    part_of_next = np.append(pairs_in[1:] & obj_tok[1:], False) & ~tt.last_in_doc
    obj_tok &= ~part_of_next
    n_objects = np.bincount(doc_of_tok[obj_tok], minlength=n_docs)

    doc, _, _, kind, _ = extract_phrases(tt, nlp, nouns=False, directions=True)
    n_actions = np.bincount(doc[kind != KINDS[3]], minlength=n_docs)
    word_tok = ~(tt.punct | tt.space)
    n_tokens = np.bincount(doc_of_tok[word_tok], minlength=n_docs)
    n_nonstop = np.bincount(doc_of_tok[word_tok & ~tt.stop], minlength=n_docs)

    n = len(tt.texts)
    out = pd.DataFrame({"instr_id": df["instr_id"].to_numpy()})
    for name, per_doc in [("n_objects", n_objects), ("n_actions", n_actions),
                          ("n_nonstop", n_nonstop), ("n_tokens", n_tokens)]:
        col = np.zeros(n, dtype=np.int64)
        col[tt.ok_idx] = per_doc
        s = pd.array(col, dtype="Int64")
        s[tt.non_english] = pd.NA
        out[name] = s
    out.attrs["skipped"] = {"empty": int(tt.empty.sum()),
                            "non_english": int(tt.non_english.sum())}
    return out[COUNT_COLUMNS]


def referral_summary(counts: pd.DataFrame) -> dict:
    """Totals and per-instruction means of :func:`referral_counts` output.

    Returns ``{"n_instructions", "n_counted", "<col>_total", "<col>_mean" for each count}``;
    means are over instructions with counts (non-English rows excluded).
    """
    _require(counts, COUNT_COLUMNS, "referral_summary input")
    cols = COUNT_COLUMNS[1:]
    counted = counts[cols].notna().all(axis=1)
    out = {"n_instructions": int(len(counts)), "n_counted": int(counted.sum())}
    for c in cols:
        v = counts.loc[counted, c].astype("int64")
        out[f"{c}_total"] = int(v.sum())
        out[f"{c}_mean"] = float(v.mean()) if len(v) else float("nan")
    return out

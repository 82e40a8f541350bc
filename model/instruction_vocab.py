"""Instruction vocabulary, R2R convention.

Tokenisation follows the R2R / Speaker-Follower convention: lower-case, split on runs of
non-word characters keeping them as tokens, drop whitespace; a run made only of
punctuation is split into single characters ("!?" -> "!", "?") unless it is only full
stops (".." stays one token). The vocabulary keeps words seen at least ``min_count`` (5)
times in the training instructions, most frequent first (ties: first seen first).

On R2R train this gives the 988 words of the published ``train_vocab.txt`` (that file has
991 lines because it includes its 3 specials); with our 4 specials the vocabulary has 992
entries. Ids 0..3 are ``<PAD> <UNK> <BOS> <EOS>``.
"""
from __future__ import annotations

import functools
import hashlib
import json
import re
import string
from collections import Counter
from pathlib import Path
from typing import Iterable, Sequence

from pipeline.atomic import atomic_text

SPECIALS = ("<PAD>", "<UNK>", "<BOS>", "<EOS>")
PAD, UNK, BOS, EOS = 0, 1, 2, 3

_SPLIT = re.compile(r"(\W+)")
_PUNCT = frozenset(string.punctuation)


@functools.lru_cache(maxsize=65536)
def _piece_tokens(piece: str) -> tuple[str, ...]:
    """Tokens of one piece of the split (cached: the same few thousand pieces recur in every text)."""
    piece = piece.strip()
    if not piece:
        return ()
    if all(c in _PUNCT for c in piece) and any(c != "." for c in piece):
        return tuple(piece)
    return (piece,)


def tokenize(text: str) -> list[str]:
    """R2R tokens of one instruction (see module docstring)."""
    out: list[str] = []
    for piece in _SPLIT.split(text.strip().lower()):
        out.extend(_piece_tokens(piece))
    return out


class Vocab:
    """Word <-> id table with the four specials first."""

    def __init__(self, words: Sequence[str], min_count: int | None = None):
        words = list(words)
        dup = [w for w, n in Counter(words).items() if n > 1]
        if dup or any(w in SPECIALS for w in words):
            raise ValueError(f"Vocab: words must be unique and exclude the specials, got duplicates {dup[:5]}")
        self.itos: list[str] = list(SPECIALS) + words
        self.stoi: dict[str, int] = {w: i for i, w in enumerate(self.itos)}
        self.min_count = min_count

    # --- building ---
    @classmethod
    def build(cls, texts: Iterable[str], min_count: int = 5) -> "Vocab":
        counts: Counter = Counter()
        for t in texts:
            counts.update(tokenize(t))
        # Counter keeps first-seen order, and sorted() is stable: ties stay first-seen first.
        words = [w for w, n in sorted(counts.items(), key=lambda kv: -kv[1]) if n >= min_count]
        return cls(words, min_count=min_count)

    @classmethod
    def from_r2r_json(cls, files: Sequence[str | Path] | str | Path, min_count: int = 5) -> "Vocab":
        """Vocabulary from R2R-format JSON files (list of {instructions: [str]})."""
        if isinstance(files, (str, Path)):
            files = [files]
        texts: list[str] = []
        for f in files:
            data = json.loads(Path(f).read_text())
            for item in data:
                texts.extend(item["instructions"])
        return cls.build(texts, min_count=min_count)

    # --- use ---
    def __len__(self) -> int:
        return len(self.itos)

    def __eq__(self, other) -> bool:
        return isinstance(other, Vocab) and self.itos == other.itos

    def __repr__(self) -> str:
        return f"Vocab({len(self)} entries, fingerprint={self.fingerprint()[:8]})"

    @property
    def words(self) -> list[str]:
        return self.itos[len(SPECIALS):]

    def encode(self, tokens: str | Sequence[str]) -> list[int]:
        """Ids of the tokens (a string is tokenised first); unknown words -> <UNK>."""
        if isinstance(tokens, str):
            tokens = tokenize(tokens)
        get = self.stoi.get
        return [get(t, UNK) for t in tokens]

    def decode(self, ids: Iterable[int], stop_at_eos: bool = True) -> list[str]:
        """Words of the ids, skipping <PAD>/<BOS> and stopping at <EOS>."""
        out = []
        for i in ids:
            i = int(i)
            if i == EOS and stop_at_eos:
                break
            if i in (PAD, BOS):
                continue
            out.append(self.itos[i])
        return out

    def decode_text(self, ids: Iterable[int]) -> str:
        return " ".join(self.decode(ids))

    # --- persistence (JSON, stored inside checkpoints) ---
    def to_json(self) -> str:
        return json.dumps({"itos": self.itos, "min_count": self.min_count})

    @classmethod
    def from_json(cls, s: str) -> "Vocab":
        d = json.loads(s)
        itos = d["itos"]
        if tuple(itos[: len(SPECIALS)]) != SPECIALS:
            raise ValueError(f"Vocab JSON: expected the specials {SPECIALS} first, got {itos[:len(SPECIALS)]}")
        return cls(itos[len(SPECIALS):], min_count=d.get("min_count"))

    def save(self, path: str | Path) -> None:
        atomic_text(path, self.to_json())

    @classmethod
    def load(cls, path: str | Path) -> "Vocab":
        return cls.from_json(Path(path).read_text())

    def fingerprint(self) -> str:
        return hashlib.sha1("\n".join(self.itos).encode()).hexdigest()

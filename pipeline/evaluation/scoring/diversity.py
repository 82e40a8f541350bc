"""Length and diversity of a set of generated instructions (the ARL table's extra columns).

On R2R-tokenised text (``pipeline.language.nlp.r2r_tokenize``), over one text per path:

- ``mean_length``: tokens per instruction;
- ``distinct-1`` / ``distinct-2``: distinct n-grams / all n-grams of the corpus (Li et al.
  2016, "A Diversity-Promoting Objective Function for Neural Conversation Models"), n-grams
  counted within each instruction;
- ``unique_instructions``: distinct texts / texts (a greedy speaker that says the same thing
  for many paths scores low);
- ``rep-4``: seq-rep-4 of Welleck et al. 2020 ("Neural Text Generation with Unlikelihood
  Training", the objective behind SAS's ULS), 1 - distinct 4-grams / 4-grams within each
  instruction, averaged over instructions with at least one 4-gram. A speaker that fills a path
  with one template ("turn left and go ... turn left and go ...") scores high, and n-gram metrics
  reward it where the references share the template's words.

Human references get the same figures from the first reference of every path, so that the
corpus has as many texts as a model's and the ratios compare.
"""
from __future__ import annotations

from typing import Iterable

import numpy as np

from pipeline.language.nlp import r2r_tokenize

DIVERSITY_METRICS = ("mean_length", "distinct-1", "distinct-2", "unique_instructions", "rep-4")


def _ngrams(tokens: list[str], n: int) -> list[tuple[str, ...]]:
    return [tuple(tokens[i:i + n]) for i in range(len(tokens) - n + 1)]


def diversity(texts: Iterable[str]) -> dict[str, float]:
    """The ``DIVERSITY_METRICS`` of ``texts`` (NaN where there is nothing to count)."""
    texts = [str(t) for t in texts]
    toks = [r2r_tokenize(t) for t in texts]
    out = {"mean_length": float(np.mean([len(t) for t in toks])) if toks else float("nan")}
    for n in (1, 2):
        grams = [g for t in toks for g in _ngrams(t, n)]
        out[f"distinct-{n}"] = len(set(grams)) / len(grams) if grams else float("nan")
    out["unique_instructions"] = len(set(texts)) / len(texts) if texts else float("nan")
    per_text = [_ngrams(t, 4) for t in toks]
    rep = [1 - len(set(g)) / len(g) for g in per_text if g]
    out["rep-4"] = float(np.mean(rep)) if rep else float("nan")
    return out

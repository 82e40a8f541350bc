"""BLEU-1..4 exactly as pycocoevalcap 1.2's ``Bleu(4)`` computes it, with the references cooked once.

``Bleu.compute_score`` cooks every path's references (n-gram counts, their per-n-gram maxima,
lengths) on every call. Here the cooked references of a corpus are kept (``ReferenceCache``)
and each call runs pycocoevalcap's own ``cook_test`` and ``BleuScorer.compute_score(option=
"closest")`` on them, so values are pycocoevalcap's (``tests/test_scoring.py``).
"""
from __future__ import annotations

from pipeline.evaluation.scoring.reference_cache import ReferenceCache, corpus_ids


def _cook(ref_lists: list[list[str]]) -> list:
    from pycocoevalcap.bleu.bleu_scorer import cook_refs

    return [cook_refs(refs) for refs in ref_lists]


class Bleu:
    """Drop-in for ``pycocoevalcap.bleu.bleu.Bleu(4)``: ``compute_score(gts, res)`` -> (BLEU-1..4,
    per-path lists)."""

    def __init__(self, cache_size: int = 8):
        self.cache = ReferenceCache(_cook, cache_size)

    def compute_score(self, gts: dict, res: dict, verbose: int = 0):
        from pycocoevalcap.bleu.bleu_scorer import BleuScorer, cook_test

        ids = corpus_ids(gts, res, "BLEU")
        crefs = self.cache.get([gts[i] for i in ids])
        scorer = BleuScorer(n=4)
        scorer.crefs = list(crefs)
        scorer.ctest = [cook_test(res[i][0], c) for i, c in zip(ids, crefs)]
        return scorer.compute_score(option="closest", verbose=verbose)


# one per process: Score's two scorers (two threads) share the references of a split
BLEU_SCORER = Bleu()

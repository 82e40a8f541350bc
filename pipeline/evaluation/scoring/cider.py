"""CIDEr exactly as pycocoevalcap 1.2's ``Cider`` computes it, with the reference side cached.

pycocoevalcap recomputes, on every call, the references' n-gram counts, their document
frequencies and every reference's tf-idf vector, although Score passes the same references
for every model and seed of a split (R4R: 9 long references per path). Here those are computed
once per distinct set of references and reused; the hypothesis side and the similarity are
pycocoevalcap's arithmetic in the same order and the same float64 operations (``np.log`` of
the document frequency, ``min(h, r) * r`` summed in n-gram insertion order, the Gaussian length
penalty with its bigram-count "length"), so values are bit-identical to ``Cider().compute_score``
(``tests/test_scoring.py`` checks it on real R2R text).
"""
from __future__ import annotations

import math
from collections import defaultdict

import numpy as np

from pipeline.evaluation.scoring.reference_cache import ReferenceCache, corpus_ids

N = 4
SIGMA = 6.0


def _precook(s: str, n: int = N) -> dict:
    words = s.split()
    counts: dict = defaultdict(int)
    for k in range(1, n + 1):
        for i in range(len(words) - k + 1):
            counts[tuple(words[i:i + k])] += 1
    return counts


class _References:
    """Document frequencies, ``ref_len`` and every reference's tf-idf vector for one corpus."""

    def __init__(self, ref_lists: list[list[str]]):
        crefs = [[_precook(r) for r in refs] for refs in ref_lists]
        df: dict = defaultdict(float)
        for refs in crefs:
            for ngram in set(ng for ref in refs for ng in ref):
                df[ngram] += 1
        self.df = df
        self.max_df = max(df.values()) if df else 0.0
        self.ref_len = np.log(float(len(crefs)))
        self.vecs = [[self.counts2vec(ref) for ref in refs] for refs in crefs]

    def counts2vec(self, cnts):
        vec = [defaultdict(float) for _ in range(N)]
        length = 0
        norm = [0.0] * N
        df = self.df
        for ngram, tf in cnts.items():
            n = len(ngram) - 1
            v = float(tf) * (self.ref_len - np.log(max(1.0, df.get(ngram, 0.0))))
            vec[n][ngram] = v
            norm[n] += pow(v, 2)
            if n == 1:  # pycocoevalcap's "length" counts bigrams
                length += tf
        return vec, [np.sqrt(x) for x in norm], length


def _sim(vec_h, norm_h, len_h, vec_r, norm_r, len_r) -> np.ndarray:
    delta = float(len_h - len_r)
    penalty = np.e ** (-(delta ** 2) / (2 * SIGMA ** 2))
    val = np.zeros(N)
    for n in range(N):
        ref = vec_r[n]
        for ngram, h in vec_h[n].items():
            r = ref.get(ngram, 0.0)
            val[n] += min(h, r) * r
        if norm_h[n] != 0 and norm_r[n] != 0:
            val[n] /= (norm_h[n] * norm_r[n])
        if math.isnan(val[n]):
            raise ValueError("CIDEr: NaN similarity")
        val[n] *= penalty
    return val


class Cider:
    """Drop-in for ``pycocoevalcap.cider.cider.Cider`` (``compute_score(gts, res)`` -> (mean,
    per-path array)) that keeps the reference side of the last ``cache_size`` corpora."""

    def __init__(self, cache_size: int = 8):
        self.cache = ReferenceCache(_References, cache_size)

    def compute_score(self, gts: dict, res: dict):
        ids = corpus_ids(gts, res, "CIDEr")
        refs = self.cache.get([gts[i] for i in ids])
        if len(ids) < refs.max_df:  # pycocoevalcap's own assertion
            raise ValueError("CIDEr: document frequency above the number of paths")
        scores = []
        for i, ref_vecs in zip(ids, refs.vecs):
            vec, norm, length = refs.counts2vec(_precook(res[i][0]))
            score = np.array([0.0] * N)
            for vec_r, norm_r, len_r in ref_vecs:
                score += _sim(vec, norm, length, vec_r, norm_r, len_r)
            avg = np.mean(score)
            avg /= len(ref_vecs)
            avg *= 10.0
            scores.append(avg)
        return np.mean(np.array(scores)), np.array(scores)


# one per process: Score's two scorers (two threads) share the references of a split
CIDER = Cider()

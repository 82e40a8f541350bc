"""ROUGE-L exactly as pycocoevalcap 1.2's ``Rouge`` computes it, with the LCS compiled.

pycocoevalcap's ``my_lcs`` fills a Python list-of-lists table per (hypothesis, reference)
pair: on the embedded DAG's Score stage it was 90 of 190 Python-seconds (R4R instructions
are ~70 tokens, 9 references each). Here the tokens are interned to integers and one numba
kernel computes every pair's LCS length with a one-row DP; the rest is pycocoevalcap's
arithmetic in the same order, in float64: ``prec = lcs / len(c)``, ``rec = lcs / len(r)``,
max of each over the references, ``(1 + b^2) p r / (r + b^2 p)`` (0 when either max is 0),
mean over hypotheses. Tokens are the ``split(" ")`` of the already-tokenised strings, as
there (an empty string is one empty token). ``tests/test_scoring.py`` checks equality with
pycocoevalcap's own ``Rouge`` on real R2R text; ``Scorer(rouge="pycocoevalcap")`` uses theirs.
"""
from __future__ import annotations

import numba
import numpy as np

BETA = 1.2  # pycocoevalcap's value ("updated based on discussion with Hovey")


def _njit(fn):
    try:  # cached next to this file; compiled in memory where that is not writable
        return numba.njit(cache=True)(fn)
    except RuntimeError:
        return numba.njit(fn)


@_njit
def _lcs_lengths(tok, a_start, a_len, b_start, b_len):
    """LCS length of token runs a_k = tok[a_start[k]:+a_len[k]] and b_k, for every k."""
    n = len(a_start)
    out = np.zeros(n, np.int64)
    width = 1
    for k in range(n):
        width = max(width, min(a_len[k], b_len[k]) + 1)
    row = np.zeros(width, np.int64)
    for k in range(n):
        # DP over the shorter run (LCS length is symmetric)
        if a_len[k] >= b_len[k]:
            ls, ll, ss, sl = a_start[k], a_len[k], b_start[k], b_len[k]
        else:
            ls, ll, ss, sl = b_start[k], b_len[k], a_start[k], a_len[k]
        for j in range(sl + 1):
            row[j] = 0
        for i in range(ll):
            t = tok[ls + i]
            diag = 0  # table[i-1][j-1]
            for j in range(1, sl + 1):
                up = row[j]  # table[i-1][j]
                if t == tok[ss + j - 1]:
                    row[j] = diag + 1
                elif row[j - 1] > up:
                    row[j] = row[j - 1]
                diag = up
        out[k] = row[sl]
    return out


def rouge_l(gts: dict, res: dict, beta: float = BETA) -> tuple[float, np.ndarray]:
    """``Rouge().compute_score(gts, res)``: same inputs (id -> [hypothesis] / [references]),
    same (mean, per-hypothesis scores) result."""
    if gts.keys() != res.keys():
        raise ValueError("rouge_l: gts and res must have the same ids")
    ids = list(gts.keys())
    intern: dict[str, int] = {}
    tok: list[int] = []

    def put(text: str) -> tuple[int, int]:
        start = len(tok)
        tok.extend(intern.setdefault(t, len(intern)) for t in text.split(" "))
        return start, len(tok) - start

    c_pos, r_pos, owner = [], [], []
    for n, i in enumerate(ids):
        hyp, refs = res[i], gts[i]
        if not isinstance(hyp, list) or len(hyp) != 1 or not isinstance(refs, list) or not refs:
            raise ValueError(f"rouge_l: id {i!r} needs one hypothesis and >= 1 reference (lists)")
        c_pos.append(put(hyp[0]))
        for r in refs:
            r_pos.append(put(r))
            owner.append(n)
    if not ids:
        return float(np.mean(np.array([]))), np.array([])
    tok_a = np.asarray(tok, np.int64)
    c = np.asarray(c_pos, np.int64)
    r = np.asarray(r_pos, np.int64)
    owner_a = np.asarray(owner, np.int64)
    lcs = _lcs_lengths(tok_a, c[owner_a, 0], c[owner_a, 1], r[:, 0], r[:, 1]).astype(np.float64)
    prec = lcs / c[owner_a, 1].astype(np.float64)
    rec = lcs / r[:, 1].astype(np.float64)
    p_max = np.full(len(ids), -np.inf)
    r_max = np.full(len(ids), -np.inf)
    np.maximum.at(p_max, owner_a, prec)
    np.maximum.at(r_max, owner_a, rec)
    b2 = beta ** 2
    ok = (p_max != 0) & (r_max != 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        score = np.where(ok, ((1 + b2) * p_max * r_max) / (r_max + b2 * p_max), 0.0)
    return float(np.mean(score)), score

"""Paired bootstrap of corpus-metric differences between two systems (Koehn 2004).

Validation splits of a speaker are small (80 paths on the embedded world, 783 on R2R
val_unseen), and two trainings that differ only in the seed differ by a few BLEU points
there. "SAS beats Speaker-Follower" needs the size of that noise next to it: resample the
paths with replacement (the same resample for both systems), recompute each *corpus*
metric on the resample, and report the difference with a 95 % percentile interval and the
share of resamples in which system B is not better than A.

Every metric is recomputed exactly as the corpus figure, from per-path statistics:

* BLEU-4 from clipped n-gram matches, n-gram counts, hypothesis length and closest
  reference length per path, combined like pycocoevalcap's BleuScorer (``closest``
  reference length, its 1e-15 / 1e-9 guards), so the full-sample value equals Bleu(4);
* METEOR from the Java scorer's own per-segment statistics (``MeteorProcess.segment_stats``),
  one ``EVAL`` per resample: the corpus METEOR of the resampled segments;
* ROUGE-L and CIDEr(-D) are means of per-path scores (pycocoevalcap computes them that
  way); CIDEr's document frequencies stay those of the full reference set, as is usual.

Inputs are already tokenised (lists of tokens joined by spaces, as the Scorer passes them).
"""
from __future__ import annotations

from collections import Counter
from typing import Sequence

import numpy as np
import pandas as pd

BOOTSTRAP_COLUMNS = ("split", "model_a", "model_b", "metric", "a", "b", "delta", "lo", "hi",
                     "p_not_better", "n", "n_boot")


def bleu_statistics(hyps: Sequence[str | Sequence[str]], refs: Sequence[Sequence[str | Sequence[str]]],
                    n: int = 4) -> np.ndarray:
    """(N, 2n + 2): clipped matches 1..n, hypothesis n-grams 1..n, hyp length, closest ref length.
    Texts are space-joined tokens or token lists."""
    words = lambda t: t.split() if isinstance(t, str) else list(t)  # noqa: E731
    out = np.zeros((len(hyps), 2 * n + 2))
    for i, (h, rs) in enumerate(zip(hyps, refs)):
        hw = words(h)
        rws = [words(r) for r in rs]
        for k in range(1, n + 1):
            hc = Counter(tuple(hw[j:j + k]) for j in range(len(hw) - k + 1))
            best: Counter = Counter()
            for rw in rws:
                best |= Counter(tuple(rw[j:j + k]) for j in range(len(rw) - k + 1))
            out[i, k - 1] = sum(min(c, best[g]) for g, c in hc.items())
            out[i, n + k - 1] = max(len(hw) - k + 1, 0)
        out[i, 2 * n] = len(hw)
        out[i, 2 * n + 1] = min((abs(len(rw) - len(hw)), len(rw)) for rw in rws)[1]
    return out


def bleu_from_statistics(stats: np.ndarray, n: int = 4) -> np.ndarray:
    """Corpus BLEU-n of summed statistics; ``stats`` (..., 2n + 2) -> (...)."""
    match, total = stats[..., :n], stats[..., n:2 * n]
    hyp_len, ref_len = stats[..., 2 * n], stats[..., 2 * n + 1]
    logp = np.log((match + 1e-15) / (total + 1e-9)).mean(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        bp = np.where(hyp_len < ref_len, np.exp(1.0 - ref_len / np.maximum(hyp_len, 1e-9)), 1.0)
    return np.where(hyp_len > 0, bp * np.exp(logp), 0.0)


def per_item_rouge_cider(hyps: Sequence[str], refs: Sequence[Sequence[str]]) -> tuple[np.ndarray, np.ndarray]:
    from pipeline.evaluation.scoring.cider import CIDER
    from pipeline.evaluation.scoring.rouge import rouge_l

    ids = list(range(len(hyps)))
    gts = {i: list(r) for i, r in zip(ids, refs)}
    res = {i: [h] for i, h in zip(ids, hyps)}
    _, rouge = rouge_l(gts, res)
    _, cider = CIDER.compute_score(gts, res)
    return np.asarray(rouge, float), np.asarray(cider, float)


def resample_weights(n: int, n_boot: int, seed: int) -> np.ndarray:
    """(n_boot, n) counts: how often each path is drawn in each resample."""
    idx = np.random.default_rng(seed).integers(0, n, size=(n_boot, n))
    w = np.zeros((n_boot, n))
    np.add.at(w, (np.repeat(np.arange(n_boot), n), idx.ravel()), 1.0)
    return w


def paired_bootstrap(hyps_a: Sequence[str], hyps_b: Sequence[str], refs: Sequence[Sequence[str]],
                     meteor=None, n_boot: int = 1000, seed: int = 0, meteor_boot: int | None = None) -> pd.DataFrame:
    """B - A on BLEU-4, METEOR (when a ``MeteorProcess`` is given), ROUGE-L, CIDEr.

    ``meteor_boot``: resamples for METEOR (the first of the same draws; None = ``n_boot``,
    0 = no METEOR row). Each METEOR resample is one ``EVAL`` in Java, about 0.2-0.5 ms
    per path, so 1,000 resamples of R2R val_unseen's 783 paths take minutes.

    Returns one row per metric: a, b (full-sample corpus values), delta = b - a, lo / hi
    (2.5 / 97.5 percentiles of the resampled deltas), p_not_better (share of resamples with
    delta <= 0). Values on pycocoevalcap's scale (CIDEr 0..10).
    """
    n = len(refs)
    if not (len(hyps_a) == len(hyps_b) == n) or n == 0:
        raise ValueError(f"paired_bootstrap: need the same non-empty set of paths, got {len(hyps_a)}, "
                         f"{len(hyps_b)} hypotheses for {n} reference lists")
    w = resample_weights(n, n_boot, seed)
    rows = []

    def add(metric, full_a, full_b, boot_a, boot_b):
        d = np.asarray(boot_b) - np.asarray(boot_a)
        rows.append({"metric": metric, "a": float(full_a), "b": float(full_b), "delta": float(full_b - full_a),
                     "lo": float(np.percentile(d, 2.5)), "hi": float(np.percentile(d, 97.5)),
                     "p_not_better": float((d <= 0).mean()), "n": n, "n_boot": len(d)})

    sa, sb = bleu_statistics(hyps_a, refs), bleu_statistics(hyps_b, refs)
    add("BLEU-4", bleu_from_statistics(sa.sum(0)), bleu_from_statistics(sb.sum(0)),
        bleu_from_statistics(w @ sa), bleu_from_statistics(w @ sb))
    k = n_boot if meteor_boot is None else min(meteor_boot, n_boot)
    if meteor is not None and k > 0:
        la = meteor.segment_stats(list(hyps_a), [list(r) for r in refs])
        lb = meteor.segment_stats(list(hyps_b), [list(r) for r in refs])
        counts = w[:k].astype(np.int64)

        def boot(lines):
            return meteor.eval_many([[ln for ln, c in zip(lines, row) for _ in range(c)] for row in counts])
        add("METEOR", meteor.eval_stats(la), meteor.eval_stats(lb), boot(la), boot(lb))
    ra, ca = per_item_rouge_cider(hyps_a, refs)
    rb, cb = per_item_rouge_cider(hyps_b, refs)
    add("ROUGE-L", ra.mean(), rb.mean(), w @ ra / n, w @ rb / n)
    add("CIDEr", ca.mean(), cb.mean(), w @ ca / n, w @ cb / n)
    return pd.DataFrame(rows)

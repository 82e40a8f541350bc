"""Scores over training seeds: per-seed rows -> the mean, its spread and a 95 % interval.

A speaker's score on one seed mixes the model with the luck of its initialisation and batch
order; the mean over seeds is what the tables report, with a Student-t interval of that mean
(``mean +- t_{0.975, n-1} * sd / sqrt(n)``) so two models can be compared by more than one draw.
Rows whose ``seed`` is missing (the floors: nothing is trained) pass through with one "seed".
"""
from __future__ import annotations

import numpy as np
import pandas as pd

# two-sided 95 % Student-t quantiles t_{0.975, df}, df = 1..30 (standard tables; no scipy here)
_T975 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
         2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
         2.045, 2.042]

SEED_COLUMNS = ("n_seeds", "seeds", "std", "ci_low", "ci_high")


def t975(df: int) -> float:
    """The 97.5 % quantile of Student's t with ``df`` degrees of freedom (normal beyond 30)."""
    if df < 1:
        return float("nan")
    return _T975[df - 1] if df <= len(_T975) else 1.960


def aggregate(per_seed: pd.DataFrame, keys=("model", "split", "metric")) -> pd.DataFrame:
    """Per-seed rows (``keys``, ``seed``, ``value``, other columns) -> one row per ``keys``:
    ``value`` = mean over seeds, ``std`` (ddof 1), ``ci_low`` / ``ci_high`` (95 % t-interval of
    the mean; NaN for one seed), ``n_seeds``, ``seeds`` ("0,1,2"). Other columns keep the value
    of the first seed; row order follows the first appearance of each key."""
    keys = list(keys)
    if per_seed.empty:
        return per_seed.drop(columns=["seed"], errors="ignore").assign(**{c: pd.Series(dtype=float) for c in SEED_COLUMNS})
    df = per_seed.copy()
    df["_order"] = np.arange(len(df))
    g = df.groupby(keys, sort=False, dropna=False)
    first = g.first().reset_index()
    stats = g["value"].agg(["mean", "std", "count"]).reset_index()
    seeds = g["seed"].agg(lambda s: ",".join(str(int(x)) for x in s.dropna().unique()) if s.notna().any() else "")
    out = first.merge(stats, on=keys).merge(seeds.rename("seeds").reset_index(), on=keys)
    n = out["count"].astype(int)
    half = np.array([t975(int(k) - 1) for k in n]) * out["std"].to_numpy() / np.sqrt(n.clip(lower=1))
    out["value"] = out["mean"]
    out["n_seeds"] = n.where(out["seeds"] != "", 1)
    out["std"] = out["std"].where(n > 1)
    out["ci_low"] = (out["mean"] - half).where(n > 1)
    out["ci_high"] = (out["mean"] + half).where(n > 1)
    out = out.sort_values("_order").drop(columns=["_order", "mean", "count", "seed"])
    return out.reset_index(drop=True)

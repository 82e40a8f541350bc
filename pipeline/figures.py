"""Learning-curve figures (PNG bytes) from training logs, for the training stages and the report.

Outside ``pipeline.report`` on purpose: the training stages draw their curve with it, and a
stage's code fingerprint covers every module it imports (a package's ``__init__`` included), so
the report's code must not be part of a training's fingerprint.

A log is a DataFrame with an ``iteration`` column. Its numeric columns are drawn in panels of
one kind and one scale each (``curve_panels``): training loss terms, validation losses,
validation language metrics, the reward model's accuracy and rewards and the policy's
advantages (ARL), gradients, the view attention's diagnostics and the rest; each series over
the iterations where it has a value (validation rows are sparse). Bare Figure + Agg canvas,
no pyplot state; PNG bytes depend only on the data.
"""
from __future__ import annotations

import io

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from pipeline.errors import InputError

# PNG metadata written by savefig: None removes matplotlib's version tag so bytes are stable.
PNG_METADATA = {"Software": None}

# Bookkeeping columns that are not curves.
NOT_CURVES = frozenset({"iteration", "epoch", "step", "time", "wall_s", "seconds", "lr", "learning_rate",
                        "sec_per_it", "phase"})
# training-loss terms whose names do not say "loss"
LOSS_TERMS = frozenset({"lm", "tal", "uls"})
PANELS = ("training loss", "validation loss", "validation metrics", "reward accuracy", "rewards",
          "advantages", "gradients", "view attention", "other")
_METRIC_WORDS = ("bleu", "cider", "meteor", "rouge", "spice")


def _panel(col: str) -> str:
    c = col.lower()
    if c.startswith(("val_", "heldout_")) and "reward" not in c:
        if c.endswith(("_loss", "_tal")):
            return "validation loss"
        if any(w in c for w in _METRIC_WORDS):
            return "validation metrics"
    if "reward" in c and "acc" in c:
        return "reward accuracy"
    if "loss" in c or c in LOSS_TERMS:
        return "training loss"
    if "reward" in c:
        return "rewards"
    if c.startswith("advantage"):
        return "advantages"
    if c.startswith("grad"):
        return "gradients"
    if "pano_" in c:  # SAS's gate spread and largest view weight (SASEncoder.diagnostics)
        return "view attention"
    return "other"


def curve_panels(log: pd.DataFrame, source: str) -> list[tuple[str, list[str]]]:
    """(panel title, columns) in PANELS order, for the panels that have a column."""
    losses, others = curve_columns(log, source)
    cols = losses + others
    return [(p, [c for c in cols if _panel(c) == p]) for p in PANELS if any(_panel(c) == p for c in cols)]


def curve_columns(log: pd.DataFrame, source: str) -> tuple[list[str], list[str]]:
    """(loss columns, other metric columns) of a log; InputError without an iteration column."""
    if "iteration" not in log.columns:
        raise InputError(source, None, "iteration", "a log table with an 'iteration' column", list(log.columns))
    numeric = [c for c in log.columns if c not in NOT_CURVES and pd.api.types.is_numeric_dtype(log[c])
               and not pd.api.types.is_bool_dtype(log[c]) and log[c].notna().any()]
    losses = [c for c in numeric if "loss" in c.lower()]
    return losses, [c for c in numeric if c not in losses]


def _png(fig: Figure, dpi: int) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata=PNG_METADATA)
    return buf.getvalue()


def empty_curve_png(title: str, dpi: int = 100) -> bytes:
    """The figure of a training that logged no iteration (e.g. resumed from its final checkpoint)."""
    fig = Figure(figsize=(4.2, 3.1), dpi=dpi)
    FigureCanvasAgg(fig)
    fig.text(0.5, 0.5, "no iterations logged", ha="center", va="center", fontsize=10)
    fig.suptitle(title, fontsize=10)
    return _png(fig, dpi)


def learning_curve_png(log: pd.DataFrame, title: str, source: str, dpi: int = 100) -> bytes:
    panels = curve_panels(log, source)
    if not panels:
        raise InputError(source, None, None, "at least one numeric loss or metric column besides 'iteration'",
                         list(log.columns))
    log = log.sort_values("iteration", kind="stable")
    it = log["iteration"].to_numpy(np.float64)
    ncol = min(3, len(panels))
    nrow = -(-len(panels) // ncol)
    fig = Figure(figsize=(4.2 * ncol, 3.1 * nrow + 0.4), dpi=dpi)
    FigureCanvasAgg(fig)
    for k, (name, cols) in enumerate(panels):
        ax = fig.add_subplot(nrow, ncol, k + 1)
        for c in cols:
            y = log[c].to_numpy(np.float64)
            m = np.isfinite(y)
            sparse = m.sum() < 0.5 * len(y)  # validation rows: mark the points
            ax.plot(it[m], y[m], marker="o" if sparse else None, ms=3, lw=1.2, label=c)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("iteration", fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6.5, frameon=False)
        ax.tick_params(labelsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _png(fig, dpi)

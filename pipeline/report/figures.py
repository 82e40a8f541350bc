"""Learning-curve figures (PNG bytes) from training logs.

A log is a DataFrame with an ``iteration`` column; columns whose name contains "loss" go on
the left panel, every other numeric column (validation metrics, rewards) on the right, each
drawn over the iterations where it has a value (validation rows are sparse). Bare Figure +
Agg canvas, no pyplot state; PNG bytes depend only on the data.
"""
from __future__ import annotations

import io

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from pipeline.errors import InputError

from pipeline.report.maps import PNG_METADATA

# Bookkeeping columns that are not curves.
NOT_CURVES = frozenset({"iteration", "epoch", "step", "time", "wall_s", "seconds", "lr", "learning_rate"})


def curve_columns(log: pd.DataFrame, source: str) -> tuple[list[str], list[str]]:
    """(loss columns, other metric columns) of a log; InputError without an iteration column."""
    if "iteration" not in log.columns:
        raise InputError(source, None, "iteration", "a log table with an 'iteration' column", list(log.columns))
    numeric = [c for c in log.columns if c not in NOT_CURVES and pd.api.types.is_numeric_dtype(log[c])
               and not pd.api.types.is_bool_dtype(log[c]) and log[c].notna().any()]
    losses = [c for c in numeric if "loss" in c.lower()]
    return losses, [c for c in numeric if c not in losses]


def learning_curve_png(log: pd.DataFrame, title: str, source: str, figsize=(9.0, 3.4), dpi: int = 100) -> bytes:
    losses, others = curve_columns(log, source)
    if not losses and not others:
        raise InputError(source, None, None, "at least one numeric loss or metric column besides 'iteration'",
                         list(log.columns))
    log = log.sort_values("iteration", kind="stable")
    it = log["iteration"].to_numpy(np.float64)
    panels = [(p, name) for p, name in ((losses, "loss"), (others, "validation / reward")) if p]
    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    for k, (cols, ylabel) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1)
        for c in cols:
            y = log[c].to_numpy(np.float64)
            m = np.isfinite(y)
            sparse = m.sum() < 0.5 * len(y)  # validation rows: mark the points
            ax.plot(it[m], y[m], marker="o" if sparse else None, ms=3, lw=1.2, label=c)
        ax.set_xlabel("iteration")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, frameon=False)
        ax.tick_params(labelsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata=PNG_METADATA)
    return buf.getvalue()

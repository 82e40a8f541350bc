"""From the canonical ``generations`` / ``instructions`` tables to scorer inputs, and back
to ``scores`` rows."""
from __future__ import annotations

import pandas as pd

from pipeline.errors import InputError, require_columns

from pipeline.evaluation.scoring.scorer import SCORES_COLUMNS, Scores


def hypotheses_from_generations(df: pd.DataFrame, model: str, split: str,
                                decoding: str | None = None,
                                source: str = "generations") -> dict:
    """``path_id -> text`` for one model/split (and decoding, when the table holds several).

    A path id that occurs twice after the filter is an InputError naming it: scoring would
    otherwise have to pick one generation silently.
    """
    require_columns(df, ["model", "split", "path_id", "text"] + (["decoding"] if decoding else []),
                    source)
    mask = (df["model"] == model) & (df["split"] == split)
    if decoding is not None:
        mask &= df["decoding"] == decoding
    sel = df.loc[mask, ["path_id", "text"]]
    dup = sel["path_id"].duplicated(keep=False)
    if dup.any():
        pid = sel.loc[dup, "path_id"].iloc[0]
        where = f"model {model!r}, split {split!r}" + (f", decoding {decoding!r}" if decoding else "")
        raise InputError(source, record=pid, field="path_id",
                         expected=f"one generation per path for {where}"
                                  + ("" if decoding else " (filter by decoding?)"),
                         got=f"{int(dup.sum())} rows share {int(sel.loc[dup, 'path_id'].nunique())} path ids")
    return dict(zip(sel["path_id"].tolist(), sel["text"].tolist()))


def references_from_instructions(df: pd.DataFrame, split: str,
                                 source: str = "instructions") -> dict:
    """``path_id -> [texts]`` of one split of the ``instructions`` table (row order kept)."""
    require_columns(df, ["split", "path_id", "text"], source)
    sel = df.loc[df["split"] == split, ["path_id", "text"]]
    grouped = sel.groupby("path_id", sort=False)["text"].agg(list)
    return grouped.to_dict()


def scores_frame(results: list[tuple[str, str, Scores]]) -> pd.DataFrame:
    """The ``scores`` table from ``(model, split, Scores)`` triples."""
    rows = [row for model, split, s in results for row in s.rows(model, split)]
    return pd.DataFrame(rows, columns=list(SCORES_COLUMNS)).astype(
        {"value": "float64", "n": "int64"})

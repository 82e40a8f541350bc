"""What the run report reads: :class:`ReportInputs` (every input optional), the reasons shown
for missing ones, and loading an input from memory or from an artifact file."""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import pandas as pd

from pipeline.errors import InputError
from pipeline.report import published as pub

# Why an input is usually absent, shown when the caller gives no reason of its own.
DEFAULT_REASONS = {
    "scores": "no scores table was given (the Score stage writes it from the generations)",
    "r4r_scores": "no R4R scores were given and the scores table has no r4r_* splits",
    "referral": "no referral counts were given (the Score stage counts objects, action phrases and "
                "non-stopwords of human and generated instructions)",
    "train_logs": "no speaker training logs were given (TrainSpeaker writes one per model)",
    "arl_logs": "no ARL training logs were given (TrainARL writes one per reward model)",
    "detection": "no detection-quality figures were given: they are measured against ground-truth object "
                 "boxes, which only the embedded world has",
    "lifting": "no lifting-quality figures were given: they are measured against ground-truth object "
               "positions and sizes, which only the embedded world has",
    "path_mixing": "no path-mixing statistics were given (MixPaths writes them)",
    "r4r_counts": "no R4R counts were given (DeriveR4R writes them)",
    "alignment": "no alignment accuracy was given: it is measured against human FGR2R chunk_view annotation",
    "augmentation": "no augmentation-path statistics were given (ExportAugmentation writes them)",
    "ablation": "no ablation scores were given (the Ablation task trains and scores variants #1-#7)",
    "bootstrap": "no paired-bootstrap table was given (the Score stage writes bootstrap.parquet unless "
                 "[Score] bootstrap = 0)",
    "examples": "no example trajectories were given",
    "viewpoints": "no viewpoints table was given, so trajectories cannot be drawn",
    "edges": "no edges table was given, so trajectories cannot be drawn",
    "rooms": "no ground-truth rooms table (embedded world only); rooms are shown from viewpoint labels where known",
}


@dataclass
class ReportInputs:
    """What one run has to report. Each table-like field is a DataFrame, a dict (figures),
    a path to a .parquet/.csv/.tsv/.json/.jsonl artifact, or None (missing: see ``reasons``).

    scores / r4r_scores / ablation: rows model, split, metric, value, n, note (ablation adds
    ``ablation`` = "#1".."#7", or maps models through ``ablation_models``). R4R rows are taken
    from ``r4r_scores`` with the ``splits`` names, else from ``scores`` with splits "r4r_<split>".
    referral: model ("human" for the references), split, n_instructions and
    ``pipeline.language.referral.referral_summary`` keys (n_objects_total/_mean, n_actions_*, n_nonstop_*).
    train_logs / arl_logs: {model: log} with an ``iteration`` column. detection / lifting /
    alignment / path_mixing / r4r_counts / augmentation: the dicts (or tables) their stages return.
    examples: dicts with scan, path_id, path, human [texts], generated {model: text}, optional
    landmarks (x, y, label rows) and split. viewpoints / edges / rooms: for the maps.
    sources: name -> artifact path, for inputs passed in memory; reasons: name -> why missing.
    """
    dataset: str = "r2r"
    description: str = ""
    scores: Any = None
    r4r_scores: Any = None
    referral: Any = None
    train_logs: Mapping[str, Any] | None = None
    arl_logs: Mapping[str, Any] | None = None
    detection: Any = None
    lifting: Any = None
    path_mixing: Any = None
    r4r_counts: Any = None
    alignment: Any = None
    augmentation: Any = None
    ablation: Any = None
    bootstrap: Any = None
    examples: Sequence[Mapping] | None = None
    viewpoints: Any = None
    edges: Any = None
    rooms: Any = None
    splits: tuple[str, str] = ("val_seen", "val_unseen")
    ablation_split: str = pub.ABLATION_SPLIT
    ablation_models: Mapping[str, str] | None = None
    selection: str | None = None
    model_labels: Mapping[str, str] = field(default_factory=dict)
    sources: Mapping[str, str] = field(default_factory=dict)
    reasons: Mapping[str, str] = field(default_factory=dict)


@dataclass
class Loaded:
    """One input as the report sees it: its value, what it cites, why it is missing."""

    value: Any          # DataFrame / dict / list, or None when missing
    source: str         # what the report cites
    reason: str | None  # why missing


def read_artifact(path) -> Any:
    """A report input file -> DataFrame (tables) or dict/list (JSON figures)."""
    path = Path(path)
    suf = path.suffix.lower()
    if suf == ".parquet":
        return pd.read_parquet(path)
    if suf in (".csv", ".tsv"):
        return pd.read_csv(path, sep="\t" if suf == ".tsv" else ",")
    if suf == ".jsonl":
        return pd.read_json(path, lines=True)
    if suf == ".json":
        with open(path) as fh:
            try:
                obj = json.load(fh)
            except json.JSONDecodeError as e:
                raise InputError(path, f"line {e.lineno} column {e.colno}", None, "valid JSON", e.msg) from None
        return pd.DataFrame(obj) if isinstance(obj, list) and obj and all(isinstance(r, dict) for r in obj) else obj
    raise InputError(path, None, None, "a .parquet, .csv, .tsv, .json or .jsonl report input", path.suffix)


def is_empty(v) -> bool:
    if isinstance(v, pd.DataFrame):
        return v.empty
    if isinstance(v, (dict, list, tuple)):
        return len(v) == 0
    return False


def load_input(inputs: ReportInputs, name: str, value=None, key: str | None = None) -> Loaded:
    """Input ``name`` of ``inputs`` (or ``value``, cited as ``key``) read, with its source and,
    when it is missing or empty, the reason shown in its place."""
    key = key or name
    value = getattr(inputs, name) if value is None and key == name else value
    reason = inputs.reasons.get(key)
    if value is None:
        return Loaded(None, "", reason or DEFAULT_REASONS.get(name, f"no {name} input was given"))
    if isinstance(value, (str, os.PathLike)):
        p = Path(value)
        if not p.exists():
            return Loaded(None, f"`{p}`", reason or f"artifact `{p}` does not exist")
        obj = read_artifact(p)
        if is_empty(obj):
            return Loaded(None, f"`{p}`", reason or f"artifact `{p}` is empty")
        return Loaded(obj, f"`{p}`", None)
    src = inputs.sources.get(key)
    source = f"`{src}`" if src else f"in-memory `{key}` input (no artifact path given)"
    if is_empty(value):
        return Loaded(None, source, reason or f"{source} is empty")
    return Loaded(value, source, None)

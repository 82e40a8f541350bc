"""The run report: paper-style tables, learning curves and example trajectories.

``build_report(ReportInputs(...), out_dir)`` writes ``report.md`` (figures as PNG files
under ``figures/``) and a self-contained ``report.html`` (the same figures as base64 PNG).
Every input is optional (:mod:`pipeline.report.inputs`); one that is missing gives its
section a line saying why (the caller's reason from ``ReportInputs.reasons``, else a default
naming what would produce it). Every table names the artifact its numbers came from; published numbers are
reference rows labelled with their paper table.

Scores arrive on pycocoevalcap's scale (0..1, CIDEr 0..10) and are printed x100, as the
paper does.
"""
from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from pipeline.atomic import atomic_bytes
from pipeline.errors import InputError

from pipeline.report import maps
from pipeline.report import published as pub
from pipeline.report.document import Document, Example, Image, Notes, Table
from pipeline.figures import curve_columns, learning_curve_png
from pipeline.report.inputs import DEFAULT_REASONS, Loaded, ReportInputs, load_input

SCORE_METRICS = ("SPICE", "CIDEr", "METEOR", "ROUGE-L", "BLEU-4", "BLEU-1")
ABLATION_METRICS = pub.PAPER_METRICS
SCALE_NOTE = ("Scores are shown x100: pycocoevalcap reports BLEU, METEOR, ROUGE-L and SPICE in 0..1 and "
              "CIDEr in 0..10, the paper prints them x100 (CIDEr 0.437 is printed 43.7).")
MAX_ROWS = 30  # rows of a per-item sub-table shown in the report (the source has them all)

# ---------------------------------------------------------------------------- formatting

def _isnan(v) -> bool:
    return v is None or (isinstance(v, (float, np.floating)) and math.isnan(v)) or v is pd.NA


def fmt(v, notes: Notes) -> str:
    """A figure as a table cell; a missing one gets a footnote saying so."""
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if _isnan(v):
        return notes.cell("n/a", "undefined or not recorded in the source (NaN / None), e.g. a ratio with a "
                                 "zero denominator")
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if v.is_integer() and abs(v) < 1e15:
            return str(int(v))
        return f"{v:.0f}" if abs(v) >= 1000 else f"{v:.4g}"
    return str(v)


def _slug(s) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", str(s)).strip("_") or "x"


# ---------------------------------------------------------------------------- scores

def scores_table(df: pd.DataFrame, source: str) -> pd.DataFrame:
    """Validate a scores table -> model, split, metric, value (float), n (float), note (str)."""
    need = ("model", "split", "metric", "value")
    missing = [c for c in need if c not in df.columns]
    if missing:
        raise InputError(source, None, missing[0], f"a scores table with columns {list(need)} (+ n, note)",
                         list(df.columns))
    out = df.copy()
    vals = pd.to_numeric(out["value"], errors="coerce")
    bad = vals.isna() & out["value"].notna()
    if bad.any():
        r = out[bad].iloc[0]
        raise InputError(source, f"{r['model']}/{r['split']}/{r['metric']}", "value", "a number or null", r["value"])
    out["value"] = vals.astype("float64")
    out["n"] = pd.to_numeric(out["n"], errors="coerce") if "n" in out else np.nan
    out["note"] = out["note"].fillna("").astype(str) if "note" in out else ""
    for c in ("model", "split", "metric"):
        out[c] = out[c].astype(str)
    keys = ["ablation"] if "ablation" in out else []
    dup = out.duplicated(keys + ["model", "split", "metric"], keep=False)
    if dup.any():
        r = out[dup].iloc[0]
        raise InputError(source, f"{r['model']}/{r['split']}/{r['metric']}", "metric",
                         "one row per model, split and metric", f"{int(dup.sum())} duplicated rows")
    return out


def _split_note(note: str) -> tuple[str, str]:
    """(what every value of a split shares: tokenizer, paths, references; the rest of the note)."""
    parts = [x for x in note.split("; ") if x]
    shared = [x for x in parts if x.startswith("tokenizer=") or re.fullmatch(r"\d+ paths, \d+ references", x)]
    return "; ".join(shared), "; ".join(x for x in parts if x not in shared)


def _own_note(row, notes: Notes) -> str:
    """Record the part of a score row's note that its whole split shares (one line under the
    table); return the row's own part."""
    shared, rest = _split_note(row["note"] or "")
    if shared:
        notes.common(f"{row['split']} {shared.replace('tokenizer=', 'tokenizer ')}")
    return rest


def _score_cell(row, metric: str, notes: Notes, source: str) -> str:
    if row is None:
        return notes.cell("—", f"no row for this model, split and metric in {source} (not scored in this run)")
    v = row["value"]
    rest = _own_note(row, notes)  # what the split shares: one line under the table, not on every cell
    if _isnan(v):
        why = rest.removeprefix(f"{metric} not computed: ")
        return notes.cell("n/a", f"{metric} not computed: {why}" if why else
                          f"{metric}: no value in {source} and no note recorded")
    shown = f"{100 * v:.1f}"
    return notes.cell(shown, f"{metric}: {rest}") if rest else shown


def _n_text(rows: pd.DataFrame, splits) -> str:
    parts = []
    for s in splits:
        n = rows.loc[rows["split"] == s, "n"].dropna()
        parts.append(str(int(n.max())) if len(n) else "?")
    return " / ".join(parts)


def _comparison_note(inputs: ReportInputs, table: int) -> str:
    run = inputs.description or "inputs not described"
    if inputs.dataset.lower() in ("r2r", "r4r"):
        return (f"Published rows are the paper's Table {table}, computed from Matterport3D imagery with ResNet-152 "
                f"features and a Visual Genome detector; this run: {run}.")
    return (f"Published rows are the paper's Table {table} on R2R/R4R (Matterport3D imagery, ResNet-152 + VG "
            f"detector); this run's rows are on the `{inputs.dataset}` dataset (described at the top): the "
            f"layout is the paper's, the numbers are not comparable.")


def _published_rows(table: int, splits_src, metrics, notes: Notes, method_filter=None):
    ref = pub.published_scores()
    ref = ref[ref["table"] == table]
    rows = []
    for method in dict.fromkeys(ref["method"]):
        if method_filter is not None and method not in method_filter:
            continue
        r = ref[ref["method"] == method]
        cells = [method, pub.label(table)]
        for s in splits_src:
            for m in metrics:
                hit = r[(r["split"] == s) & (r["metric"] == m)]
                cells.append(f"{hit['value'].iloc[0]:.1f}" if len(hit) else
                             notes.cell("n/p", f"not published in paper Table {table}"))
        rows.append(cells)
    return rows


def _section_scores(doc: Document, inputs: ReportInputs, table: int, inp: Loaded, splits, title: str,
                    split_names: Sequence[str]):
    """Table 1 / Table 2 layout: methods x (split x metric), published rows first."""
    metrics = SCORE_METRICS
    notes = Notes()
    rows = _published_rows(table, ("val_seen", "val_unseen"), metrics, notes)
    kinds = ["published"] * len(rows)
    doc.h(1, title)
    if inp.value is None:
        doc.missing(f"{title}: this run's rows", inp.reason)
    else:
        sc = scores_table(inp.value, inp.source)
        # only the table's metrics: diversity rows also exist for the humans, who have no scores
        sc = sc[sc["split"].isin(list(splits)) & sc["metric"].isin(list(metrics))]
        if sc.empty:
            present = sorted(scores_table(inp.value, inp.source)["split"].unique())
            doc.missing(f"{title}: this run's rows", f"{inp.source} has no rows for splits {list(splits)} "
                        f"(splits present: {present})")
        lookup = {(r["model"], r["split"], r["metric"]): r for r in sc.to_dict("records")}
        for model in dict.fromkeys(sc["model"]):
            mrows = sc[sc["model"] == model]
            k = pd.to_numeric(inp.value.loc[inp.value["model"] == model, "n_seeds"], errors="coerce").max() \
                if "n_seeds" in inp.value else float("nan")
            seeds = f"mean of {int(k)} seeds; " if k == k and k > 1 else ""
            cells = [inputs.model_labels.get(model, model), f"this run ({seeds}n = {_n_text(mrows, splits)} paths)"]
            cells += [_score_cell(lookup.get((model, s, m)), m, notes, inp.source) for s in splits for m in metrics]
            rows.append(cells)
            kinds.append("ours")
    groups = [("", 2)] + [(name, len(metrics)) for name in split_names]
    src = f"this run: {inp.source or 'none'}; published: {pub.PAPER} Table {table}"
    doc.table(Table(["Method", "Provenance"] + list(metrics) * len(splits), rows, caption=title, source=src,
                    groups=groups, row_kinds=kinds,
                    notes=[SCALE_NOTE, _comparison_note(inputs, table)] + notes.lines()))


def _ablation_id(df: pd.DataFrame, mapping: Mapping[str, str] | None) -> pd.Series:
    if "ablation" in df:
        ids = df["ablation"].astype(str)
    elif mapping:
        ids = df["model"].map(dict(mapping))
    else:
        ids = df["model"].astype(str)
    return ids.map(lambda s: s if not isinstance(s, str) or s.startswith("#") else f"#{s}"
                   if s.isdigit() else s)


def _section_ablation(doc: Document, inputs: ReportInputs):
    title = f"Ablation (paper Table 3 layout): R2R {inputs.ablation_split}"
    doc.h(1, title)
    inp = load_input(inputs, "ablation")
    notes = Notes()
    ours: dict[str, list] = {}
    if inp.value is None:
        doc.missing("Ablation: this run's rows", inp.reason)
    else:
        if not isinstance(inp.value, pd.DataFrame):
            raise InputError(inp.source, None, None, "an ablation scores table", type(inp.value).__name__)
        df = inp.value.copy()
        if "split" not in df:
            df["split"] = inputs.ablation_split
        sc = scores_table(df, inp.source)
        sc["ablation"] = _ablation_id(sc, inputs.ablation_models)
        unmapped = sc["ablation"].isna()
        if unmapped.any():
            raise InputError(inp.source, sc.loc[unmapped, "model"].iloc[0], "model",
                             "a model named in ReportInputs.ablation_models", "no ablation id")
        sel = sc[sc["split"] == inputs.ablation_split]
        if sel.empty:
            doc.missing("Ablation: this run's rows", f"{inp.source} has no rows for split "
                        f"{inputs.ablation_split!r} (splits present: {sorted(sc['split'].unique())})")
        for aid, g in sel.groupby("ablation", sort=False):
            ours[aid] = g
    flag = lambda b: "yes" if b else "no"  # noqa: E731
    rows, kinds = [], []
    ids = list(pub.ABLATION_CONFIG) + [a for a in ours if a not in pub.ABLATION_CONFIG]
    ref = pub.published_scores()
    ref = ref[ref["table"] == 3]
    for aid in ids:
        cfg = pub.ABLATION_CONFIG.get(aid)
        conf = ([cfg["training"], flag(cfg["PM"]), flag(cfg["TAL"]), cfg["reward"] or "none"] if cfg else
                [notes.cell("?", "not one of the paper's ablation rows #1-#7: configuration as the model name says")]
                * 4)
        if cfg:
            r = ref[ref["method"] == aid]
            rows.append([aid, *conf, pub.label(3)] + [f"{r.loc[r['metric'] == m, 'value'].iloc[0]:.1f}"
                                                      for m in ABLATION_METRICS])
            kinds.append("published")
        if aid in ours:
            g = ours[aid]
            lookup = {r["metric"]: r for r in g.to_dict("records")}
            models = ", ".join(dict.fromkeys(g["model"]))
            n = g["n"].dropna()
            rows.append([aid, *conf, f"this run ({inp.source}; model {models}; n = "
                         f"{int(n.max()) if len(n) else '?'} paths)"]
                        + [_score_cell(lookup.get(m), m, notes, inp.source) for m in ABLATION_METRICS])
            kinds.append("ours")
    doc.table(Table(["#", "Training", "PM", "TAL", "ARL reward", "Provenance"] + list(ABLATION_METRICS), rows,
                    caption=title, source=f"this run: {inp.source or 'none'}; published: {pub.PAPER} Table 3",
                    row_kinds=kinds, notes=[SCALE_NOTE, "SF = student forcing, TF = teacher forcing, PM = path "
                                            "mixing, TAL = temporal alignment loss.", _comparison_note(inputs, 3)]
                    + notes.lines()))


# ---------------------------------------------------------------------------- referral

REFERRAL_FIELDS = [("n_objects", "objects"), ("n_actions", "action phrases"), ("n_nonstop", "non-stopwords")]


def _referral_col(df: pd.DataFrame, base: str, stat: str, source: str) -> pd.Series:
    for name in (f"{base}_{stat}", f"{base[2:]}_{stat}"):
        if name in df:
            return df[name]
    raise InputError(source, None, f"{base}_{stat}", f"referral columns {base}_total and {base}_mean "
                     "(pipeline.language.referral.referral_summary keys)", list(df.columns))


def _section_referral(doc: Document, inputs: ReportInputs):
    title = "Spatial and semantic referrals (the paper's referral table layout)"
    doc.h(1, title)
    doc.p(pub.WITHHELD_REFERRAL)
    inp = load_input(inputs, "referral")
    if inp.value is None:
        doc.missing("Referral counts", inp.reason)
        return
    df = inp.value if isinstance(inp.value, pd.DataFrame) else pd.DataFrame(inp.value)
    for c in ("model", "split", "n_instructions"):
        if c not in df:
            raise InputError(inp.source, None, c, "referral columns model, split, n_instructions, "
                             "n_objects_total, n_objects_mean, ...", list(df.columns))
    notes = Notes()
    cols = {f"{b}_{s}": _referral_col(df, b, s, inp.source) for b, _ in REFERRAL_FIELDS for s in ("total", "mean")}
    rows = []
    for k in range(len(df)):
        model = str(df["model"].iloc[k])
        rows.append([inputs.model_labels.get(model, model), str(df["split"].iloc[k]),
                     fmt(df["n_instructions"].iloc[k], notes)]
                    + [fmt(cols[f"{b}_{s}"].iloc[k], notes) for b, _ in REFERRAL_FIELDS for s in ("total", "mean")])
    header = ["Speaker", "Split", "Instructions"] + [f"{name} {s}" for _, name in REFERRAL_FIELDS
                                                      for s in ("total", "per instr.")]
    doc.table(Table(header, rows, caption=title, source=f"this run: {inp.source}", notes=[
        "'human' rows count the reference instructions; means are per counted instruction."] + notes.lines()))


DIVERSITY_FIELDS = (("mean_length", "Mean length"), ("distinct-1", "Distinct-1"), ("distinct-2", "Distinct-2"),
                    ("unique_instructions", "Unique instr."), ("rep-4", "Rep-4"))


def _section_metric_rows(doc: Document, inputs: ReportInputs, title: str, fields, note: str):
    """One row per model and split of the scores table's ``fields`` metrics (Score writes them)."""
    doc.h(1, title)
    inp = load_input(inputs, "scores")
    df = inp.value if isinstance(inp.value, pd.DataFrame) else None
    keys = [k for k, _ in fields]
    if df is None or "metric" not in df or not df["metric"].isin(keys).any():
        doc.missing(title, inp.reason or f"{inp.source} has no {', '.join(keys)} rows (Score writes them)")
        return
    notes = Notes()
    d = df[df["metric"].isin(keys)]
    rows = []
    for (split, model), g in d.groupby(["split", "model"], sort=True):
        v = dict(zip(g["metric"], g["value"]))
        rows.append([inputs.model_labels.get(str(model), str(model)), str(split)]
                    + [fmt(v[k], notes) if k in v else notes.cell("—", f"no {k} row in {inp.source}") for k in keys])
    doc.table(Table(["Speaker", "Split"] + [n for _, n in fields], rows, caption=title,
                    source=f"this run: {inp.source}", notes=[note] + notes.lines()))


def _section_diversity(doc: Document, inputs: ReportInputs):
    """Length and distinct-n per model and split: the scores table's diversity rows (Score)."""
    _section_metric_rows(doc, inputs, "Length and diversity of the generations", DIVERSITY_FIELDS,
                         "R2R tokens, one instruction per path; distinct-n = distinct n-grams / all n-grams of "
                         "the split; rep-4 = repeated 4-grams / 4-grams within an instruction (Welleck et "
                         "al. 2020), averaged; 'human' = the first reference of every path.")


GROUNDING_FIELDS = (("first_turn", "First turn"), ("turn_sequence", "Turn sequence"),
                    ("room_precision", "Room P"), ("room_recall", "Room R"), ("final_room", "Final room"),
                    ("stop_word", "Stop word"))


def _section_grounding(doc: Document, inputs: ReportInputs):
    """Turns, rooms and stop word against the references (``pipeline.evaluation.scoring.grounding``)."""
    _section_metric_rows(doc, inputs, "Turns, rooms and stop word against the references", GROUNDING_FIELDS,
                         "Fractions of paths (room P/R: means over paths naming a room): the first turn phrase / "
                         "the whole turn sequence / the last room / the last word equal those of some human "
                         "reference of the path; room categories with synonyms folded (pipeline/evaluation/scoring/grounding.py).")


BOOTSTRAP_NEED = ("split", "model_a", "model_b", "metric", "a", "b", "delta", "lo", "hi", "p_not_better")


def _section_bootstrap(doc: Document, inputs: ReportInputs):
    """Paired-bootstrap differences (Score's bootstrap.parquet): is B's lead over A real?"""
    title = "Differences with confidence intervals (paired bootstrap)"
    doc.h(1, title)
    inp = load_input(inputs, "bootstrap")
    df = inp.value if isinstance(inp.value, pd.DataFrame) else None
    if df is None:
        doc.missing(title, inp.reason or "no bootstrap table ([Score] bootstrap = 0?)")
        return
    missing = [c for c in BOOTSTRAP_NEED if c not in df.columns]
    if missing:
        raise InputError(inp.source, None, missing[0], f"a bootstrap table with columns {list(BOOTSTRAP_NEED)}",
                         list(df.columns))
    notes, rows = Notes(), []
    for _, r in df.iterrows():
        lab = lambda m: inputs.model_labels.get(str(m), str(m))  # noqa: E731
        verdict = (f"{lab(r['model_b'])} better" if r["lo"] > 0 else
                   (f"{lab(r['model_a'])} better" if r["hi"] < 0 else "not resolved"))
        rows.append([str(r["split"]), f"{lab(r['model_b'])} vs {lab(r['model_a'])}", str(r["metric"]),
                     f"{100 * r['a']:.1f}", f"{100 * r['b']:.1f}", f"{100 * r['delta']:+.1f}",
                     f"[{100 * r['lo']:+.1f}, {100 * r['hi']:+.1f}]", f"{r['p_not_better']:.3f}",
                     fmt(r.get("n_boot"), notes), verdict])
    doc.table(Table(["Split", "B vs A", "Metric", "A", "B", "B - A", "95 % interval", "P(B <= A)", "resamples",
                     "verdict"], rows, caption=title, source=f"this run: {inp.source}", notes=[
        "Paths resampled with replacement, the same resample for both models; each corpus metric recomputed "
        "on every resample (METEOR by the Java scorer from its per-segment statistics). 'not resolved': the "
        "interval contains 0, i.e. this many paths cannot tell the two models apart on that metric."]
        + notes.lines()))


# ---------------------------------------------------------------------------- figures

def _figures(doc: Document, obj, source: str, caption: str, reference: Mapping | None = None,
             reference_label: str = ""):
    """A dict of figures (or a table) as report tables; ``reference``: published values by key."""
    notes = Notes()
    if isinstance(obj, pd.DataFrame):
        _frame_table(doc, obj, source, caption)
        return
    if not isinstance(obj, Mapping):
        raise InputError(source, None, None, "a dict of figures or a table", type(obj).__name__)
    # dict of dicts with scalar values (per split, or {"ours", "paper"}): one row per key
    if obj and all(isinstance(v, Mapping) for v in obj.values()) and \
            all(np.isscalar(x) or x is None for v in obj.values() for x in v.values()):
        keys = list(dict.fromkeys(k for v in obj.values() for k in v))
        rows = [[str(name)] + [fmt(v[k], notes) if k in v else notes.cell("—", f"not reported for this row in "
                                                                            f"{source}") for k in keys]
                for name, v in obj.items()]
        kinds = ["ours"] * len(rows)
        if reference:
            for name, v in reference.items():
                rows.append([f"{name}: {reference_label}"] + [fmt(v[k], notes) if k in v else
                                                             notes.cell("n/p", "not published") for k in keys])
                kinds.append("published")
        doc.table(Table(["Key"] + keys, rows, caption=caption, source=source, row_kinds=kinds, notes=notes.lines()))
        return
    scalars, frames, omitted = {}, {}, []

    def walk(prefix, d):
        for k, v in d.items():
            key = f"{prefix}{k}"
            if isinstance(v, pd.DataFrame):
                frames[key] = v
            elif isinstance(v, Mapping):
                walk(f"{key}.", v)
            elif isinstance(v, (np.ndarray, list, tuple)):
                omitted.append(f"{key} ({len(v)} values)")
            else:
                scalars[key] = v

    walk("", obj)
    if reference is not None and any(isinstance(v, Mapping) for v in reference.values()):
        flat_ref = "; ".join(f"{k}: " + ", ".join(f"{a} = {b}" for a, b in v.items()) for k, v in reference.items())
        doc.p(f"For reference, {reference_label}: {flat_ref}.")
        reference = None
    if scalars:
        cols = ["Figure", "This run"] + (["Published"] if reference is not None else [])
        rows = []
        for k, v in scalars.items():
            row = [k, fmt(v, notes)]
            if reference is not None:
                row.append(fmt(reference[k], notes) if k in reference else
                           notes.cell("n/p", "the paper gives no figure for this"))
            rows.append(row)
        extra = ([f"Published: {reference_label}."] if reference is not None else []) + \
            ([f"Per-item arrays not shown: {', '.join(omitted)}."] if omitted else [])
        doc.table(Table(cols, rows, caption=caption, source=source, notes=extra + notes.lines()))
    for k, f in frames.items():
        _frame_table(doc, f, source, f"{caption}: {k}")


def _frame_table(doc: Document, df: pd.DataFrame, source: str, caption: str):
    notes = Notes()
    extra = []
    if "n_gt" in df.columns:
        df = df.sort_values("n_gt", ascending=False, kind="stable")
    if len(df) > MAX_ROWS:
        extra.append(f"Showing the first {MAX_ROWS} of {len(df)} rows" +
                     (" (most ground-truth instances first)" if "n_gt" in df.columns else "") +
                     f"; all rows are in {source}.")
        df = df.head(MAX_ROWS)
    rows = [[fmt(v, notes) for v in r] for r in df.itertuples(index=False)]
    doc.table(Table([str(c) for c in df.columns], rows, caption=caption, source=source, notes=extra + notes.lines()))


def _section_figures(doc: Document, inputs: ReportInputs, name: str, title: str, caption: str,
                     reference=None, reference_label: str = "", intro: str | None = None, transform=None):
    doc.h(2, title)
    if intro:
        doc.p(intro)
    inp = load_input(inputs, name)
    if inp.value is None:
        doc.missing(title, inp.reason)
        if reference is not None and reference_label:
            doc.p(f"For reference, {reference_label}: " + ", ".join(f"{k} = {v}" for k, v in reference.items()) + ".")
        return
    value = transform(inp.value) if transform is not None else inp.value
    _figures(doc, value, inp.source, caption, reference, reference_label)


def _path_mixing_dict(obj):
    """mix_stats output / stats_table frame / plain dict -> {metric: value}."""
    if isinstance(obj, pd.DataFrame) and {"metric", "ours"} <= set(obj.columns):
        return dict(zip(obj["metric"], obj["ours"]))
    if isinstance(obj, Mapping) and obj and all(isinstance(v, Mapping) and "ours" in v for v in obj.values()):
        return {k: v["ours"] for k, v in obj.items()}
    return obj


# ---------------------------------------------------------------------------- curves

def _section_curves(doc: Document, inputs: ReportInputs, name: str, title: str, counter: list):
    doc.h(2, title)
    logs = getattr(inputs, name)
    if not logs:
        doc.missing(title, inputs.reasons.get(name) or DEFAULT_REASONS[name])
        return
    notes = Notes()
    summary = []
    for model, log in logs.items():
        inp = load_input(inputs, name, value=log, key=f"{name}.{model}")
        if inp.value is None:
            doc.missing(f"{title}: {model}", inp.reason)
            continue
        df = inp.value
        if not isinstance(df, pd.DataFrame):
            raise InputError(inp.source, None, None, "a log table (iteration, loss..., metrics...)", type(df).__name__)
        label = inputs.model_labels.get(model, model)
        png = learning_curve_png(df, f"{label} ({title.lower()})", inp.source)
        counter[0] += 1
        doc.image(Image(f"{counter[0]:02d}_{_slug(name)}_{_slug(model)}.png", png, f"{title}: {label}",
                        f"{label}: from {inp.source}"))
        losses, others = curve_columns(df, inp.source)
        d = df.sort_values("iteration", kind="stable")
        last = {c: d[c].dropna().iloc[-1] for c in losses}
        best = {c: d.loc[d[c].idxmax()] for c in others}
        summary.append((label, inp.source, int(d["iteration"].max()), last,
                        {c: (r[c], r["iteration"]) for c, r in best.items()}))
    if summary:
        loss_cols = list(dict.fromkeys(c for s in summary for c in s[3]))
        met_cols = list(dict.fromkeys(c for s in summary for c in s[4]))
        rows = []
        for label, src, it, last, best in summary:
            row = [label, src, str(it)]
            row += [fmt(last[c], notes) if c in last else notes.cell("—", "not logged for this model")
                    for c in loss_cols]
            row += [f"{fmt(best[c][0], notes)} @ {fmt(best[c][1], notes)}" if c in best else
                    notes.cell("—", "not logged for this model") for c in met_cols]
            rows.append(row)
        doc.table(Table(["Model", "Log", "Last iteration"] + [f"last {c}" for c in loss_cols]
                        + [f"max {c}" for c in met_cols], rows, caption=f"{title}: summary",
                        source="the logs named per row", notes=notes.lines()))


# ---------------------------------------------------------------------------- examples

def _landmarks(v, where: str) -> pd.DataFrame | None:
    if v is None:
        return None
    df = v if isinstance(v, pd.DataFrame) else pd.DataFrame(list(v))
    if len(df) and not {"x", "y", "label"} <= set(df.columns):
        raise InputError(where, None, "landmarks", "rows with x, y, label", list(df.columns))
    return df


def _section_examples(doc: Document, inputs: ReportInputs, counter: list):
    doc.h(1, "Example trajectories")
    if not inputs.examples:
        doc.missing("Examples", inputs.reasons.get("examples") or DEFAULT_REASONS["examples"])
        return
    vp, ed, rooms = load_input(inputs, "viewpoints"), load_input(inputs, "edges"), load_input(inputs, "rooms")
    no_map = vp.reason if vp.value is None else (ed.reason if ed.value is None else None)
    src = inputs.sources.get("examples")
    doc.p("Maps are top-down views of the house graph (dots: viewpoints coloured by room where known; thin "
          "lines: navigable edges); the thick arrowed line is the path from the green start to the red end; "
          "stars are landmarks. Viewpoints of other floors are faded." + (f" Examples from `{src}`." if src else ""))
    for k, ex in enumerate(inputs.examples):
        where = f"examples[{k}]"
        for key in ("scan", "path_id", "path", "human", "generated"):
            if key not in ex:
                raise InputError(where, ex.get("path_id"), key, "example keys scan, path_id, path, human, "
                                 "generated (+ landmarks, split)", "missing")
        human = [ex["human"]] if isinstance(ex["human"], str) else list(ex["human"])
        gen = ex["generated"]
        if not isinstance(gen, Mapping):
            raise InputError(where, ex["path_id"], "generated", "a dict model -> instruction", type(gen).__name__)
        split = f", {ex['split']}" if ex.get("split") else ""
        title = f"{ex['scan']} path {ex['path_id']}{split} ({len(ex['path'])} viewpoints)"
        image = None
        if no_map is None:
            png = maps.trajectory_png(vp.value, ed.value, list(ex["path"]),
                                      landmarks=_landmarks(ex.get("landmarks"), where), title=title,
                                      rooms=rooms.value, scan=str(ex["scan"]), extent="path")
            counter[0] += 1
            image = Image(f"{counter[0]:02d}_example_{_slug(ex['scan'])}_{_slug(ex['path_id'])}.png", png,
                          f"map of {title}")
        lines = [(f"human {i + 1}", t) for i, t in enumerate(human)]
        for model, text in gen.items():
            texts = [text] if isinstance(text, str) else list(text)
            lines += [(inputs.model_labels.get(model, model), t) for t in texts]
        doc.example(Example(title, image, no_map, lines,
                            caption=f"graph: {vp.source}; edges: {ed.source}" if image is not None else ""))


# ---------------------------------------------------------------------------- appendix

def _section_all_scores(doc: Document, inputs: ReportInputs):
    doc.h(1, "Appendix: every score value")
    for name in ("scores", "r4r_scores", "ablation"):
        inp = load_input(inputs, name)
        if name == "r4r_scores" and inp.value is None and _r4r_from_scores(inputs)[0].value is not None:
            continue  # its rows are the scores table's r4r_* splits, listed above
        if inp.value is None:
            doc.missing(f"Appendix: {name}", inp.reason)
            continue
        df = inp.value.copy()
        if name == "ablation" and "split" not in df:
            df["split"] = inputs.ablation_split
        sc = scores_table(df, inp.source)
        # one row per model and split, one column per metric (pycocoevalcap scale; the values are
        # also in the Parquet file): what every value of a split shares is one line under the table
        notes = Notes()
        metrics = list(dict.fromkeys(sc["metric"]))
        keys = ["ablation"] if "ablation" in sc else []
        # a note that every row of a metric carries is marked on the column, not on each cell
        rests = sc.assign(rest=[_split_note(x or "")[1] for x in sc["note"]]).groupby("metric", sort=False)["rest"]
        column_note = {m: r.iloc[0] for m, r in rests if r.nunique() == 1 and r.iloc[0]}
        header = [f"{m} {notes.mark(column_note[m])}" if m in column_note else m for m in metrics]
        rows = []
        for key, g in sc.groupby(keys + ["model", "split"], sort=False):
            by = {r["metric"]: r for r in g.to_dict("records")}
            cells = []
            for m in metrics:
                r = by.get(m)
                if r is None:
                    cells.append(notes.cell("—", "no row for this model, split and metric"))
                    continue
                rest = _own_note(r, notes)
                own = rest if rest and column_note.get(m) != rest else ""
                if _isnan(r["value"]):
                    cells.append(notes.cell("n/a", own or rest or "no value and no note in the source"))
                else:
                    cells.append(f"{r['value']:.4g}" + (f" {notes.mark(own)}" if own else ""))
            rows.append([str(k) for k in (key if isinstance(key, tuple) else (key,))] + cells)
        doc.table(Table([*(k.capitalize() for k in keys), "Model", "Split", *header], rows,
                        caption=f"{name}: every value (each metric on its own scale: pycocoevalcap 0..1, "
                                f"CIDEr 0..10, agreement 0..1)", source=inp.source, notes=notes.lines()))


# ---------------------------------------------------------------------------- build

def _inputs_overview(doc: Document, inputs: ReportInputs):
    rows = []
    for name in ("scores", "r4r_scores", "ablation", "referral", "detection", "lifting", "alignment",
                 "path_mixing", "r4r_counts", "augmentation", "viewpoints", "edges", "rooms"):
        inp = load_input(inputs, name)
        if name == "r4r_scores" and inp.value is None and inputs.r4r_scores is None:
            r4r, _ = _r4r_from_scores(inputs)
            if r4r.value is not None:
                inp = Loaded(r4r.value, f"{r4r.source} (its r4r_* splits)", None)
        rows.append([name, "present" if inp.value is not None else "missing",
                     inp.source if inp.value is not None else inp.reason])
    for name in ("train_logs", "arl_logs"):
        logs = getattr(inputs, name)
        rows.append([name, f"{len(logs)} model(s)" if logs else "missing",
                     ", ".join(map(str, logs)) if logs else inputs.reasons.get(name) or DEFAULT_REASONS[name]])
    rows.append(["examples", f"{len(inputs.examples)} path(s)" if inputs.examples else "missing",
                 inputs.sources.get("examples", "in-memory examples") if inputs.examples else
                 inputs.reasons.get("examples") or DEFAULT_REASONS["examples"]])
    doc.table(Table(["Input", "Status", "Source, or why missing"], rows, caption="Inputs of this report"))


def _r4r_sample_note(inputs: ReportInputs) -> str:
    """" (sampled: ...)" when DeriveR4R kept a sample of the paths (its ``max_paths``), else ""."""
    counts = load_input(inputs, "r4r_counts").value
    if not isinstance(counts, Mapping):
        return ""
    parts = [f"{k}: {v['total_paths']} of {v['all_paths']} paths" for k, v in sorted(counts.items())
             if isinstance(v, Mapping) and v.get("all_paths") is not None and v.get("total_paths", 0) < v["all_paths"]]
    return f" (a seeded uniform sample of the R4R paths, DeriveR4R max_paths; {'; '.join(parts)})" if parts else ""


def _r4r_from_scores(inputs: ReportInputs) -> tuple[Loaded, tuple[str, ...]]:
    """R4R rows: ``r4r_scores`` with the ``splits`` names, else ``scores`` rows of splits "r4r_<split>"."""
    r4r = load_input(inputs, "r4r_scores")
    if r4r.value is None and inputs.r4r_scores is None:
        base = load_input(inputs, "scores")
        if base.value is not None:
            prefixed = tuple(f"r4r_{s}" for s in inputs.splits)
            if scores_table(base.value, base.source)["split"].isin(prefixed).any():
                return base, prefixed
    return r4r, tuple(inputs.splits)


def build_document(inputs: ReportInputs) -> Document:
    """The report as a :class:`Document` (what :func:`build_report` renders)."""
    doc = Document(f"SAS pipeline report: {inputs.dataset}")
    doc.p(f"Dataset: `{inputs.dataset}`. Inputs of this run: {inputs.description or 'not described by the caller'}.")
    doc.p(SCALE_NOTE)
    doc.p("Model selection: " + (inputs.selection or "not stated by the run (the pipeline's default selects "
                                 "checkpoints on val_seen; the paper selected on ValUnseen)") + ".")
    s1, s2 = inputs.splits
    _section_scores(doc, inputs, 1, load_input(inputs, "scores"), inputs.splits,
                    f"Table 1 layout: {inputs.dataset} {s1} / {s2}", [s1, s2])
    r4r, splits = _r4r_from_scores(inputs)
    _section_scores(doc, inputs, 2, r4r, splits, f"Table 2 layout: R4R from {inputs.dataset} {s1} / {s2}"
                    + _r4r_sample_note(inputs), [f"R4R {s1}", f"R4R {s2}"])
    _section_ablation(doc, inputs)
    _section_referral(doc, inputs)
    _section_diversity(doc, inputs)
    _section_grounding(doc, inputs)
    _section_bootstrap(doc, inputs)
    counter = [0]
    doc.h(1, "Training")
    _section_curves(doc, inputs, "train_logs", "Speaker learning curves", counter)
    _section_curves(doc, inputs, "arl_logs", "ARL learning curves", counter)
    doc.h(1, "Perception quality")
    _section_figures(doc, inputs, "detection", "Detection", "Detection quality against ground-truth boxes")
    _section_figures(doc, inputs, "lifting", "Box lifting", "Lifting quality: relative distance and size errors")
    doc.h(1, "Data")
    _section_figures(doc, inputs, "path_mixing", "Path mixing", "Path-mixing dataset statistics",
                     reference=pub.PATH_MIXING, reference_label=pub.PATH_MIXING_LABEL, transform=_path_mixing_dict)
    _section_figures(doc, inputs, "r4r_counts", "R4R derivation", "R4R counts per split",
                     reference=pub.R4R_COUNTS, reference_label=pub.R4R_COUNTS_LABEL)
    _section_figures(doc, inputs, "alignment", "Sub-instruction alignment",
                     "Alignment accuracy against human FGR2R chunk_view (fractions 0..1; MAE in viewpoints)")
    _section_figures(doc, inputs, "augmentation", "Speaker augmentation paths", "Sampled augmentation paths")
    _section_examples(doc, inputs, counter)
    _section_all_scores(doc, inputs)
    doc.h(1, "Appendix: inputs of this report")
    _inputs_overview(doc, inputs)
    return doc


def build_report(inputs: ReportInputs, out_dir) -> tuple[Path, Path]:
    """Write ``report.md`` (+ ``figures/*.png``) and self-contained ``report.html`` -> their paths."""
    out_dir = Path(out_dir)
    doc = build_document(inputs)
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    for im in doc.images():
        atomic_bytes(fig_dir / im.name, im.png)
    md, html_path = out_dir / "report.md", out_dir / "report.html"
    atomic_bytes(md, doc.markdown("figures").encode("utf-8"))
    atomic_bytes(html_path, doc.html().encode("utf-8"))
    return md, html_path

"""docs/RESULTS.md and the README headline, generated from one tree's artifacts.

    python -m pipeline.report.results artifacts/synthetic            # print RESULTS.md
    python -m pipeline.report.results artifacts/synthetic --write    # docs/RESULTS.md + README headline
    python -m pipeline.report.results artifacts/r2r --write          # docs/RESULTS_r2r.md + its headline

One document and one README headline block per dataset (the tree's directory name).

Every figure comes from the artifacts of the tree named (Score's ``scores.parquet`` over seeds,
``scores_per_seed.parquet``, ``bootstrap.parquet``, the stages' quality and summary files, the
stage markers' build times); the header states the commit, profile, dataset and seeds they came
from, so a document can be checked against the run that made it. Nothing is typed in by hand.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq

from pipeline.atomic import atomic_text

MAIN = ["BLEU-4", "METEOR", "ROUGE-L", "CIDEr"]
GROUND = ["landmark_precision", "landmark_recall", "landmark_ref_precision", "first_turn", "turn_sequence",
          "final_room", "unique_instructions", "rep-4", "mean_length"]
LABEL = {"landmark_precision": "landmark P", "landmark_recall": "landmark R", "landmark_ref_precision": "landmark ref P",
         "first_turn": "first turn", "turn_sequence": "turn seq.", "final_room": "final room",
         "unique_instructions": "unique", "mean_length": "words"}
# scores.parquet keeps each metric on its own scale (pycocoevalcap 0..1, CIDEr 0..10, agreement 0..1):
# the tables print percentages, CIDEr x 100, as the paper does
SCALE = 100.0
UNSCALED = {"mean_length"}  # tokens per instruction, not a share


def headline_markers(dataset: str) -> tuple[str, str]:
    """The README lines around a dataset's headline block (the embedded world's has no name)."""
    tag = "" if dataset == "synthetic" else f" {dataset}"
    return (f"<!-- RESULTS HEADLINE{tag} BEGIN (python -m pipeline.report.results --write) -->",
            f"<!-- RESULTS HEADLINE{tag} END -->")


def results_path(repo: Path, dataset: str) -> Path:
    return repo / "docs" / ("RESULTS.md" if dataset == "synthetic" else f"RESULTS_{dataset}.md")


def _json(p: Path) -> dict | None:
    return json.loads(p.read_text()) if p.exists() else None


def run_info(root: Path) -> dict:
    """Commit, profile and seeds of the tree: from the Score marker (its parameters) and git."""
    marker = _json(root / "score" / "_stage.json") or {}
    params = marker.get("params", {}) if isinstance(marker.get("params"), dict) else {}
    commit = marker.get("commit") or "unknown (the Score marker records none)"
    return {"dataset": root.name, "root": str(root), "commit": commit.removesuffix("+dirty"),
            "dirty": commit.endswith("+dirty"), "profile": marker.get("profile", "unknown"),
            "seeds": params.get("seeds"), "models": params.get("models"),
            "created": marker.get("created")}


def decodings(root: Path) -> str:
    """How the tree's speakers decoded (the ``decoding`` column of every Generate stage), e.g. 'greedy'."""
    found = sorted({d for p in sorted(root.glob("generate_*/generations.parquet"))
                    for d in pd.read_parquet(p, columns=["decoding"]).decoding.unique()})
    return " / ".join(found) if found else "(decoding unknown: no generations found)"


def _fmt(row: pd.Series | None) -> str:
    if row is None or pd.isna(row["value"]):
        return "–"
    scale = 1.0 if row.name in UNSCALED else SCALE
    v = row["value"] * scale
    if row.get("n_seeds", 1) and row.get("n_seeds", 1) > 1 and not pd.isna(row.get("ci_low")):
        return f"{v:.1f} ± {(row['ci_high'] - row['value']) * scale:.1f}"
    return f"{v:.1f}"


def score_table(scores: pd.DataFrame, split: str, metrics: list[str], models: list[str]) -> list[str]:
    s = scores[scores.split == split]
    if s.empty:
        return [f"(no {split} rows)"]
    cols = [LABEL.get(m, m) for m in metrics]
    lines = ["| model | seeds | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
    for m in models:
        g = s[s.model == m].set_index("metric")
        if g.empty:
            continue
        n = int(g["n_seeds"].max()) if "n_seeds" in g else 1
        cells = [_fmt(g.loc[k]) if k in g.index else "–" for k in metrics]
        lines.append(f"| {m} | {'–' if m == 'human' or str(m).startswith('floor_') else n} | " + " | ".join(cells) + " |")
    return lines


def bootstrap_table(boot: pd.DataFrame, split: str) -> list[str]:
    b = boot[(boot.split == split) & boot.metric.isin(MAIN)]
    if b.empty:
        return [f"(no bootstrap rows on {split})"]
    lines = ["| B − A | metric | Δ | 95 % interval | P(B ≤ A) | paths |", "|---|---|---|---|---|---|"]
    for r in b.itertuples():
        lines.append(f"| {r.model_b} − {r.model_a} | {r.metric} | {r.delta * SCALE:+.2f} | "
                     f"[{r.lo * SCALE:+.2f}, {r.hi * SCALE:+.2f}] (±{(r.hi - r.lo) / 2 * SCALE:.2f}) | "
                     f"{r.p_not_better:.3f} | {r.n} |")
    return lines


def per_seed_table(per_seed: pd.DataFrame, split: str, models: list[str]) -> list[str]:
    p = per_seed[(per_seed.split == split) & per_seed.metric.isin(MAIN) & per_seed.seed.notna()]
    if p.empty:
        return []
    lines = ["| model | seed | " + " | ".join(MAIN) + " |", "|---|---|" + "---|" * len(MAIN)]
    for m in models:
        for sd, g in p[p.model == m].groupby("seed"):
            g = g.set_index("metric")
            lines.append(f"| {m} | {int(sd)} | " + " | ".join(f"{g.loc[k, 'value'] * SCALE:.1f}" if k in g.index
                                                              else "–" for k in MAIN) + " |")
    return lines


def stage_figures(root: Path) -> list[str]:
    lines = []
    det = _json(root / "boxes" / "quality.json")
    if det and det.get("backend") == "reverie":  # imported annotations: what was read, not a detector's quality
        c = det.get("counts", {})
        lines.append(f"- Boxes (REVERIE, {c.get('files', 0):,} viewpoint files): {c.get('detections', 0):,} kept "
                     f"(top {det.get('top_k', 6)} per view; {c.get('boxes_beyond_top_k', 0):,} beyond it), "
                     f"{c.get('objects', 0):,} objects, {det.get('classes')} classes; skipped: "
                     f"{c.get('boxes_unmapped', 0)} unmapped names, {c.get('boxes_outside_view', 0)} boxes outside the view.")
    elif det:
        lines.append(f"- Boxes ({det.get('backend')}), {det.get('split')}: precision {det.get('precision', float('nan')):.3f}, "
                     f"recall {det.get('recall', float('nan')):.3f}, mAP {det.get('mAP', float('nan')):.3f} at IoU "
                     f"{det.get('iou')} ({det.get('n_det')} detections, {det.get('n_gt')} ground-truth boxes).")
    tr = _json(root / "detector" / "train_stats.json")
    if tr:
        lines.append(f"- Detector training: {tr['iterations']} iterations in {tr['seconds']:.0f} s, loss "
                     f"{tr['loss_first']:.3f} → {tr['loss_last']:.3f}.")
    lift = _json(root / "lift" / "quality.json")
    if lift and lift.get("backend") == "reverie":
        dist = lift.get("distance_m", {})
        lines.append(f"- 3-D objects (REVERIE centres): {lift.get('boxes', 0):,} boxes, median distance "
                     f"{dist.get('median', float('nan')):.2f} m (max {dist.get('max', float('nan')):.2f} m), "
                     f"{100 * lift.get('centre_within_view_fov', float('nan')):.1f} % of centres inside their view; "
                     f"sizes estimated from the box and the distance.")
    elif lift and "median_distance_error" in lift:
        lines.append(f"- Lifting: median relative distance error {lift['median_distance_error'] * 100:.2f} %, size "
                     f"error {lift.get('median_size_error', float('nan')) * 100:.1f} % over {lift.get('boxes')} boxes.")
    for d in sorted(root.glob("train_*_seed*")):
        s = _json(d / "summary.json")
        if s:
            lines.append(f"- {d.name}: best {s.get('best_metric')} {s.get('best_value', float('nan')):.4f} at "
                         f"iteration {s.get('best_iteration')} ({s.get('parameters', 0) / 1e6:.2f} M parameters).")
    for d in sorted(root.glob("arl_*")):
        s = _json(d / "summary.json")
        if s:
            keep = {k: v for k, v in s.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
            lines.append(f"- {d.name}: " + ", ".join(f"{k} {v:.4g}" for k, v in sorted(keep.items())) + ".")
    return lines


def object_counts(root: Path) -> list[str]:
    """Boxes, 3-D objects and triples on the viewpoints of each split's paths (R2R: splits share
    houses, train and val_seen in particular, so a viewpoint may count for both)."""
    tables = {"boxes": root / "boxes" / "detections.parquet", "3-D objects": root / "lift" / "objects3d.parquet",
              "triples": root / "triples" / "triples.parquet"}
    paths_p = root / "import" / "paths.parquet"
    if not paths_p.exists() or not all(p.exists() for p in tables.values()):
        return []
    keys = (pd.read_parquet(paths_p, columns=["split", "scan", "path"]).explode("path")
            .rename(columns={"path": "viewpoint"}).drop_duplicates())
    splits = sorted(keys["split"].unique())
    cols: dict[str, pd.Series] = {"viewpoints": keys.groupby("split").size()}
    for name, p in tables.items():
        schema = pq.read_schema(p).names
        has_id = name == "boxes" and "object_id" in schema  # REVERIE ids; a detector has none
        has_derived = name == "boxes" and "derived" in schema  # far objects (PrecomputeBoxes far_radius)
        rows = pd.read_parquet(p, columns=["scan", "viewpoint"] + (["object_id"] if has_id else [])
                               + (["derived"] if has_derived else []))
        on = keys.merge(rows, on=["scan", "viewpoint"])  # one row per (split, record)
        cols[name] = on.groupby("split").size()
        if has_id:
            cols["distinct objects"] = on[["split", "scan", "object_id"]].drop_duplicates().groupby("split").size()
        if has_derived and on["derived"].any():
            cols["of the boxes derived"] = on[on["derived"]].groupby("split").size()
    names = [n for n in ("boxes", "of the boxes derived", "distinct objects", "3-D objects", "triples") if n in cols]
    lines = ["| split | viewpoints | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for sp in splits:
        lines.append(f"| {sp} | " + " | ".join(f"{int(cols[n].get(sp, 0)):,}" for n in ["viewpoints", *names]) + " |")
    return lines


def stage_times(root: Path) -> list[str]:
    rows = []
    for m in sorted(root.glob("*/_stage.json")):
        j = json.loads(m.read_text())
        if "build_seconds" in j:
            rows.append((m.parent.name, j["build_seconds"]))
    for m in sorted(root.glob("*_shards/*/_stage.json")):
        j = json.loads(m.read_text())
        if "build_seconds" in j:
            rows.append((m.parent.parent.name, j["build_seconds"]))
    if not rows:
        return []
    df = pd.DataFrame(rows, columns=["stage", "s"]).groupby("stage")["s"].agg(["sum", "count"]).sort_values(
        "sum", ascending=False)
    lines = [f"Build time per stage (sum over shards and seeds; CPU-bound stages ran side by side under "
             f"`--workers 2`): total {df['sum'].sum() / 60:.1f} min of stage time.", "",
             "| stage | seconds | tasks |", "|---|---|---|"]
    lines += [f"| {k} | {r['sum']:.0f} | {int(r['count'])} |" for k, r in df.head(15).iterrows()]
    return lines


def _models(scores: pd.DataFrame, order=None) -> list[str]:
    """Learnt models in the run's order, then the floors, then the humans."""
    learnt = [m for m in scores.model.unique() if m != "human" and not str(m).startswith("floor_")]
    rank = {m: i for i, m in enumerate(order or [])}
    learnt = sorted(learnt, key=lambda m: (rank.get(m, len(rank)), m))
    return learnt + [m for m in scores.model.unique() if str(m).startswith("floor_")] + \
        (["human"] if (scores.model == "human").any() else [])


def headline(root: Path, objs: list[str] | None = None) -> str:
    """The README's headline: val_unseen main metrics and grounding, with run facts."""
    info = run_info(root)
    scores = pd.read_parquet(root / "score" / "scores.parquet")
    models = [m for m in _models(scores, info["models"]) if m != "human"]
    lines = [f"{info['dataset']} val_unseen, mean over seeds with the 95 % t-interval of the mean "
             f"(commit `{info['commit']}`{' + local changes' if info['dirty'] else ''}, profile {info['profile']}, "
             f"seeds {info['seeds']}); full tables in docs/{results_path(Path('.'), info['dataset']).name}.", ""]
    ground = [g for g in GROUND[:3] if (scores.metric == g).any()]
    lines += score_table(scores, "val_unseen", MAIN + ground, models)
    if ground:
        lines += ["", "Landmark P: the objects a speaker names that are visible along the path; R: of the visible "
                      "classes the path's references name, those it names; ref P: the objects it names that a "
                      "reference of the path names too (pipeline/evaluation/landmarks.py)."]
    if info["dataset"] == "synthetic":  # real data only: what the objects cover
        objs = []
    elif objs is None:
        objs = object_counts(root)
    if objs:
        lines += ["", "Objects on the viewpoints of each split's paths:", "", *objs]
    return "\n".join(lines)


def results_markdown(root: Path, objs: list[str] | None = None) -> str:
    root = Path(root)
    info = run_info(root)
    scores = pd.read_parquet(root / "score" / "scores.parquet")
    per_seed_p = root / "score" / "scores_per_seed.parquet"
    per_seed = pd.read_parquet(per_seed_p) if per_seed_p.exists() else pd.DataFrame()
    boot_p = root / "score" / "bootstrap.parquet"
    boot = pd.read_parquet(boot_p) if boot_p.exists() else pd.DataFrame()
    models = _models(scores, info["models"])
    out = ["# Results", "",
           "Generated by `python -m pipeline.report.results <artifacts> --write` from the artifacts of one run; "
           "do not edit by hand.", "",
           f"- Dataset: {info['dataset']} (`{info['root']}`)",
           f"- Commit: `{info['commit']}`{' with local changes' if info['dirty'] else ''}",
           f"- Profile: {info['profile']}",
           f"- Seeds: {info['seeds']} (every trained model; ARL fine-tunes the first seed's speaker)",
           f"- Scores: pycocoevalcap, corpus level, one {decodings(root)} generation per path against all its "
           "references, R2R tokenisation; values in %, CIDEr x 100; `a ± b` = mean over seeds ± half the 95 % "
           "t-interval.", ""]
    for split in ("val_unseen", "val_seen"):
        if not (scores.split == split).any():
            continue
        out += [f"## {split}", "", *score_table(scores, split, MAIN, models), "",
                *score_table(scores, split, [g for g in GROUND if (scores.metric == g).any()], models), ""]
        if not boot.empty:
            seed = boot["seed"].iloc[0] if "seed" in boot else 0
            out += [f"Paired bootstrap over paths (seed {seed}, {int(boot['n_boot'].max())} resamples):", "",
                    *bootstrap_table(boot, split), ""]
        ps = per_seed_table(per_seed, split, models) if not per_seed.empty else []
        if ps:
            out += ["Per seed:", "", *ps, ""]
    objs = object_counts(root) if objs is None else objs
    if objs:
        out += ["## Objects per split", "", "On the viewpoints of each split's paths (`boxes/detections.parquet`, "
                "`lift/objects3d.parquet`, `triples/triples.parquet`):", "", *objs, ""]
    figs = stage_figures(root)
    if figs:
        out += ["## Stage figures", "", *figs, ""]
    times = stage_times(root)
    if times:
        out += ["## Cost", "", *times, ""]
    return "\n".join(out).rstrip() + "\n"


def write_docs(root: Path, repo: Path) -> None:
    """The dataset's results document and its README block between the headline markers, both
    atomically."""
    root = Path(root)
    begin, end = headline_markers(root.name)
    readme = repo / "README.md"
    text = readme.read_text()
    if begin not in text or end not in text:
        raise SystemExit(f"{readme}: no headline markers for {root.name} ({begin!r} ... {end!r})")
    objs = object_counts(root)  # both documents show it: read the tables once
    atomic_text(results_path(repo, root.name), results_markdown(root, objs))
    new = re.sub(re.escape(begin) + r".*?" + re.escape(end),
                 lambda _: f"{begin}\n{headline(root, objs)}\n{end}", text, flags=re.S)
    atomic_text(readme, new)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("artifacts", type=Path, help="a dataset's artifact directory, e.g. artifacts/synthetic")
    ap.add_argument("--write", action="store_true", help="write the dataset's docs/RESULTS*.md and README headline")
    a = ap.parse_args(argv)
    if not (a.artifacts / "score" / "scores.parquet").exists():
        print(f"{a.artifacts}: no score/scores.parquet (run the DAG first)", file=sys.stderr)
        return 2
    if a.write:
        write_docs(a.artifacts, Path(__file__).resolve().parents[2])
    else:
        sys.stdout.write(results_markdown(a.artifacts))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

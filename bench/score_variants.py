"""Train, decode and score several speaker variants on one artifact tree (a quick ablation table,
e.g. for docs/DECISIONS.md).

    .venv/bin/python bench/score_variants.py speaker_follower sas abl4_tal sas_no_uls
    LUIGI_CONFIG_PATH=my.cfg .venv/bin/python bench/score_variants.py sas --no-train

Each name is a ``tasks.speaker.VARIANTS`` key (or ``arl_cnn`` / ``arl_gru``); missing
``TrainSpeaker`` / ``Generate`` stages are built first with ``--workers 2`` (skip with
``--no-train``: score what is there). Scores val_seen / val_unseen with the code the Score
stage runs (``tasks.evaluation.score_generations``, landmarks, diversity) but without R4R,
SPICE, referral analysis or writing ``score/``: a quick look, not an artifact. Prints one
row per split and model, x100 (length in R2R tokens, ``distinct`` = distinct instructions;
``first_turn`` / ``room_recall`` from ``pipeline.evaluation.scoring.grounding``).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("variants", nargs="+")
    ap.add_argument("--no-train", action="store_true", help="score existing generations only")
    ap.add_argument("--splits", nargs="+", default=["val_seen", "val_unseen"])
    args = ap.parse_args()

    import luigi
    import pandas as pd

    from pipeline.evaluation import scoring
    from dag.stage import dataset
    from tasks.evaluation import Score, _references, score_generations
    from tasks.generate import Generate

    if not args.no_train:
        ok = luigi.build([Generate(variant=v) for v in args.variants], local_scheduler=True, workers=2,
                         log_level="WARNING")
        if not ok:
            sys.exit("building the variants failed (see the luigi log above)")
    root = dataset().dataset_dir()
    # the world's ground truth only on the embedded world; REVERIE's boxes on R2R
    d = {k: root / k for k in ("import", "r4r", "world", "boxes") if (root / k).exists()}
    refs = _references(d)
    gens = pd.concat([pd.read_parquet(Generate(variant=v).stage_dir() / "generations.parquet")
                      for v in args.variants], ignore_index=True)
    gens = gens[gens.split.isin(args.splits)]
    with scoring.Scorer(metrics=["BLEU", "METEOR", "ROUGE-L", "CIDEr"]) as sc:
        rows = [score_generations(gens, refs, sc), Score._diversity(gens, refs), Score._grounding(gens, refs)]
    if "boxes" in d:  # landmark grounding against the objects along the path
        score = Score()
        rows.append(score._landmarks(score._landmark_context(d), gens, refs))
    s = pd.concat(rows, ignore_index=True)
    t = s.pivot_table(index=["split", "model"], columns="metric", values="value")
    cols = [c for c in ("BLEU-4", "METEOR", "ROUGE-L", "CIDEr", "landmark_precision", "landmark_recall",
                        "landmark_ref_precision",
                        "first_turn", "room_recall") if c in t]
    out = (t[cols] * 100).round(1)
    out["length"] = t["mean_length"].round(1)
    out["distinct"] = gens.groupby(["split", "model"]).text.nunique()
    out = out.drop(index="human", level="model", errors="ignore")
    out["distinct"] = out["distinct"].astype("Int64")
    print(out.to_string())


if __name__ == "__main__":
    main()

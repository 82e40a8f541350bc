"""Train a speaker variant with changed settings on the current tree's inputs and score it on val_seen.

    LUIGI_CONFIG_PATH=configs/r2r.cfg .venv/bin/python bench/probe_training.py sas --seeds 0 1 2 \
        --set word_dropout=0.25 --out /tmp/probe_wd [--decodings greedy beam5:1.5]

The development loop behind a profile's choices: ``TrainSpeaker``'s configuration for the
variant and seed (the profile's values, then each ``--set field=value`` of ``TrainConfig`` or
``SpeakerConfig``), trained by the same ``model.train.train_speaker`` on the same datasets as the
stage, into ``--out/<variant>_seed<n>`` (resumed when it is there) rather than the tree, so a
trial never touches an artifact. The stages upstream of ``TrainSpeaker`` must be complete
(run ``All`` once). Per seed it prints the greedy val_seen BLEU-4 / METEOR / ROUGE-L / CIDEr
against all references (pycocoevalcap, R2R tokenisation: Score's protocol), the distinct
instructions, words and rep-4 per instruction (Score's diversity figures), on real data the landmark
precision / recall against REVERIE's objects along the path (Score's ``landmark_*`` rows) and the
conditioning gap of ``probe_conditioning.py``; then the mean over seeds. ``--decodings`` scores other decodings of
the same checkpoint as well (``beam<width>:<length_penalty>``, as ``probe_decoding.py``).
val_unseen is never read: choices are made on val_seen.
"""
import argparse
import ast
import sys
import time
from pathlib import Path

import pandas as pd
import torch

sys.path.insert(0, ".")  # the checkout whose tree is read
sys.path.insert(0, str(Path(__file__).resolve().parent))

import tasks  # noqa: E402,F401  (registers the stages)
from model import train as model_train  # noqa: E402
from model.decode import generate  # noqa: E402
from pipeline.evaluation.scoring.scorer import Scorer  # noqa: E402
from pipeline.evaluation.scoring.diversity import diversity  # noqa: E402
from probe_conditioning import losses  # noqa: E402
from probe_decoding import parse_decoding  # noqa: E402
from dag.stage import dataset  # noqa: E402
from pipeline.evaluation import landmarks  # noqa: E402
from tasks.evaluation import Score  # noqa: E402
from tasks.speaker import TrainSpeaker  # noqa: E402

METRICS = ("BLEU-4", "METEOR", "ROUGE-L", "CIDEr")


def parse_sets(pairs: list[str]) -> dict:
    out = {}
    for p in pairs:
        k, _, v = p.partition("=")
        try:
            out[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            out[k] = v  # a bare word: a string setting such as pano_norm=batch
    return out


def probe(variant: str, seed: int, sets: dict, out: Path, decodings: list[str]) -> list[dict]:
    t = TrainSpeaker(variant=variant, seed=seed)
    tc, mc = t.configs()
    unknown = [k for k in sets if not hasattr(tc, k) and not hasattr(mc, k)]
    if unknown:
        raise SystemExit(f"--set: {unknown} are fields of neither TrainConfig nor SpeakerConfig")
    tc = tc.replace(progress_bar=False, **{k: v for k, v in sets.items() if hasattr(tc, k)})
    mc = mc.replace(**{k: v for k, v in sets.items() if hasattr(mc, k) and not hasattr(tc, k)})
    data, vocab, train, val_sets = t.datasets(mc, val_splits=("val_seen",))  # choices are made on val_seen
    val = val_sets["val_seen"]
    t0 = time.perf_counter()
    work = out / f"{variant}_seed{seed}"
    model_train.train_speaker(tc, mc, train, {"val_seen": val}, work)
    model, _, _ = model_train.load_speaker(work / "best.pt")
    model.eval()
    own, other = losses(model, val)
    refs = {str(p): list(g.text) for p, g in
            data.instructions[data.instructions.split == "val_seen"].groupby("path_id")}
    lm = landmark_scorer(data)
    rows = []
    with Scorer(METRICS, tokenizer="r2r") as sc:
        for d in decodings:
            method, width, lp = parse_decoding(d)
            g = generate(model, val, vocab, method, 32, tc.decode_max_len, width, lp)  # Generate's decoding
            gen = {str(p): t for p, t in zip(g.path_id, g.text)}
            scores = sc.score(gen, refs)
            div = diversity(gen.values())
            row = {"variant": variant, "seed": seed, "decoding": d,
                   **{m: round(100 * scores[m].value, 2) for m in METRICS},
                   "distinct": len(set(gen.values())), "paths": len(gen), "words": round(div["mean_length"], 1),
                   "rep-4": round(100 * div["rep-4"], 1), **lm(g), "gap": round(other - own, 3),
                   "seconds": round(time.perf_counter() - t0)}
            print(row, flush=True)
            rows.append(row)
    return rows


def landmark_scorer(data):
    """gen -> {landmark P, R} on val_seen as Score computes them (REVERIE's objects along the path);
    {} on the embedded world, whose truth (instance buffers) is not among a speaker's inputs."""
    d = TrainSpeaker(variant="sas").input_dirs()
    if dataset().name == "synthetic" or "boxes" not in d:
        return lambda gen: {}
    paths, vis, classes, terms, _, _ = Score._landmark_context(d)
    paths = paths[paths.split == "val_seen"]
    ins = data.instructions[data.instructions.split == "val_seen"]
    named = landmarks.reference_mentions(ins[["path_id", "text"]], classes, terms)

    def score(gen):
        r = landmarks.landmark_scores(gen[["path_id", "text"]], paths, vis, classes, ref_named=named, terms=terms)
        return {"lm_P": round(100 * r["landmark_precision"], 1), "lm_R": round(100 * r["landmark_recall"], 1)}
    return score


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("variant")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--set", dest="sets", nargs="*", default=[], metavar="FIELD=VALUE")
    ap.add_argument("--out", type=Path, required=True, help="scratch directory for the checkpoints")
    ap.add_argument("--decodings", nargs="+", default=["greedy"], help="greedy and/or beam<width>:<penalty>")
    args = ap.parse_args()
    torch.set_num_threads(1)
    sets = parse_sets(args.sets)
    print(f"{args.variant} {sets or '(profile values)'}", flush=True)
    rows = pd.DataFrame([r for s in args.seeds for r in probe(args.variant, s, sets, args.out, args.decodings)])
    print(rows.to_string(index=False))
    for d, g in rows.groupby("decoding", sort=False):
        if len(g) > 1:
            cols = list(METRICS) + ["distinct", "words", "rep-4"] + [c for c in ("lm_P", "lm_R") if c in g] + ["gap"]
            print("mean", d, g[cols].mean().round(3).to_dict())


if __name__ == "__main__":
    main()

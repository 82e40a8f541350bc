"""Decode the tree's trained speakers on val_seen with several decodings and score each.

    LUIGI_CONFIG_PATH=configs/r2r.cfg .venv/bin/python bench/probe_decoding.py \
        --variants sas speaker_follower --seeds 0 1 2 --decodings greedy beam3:0 beam3:1 beam5:1

The development loop behind ``[Generate]``'s decoding: each variant's ``best.pt`` from the tree
(``All`` must have trained it), decoded by ``Generate``'s own code (the same datasets, the same
``model.decode.generate``) into memory, never into the tree. A decoding is ``greedy`` or
``beam<width>:<length_penalty>``. Per variant, seed and decoding it prints the val_seen BLEU-4 /
METEOR / ROUGE-L / CIDEr against all references (pycocoevalcap, R2R tokenisation: Score's
protocol), the distinct instructions and the mean length in words; then the mean over seeds.
val_unseen is never read: choices are made on val_seen.
"""
import argparse
import sys
import time
from pathlib import Path

import pandas as pd
import torch

sys.path.insert(0, ".")  # the checkout whose tree is read

import tasks  # noqa: E402,F401  (registers the stages)
from model import decode as model_decode  # noqa: E402
from model import train as model_train  # noqa: E402
from pipeline.evaluation.scoring.scorer import Scorer  # noqa: E402
from tasks.generate import Generate, eval_data  # noqa: E402

METRICS = ("BLEU-4", "METEOR", "ROUGE-L", "CIDEr")


def parse_decoding(s: str) -> tuple[str, int, float]:
    if s == "greedy":
        return "greedy", 1, 1.0
    if s.startswith("beam") and ":" in s:
        w, lp = s[4:].split(":")
        return "beam", int(w), float(lp)
    raise SystemExit(f"--decodings: {s!r} is neither 'greedy' nor 'beam<width>:<length_penalty>'")


def probe(variant: str, seed: int, decodings: list[str]) -> list[dict]:
    g = Generate(variant=variant, seed=seed)
    ckpt = g.input_dirs()["model"] / "best.pt"
    model, vocab, mc = model_train.load_speaker(ckpt)
    data = eval_data(g, mc)
    ds = data.dataset(["val_seen"], vocab, "val_seen")
    refs = {str(p): list(x.text) for p, x in
            data.instructions[data.instructions.split == "val_seen"].groupby("path_id")}
    rows = []
    with Scorer(METRICS, tokenizer="r2r") as sc:
        for d in decodings:
            method, width, lp = parse_decoding(d)
            t0 = time.perf_counter()
            gen = model_decode.generate(model, ds, vocab, method, g.batch_size, g.max_len, width, lp)
            scores = sc.score({str(p): t for p, t in zip(gen.path_id, gen.text)}, refs)
            row = {"variant": variant, "seed": seed, "decoding": d,
                   **{m: round(100 * scores[m].value, 2) for m in METRICS},
                   "distinct": gen.text.nunique(), "paths": len(gen),
                   "words": round(gen.text.str.split().str.len().mean(), 1),
                   "seconds": round(time.perf_counter() - t0)}
            print(row, flush=True)
            rows.append(row)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", nargs="+", default=["sas", "speaker_follower"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--decodings", nargs="+", default=["greedy", "beam3:1"])
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = pd.DataFrame([r for v in args.variants for s in args.seeds for r in probe(v, s, args.decodings)])
    print(rows.to_string(index=False))
    if rows.seed.nunique() > 1:
        cols = list(METRICS) + ["distinct", "words"]
        print(rows.groupby(["variant", "decoding"], sort=False)[cols].mean().round(2).to_string())


if __name__ == "__main__":
    main()

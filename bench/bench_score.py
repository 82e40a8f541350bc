"""Scoring cost at R2R val_unseen size: 783 generations against 2349 references.

Generation of path i = first instruction of path i+1 (a realistic "wrong but fluent"
instruction); references = all 3 instructions of path i. Prints seconds per metric, the
METEOR first call (JVM + paraphrase table start-up included) and the second call on the
same kept-alive process, and the tokenisers.

    .venv/bin/python bench/bench_score.py [--data ../shared/data] [--repeat 3] [--all]
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.evaluation.scoring import Scorer, ptb_tokenize, r2r_join  # noqa: E402


def load(data: Path):
    paths = json.loads((data / "R2R" / "R2R_val_unseen.json").read_text())
    refs = {p["path_id"]: p["instructions"] for p in paths}
    ids = list(refs)
    hyps = {pid: refs[ids[(i + 1) % len(ids)]][0] for i, pid in enumerate(ids)}
    return hyps, refs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each Python metric (median)")
    ap.add_argument("--all", action="store_true",
                    help="also time one Scorer with every metric (METEOR start-up overlapped)")
    args = ap.parse_args()
    hyps, refs = load(args.data)
    texts = list(hyps.values()) + [t for rs in refs.values() for t in rs]
    print(f"corpus: {len(hyps)} generations, {sum(map(len, refs.values()))} references")

    t0 = time.perf_counter()
    r2r_join(texts)
    print(f"tokenize r2r          {time.perf_counter() - t0:7.2f} s  ({len(texts)} texts)")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        ptb_tokenize(texts, Path(tmp))
        print(f"tokenize ptb (Java)   {time.perf_counter() - t0:7.2f} s")

    for metric in ("BLEU", "ROUGE-L", "CIDEr"):
        times, value = [], None
        with Scorer([metric]) as scorer:
            for _ in range(args.repeat):
                result = scorer.score(hyps, refs)
                times.append(result.seconds[metric])
        name = "BLEU-4" if metric == "BLEU" else metric
        value = result[name].value
        print(f"{metric:<21} {statistics.median(times):7.2f} s  (median of {args.repeat}; "
              f"{name} = {value:.4f})")
        if metric == "CIDEr":  # ours caches the references' side: first call vs pycocoevalcap's own
            from pycocoevalcap.cider.cider import Cider

            from pipeline.evaluation.scoring.cider import CIDER
            from pipeline.language.nlp import r2r_tokenize

            tok = lambda t: " ".join(r2r_tokenize(t))  # noqa: E731
            gts = {k: [tok(t) for t in v] for k, v in refs.items()}
            res = {k: [tok(hyps[k])] for k in refs}
            CIDER.cache.clear()
            t0 = time.perf_counter()
            ours = CIDER.compute_score(gts, res)[0]
            t_ours = time.perf_counter() - t0
            t0 = time.perf_counter()
            theirs = Cider().compute_score(gts, res)[0]
            t_theirs = time.perf_counter() - t0
            assert ours == theirs
            print(f"CIDEr first call      {t_ours:7.2f} s  (references' side computed; pycocoevalcap's "
                  f"Cider {t_theirs:.2f} s, equal value)")

    t0 = time.perf_counter()
    with Scorer(["METEOR"]) as scorer:
        first = scorer.score(hyps, refs)
        t_first = time.perf_counter() - t0
        t1 = time.perf_counter()
        second = scorer.score(hyps, refs)
        t_second = time.perf_counter() - t1
    assert first["METEOR"].value == second["METEOR"].value
    print(f"METEOR first call     {t_first:7.2f} s  (Java start-up included; "
          f"METEOR = {first['METEOR'].value:.4f})")
    print(f"METEOR second call    {t_second:7.2f} s  (same process kept alive)")

    with Scorer(["SPICE"]) as scorer:
        ok, note = scorer.spice_status()
        if ok:
            t0 = time.perf_counter()
            value = scorer.score(hyps, refs)["SPICE"].value
            print(f"SPICE                 {time.perf_counter() - t0:7.2f} s  (SPICE = {value})")
        else:
            print("SPICE                 not run: " + note.split(";")[0])

    if args.all:
        t0 = time.perf_counter()
        with Scorer() as scorer:
            result = scorer.score(hyps, refs)
            t_all = time.perf_counter() - t0
            t1 = time.perf_counter()
            scorer.score(hyps, refs)
            t_again = time.perf_counter() - t1
        print(f"all metrics, 1st call {t_all:7.2f} s  (Scorer created + first score)")
        print(f"all metrics, 2nd call {t_again:7.2f} s")


if __name__ == "__main__":
    main()

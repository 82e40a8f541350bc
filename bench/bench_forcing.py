"""Teacher vs student forcing on a built embedded tree: loss curves, input agreement, BLEU.

    LUIGI_CONFIG_PATH=<tree>/luigi.cfg .venv/bin/python bench/bench_forcing.py \\
        --iterations 400 --eval-every 100 --variants tf sf sf_argmax ramp1 ramp50

Needs the upstream stages of ``TrainSpeaker`` built (import, align, features, triples,
objects, boxes: e.g. ``luigi --module tasks TrainSpeaker --variant abl2_tf``). Every variant
trains the ablation's speaker (``TrainSpeaker(variant="abl1_sf")``: SAS, CPU profile, no
path mixing, no TAL, ULS) from the same seed with the loop of ``model.train`` (AdamW, the
profile's lr, batch and clip) and only the forcing changed:

* ``tf``         teacher forcing;
* ``sf``         student forcing, sampled previous token (the ablation row as trained);
* ``sf_argmax``  student forcing, argmax previous token;
* ``rampX``      scheduled sampling: the model's token fed with probability rising linearly
  from 0 to X % over the run (``ramp100`` ends in pure student forcing);
* ``constX``     scheduled sampling at a constant X %.

Printed per evaluation: the training LM loss under the variant's own inputs (mean since the
last evaluation), ``sf_agree`` (share of fed tokens equal to the reference), the
teacher-forced val_seen LM loss, greedy val_seen BLEU-4 (quick corpus BLEU, model selection's
split) and, at the end, greedy val_unseen BLEU-4 (the reported split).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.data import collate  # noqa: E402
from model.losses import speaker_loss  # noqa: E402
from model.speaker import Speaker  # noqa: E402
from model.train import EpochSampler, evaluate  # noqa: E402


def share_fn(name: str, iterations: int):
    if name == "tf":
        return "teacher", "sample", lambda it: 0.0
    if name == "sf":
        return "student", "sample", lambda it: 1.0
    if name == "sf_argmax":
        return "student", "argmax", lambda it: 1.0
    if name.startswith("ramp"):
        x = float(name[4:]) / 100
        return "student", "sample", lambda it: x * it / max(iterations - 1, 1)
    if name.startswith("const"):
        x = float(name[5:]) / 100
        return "student", "sample", lambda it: x
    raise SystemExit(f"unknown variant {name!r}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--iterations", type=int, default=400)
    ap.add_argument("--eval-every", type=int, default=100)
    ap.add_argument("--variants", nargs="+", default=["tf", "sf", "sf_argmax", "ramp100", "ramp50"])
    ap.add_argument("--lr", type=float, default=None, help="override the profile's learning rate")
    ap.add_argument("--val-paths", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="CSV of every evaluation row")
    args = ap.parse_args()
    torch.set_num_threads(1)

    import pandas as pd

    import tasks  # noqa: F401  (registers the stages; reads LUIGI_CONFIG_PATH)
    from model.instruction_vocab import Vocab
    from tasks.speaker import SpeakerData, TrainSpeaker

    task = TrainSpeaker(variant="abl1_sf")
    tc, mc = task.configs()
    tc = tc.replace(val_max_paths=args.val_paths, val_max_instructions=240, seed=args.seed,
                    **({} if args.lr is None else {"lr": args.lr}))
    data = SpeakerData(task, use_pm=False, use_structural=mc.use_structural, use_semantic=mc.use_semantic or mc.use_room)
    vocab = Vocab.build(data.instructions[data.instructions.split == "train"].text, min_count=task.min_word_count)
    train = data.dataset(["train"], vocab, "train")
    val = {s: data.dataset([s], vocab, s) for s in ("val_seen", "val_unseen")}
    mc = mc.with_dims(train.dims).replace(vocab_size=len(vocab))
    print(f"train {len(train)} instructions, val_seen {len(val['val_seen'])}, lr {tc.lr}, batch {tc.batch_size}, "
          f"uls_every {tc.uls_every}, use_tal {tc.use_tal}")
    rows = []
    for name in args.variants:
        forcing, mode, share = share_fn(name, args.iterations)
        cfg = tc.replace(forcing=forcing, student_mode=mode)
        torch.manual_seed(args.seed)
        model = Speaker(mc)
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=tuple(cfg.betas), weight_decay=cfg.weight_decay)
        sampler = EpochSampler(len(train), args.seed)
        rng = np.random.default_rng([args.seed, 1])
        acc: dict[str, list] = {"lm": [], "sf_agree": []}
        t0 = time.perf_counter()
        for it in range(args.iterations):
            batch = collate([train[int(i)] for i in sampler.next(cfg.batch_size)])
            model.train()
            loss, st = speaker_loss(model, batch, cfg, rng, it, share=share(it))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            acc["lm"].append(st["lm"])
            acc["sf_agree"].append(st.get("sf_agree", 1.0))
            last = it + 1 == args.iterations
            if (it + 1) % args.eval_every == 0 or last:
                ev = evaluate(model, val["val_seen"], cfg)
                row = {"variant": name, "iteration": it + 1, "share": share(it), "train_lm": np.mean(acc["lm"]),
                       "sf_agree": np.mean(acc["sf_agree"]), "val_seen_tf_loss": ev["loss"],
                       "val_seen_bleu4": 100 * ev["bleu4"], "sec_per_it": (time.perf_counter() - t0) / (it + 1)}
                if last:
                    row["val_unseen_bleu4"] = 100 * evaluate(model, val["val_unseen"], cfg)["bleu4"]
                rows.append(row)
                acc = {"lm": [], "sf_agree": []}
                print(" ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()),
                      flush=True)
    df = pd.DataFrame(rows)
    print(df.to_string(index=False, float_format=lambda x: f"{x:.3f}"))
    if args.out:
        df.to_csv(args.out, index=False)


if __name__ == "__main__":
    main()

"""ARL on a built tree: does the adversarial term matter? Reward accuracy, gradient ratio, change.

    LUIGI_CONFIG_PATH=<tree>/luigi.cfg .venv/bin/python bench/bench_arl_embedded.py \\
        --rewards cnn gru --pg-weights 1 --iterations 400

Needs ``TrainSpeaker(variant=<base>)`` built in the tree (its ``best.pt`` is the start). Runs
``model.arl.train_arl`` with the ``TrainARL`` profile's configuration (``--profile``) and the
given overrides, into ``--work`` (fresh per run), and prints per run:

* ``acc_init`` / ``acc_pre``: held-out reward accuracy on val_seen (human reference vs a
  policy sample of the same path, one pair per path) before and after the reward
  pre-training, with the 95 % interval of chance for that many pairs;
* ``ratio``: median |grad PG| / |grad TF| over the policy iterations;
* ``bleu_init`` / ``bleu_best``: quick val_seen BLEU-4 of the start and of the selected
  checkpoint (the selection metric), ``best_it`` its iteration, ``dparam`` the relative
  L2 change of the selected speaker's parameters from the start;
* ``unseen_init`` / ``unseen_best``: quick val_unseen BLEU-4 of both (the reported split:
  printed, never used for a choice).
"""
from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rewards", nargs="+", default=["cnn", "gru"])
    ap.add_argument("--pg-weights", nargs="+", type=float, default=[1.0])
    ap.add_argument("--base", default="sas")
    ap.add_argument("--profile", default="cpu", choices=["cpu", "paper"])
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--pretrain", type=int, default=None, help="reward_pretrain (default: the profile's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", nargs="*", default=[], help="further ARLConfig overrides, field=value (JSON values)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_arl_embedded"))
    ap.add_argument("--speaker-ckpt", type=Path, default=None, help="the start (default: the tree's TrainSpeaker best.pt)")
    args = ap.parse_args()
    torch.set_num_threads(1)

    import json

    import tasks  # noqa: F401  (registers the stages; reads LUIGI_CONFIG_PATH)
    from model.arl import train_arl
    from model.train import evaluate, load_speaker
    from tasks.arl import TrainARL
    from tasks.speaker import VARIANTS, SpeakerData

    use_pm = VARIANTS[args.base].get("use_pm", False)
    rows = []
    data = None
    for reward in args.rewards:
        for w in args.pg_weights:
            task = TrainARL(reward=reward, base=args.base, profile=args.profile, seed=args.seed, pg_weight=w,
                            **({} if args.iterations is None else {"iterations": args.iterations}),
                            **({} if args.pretrain is None else {"reward_pretrain": args.pretrain}))
            cfg = task.config().replace(progress_bar=False)
            for kv in args.set:
                k, v = kv.split("=", 1)
                cfg = cfg.replace(**{k: json.loads(v)})
            ckpt = args.speaker_ckpt or task.input_dirs()["speaker"] / "best.pt"
            init, vocab, mc = load_speaker(ckpt)
            if data is None:
                data = SpeakerData(task, use_pm=use_pm, use_structural=mc.use_structural and mc.arch == "sas",
                                   use_semantic=(mc.use_semantic or mc.use_room) and mc.arch == "sas")
                train = data.dataset(["train"] + (["pm"] if use_pm else []), vocab, "train")
                val = {s: data.dataset([s], vocab, s) for s in ("val_seen", "val_unseen")}
            out = args.work / f"{reward}_pg{w:g}_s{args.seed}"
            shutil.rmtree(out, ignore_errors=True)
            t0 = time.perf_counter()
            r = train_arl(cfg, ckpt, train, {"val_seen": val["val_seen"]}, out)
            sec = time.perf_counter() - t0
            log = r["log"]
            pol = log[log["phase"] == "policy"]
            best, _, _ = load_speaker(r["speaker_checkpoint"])
            a = torch.cat([p.flatten() for p in init.state_dict().values()])
            b = torch.cat([p.flatten() for p in best.state_dict().values()])
            ucfg = __import__("model.config", fromlist=["TrainConfig"]).TrainConfig(
                val_max_paths=cfg.val_max_paths, val_max_instructions=240, decode_max_len=cfg.decode_max_len)
            pre = r["pretrain"]
            row = {"reward": reward, "pg_weight": w, "pre_its": pre["iterations"],
                   "acc_init": float(log["heldout_reward_acc"].dropna().iloc[0]),
                   "acc_pre": pre["heldout_reward_acc"], "chance_hi": pre["chance_interval"][1],
                   "acc_end": float(log["val_seen_reward_acc"].dropna().iloc[-1]),
                   "ratio": float(pol["grad_ratio"].median()) if len(pol) else float("nan"),
                   "bleu_init": 100 * float(log["val_seen_bleu4"].dropna().iloc[0]),
                   "bleu_best": 100 * r["best_value"], "best_it": r["best_iteration"],
                   "dparam": float((b - a).norm() / a.norm()),
                   "unseen_init": 100 * evaluate(init, val["val_unseen"], ucfg)["bleu4"],
                   "unseen_best": 100 * evaluate(best, val["val_unseen"], ucfg)["bleu4"], "sec": sec}
            rows.append(row)
            print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)
    import pandas as pd

    print(pd.DataFrame(rows).to_string(index=False, float_format=lambda x: f"{x:.3f}"))


if __name__ == "__main__":
    main()

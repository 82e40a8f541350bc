"""Does a trained speaker condition on its path? Teacher-forced loss with the path's own inputs
against another path's, and the distinct instructions it wrote.

    LUIGI_CONFIG_PATH=configs/r2r.cfg .venv/bin/python bench/probe_conditioning.py sas:0 speaker_follower:0

For each ``variant:seed`` of the tree of the current configuration (``[dataset] root``): the
LM loss of its ``best.pt`` on every path of ``--split`` (first instruction per path) with the
path's own features and actions, and with the features and actions of the next path in the
batch (same instruction): an unconditioned language model scores both alike. Then the distinct
greedy instructions of its ``Generate`` output on that split.
"""
import argparse
import sys

import numpy as np
import pandas as pd
import torch

sys.path.insert(0, ".")  # the checkout whose tree is read

import tasks  # noqa: E402,F401  (registers the stages)
from model import train as model_train  # noqa: E402
from model.data import collate  # noqa: E402
from model.losses import lm_loss  # noqa: E402
from tasks.generate import Generate, eval_data  # noqa: E402


def losses(model, ds, batch_size: int = 64) -> tuple[float, float]:
    idx = ds.first_item_per_path()
    own = other = 0.0
    n = 0
    with torch.no_grad():
        for s in range(0, len(idx), batch_size):
            items = [ds[int(i)] for i in idx[s:s + batch_size]]
            if len(items) < 2:
                continue
            b = collate(items)
            logits, _ = model(b)
            # the same instructions over the next item's path (no alignment: TAL is not scored)
            swapped = [dict(items[(i + 1) % len(items)], tokens=it["tokens"],
                            tal_span=np.full((len(it["tokens"]) - 1, 2), -1)) for i, it in enumerate(items)]
            b2 = collate(swapped)
            logits2, _ = model(b2)
            own += lm_loss(logits, b["targets"], model.cfg.pad_id).item() * len(items)
            other += lm_loss(logits2, b2["targets"], model.cfg.pad_id).item() * len(items)
            n += len(items)
    return own / n, other / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("speakers", nargs="+", help="variant:seed")
    ap.add_argument("--split", default="val_seen")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = []
    for spec in args.speakers:
        variant, seed = spec.split(":")
        g = Generate(variant=variant, seed=int(seed))
        model, vocab, mc = model_train.load_speaker(g.input_dirs()["model"] / "best.pt")
        data = eval_data(g, mc)
        own, other = losses(model.eval(), data.dataset([args.split], vocab, args.split))
        gen = pd.read_parquet(g.stage_dir() / "generations.parquet")
        gen = gen[gen.split == args.split]
        rows.append({"speaker": spec, "split": args.split, "loss_own": round(own, 3), "loss_other": round(other, 3),
                     "gap": round(other - own, 3), "distinct": gen.text.nunique(), "paths": len(gen),
                     "distinct_%": round(100 * gen.text.nunique() / max(len(gen), 1), 1)})
        print(rows[-1], flush=True)
    print(pd.DataFrame(rows).to_string(index=False))


if __name__ == "__main__":
    main()

"""Time a speaker stage's data preparation on a built tree: what every TrainSpeaker, TrainARL
and Generate does before its first iteration.

    LUIGI_CONFIG_PATH=configs/r2r.cfg .venv/bin/python bench/bench_speaker_data.py --variants sas speaker_follower

Per variant: ``TrainSpeaker.datasets`` with val_seen, as the stage and ``probe_training.py`` call
it: reading the tables and features (``SpeakerData``: the feature HDF5, the objects and their ROI
PCA, the semantic encodings), the R2R vocabulary, and the train (with path mixing when the variant
uses it) and val_seen datasets (actions, viewpoint checks, tokens, TAL spans), in seconds of wall
time and CPU time, one torch thread; then the assembly of ``--batches`` training batches (items
in the agent frame and ``collate``), what every iteration pays before the model runs. The tree's
stages up to TrainSpeaker's inputs must be complete (run ``All`` once).
"""
import argparse
import sys
import time

import numpy as np
import torch

sys.path.insert(0, ".")  # the checkout whose tree is read

import tasks  # noqa: E402,F401  (registers the stages)
from model.data import collate  # noqa: E402
from tasks.speaker import TrainSpeaker  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", nargs="+", default=["sas", "speaker_follower"])
    ap.add_argument("--batches", type=int, default=100, help="training batches to assemble after the "
                                                              "preparation (items + collate), timed twice")
    ap.add_argument("--batch-size", type=int, default=32)
    args = ap.parse_args()
    torch.set_num_threads(1)
    for v in args.variants:
        t = TrainSpeaker(variant=v, seed=0)
        _, mc = t.configs()
        w, c = time.perf_counter(), time.process_time()
        data, _, train, val = t.datasets(mc, val_splits=("val_seen",))
        w, c = time.perf_counter() - w, time.process_time() - c
        print(f"{v}: {w:.2f} s wall, {c:.2f} s CPU; {len(train)} train items, {len(val['val_seen'])} val_seen "
              f"items, {len(data.provider.keys)} viewpoints", flush=True)
        if args.batches:
            # what the training loop does per iteration before the model sees a batch; the first pass
            # reads most viewpoints for the first time (checked), the second is a later epoch's cost
            idx = np.random.default_rng(0).integers(0, len(train), (args.batches, args.batch_size))
            for name in ("first pass", "second pass"):
                w = time.perf_counter()
                for b in idx:
                    collate([train[int(i)] for i in b])
                w = time.perf_counter() - w
                print(f"  {name}: {1e3 * w / args.batches:.1f} ms per batch of {args.batch_size} "
                      f"({args.batches} batches)", flush=True)


if __name__ == "__main__":
    main()

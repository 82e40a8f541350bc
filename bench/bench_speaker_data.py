"""Time a speaker stage's data preparation on a built tree: what every TrainSpeaker, TrainARL
and Generate does before its first iteration.

    LUIGI_CONFIG_PATH=configs/r2r.cfg .venv/bin/python bench/bench_speaker_data.py --variants sas speaker_follower

Per variant: ``TrainSpeaker.datasets`` with val_seen, as the stage and ``probe_training.py`` call
it: reading the tables and features (``SpeakerData``: the feature HDF5, the objects and their ROI
PCA, the semantic encodings), the R2R vocabulary, and the train (with path mixing when the variant
uses it) and val_seen datasets (actions, viewpoint checks, tokens, TAL spans), in seconds of wall
time and CPU time, one torch thread. The tree's stages up to TrainSpeaker's inputs must be
complete (run ``All`` once).
"""
import argparse
import sys
import time

import torch

sys.path.insert(0, ".")  # the checkout whose tree is read

import tasks  # noqa: E402,F401  (registers the stages)
from tasks.speaker import TrainSpeaker  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", nargs="+", default=["sas", "speaker_follower"])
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


if __name__ == "__main__":
    main()

"""Time a speaker stage's data preparation on a built tree: what every TrainSpeaker, TrainARL
and Generate does before its first iteration.

    LUIGI_CONFIG_PATH=configs/r2r.cfg .venv/bin/python bench/bench_speaker_data.py --variants sas speaker_follower

Per variant: reading the tables and features (``SpeakerData``: the feature HDF5, the objects
and their ROI PCA, the semantic encodings), the R2R vocabulary, and the train (with path mixing
when the variant uses it) and val_seen datasets (actions, viewpoint checks, tokens, TAL spans),
in seconds of wall time and CPU time, one torch thread. The tree's stages up to TrainSpeaker's
inputs must be complete (run ``All`` once).
"""
import argparse
import sys
import time

import torch

sys.path.insert(0, ".")  # the checkout whose tree is read

import tasks  # noqa: E402,F401  (registers the stages)
from model import instruction_vocab  # noqa: E402
from tasks.speaker import SpeakerData, TrainSpeaker  # noqa: E402


class Clock:
    def __init__(self):
        self.rows = []

    def __call__(self, what, fn):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        self.rows.append((what, time.perf_counter() - w, time.process_time() - c))
        return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", nargs="+", default=["sas", "speaker_follower"])
    args = ap.parse_args()
    torch.set_num_threads(1)
    for v in args.variants:
        t = TrainSpeaker(variant=v, seed=0)
        _, mc = t.configs()
        use_pm = t.overrides().get("use_pm", False)
        clock = Clock()
        data = clock("tables + features", lambda: SpeakerData(
            t, use_pm=use_pm, use_structural=mc.use_structural and mc.arch == "sas",
            use_semantic=(mc.use_semantic or mc.use_room) and mc.arch == "sas"))
        texts = data.instructions[data.instructions.split == "train"].text
        vocab = clock("vocabulary", lambda: instruction_vocab.Vocab.build(texts, min_count=t.min_word_count))
        train = clock("train dataset", lambda: data.dataset(["train"] + (["pm"] if use_pm else []), vocab, "train"))
        val = clock("val_seen dataset", lambda: data.dataset(["val_seen"], vocab, "val_seen"))
        print(f"{v}: {len(train)} train items, {len(val)} val_seen items, {len(data.provider.keys)} viewpoints")
        for what, w, c in clock.rows:
            print(f"  {what:<18} {w:7.2f} s wall {c:7.2f} s CPU")
        print(f"  {'total':<18} {sum(r[1] for r in clock.rows):7.2f} s wall {sum(r[2] for r in clock.rows):7.2f} s CPU",
              flush=True)


if __name__ == "__main__":
    main()

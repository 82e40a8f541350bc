"""The agent frame's effect, before / after: speakers trained with the views in the panorama's frame.

Before the agent frame (``model.data.to_agent_frame``) the 36 views, their angle features and the
objects' angles were given in the panorama's absolute frame (view 0 at heading 0) while the
actions were relative to the agent: the model could not tell which view was ahead. This script
retrains the named speakers with exactly that input (``to_agent_frame`` at heading 0 for every
step: no roll, absolute angles; the actions untouched), the profile's configuration and the
DAG's seeds, decodes val_unseen greedily and scores it with Score's code; the "after" rows are
the tree's own ``score/scores_per_seed.parquet`` (the same speakers in the agent frame).

    .venv/bin/python bench/bench_frame_effect.py --variants sas speaker_follower --seeds 0 1 2

Reads the tree of the current configuration (``[dataset] root``, a built default run); writes
only under ``--work``. Prints per variant and frame the mean over seeds (and each seed) of
BLEU-4, first-turn and turn-sequence agreement and landmark precision / recall, x100.
"""
from __future__ import annotations

import argparse
import shutil
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

METRICS = ["BLEU-4", "first_turn", "turn_sequence", "landmark_precision", "landmark_recall"]


def _train_and_decode(variant: str, seed: int, work: Path, split: str):
    """One speaker in the panorama frame -> its generations on ``split`` (a DataFrame)."""
    import numpy as np
    import torch

    import tasks  # noqa: F401  (registers the stages; reads LUIGI_CONFIG_PATH)
    from model import data as model_data
    from model import instruction_vocab as model_vocab
    from model import train as model_train
    from model.decode import generate
    from tasks.speaker import SpeakerData, TrainSpeaker

    torch.set_num_threads(1)
    agent_frame = model_data.to_agent_frame
    # the panorama's frame: every step "faces" heading 0, so nothing is rolled and the angles are absolute
    model_data.to_agent_frame = lambda steps, heading, angle_dim: agent_frame(steps, np.zeros_like(heading), angle_dim)
    t = TrainSpeaker(variant=variant, seed=seed)
    tc, mc = t.configs()
    tc = tc.replace(progress_bar=False)
    data = SpeakerData(t, use_pm=t.overrides().get("use_pm", False), use_structural=mc.use_structural and mc.arch == "sas",
                       use_semantic=(mc.use_semantic or mc.use_room) and mc.arch == "sas")
    vocab = model_vocab.Vocab.build(data.instructions[data.instructions.split == "train"].text, min_count=t.min_word_count)
    train = data.dataset(["train"] + (["pm"] if t.overrides().get("use_pm") else []), vocab, "train")
    val = {s: data.dataset([s], vocab, s) for s in ("val_seen", "val_unseen") if (data.paths.split == s).any()}
    out = work / f"{variant}_seed{seed}"
    shutil.rmtree(out, ignore_errors=True)
    model_train.train_speaker(tc, mc, train, val, out)
    model, _, _ = model_train.load_speaker(out / "best.pt")
    g = generate(model.eval(), data.dataset([split], vocab, split), vocab)
    g.insert(0, "split", split)
    g.insert(0, "seed", seed)
    g.insert(0, "model", variant)
    return g


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", nargs="+", default=["sas", "speaker_follower"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--split", default="val_unseen")
    ap.add_argument("--workers", type=int, default=2, help="trainings side by side, one torch thread each")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_frame_effect"))
    args = ap.parse_args()

    import pandas as pd

    from dag.stage import dataset
    from pipeline.evaluation import scoring
    from tasks.evaluation import Score, _references, score_generations

    jobs = [(v, s) for v in args.variants for s in args.seeds]
    with ProcessPoolExecutor(args.workers) as ex:
        gens = pd.concat(list(ex.map(_train_and_decode, *zip(*jobs), [args.work] * len(jobs), [args.split] * len(jobs))),
                         ignore_index=True)
    root = dataset().dataset_dir()
    d = {k: root / k for k in ("import", "r4r", "world", "boxes") if (root / k).exists()}
    refs = _references(d)
    rows = []
    for seed, g in gens.groupby("seed"):
        with scoring.Scorer(metrics=["BLEU"]) as sc:
            parts = [score_generations(g, refs, sc), Score._grounding(g, refs)]
        if "boxes" in d:
            score = Score()
            parts.append(score._landmarks(score._landmark_context(d), g, refs))
        rows.append(pd.concat(parts, ignore_index=True).assign(seed=seed))
    before = pd.concat(rows, ignore_index=True).assign(frame="panorama (before)")
    after = pd.read_parquet(root / "score" / "scores_per_seed.parquet").assign(frame="agent (after)")
    both = pd.concat([before, after], ignore_index=True)
    both = both[both.model.isin(args.variants) & (both.split == args.split) & both.metric.isin(METRICS)
                & both.seed.isin(args.seeds)]
    per_seed = both.pivot_table(index=["model", "frame", "seed"], columns="metric", values="value")[METRICS] * 100
    print(f"{args.split}, greedy, x100, seeds {args.seeds}; per seed:")
    print(per_seed.round(1).to_string())
    print("mean over seeds:")
    print(per_seed.groupby(level=["model", "frame"]).mean().round(1).to_string())


if __name__ == "__main__":
    main()

"""ARL iteration time relative to a teacher-forcing (TF) iteration.

    .venv/bin/python bench/bench_arl.py                       # the cpu and paper profiles, batch 8
    .venv/bin/python bench/bench_arl.py --profiles cpu --reps 5 --sample-lens 30 60

An iteration = forward + backward + AdamW step on a random batch shaped like R2R
(``model.data.random_batch``: 7 steps, 36 views, 80-token instructions):

* TF       - the speaker's objective (LM + ULS + TAL, 2:1:1), ``model.losses.speaker_loss``;
* policy   - ARL policy step: free-running multinomial sampling with grad (``sample_len``
  tokens: random weights rarely emit <EOS>, so samples run to the limit, the worst case),
  reward of the samples, value head, REINFORCE + the TF objective (tf_weight 1);
* reward   - ARL reward step: sampling without grad + reward model on human and sampled
  instructions (CNN and GRU);
* ARL mean - (policy + reward) / 2, the cost per iteration under alternation.

Profiles: ``cpu`` = ``SpeakerConfig.cpu()`` / ``TrainConfig.cpu()`` / ``RewardConfig()`` (the
embedded DAG's), ``paper`` = ``SpeakerConfig.paper()`` / ``TrainConfig.paper()`` /
``RewardConfig.paper()``. Median of ``--reps`` after 2 warm-ups,
``torch.set_num_threads(--threads)``; the 1-minute load average is printed since other
processes on a shared machine inflate the numbers. ``--device cuda`` times on a GPU.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.arl import ARLConfig, ValueHead, model_reward_fn, policy_step, reward_step  # noqa: E402
from model.config import SpeakerConfig, TrainConfig  # noqa: E402
from model.data import random_batch  # noqa: E402
from model.losses import speaker_loss  # noqa: E402
from model.reward import RewardConfig, RewardModel, visual_dim  # noqa: E402
from model.speaker import Speaker  # noqa: E402


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def timed(fn, reps, device, reset):
    """Median and min seconds of ``fn``; ``reset`` (untimed) before every call restores the
    weights and seeds, so every call does the same work (same ULS prefix, same samples:
    otherwise the updates change how soon samples emit <EOS>)."""
    out = []
    for i in range(reps + 2):
        reset()
        _sync(device)
        t = time.perf_counter()
        fn()
        _sync(device)
        if i >= 2:
            out.append(time.perf_counter() - t)
    return float(np.median(out)), float(np.min(out))


def to_device(batch, device):
    return {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}


def bench_profile(name, reps, sample_lens, batch_size, device):
    mcfg = SpeakerConfig.cpu() if name == "cpu" else SpeakerConfig.paper()
    tcfg = TrainConfig.cpu() if name == "cpu" else TrainConfig.paper()
    torch.manual_seed(0)
    model = Speaker(mcfg).to(device).train()
    batch = to_device(random_batch(mcfg, batch_size=batch_size, n_steps=7, n_tokens=80, seed=0), device)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    init = {k: v.clone() for k, v in model.state_dict().items()}
    rng = [np.random.default_rng(0)]

    def reset():
        model.load_state_dict(init)
        rng[0] = np.random.default_rng(0)
        torch.manual_seed(0)

    def tf_step():
        loss, _ = speaker_loss(model, batch, tcfg, rng[0], 0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    tf_med, tf_min = timed(tf_step, reps, device, reset)
    print(f"\n[{name}] speaker {model.num_parameters() / 1e6:.2f}M params, batch {batch_size}, device {device}")
    print(f"  TF iteration (LM+ULS+TAL)                       median {tf_med * 1e3:8.1f} ms  (min {tf_min * 1e3:.1f})")
    for arch in ("cnn", "gru"):
        rcfg = (RewardConfig(arch=arch) if name == "cpu" else RewardConfig.paper(arch)).replace(glove=None)
        table = 50 if rcfg.emb_dim != 50 else None  # same shapes as the GloVe-initialised model
        rm = RewardModel(rcfg, mcfg.vocab_size, visual_dim(mcfg.view_dim), table_dim=table).to(device)
        ropt = torch.optim.AdamW(rm.parameters(), lr=5e-4)
        vh = ValueHead(mcfg.hidden).to(device)
        popt = torch.optim.AdamW(list(model.parameters()) + list(vh.parameters()), lr=1e-4)
        print(f"  reward model {arch}: {rm.num_parameters() / 1e6:.2f}M params")
        for L in sample_lens:
            acfg = ARLConfig(reward=rcfg, sample_max_len=L)
            seen = {}

            def pol():
                rm.eval()
                loss, st = policy_step(model, vh, batch, model_reward_fn(rm, batch), acfg, tcfg, rng[0], 0)
                popt.zero_grad(set_to_none=True)
                loss.backward()
                popt.step()
                seen["policy"] = st["sample_len"]

            def rew():
                rm.train()
                loss, st = reward_step(model, rm, batch, acfg)
                ropt.zero_grad(set_to_none=True)
                loss.backward()
                ropt.step()
                seen["reward"] = st["sample_len"]

            p_med, _ = timed(pol, reps, device, reset)
            r_med, _ = timed(rew, reps, device, reset)
            mean = (p_med + r_med) / 2
            print(f"    sample_len {L:3d} (mean sampled {seen['policy']:4.1f}): policy {p_med * 1e3:8.1f} ms "
                  f"({p_med / tf_med:4.2f}x TF)  reward {r_med * 1e3:8.1f} ms ({r_med / tf_med:4.2f}x)  "
                  f"ARL mean {mean * 1e3:8.1f} ms ({mean / tf_med:4.2f}x TF)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profiles", nargs="+", default=["cpu", "paper"], choices=["cpu", "paper"])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--sample-lens", type=int, nargs="+", default=[30, 80])
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(f"torch {torch.__version__}, threads {args.threads}, load average {os.getloadavg()[0]:.2f}")
    for p in args.profiles:
        bench_profile(p, args.reps, args.sample_lens, args.batch, device)


if __name__ == "__main__":
    main()

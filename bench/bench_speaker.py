"""Speaker benchmarks: training-step time, parameter counts, decoding throughput.

    .venv/bin/python bench/bench_speaker.py                 # batch 8 and 64, all archs
    .venv/bin/python bench/bench_speaker.py --batches 8 --reps 10 --no-decode
    .venv/bin/python bench/bench_speaker.py --archs sas sas+objects --batches 8 --no-decode
    .venv/bin/python bench/bench_speaker.py --device cuda [--amp]    # a GPU (model/device.py)

Inputs are random but shaped like R2R: 7 steps x 36 views x 2176-d view features, K = 6
objects of 2052-d, 80 tokens, vocabulary 992 (``model.data.random_batch``). A training
step = forward + backward + AdamW step. SAS is timed with its full objective
(LM + TAL + ULS, 2:1:1) and with LM + TAL only; the baselines with LM only (their
objective). Decoding: instructions per second for greedy and beam-5 search of 80 tokens
(<EOS> is suppressed so that every instruction is 80 tokens long: the worst case, and the
same work for every model).

Timings are the median (and min) of ``--reps`` steps after 2 warm-up steps, with
``torch.set_num_threads(--threads)`` (2 = this machine); the configurations run
round-robin so that other processes slow them alike. The 1-minute load average is
printed: on a shared box other processes inflate wall times (OpenMP threads wait for each
other), so ``--threads 1 --clock cpu`` gives the steadier relative figures.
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

from model.config import SpeakerConfig, TrainConfig  # noqa: E402
from model.data import random_batch  # noqa: E402
from model.decode import beam_search, greedy_decode  # noqa: E402
from model.device import autocast, resolve, to_device  # noqa: E402
from model.losses import speaker_loss  # noqa: E402
from model.speaker import Speaker  # noqa: E402


class Stepper:
    """One (model, objective) pair with its own AdamW; ``step`` times one training step."""

    def __init__(self, arch, objective, tcfg, device, amp=False):
        self.arch, self.objective, self.tcfg, self.device, self.amp = arch, objective, tcfg, device, amp
        # "sas+objects": SAS with the object-level decoder attention (decoder_objects, the CPU
        # default's decoder; off in the paper profile)
        self.model = Speaker(SpeakerConfig.paper("sas", decoder_objects=True) if arch == "sas+objects"
                             else SpeakerConfig.paper(arch)).to(device)
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=5e-4, fused=True)
        self.rng = np.random.default_rng(0)
        self.i = 0

    clock = staticmethod(time.perf_counter)

    def step(self, batch) -> float:
        self.model.train()
        sync(self.device)
        t = self.clock()
        with autocast(self.device, self.amp):
            loss, _ = speaker_loss(self.model, batch, self.tcfg, self.rng, self.i)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        sync(self.device)
        self.i += 1
        return self.clock() - t


def sync(device):
    """GPU work is asynchronous: time it to its end."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_decode(model, batch, reps, width=1, device=torch.device("cpu"), amp=False):
    """Instructions per second (median over reps) of greedy (width 1) or beam search."""
    times = []
    for _ in range(reps):
        sync(device)
        t = Stepper.clock()
        with autocast(device, amp):
            if width == 1:
                greedy_decode(model, batch, max_len=80)
            else:
                beam_search(model, batch, width=width, max_len=80)
        sync(device)
        times.append(Stepper.clock() - t)
    return batch["tokens_in"].shape[0] / float(np.median(times))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", type=int, nargs="+", default=[8, 64])
    ap.add_argument("--archs", nargs="+", default=["sas", "speaker_follower", "envdrop"])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-decode", action="store_true")
    ap.add_argument("--decode-batch", type=int, default=64)
    ap.add_argument("--device", default="cpu", help="auto | cpu | cuda[:N] (model/device.py)")
    ap.add_argument("--amp", action="store_true", help="bfloat16 autocast (CUDA only)")
    ap.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                    help="cpu: process CPU time (use with --threads 1 on a busy machine: less "
                         "sensitive to other processes than wall time)")
    args = ap.parse_args(argv)
    dev = resolve(args.device)
    if args.clock == "cpu":
        if dev.type == "cuda":
            ap.error("--clock cpu measures the CPU's time: use the wall clock on a GPU")
        Stepper.clock = staticmethod(time.process_time)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, device {dev}{' (' + torch.cuda.get_device_name(dev) + ')' if dev.type == 'cuda' else ''}"
          f"{', AMP bf16' if args.amp and dev.type == 'cuda' else ''}, {args.threads} threads, {args.clock} clock, "
          f"load average {os.getloadavg()[0]:.1f}")

    full = TrainConfig(use_tal=True, use_uls=True)
    lm_tal = TrainConfig(use_tal=True, use_uls=False)
    lm_only = TrainConfig(use_tal=False, use_uls=False)
    steppers = []
    for arch in args.archs:
        objectives = {"sas": [("LM+TAL+ULS", full), ("LM+TAL", lm_tal)],
                      "sas+objects": [("LM+TAL+ULS", full)]}.get(arch, [("LM", lm_only)])
        steppers += [Stepper(arch, name, tc, dev, args.amp) for name, tc in objectives]
    rows = []
    cfg = SpeakerConfig.paper()  # all paper profiles share the feature dims: one batch for all
    for bs in args.batches:
        batch = to_device(random_batch(cfg, bs, 7, 80, seed=bs), dev)
        for st in steppers:  # warm-up
            st.step(batch), st.step(batch)
        times = {id(st): [] for st in steppers}
        for _ in range(args.reps):  # round-robin, so load from other processes hits all alike
            for st in steppers:
                times[id(st)].append(st.step(batch))
        for st in steppers:
            t = 1e3 * np.asarray(times[id(st)])
            rows.append((st.arch, st.model.num_parameters(), bs, st.objective, float(np.median(t)), float(t.min())))
            print(f"  {st.arch:17s} batch {bs:3d} {st.objective:11s} {np.median(t):8.1f} ms/it (min {t.min():.1f})",
                  flush=True)
        del batch
    if not args.no_decode:
        batch = to_device(random_batch(cfg, args.decode_batch, 7, 80, seed=1), dev)
        for st in steppers:
            if st.objective == "LM+TAL":
                continue
            m = st.model.eval()
            eos_bias = m.decoder.out.bias.data[m.cfg.eos_id].item()
            m.decoder.out.bias.data[m.cfg.eos_id] = -1e4  # never stop early: always 80 tokens
            g = time_decode(m, batch, max(2, args.reps // 2), 1, dev, args.amp)
            b5 = time_decode(m, batch, max(2, args.reps // 2), 5, dev, args.amp)
            m.decoder.out.bias.data[m.cfg.eos_id] = eos_bias
            rows.append((st.arch, m.num_parameters(), args.decode_batch, "decode", g, b5))
            print(f"  {st.arch:17s} decode batch {args.decode_batch}: greedy {g:.1f} instr/s, beam5 {b5:.1f} instr/s",
                  flush=True)
        del batch

    print()
    print(f"{'arch':18s} {'params':>8s} {'batch':>5s} {'objective':12s} {'ms/it':>9s} {'min':>9s}")
    for arch, n, bs, name, a, b in rows:
        if name == "decode":
            print(f"{arch:18s} {n / 1e6:7.2f}M {bs:5d} {'decode':12s} greedy {a:7.1f} instr/s, beam5 {b:7.1f} instr/s")
        else:
            print(f"{arch:18s} {n / 1e6:7.2f}M {bs:5d} {name:12s} {a:9.1f} {b:9.1f}")
    sf = {bs: a for arch, _, bs, name, a, _ in rows if arch == "speaker_follower" and name == "LM"}
    for arch, _, bs, name, a, _ in rows:
        if arch == "sas" and bs in sf and name != "decode":
            print(f"SAS ({name}) / Speaker-Follower at batch {bs}: {a / sf[bs]:.2f}x")
    print(f"load average at end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()

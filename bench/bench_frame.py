"""What the agent frame costs when an item is assembled (model.data.to_agent_frame).

Times, per item of T steps at the paper's feature dims (36 views of 2,176, K = 6 objects of
2,052, semantics 900), the stacking of the step features that ``SpeakerDataset.__getitem__``
does without a frame, ``to_agent_frame`` (each step's views gathered straight into the stacked
array, then the 128 angle columns rewritten) and the same result as a stack followed by one
flat gather per key. Median of ``--reps``.

    .venv/bin/python bench/bench_frame.py [--steps 7] [--reps 50]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from model.data import FEATURE_KEYS, agent_frame_index, to_agent_frame, view_angle_features


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=7)
    ap.add_argument("--reps", type=int, default=50)
    args = ap.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    f32 = lambda *s: rng.standard_normal(s, dtype=np.float32)  # noqa: E731
    steps = [{"views": f32(36, 2176), "objects": f32(36, 6, 2052), "object_mask": rng.random((36, 6)) < 0.5,
              "view_sem": f32(36, 900), "view_sem_mask": rng.random(36) < 0.5, "room_sem": f32(900),
              "room_sem_mask": np.asarray(True)} for _ in range(args.steps)]
    heading = rng.uniform(-np.pi, np.pi, args.steps)

    def stack():
        return {k: np.stack([s[k] for s in steps]) for k in FEATURE_KEYS}

    def stack_then_gather():   # the same result through two copies
        st = stack()
        idx = (np.arange(args.steps)[:, None] * 36 + agent_frame_index(heading)[0]).ravel()
        for k in ("views", "objects", "object_mask", "view_sem", "view_sem_mask"):
            st[k] = np.take(st[k].reshape((-1,) + st[k].shape[2:]), idx, axis=0).reshape(st[k].shape)
        st["views"][..., -128:] = view_angle_features(128, heading)
        return st

    def framed():
        return to_agent_frame(steps, heading, 128)

    res = {}
    for name, f in (("stack", stack), ("to_agent_frame", framed), ("stack, then gather", stack_then_gather)):
        f()
        ts = []
        for _ in range(args.reps):
            t = time.perf_counter()
            f()
            ts.append(time.perf_counter() - t)
        res[name] = float(np.median(ts)) * 1e3
    mb = sum(v.nbytes for v in stack().values()) / 2 ** 20
    print(f"item of {args.steps} steps, paper dims ({mb:.1f} MiB of features), median of {args.reps}:")
    for name, ms in res.items():
        print(f"  {name:22s} {ms:7.2f} ms")
    print(f"  agent frame cost       {res['to_agent_frame'] - res['stack']:7.2f} ms per item (to_agent_frame - stack)")
    a, b = framed(), stack_then_gather()
    assert all(np.array_equal(a[k], b[k]) for k in FEATURE_KEYS)


if __name__ == "__main__":
    main()

"""Luigi parameters of the torch stages: threads, device and AMP (no stages here, so a stage that
imports this module does not take another stage's code into its fingerprint)."""
from __future__ import annotations

import luigi


def torch_threads_param():
    """``threads``: torch intra-op threads of one training/decoding task. Not significant: it
    changes speed, not the model (up to float reduction order, see docs/DESIGN.md "Determinism").
    1 by default because two OpenMP threads on a shared 2-core CPU run 2-7x slower than one
    (measured); run independent trainings side by side with ``--workers 2`` instead."""
    return luigi.IntParameter(default=1, significant=False,
                              description="torch threads (1 = fastest on a shared 2-core CPU; use --workers 2)")


def set_torch_threads(n: int) -> None:
    import torch

    if n < 1:
        raise ValueError(f"threads must be >= 1, got {n}")
    torch.set_num_threads(n)


def device_param():
    """``device``: auto (CUDA when torch sees a GPU, else the CPU) | cpu | cuda[:N] (model/device.py)."""
    return luigi.Parameter(default="auto", significant=False,
                           description="auto | cpu | cuda[:N]: where the stage's torch work runs (auto: a GPU "
                                       "when torch sees one)")


def amp_param():
    return luigi.BoolParameter(default=False, significant=False,
                               description="bfloat16 autocast of the forward passes on CUDA (no effect on the CPU)")


def device_fingerprint(task) -> dict:
    """What of ``device`` / ``amp`` a stage's output depends on: the resolved device type (a GPU
    draws its dropout masks and samples from another generator than the CPU) and whether AMP
    is on there. The same on every CPU machine, so a CPU tree stays complete under ``auto``."""
    from model.device import resolve

    kind = resolve(task.device).type
    return {"device": kind, "amp": bool(getattr(task, "amp", False)) and kind == "cuda"}


def val_splits_param():
    """``val_splits``: the validation sets of a training stage. The first chooses the
    checkpoint and must not be val_unseen, the reported split; the others are only logged
    (learning curve, train log). Logging val_unseen costs a decoding of its paths at every
    validation, for a curve no choice reads: the R2R profile validates on val_seen alone."""
    return luigi.ListParameter(default=["val_seen", "val_unseen"],
                               description="validation splits: the first (val_seen) chooses the checkpoint, "
                                           "the others are only logged")


def checked_val_splits(owner: str, splits) -> list[str]:
    splits = [str(s) for s in splits]
    if not splits or splits[0] == "val_unseen" or len(set(splits)) != len(splits):
        raise ValueError(f"[{owner}] val_splits: expected distinct splits, the first of them the one the "
                         f"checkpoint is chosen on (val_seen; val_unseen is the reported split), got {splits}")
    return splits

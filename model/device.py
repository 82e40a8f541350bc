"""Where the torch stages run: ``device = auto | cpu | cuda[:N]``, batches moved there, AMP.

One code path for every device: the CPU tests run the same calls (``.to(cpu)`` is a no-op, so
a CPU run gives the same bits as code that never moves anything). On CUDA, dropout masks and
samples come from the CUDA generator, so a seed gives other (equally reproducible) numbers than
on the CPU: the resolved device type is part of a stage's fingerprint (``tasks.speaker``).

AMP (``amp``, CUDA only): the forward passes under ``torch.autocast`` in bfloat16, which needs
no loss scaling; the losses, the optimiser state and the checkpoints stay float32.
"""
from __future__ import annotations

import contextlib
from typing import Any, Mapping

import torch

DEVICES = ("auto", "cpu", "cuda")


def resolve(name: str) -> torch.device:
    """``auto``: CUDA when torch sees a GPU, else the CPU. ``cuda`` without a GPU is an error
    (a run asked for a GPU should not silently take hours on the CPU)."""
    kind = str(name).split(":", 1)[0]
    if kind not in DEVICES:
        raise ValueError(f"device: expected one of {DEVICES} (or cuda:N), got {name!r}")
    if kind == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if kind == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device = {name!r}, but torch sees no CUDA device here (torch {torch.__version__}, "
                         f"built with CUDA {torch.version.cuda}); use device = auto or cpu")
    return torch.device(name)


def to_device(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    """A collated batch with its tensors on ``device`` (lists of ids and the like as they are)."""
    if device.type == "cpu":
        return dict(batch)
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def autocast(device: torch.device, amp: bool):
    """bfloat16 autocast on CUDA when ``amp``; nothing otherwise."""
    if amp and device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def of(module: torch.nn.Module) -> torch.device:
    """The device a module's parameters are on."""
    return next(module.parameters()).device

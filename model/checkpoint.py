"""The checkpoint scaffold of speaker training (:mod:`model.train`) and ARL (:mod:`model.arl`).

One place for what both loops need to stop and resume exactly: atomic writes
(:mod:`pipeline.atomic`, so a kill never leaves a half-written file), the RNG
states (python, numpy global, torch, the loop's numpy Generator), seeding, reading a
checkpoint of a given format, and checking that a checkpoint belongs to this run
(vocabulary, model config, train config, training set size).

Checkpoint formats are versioned strings (``"sas-speaker-checkpoint/1"``). A file of another
format, or another version of the same format, is refused with an ``InputError`` naming the
file and both formats: no conversion of old layouts is attempted (retrain, or rerun the
stage, which writes the current format).
"""
from __future__ import annotations

import dataclasses
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipeline.atomic import atomic_parquet, atomic_write  # noqa: F401 - model.train/arl use them
from pipeline.errors import InputError

from model.config import RESUME_SAFE_FIELDS, SpeakerConfig, TrainConfig
from model.instruction_vocab import Vocab


# ---------------------------------------------------------------------------- atomic writes
def atomic_torch_save(obj: Any, path: str | Path) -> Path:
    return atomic_write(path, lambda tmp: torch.save(obj, tmp))


# ---------------------------------------------------------------------------- RNG state
def seed_all(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def rng_states(train_rng: np.random.Generator) -> dict:
    """Every RNG a training iteration draws from, in a form ``torch.load(weights_only=True)`` reads."""
    np_state = np.random.get_state()
    py_state = random.getstate()
    out = {"torch": torch.get_rng_state(),
           "numpy_global": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), *np_state[2:]],
           "python": [py_state[0], list(py_state[1]), py_state[2]],
           "train_rng": train_rng.bit_generator.state}
    if torch.cuda.is_available() and torch.cuda.is_initialized():  # a GPU run draws its dropout there
        out["cuda"] = torch.cuda.get_rng_state_all()
    return out


def set_rng_states(d: dict, train_rng: np.random.Generator) -> None:
    torch.set_rng_state(d["torch"])
    g = d["numpy_global"]
    np.random.set_state((g[0], g[1].numpy().astype(np.uint32), *g[2:]))
    p = d["python"]
    random.setstate((p[0], tuple(p[1]), p[2]))
    train_rng.bit_generator.state = d["train_rng"]
    if "cuda" in d and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(d["cuda"])


# ---------------------------------------------------------------------------- reading and checking
def load_format(path: str | Path, fmt: str, what: str) -> dict:
    """The checkpoint dict at ``path`` if its ``format`` is ``fmt``; else InputError.

    ``what`` names the kind of file in the message ("a speaker checkpoint")."""
    path = Path(path)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as e:  # truncated / foreign file
        raise InputError(path, None, None, f"{what} ({fmt})", f"unreadable: {e}") from e
    got = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
    if got != fmt:
        family = fmt.rsplit("/", 1)[0]
        if isinstance(got, str) and got.rsplit("/", 1)[0] == family:
            got = f"{got} (another version of this format: not read; retrain or rerun the stage)"
        raise InputError(path, None, "format", f"{what} ({fmt})", got)
    for key, cls in (("model_config", SpeakerConfig), ("train_config", TrainConfig)):
        if key in ckpt:
            _check_config(path, key, cls, ckpt[key])
    return ckpt


def _check_config(path: Path, key: str, cls: type, stored) -> None:
    """A stored config must have exactly the fields of ``cls`` now: a switch since removed, or
    one added since (whose default need not be what the checkpoint's model did), means the
    checkpoint was written by another version of the code, and no layout is converted."""
    names = {f.name for f in dataclasses.fields(cls)}
    if not isinstance(stored, dict):
        raise InputError(path, None, key, f"a {cls.__name__} dict", type(stored).__name__)
    gone, new = sorted(set(stored) - names), sorted(names - set(stored))
    if gone or new:
        got = "; ".join(s for s in (gone and f"fields this version has not: {gone}",
                                    new and f"no value for {new}") if s)
        raise InputError(path, None, key, f"the {cls.__name__} fields of this version (written by another "
                         "version of the code: retrain, or rerun the stage)", got)
    try:
        cls.from_dict(stored)
    except (TypeError, ValueError) as e:
        raise InputError(path, None, key, f"a valid {cls.__name__}", str(e)) from e


def check_checkpoint(ckpt: dict, path, vocab: Vocab | None = None, model_cfg: SpeakerConfig | None = None,
                     train_cfg: TrainConfig | None = None, n_train: int | None = None) -> None:
    """Raise InputError when a checkpoint does not belong to this vocabulary / config / data."""
    if vocab is not None:
        theirs = Vocab.from_json(ckpt["vocab"])
        if theirs != vocab:
            diff = next((i for i, (a, b) in enumerate(zip(theirs.itos, vocab.itos)) if a != b),
                        min(len(theirs), len(vocab)))
            raise InputError(path, None, "vocab", f"the vocabulary of this run ({len(vocab)} entries, "
                             f"fingerprint {vocab.fingerprint()[:8]})",
                             f"{len(theirs)} entries, fingerprint {theirs.fingerprint()[:8]}, first "
                             f"difference at id {diff}")
    if model_cfg is not None:
        mine, theirs = model_cfg.to_dict(), ckpt["model_config"]
        for k in sorted(set(mine) | set(theirs)):
            if mine.get(k) != theirs.get(k):
                raise InputError(path, None, f"model_config.{k}", repr(mine.get(k)), theirs.get(k))
    if train_cfg is not None:
        mine, theirs = train_cfg.to_dict(), ckpt["train_config"]
        for k in sorted(set(mine) | set(theirs)):
            if k not in RESUME_SAFE_FIELDS and mine.get(k) != theirs.get(k):
                raise InputError(path, None, f"train_config.{k}", repr(mine.get(k)), theirs.get(k))
    if n_train is not None and ckpt["data_order"]["n"] != n_train:
        raise InputError(path, None, "data_order.n", f"a training set of {n_train} items",
                         ckpt["data_order"]["n"])

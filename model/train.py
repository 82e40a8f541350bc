"""Speaker training loop with exact checkpoint/resume, validation and logs.

``train_speaker(cfg, model_cfg, train_ds, val_ds, out_dir)`` trains with AdamW and an lr
schedule, validates every ``cfg.val_every`` iterations (teacher-forced loss, and greedy
decoding of one instruction per path scored with a quick corpus BLEU-4 and CIDEr-D), keeps
the best checkpoint by ``cfg.best_metric`` and writes ``out_dir/``:

* ``last.pt``  - everything needed to continue: model, optimiser, scheduler, RNG states
  (python, numpy global, torch, the loop's numpy Generator), data order (epoch, cursor),
  iteration, vocabulary JSON, model and train configs, the log and the best-so-far;
* ``best.pt``  - same format, at the best validation (the final model when no val set);
* ``learning_curve.png``.

All writes are atomic (temp file + ``os.replace``). Calling ``train_speaker`` again with
the same ``out_dir`` resumes from ``last.pt`` and, on CPU with the same seed, reaches
bit-for-bit the parameters of an uninterrupted run; a ``last.pt`` that cannot be read (cut
short by a kill during a save without atomic rename) is logged and the run resumes from
``best.pt``, or starts over when that cannot be read either (:func:`resume_point`).
Resuming with another vocabulary, model config, train config (apart from
:data:`RESUME_SAFE_FIELDS` such as ``iterations``; note that a linear/cosine schedule then
stretches to the new length), validation sets or training set size raises ``InputError``
naming the checkpoint and the field.

The scores here are for model selection only; the reported metrics come from the scoring
stage (pycocoevalcap).
"""
from __future__ import annotations

import logging
import math
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import pandas as pd
import torch

from pipeline.errors import InputError
from pipeline.evaluation.scoring.bootstrap import bleu_from_statistics, bleu_statistics

from model.checkpoint import (atomic_torch_save, check_checkpoint, load_format, rng_states, seed_all,
                              set_rng_states)
from model.config import SpeakerConfig, TrainConfig
from model.data import SpeakerDataset, collate
from model import device as devices
from model.decode import greedy_decode
from model.losses import eval_mode, lm_loss, speaker_loss, tal_loss
from model.speaker import Speaker
from model.instruction_vocab import Vocab

CKPT_FORMAT = "sas-speaker-checkpoint/1"
_log = logging.getLogger(__name__)
VAL_METRICS = ("loss", "tal", "bleu4", "cider")


# ---------------------------------------------------------------------------- quick metrics
def _ngrams(words: Sequence[str], n: int) -> Counter:
    return Counter(tuple(words[i:i + n]) for i in range(len(words) - n + 1))


def quick_bleu4(hyps: Sequence[Sequence[str]], refs: Sequence[Sequence[Sequence[str]]]) -> float:
    """Corpus BLEU-4 (Papineni et al.), clipped counts over all references, brevity penalty
    with the closest reference length, as pycocoevalcap computes it (no smoothing): the
    bootstrap's per-path statistics summed over the corpus."""
    if not hyps:
        return 0.0
    return float(bleu_from_statistics(bleu_statistics(hyps, refs).sum(0)))


def quick_cider(hyps: Sequence[Sequence[str]], refs: Sequence[Sequence[Sequence[str]]], sigma: float = 6.0) -> float:
    """Corpus CIDEr-D (Vedantam et al.): tf-idf n-grams 1..4 with document frequencies from
    the references of this corpus, clipped hypothesis tf, Gaussian length penalty, x10."""
    N = len(hyps)
    if N == 0:
        return 0.0
    df: Counter = Counter()
    ref_counts = []
    for rs in refs:
        rc = [[_ngrams(r, n) for n in range(1, 5)] for r in rs]
        ref_counts.append(rc)
        df.update({g for r in rc for c in r for g in c})
    log_n = math.log(float(N))

    def vec(counts):
        v = [{g: tf * (log_n - math.log(max(1.0, df[g]))) for g, tf in c.items()} for c in counts]
        return v, [math.sqrt(sum(x * x for x in d.values())) for d in v]

    score = 0.0
    for h, rc, rs in zip(hyps, ref_counts, refs):
        hv, hn = vec([_ngrams(h, n) for n in range(1, 5)])
        s = np.zeros(4)
        for r, counts in zip(rs, rc):
            rv, rn = vec(counts)
            pen = math.exp(-((len(h) - len(r)) ** 2) / (2 * sigma ** 2))
            for n in range(4):
                val = sum(min(x, rv[n][g]) * rv[n][g] for g, x in hv[n].items() if g in rv[n])
                if hn[n] and rn[n]:
                    s[n] += val / (hn[n] * rn[n]) * pen
        score += s.mean() / len(rs) * 10.0
    return float(score / N)


# ---------------------------------------------------------------------------- data order
class EpochSampler:
    """Batches of indices from a fresh permutation per epoch (rng = [seed, epoch], or
    [seed, stream, epoch] for a second stream); the state (epoch, cursor) is all a
    checkpoint needs to replay the same order."""

    def __init__(self, n: int, seed: int, stream: int | None = None):
        if n <= 0:
            raise ValueError("EpochSampler: empty training set")
        self.n, self.seed, self.stream, self.epoch, self.cursor = n, seed, stream, 0, 0
        self._perm = self._make()

    def _make(self) -> np.ndarray:
        key = [self.seed, self.epoch] if self.stream is None else [self.seed, self.stream, self.epoch]
        return np.random.default_rng(key).permutation(self.n)

    def next(self, k: int) -> np.ndarray:
        out = [np.zeros(0, np.int64)]
        while k > 0:
            take = min(k, self.n - self.cursor)
            out.append(self._perm[self.cursor:self.cursor + take])
            self.cursor += take
            k -= take
            if self.cursor == self.n:
                self.epoch, self.cursor = self.epoch + 1, 0
                self._perm = self._make()
        return np.concatenate(out)

    def state_dict(self) -> dict:
        return {"n": self.n, "seed": self.seed, "epoch": self.epoch, "cursor": self.cursor}

    def load_state_dict(self, d: dict) -> None:
        self.epoch, self.cursor = int(d["epoch"]), int(d["cursor"])
        self._perm = self._make()


class MixedSampler:
    """Batches with a fixed share of items from an auxiliary pool (the path-mixing pairs).

    Augmentation in the field is mixed in at a rate, not by pool size: a pool larger than
    the human data (the paper's 162k PM pairs against R2R's 14k) would otherwise make most
    batches synthetic. Each pool is cycled by its own :class:`EpochSampler`; the number of
    auxiliary items per batch is ``share * batch`` with the fraction carried over to the
    next batch, so the long-run share is exact and the order is a function of the seed.
    """

    def __init__(self, main_idx: np.ndarray, aux_idx: np.ndarray, share: float, seed: int):
        if not 0.0 <= share <= 1.0:
            raise ValueError(f"MixedSampler: share must be in [0, 1], got {share}")
        self.main_idx, self.aux_idx = np.asarray(main_idx, np.int64), np.asarray(aux_idx, np.int64)
        self.n, self.share, self.carry = len(self.main_idx) + len(self.aux_idx), float(share), 0.0
        self.main = EpochSampler(len(self.main_idx), seed)
        self.aux = EpochSampler(len(self.aux_idx), seed, stream=1)

    def next(self, k: int) -> np.ndarray:
        self.carry += self.share * k
        n_aux = min(int(self.carry + 1e-9), k)
        self.carry -= n_aux
        return np.concatenate([self.main_idx[self.main.next(k - n_aux)], self.aux_idx[self.aux.next(n_aux)]])

    def state_dict(self) -> dict:
        return {"n": self.n, "share": self.share, "carry": self.carry,
                "main": self.main.state_dict(), "aux": self.aux.state_dict()}

    def load_state_dict(self, d: dict) -> None:
        self.carry = float(d["carry"])
        self.main.load_state_dict(d["main"])
        self.aux.load_state_dict(d["aux"])


def make_sampler(train_ds: SpeakerDataset, cfg: TrainConfig, aux_split: str = "pm"):
    """The training order: one pool (``pm_share < 0`` or no ``aux_split`` items), else a
    :class:`MixedSampler` with ``pm_share`` of each batch from the ``aux_split`` items."""
    split = train_ds.items["split"].to_numpy() if hasattr(train_ds, "items") else None
    if cfg.pm_share < 0 or split is None or not (split == aux_split).any():
        return EpochSampler(len(train_ds), cfg.seed)
    aux = split == aux_split
    if aux.all():
        raise InputError(f"training set {train_ds.name!r}", None, "split",
                         f"items besides the {aux_split!r} ones (pm_share mixes them into the rest)", aux_split)
    return MixedSampler(np.flatnonzero(~aux), np.flatnonzero(aux), cfg.pm_share, cfg.seed)


def lr_lambda(cfg: TrainConfig) -> Callable[[int], float]:
    def f(step: int) -> float:
        if cfg.warmup and step < cfg.warmup:
            return (step + 1) / cfg.warmup
        if cfg.schedule == "constant":
            return 1.0
        span = max(cfg.iterations - cfg.warmup, 1)
        frac = min(max(step - cfg.warmup, 0) / span, 1.0)
        return 1.0 - frac if cfg.schedule == "linear" else 0.5 * (1.0 + math.cos(math.pi * frac))
    return f


# ---------------------------------------------------------------------------- checkpoints
def load_checkpoint(path: str | Path) -> dict:
    """A speaker checkpoint (format :data:`CKPT_FORMAT`); InputError for any other file."""
    return load_format(path, CKPT_FORMAT, "a speaker checkpoint")


def resume_point(last_path: Path, fallback: Path, check: Callable[[dict, Path], None]
                 ) -> tuple[Path | None, dict | None]:
    """(path, checkpoint) a run resumes from, or (None, None) to start over; logs which.

    ``last.pt`` is written atomically, but a kill during a save on a filesystem without atomic
    rename (some network filesystems), or a disk error, can leave it cut short. An unreadable
    ``last.pt`` is reported and the run resumes from ``fallback`` (``best.pt``: the same format
    and full state, from the best validation, so possibly older), or starts over when that
    cannot be read either. ``check(ckpt, path)`` raises when a checkpoint belongs to another
    run; such a file, or one of another format, is an error, not damage: nothing falls back.
    """
    if not last_path.exists():
        return None, None
    try:
        ckpt = load_checkpoint(last_path)
    except InputError as e:
        if e.field is not None:  # readable, but another format: the wrong file, not a damaged one
            raise
        damage = str(e.got)[:160]
    else:
        check(ckpt, last_path)
        return last_path, ckpt
    ckpt = None
    if fallback.exists():
        try:
            ckpt = load_checkpoint(fallback)
        except InputError as e:
            if e.field is not None:
                raise
    if ckpt is None:
        _log.warning("%s is unreadable (%s) and %s cannot be read: training starts over from iteration 0",
                     last_path, damage, fallback)
        return None, None
    check(ckpt, fallback)
    _log.warning("%s is unreadable (%s): resuming from %s at iteration %d", last_path, damage, fallback,
                 int(ckpt["iteration"]))
    return fallback, ckpt


def load_speaker(path: str | Path, vocab: Vocab | None = None, model_cfg: SpeakerConfig | None = None
                 ) -> tuple[Speaker, Vocab, SpeakerConfig]:
    """A trained speaker from a checkpoint, in eval mode -> (model, vocab, config).
    ``vocab`` / ``model_cfg`` given: checked against the checkpoint (InputError if not the same)."""
    ckpt = load_checkpoint(path)
    check_checkpoint(ckpt, path, vocab, model_cfg)
    cfg = SpeakerConfig.from_dict(ckpt["model_config"])
    model = Speaker(cfg)
    model.load_state_dict(ckpt["model"])
    model.eval()
    return model, Vocab.from_json(ckpt["vocab"]), cfg


# ---------------------------------------------------------------------------- validation
def evenly_spaced(n: int, cap: int | None) -> np.ndarray:
    """Indices of at most ``cap`` of ``n`` items, evenly spaced (all of them if cap is None)."""
    if cap is None or cap >= n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, cap).round().astype(int))


@torch.no_grad()
def evaluate(model: Speaker, ds: SpeakerDataset, cfg: TrainConfig, amp: bool = False) -> dict[str, float]:
    """Teacher-forced loss (LM, TAL) and greedy-decoding BLEU-4 / CIDEr-D on one val set, on the
    model's device."""
    dev = devices.of(model)
    with eval_mode(model), devices.autocast(dev, amp):
        # Capped val sets take evenly spaced items, not the first N: R2R files are grouped by
        # house, so a prefix covers a few houses only.
        inst = evenly_spaced(len(ds), cfg.val_max_instructions)
        lm_sum = tal_sum = 0.0
        tokens = 0
        for s in range(0, len(inst), cfg.val_batch_size):
            b = devices.to_device(collate([ds[int(i)] for i in inst[s:s + cfg.val_batch_size]]), dev)
            logits, attn = model(b)
            k = int((b["targets"] != model.cfg.pad_id).sum())
            lm_sum += lm_loss(logits, b["targets"], model.cfg.pad_id).item() * k
            tal_sum += tal_loss(attn, b["tal"], b["tal_mask"], b["step_mask"]).item() * k
            tokens += k
        idx = ds.first_item_per_path()
        idx = idx[evenly_spaced(len(idx), cfg.val_max_paths)]
        refs_by_path = ds.references()
        hyps, refs, first = [], [], None
        for s in range(0, len(idx), cfg.val_batch_size):
            items = [ds[int(i)] for i in idx[s:s + cfg.val_batch_size]]
            batch = devices.to_device(collate(items), dev)
            first = batch if first is None else first
            ids, _ = greedy_decode(model, batch, cfg.decode_max_len)
            hyps += [ds.vocab.decode(x) for x in ids]
            refs += [refs_by_path[it["path_id"]] for it in items]
        out = {"loss": lm_sum / max(tokens, 1), "tal": tal_sum / max(tokens, 1),
               "bleu4": quick_bleu4(hyps, refs), "cider": quick_cider(hyps, refs)}
        if hasattr(model.encoder, "diagnostics") and first is not None:  # SAS: is the panoramic branch used?
            out.update(model.encoder.diagnostics(first))
    return out


def _val_sets(val_ds) -> dict[str, SpeakerDataset]:
    if val_ds is None:
        return {}
    if isinstance(val_ds, SpeakerDataset):
        return {"val": val_ds}
    if isinstance(val_ds, Mapping):
        return dict(val_ds)
    return {d.name: d for d in val_ds}


def checked_val_sets(val_ds, train_ds: SpeakerDataset) -> dict[str, SpeakerDataset]:
    """Named val sets, each with the training set's vocabulary and feature dims."""
    sets = _val_sets(val_ds)
    for name, d in sets.items():
        if d.vocab != train_ds.vocab or d.dims != train_ds.dims:
            raise InputError(f"val set {name!r}", None, "vocab/dims", "the training set's vocabulary and "
                             "feature dims", f"{len(d.vocab)} entries, dims {d.dims}")
    return sets


def selection_metric(best_metric: str, sets: Mapping, allowed: Sequence[str], owner: str) -> tuple[str | None, bool]:
    """(resolved selection metric, whether lower is better) for ``<owner>.best_metric``."""
    metric = _resolve_metric(best_metric, list(sets))
    if metric is not None and not metric.endswith(tuple(f"_{m}" for m in allowed)):
        raise ValueError(f"{owner}.best_metric: expected one of {allowed} (optionally "
                         f"'<val set>_' first, val sets {list(sets)}), got {best_metric!r}")
    return metric, metric is not None and metric.endswith(("_loss", "_tal"))


def _resolve_metric(name: str, sets: Sequence[str]) -> str | None:
    if not sets:
        return None
    if any(name.startswith(f"{s}_") for s in sets):
        return name
    return f"{sets[0]}_{name}"


def plot_learning_curve(log: pd.DataFrame, path: Path, title: str = "") -> None:
    """The report's learning-curve figure (one panel per kind of series), written atomically."""
    from pipeline.atomic import atomic_bytes
    from pipeline.figures import empty_curve_png, learning_curve_png

    logged = "iteration" in log and len(log)
    atomic_bytes(path, learning_curve_png(log, title, str(path)) if logged else empty_curve_png(title))


# ---------------------------------------------------------------------------- training
@dataclass
class TrainResult:
    model: Speaker                    # the model after the last iteration
    vocab: Vocab
    model_cfg: SpeakerConfig
    train_log: pd.DataFrame           # iteration, loss, lm, tal, uls, lr, sec_per_it, <val>_<metric>
    best_metric: str | None
    best_value: float | None
    best_iteration: int | None
    last_checkpoint: Path
    best_checkpoint: Path
    learning_curve: Path
    resumed_from: int                 # iteration the run resumed from (0: fresh)


def resume_loop(ckpt: dict, path: Path, states: dict, sampler, train_rng: np.random.Generator, metric: str,
                sets) -> tuple[list[dict], dict, int]:
    """Put a training loop back where ``ckpt`` left it (speaker training and ARL alike): each
    ``states`` object (checkpoint key -> module / optimiser / scheduler) loads its state, then
    the data order and the RNG streams. A checkpoint that selected its best model on another
    metric is refused, naming ``path``. Returns (log, best, iteration)."""
    for key, obj in states.items():
        obj.load_state_dict(ckpt[key])
    sampler.load_state_dict(ckpt["data_order"])
    set_rng_states(ckpt["rng"], train_rng)
    if ckpt["best"].get("metric") != metric and ckpt["best"].get("value") is not None:
        raise InputError(path, None, "best.metric", f"model selection on {metric!r} (val sets "
                         f"{list(sets)})", ckpt["best"].get("metric"))
    return list(ckpt["log"]), dict(ckpt["best"]), int(ckpt["iteration"])


def train_speaker(cfg: TrainConfig, model_cfg: SpeakerConfig, train_ds: SpeakerDataset,
                  val_ds: SpeakerDataset | Mapping[str, SpeakerDataset] | Sequence[SpeakerDataset] | None,
                  out_dir: str | Path, progress: Callable[[int, int, dict], None] | None = None,
                  device: str = "cpu", amp: bool = False) -> TrainResult:
    """Train (or resume) a speaker; see the module docstring.

    The feature dims and ``vocab_size`` of ``model_cfg`` are taken from ``train_ds``
    (provider dims, vocabulary). ``progress(iteration, total, record)`` is called after
    every iteration (record: that iteration's losses, lr and any validation metrics).
    ``device`` / ``amp``: ``model.device`` (checkpoints load onto the CPU whatever device wrote them).
    """
    from tqdm.auto import tqdm

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    vocab = train_ds.vocab
    model_cfg = model_cfg.with_dims(train_ds.dims).replace(vocab_size=len(vocab))
    sets = checked_val_sets(val_ds, train_ds)
    metric, minimise = selection_metric(cfg.best_metric, sets, VAL_METRICS, "TrainConfig")
    seed_all(cfg.seed)
    dev = devices.resolve(device)
    model = Speaker(model_cfg).to(dev)
    try:
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=tuple(cfg.betas),
                                weight_decay=cfg.weight_decay, fused=True)
    except (RuntimeError, TypeError):  # fused kernel unavailable for this build/device
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=tuple(cfg.betas), weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(cfg))
    sampler = make_sampler(train_ds, cfg)
    train_rng = np.random.default_rng([cfg.seed, 1])
    log: list[dict] = []
    best = {"value": None, "iteration": None}
    last_path, best_path, curve_path = out_dir / "last.pt", out_dir / "best.pt", out_dir / "learning_curve.png"

    start = 0
    ckpt_path, ckpt = resume_point(last_path, best_path,
                                   lambda c, p: check_checkpoint(c, p, vocab, model_cfg, cfg, len(train_ds)))
    if ckpt is not None:
        log, best, start = resume_loop(ckpt, ckpt_path, {"model": model, "optimizer": opt, "scheduler": sched},
                                       sampler, train_rng, metric, sets)
        del ckpt

    def snapshot(it: int) -> dict:
        return {"format": CKPT_FORMAT, "iteration": it, "model": model.state_dict(),
                "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "rng": rng_states(train_rng),
                "data_order": sampler.state_dict(), "vocab": vocab.to_json(),
                "model_config": model_cfg.to_dict(), "train_config": cfg.to_dict(), "log": log,
                "best": dict(best, metric=metric)}

    bar = tqdm(total=cfg.iterations, initial=start, disable=not cfg.progress_bar, desc=f"train {model_cfg.arch}")
    it = start
    try:
        while it < cfg.iterations:
            t0 = time.perf_counter()
            batch = devices.to_device(collate([train_ds[int(i)] for i in sampler.next(cfg.batch_size)]), dev)
            model.train()
            with devices.autocast(dev, amp):
                loss, stats = speaker_loss(model, batch, cfg, train_rng, it)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip > 0:
                stats["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip))
            lr = opt.param_groups[0]["lr"]
            opt.step()
            sched.step()
            it += 1
            rec = {"iteration": it, **stats, "lr": lr, "sec_per_it": time.perf_counter() - t0}
            validated = bool(sets) and (it % cfg.val_every == 0 or it == cfg.iterations)
            if validated:
                for name, d in sets.items():
                    rec.update({f"{name}_{k}": v for k, v in evaluate(model, d, cfg, amp).items()})
            if validated or it % cfg.log_every == 0 or it == 1 or it == cfg.iterations:
                log.append(rec)
            if validated:
                value = rec[metric]
                if best["value"] is None or (value < best["value"] if minimise else value > best["value"]):
                    best = {"value": value, "iteration": it}
                    atomic_torch_save(snapshot(it), best_path)
            if it % cfg.ckpt_every == 0 or it == cfg.iterations:
                atomic_torch_save(snapshot(it), last_path)
                plot_learning_curve(pd.DataFrame(log), curve_path, f"{model_cfg.arch} speaker")
            bar.update(1)
            bar.set_postfix(loss=f"{stats['loss']:.3f}")
            if progress is not None:
                progress(it, cfg.iterations, rec)
    finally:
        bar.close()
    if not last_path.exists():  # iterations == 0
        atomic_torch_save(snapshot(it), last_path)
    # start == it: resumed at the end, so the curve on disk may predate the last checkpoint
    # (a kill between saving last.pt and plotting): draw it from the full log
    if not curve_path.exists() or start == it:
        plot_learning_curve(pd.DataFrame(log), curve_path, f"{model_cfg.arch} speaker")
    if not sets and (not best_path.exists() or start < it):  # no val set: best = final
        atomic_torch_save(snapshot(it), best_path)
    train_log = pd.DataFrame(log)
    return TrainResult(model=model, vocab=vocab, model_cfg=model_cfg, train_log=train_log, best_metric=metric,
                       best_value=best["value"], best_iteration=best["iteration"], last_checkpoint=last_path,
                       best_checkpoint=best_path, learning_curve=curve_path, resumed_from=start)

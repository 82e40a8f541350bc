"""Adversarial reward learning (ARL) fine-tuning of a speaker (paper section 5.1, appendix A).

Following Wang et al. 2018 ("No Metrics Are Perfect", AREL): a reward model R_omega defines
the Reward-Boltzmann distribution Pi(X) ~ exp R(X); the game

    max_beta min_omega  KL(Pi_human || Pi_omega) - KL(Pi_beta || Pi_omega)

gives the two alternating updates implemented here:

* **Reward step** (omega): the gradient of the objective above is -E_human[dR] + E_beta[dR],
  so the loss is ``-mean R(human) + mean R(sampled)`` (``reward_loss="boltzmann"``, the
  default). R is the sigmoid score of :mod:`model.reward`, which bounds it and so keeps the
  reward from running off (the role of AREL's regularisation). Options: ``"hinge"``
  ``mean relu(margin - R(human) + R(sampled))`` per path, ``"bce"`` (GAN-style logistic
  loss), an L2 penalty on the logits (``reward_logit_l2``, default 0.01: without it the
  logits run to the saturated ends of the sigmoid, some held-out human instructions score
  near 0 and the policy's reward loses its spread), and mismatched negatives (a
  human instruction paired with another path of the batch, ``mismatch_weight``) which
  force the model to use the trajectory.
* **Policy step** (beta): REINFORCE on *free-running* samples (multinomial sampling from the
  speaker, <PAD>/<UNK>/<BOS> banned, up to ``sample_max_len`` tokens or <EOS>):
  ``L_pg = -sum_t (R(X) - b_t) log p(x_t | x_<t) / #tokens``, where b_t is a learned
  baseline: a value head (two-layer MLP) on the decoder LSTM state that chose x_t,
  trained with ``MSE(b_t, R(X))`` on *detached* states (so the baseline never shapes the
  speaker) and detached in the advantage (so it reduces variance without bias). The
  speaker's own objective is mixed in: ``L = pg_weight L_pg + tf_weight L_TF +
  value_weight L_value - entropy_weight H``, with L_TF the checkpoint's TF objective
  (LM + ULS + TAL with its lambdas, ``tf_objective="speaker"``) or LM alone (``"lm"``).
  The KL form also carries the policy's entropy; with R in (0, 1) the sequence entropy
  (tens of nats) would swamp the reward, so it is an optional token-level bonus
  (``entropy_weight``, default 0).

Alternation: iterations are counted together; iteration i (0-based) trains the
``first_phase`` model when ``(i // alternate_every)`` is even, else the other (the paper:
alternately every 100 iterations). The default starts with the reward model, since it starts
untrained while the policy starts from the TF checkpoint.

Both steps sample with the speaker in training mode (dropout on), so the reward model sees
exactly the distribution the policy gradient optimises; the reward used by the policy comes
from the reward model in eval mode. Validation decodes greedily (eval mode).

Outputs of :func:`train_arl` in ``out_dir``: ``last.pt`` (full ARL state, for resume),
``best.pt`` (ARL state at the best validation), ``speaker_best.pt`` (that speaker in the
TrainSpeaker checkpoint format: ``model.train.load_speaker`` reads it), ``arl_log.parquet``
and ``arl_curve.png``. Resume after a kill reaches bit-for-bit the result of an
uninterrupted run (CPU, same seed): model, value head, reward model, both optimisers, RNG
states (python, numpy, torch, the loop's Generator), data order and iteration are saved.
"""
from __future__ import annotations

import dataclasses
import hashlib
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import pandas as pd
import torch
import torch.nn as nn
import torch.nn.functional as F

from pipeline.errors import InputError

from model.config import SpeakerConfig, TrainConfig
from model.data import SpeakerDataset, collate
from model.decode import greedy_decode
from model.losses import eval_mode, lm_loss, speaker_loss
from model.reward import (RewardConfig, RewardModel, pairwise_accuracy, trajectory_visual, visual_dim,
                     words_of_samples, words_of_targets)
from model.speaker import Encoded, Speaker
from model.train import (CKPT_FORMAT, EpochSampler, _atomic_torch_save, _checked_val_sets, _rng_states, _seed_all,
                    _selection, _set_rng_states, check_checkpoint, evaluate, load_checkpoint)
from model.instruction_vocab import Vocab

ARL_FORMAT = "sas-arl-checkpoint/1"
# A finite "minus infinity" for banned tokens: exp() is exactly 0, and 0 * logp stays 0
# (with -inf the entropy and masked log-probs would produce NaN gradients).
BANNED_LOGIT = -1e9
# Validation metrics a run may select its best checkpoint on (the rewards are not: the
# reward model moves during training, so they are not comparable across iterations).
SELECT_METRICS = ("loss", "tal", "bleu4", "cider")

# ARLConfig fields that may change between a checkpoint and the run resuming it.
ARL_RESUME_SAFE = frozenset({"iterations", "val_every", "ckpt_every", "log_every", "progress_bar",
                             "val_max_paths", "val_max_instructions", "val_reward_paths", "val_batch_size"})


@dataclass(frozen=True)
class ARLConfig:
    """ARL fine-tuning settings. Defaults: a small CPU run; :meth:`paper` the paper's scale."""

    reward: RewardConfig = field(default_factory=RewardConfig)
    iterations: int = 1000
    alternate_every: int = 100        # N: switch between policy and reward training every N iterations
    first_phase: str = "reward"       # "reward" | "policy"
    batch_size: int = 8
    # --- optimisers (AdamW) ---
    policy_lr: float = 1e-4           # the speaker (fine-tuning: below TF's 5e-4)
    value_lr: float = 1e-3            # value head (same optimiser, own param group)
    reward_lr: float = 5e-4
    weight_decay: float = 0.01
    reward_weight_decay: float = 0.01
    betas: tuple = (0.9, 0.999)
    grad_clip: float = 5.0            # per optimiser, max global grad norm; 0 disables
    # --- policy objective ---
    pg_weight: float = 1.0
    tf_weight: float = 1.0            # weight of the teacher-forcing objective
    tf_objective: str = "speaker"     # "speaker" (checkpoint's LM+ULS+TAL) | "lm"
    value_weight: float = 1.0
    value_hidden: int = 64
    entropy_weight: float = 0.0
    n_samples: int = 1                # free-running samples per trajectory
    sample_max_len: int = 60
    temperature: float = 1.0
    # --- reward objective ---
    reward_loss: str = "boltzmann"    # "boltzmann" | "hinge" | "bce"
    reward_margin: float = 0.5        # hinge only
    reward_logit_l2: float = 0.01     # L2 on the reward logits: keeps the sigmoid off saturation
    mismatch_weight: float = 0.0
    seed: int = 0
    # --- validation / checkpoints / logs ---
    val_every: int = 200
    val_at_start: bool = True         # validate the initial (TF) speaker as iteration 0
    val_max_paths: int | None = None
    val_max_instructions: int | None = None
    val_reward_paths: int | None = 64  # paths whose human / greedy rewards are logged per val set
    val_batch_size: int = 32
    decode_max_len: int = 80
    best_metric: str = "bleu4"        # as TrainConfig.best_metric
    ckpt_every: int = 200
    log_every: int = 10
    progress_bar: bool = True

    def __post_init__(self):
        if self.first_phase not in ("reward", "policy"):
            raise ValueError(f"ARLConfig.first_phase: expected 'reward' or 'policy', got {self.first_phase!r}")
        if self.tf_objective not in ("speaker", "lm"):
            raise ValueError(f"ARLConfig.tf_objective: expected 'speaker' or 'lm', got {self.tf_objective!r}")
        if self.reward_loss not in ("boltzmann", "hinge", "bce"):
            raise ValueError(f"ARLConfig.reward_loss: expected boltzmann/hinge/bce, got {self.reward_loss!r}")
        if self.alternate_every < 1 or self.n_samples < 1 or self.sample_max_len < 1 or self.batch_size < 1:
            raise ValueError("ARLConfig: alternate_every, n_samples, sample_max_len, batch_size must be >= 1")
        if self.iterations < 0 or self.temperature <= 0:
            raise ValueError("ARLConfig: iterations must be >= 0 and temperature > 0")
        if isinstance(self.reward, dict):  # tolerate a dict (JSON) for the nested config
            object.__setattr__(self, "reward", RewardConfig.from_dict(self.reward))

    @classmethod
    def paper(cls, arch: str = "gru", **overrides) -> "ARLConfig":
        """Paper scale: batch 8, alternation every 100 iterations, AdamW, 80-token samples.
        The paper gives no ARL iteration count or learning rates; 20k iterations and the
        defaults' rates are our choice."""
        kw = dict(reward=RewardConfig.paper(arch), iterations=20_000, alternate_every=100, batch_size=8,
                  sample_max_len=80, val_every=1000, ckpt_every=1000, log_every=50)
        kw.update(overrides)
        return cls(**kw)

    def replace(self, **kw) -> "ARLConfig":
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["betas"] = list(d["betas"])
        d["reward"] = self.reward.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ARLConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"ARLConfig: unknown field(s) {sorted(unknown)}")
        kw = dict(d)
        if "betas" in kw:
            kw["betas"] = tuple(kw["betas"])
        if isinstance(kw.get("reward"), dict):
            kw["reward"] = RewardConfig.from_dict(kw["reward"])
        return cls(**kw)


def phase_of(iteration: int, cfg: ARLConfig) -> str:
    """Which model 0-based ``iteration`` trains: "reward" or "policy"."""
    other = "policy" if cfg.first_phase == "reward" else "reward"
    return cfg.first_phase if (iteration // cfg.alternate_every) % 2 == 0 else other


# ---------------------------------------------------------------------------- sampling
class ValueHead(nn.Module):
    """Learned baseline b_t = MLP(decoder state h_t) -> (B, L)."""

    def __init__(self, hidden: int, value_hidden: int = 64):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(hidden, value_hidden), nn.ReLU(), nn.Linear(value_hidden, 1))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.net(h).squeeze(-1)


@dataclass
class Samples:
    """Free-running samples: ``tokens`` (B,L) (<PAD> after <EOS>), ``valid`` (B,L) (tokens up
    to and including <EOS>), ``logp`` (B,L) log-probability of each sampled token (with
    grad when sampled with grad), ``hidden`` (B,L,H) the decoder LSTM state that chose it,
    ``entropy`` (B,L) of each step's distribution (or None)."""

    tokens: torch.Tensor
    valid: torch.Tensor
    logp: torch.Tensor
    hidden: torch.Tensor
    entropy: torch.Tensor | None = None

    @property
    def lengths(self) -> torch.Tensor:
        return self.valid.sum(1)


def sample_instructions(model: Speaker, enc: Encoded, max_len: int, temperature: float = 1.0,
                        greedy: bool = False, need_entropy: bool = False) -> Samples:
    """Sample instructions token by token from ``enc`` (grad flows when grad is enabled).

    Uses the model's public ``step``; runs in whatever mode (train/eval) the model is in.
    Stops early once every row has produced <EOS>.
    """
    cfg = model.cfg
    B, dev = enc.ctx.shape[0], enc.ctx.device
    banned = torch.tensor([cfg.pad_id, cfg.unk_id, cfg.bos_id], device=dev)
    tok = torch.full((B,), cfg.bos_id, dtype=torch.long, device=dev)
    state, alive = enc.state, torch.ones(B, dtype=torch.bool, device=dev)
    toks, lps, hs, ents, valid = [], [], [], [], []
    for _ in range(max_len):
        logits, _, state = model.step(tok, enc, state)
        logp = torch.log_softmax(logits.index_fill(-1, banned, BANNED_LOGIT) / temperature, -1)
        with torch.no_grad():
            nxt = logp.argmax(-1) if greedy else torch.multinomial(logp.detach().exp(), 1).squeeze(1)
        lps.append(logp.gather(1, nxt.unsqueeze(1)).squeeze(1))
        if need_entropy:
            ents.append(-(logp.exp() * logp).sum(-1))
        hs.append(state[0][0])
        valid.append(alive)
        toks.append(nxt.masked_fill(~alive, cfg.pad_id))
        alive = alive & (nxt != cfg.eos_id)
        tok = nxt
        if not bool(alive.any()):
            break
    return Samples(torch.stack(toks, 1), torch.stack(valid, 1), torch.stack(lps, 1), torch.stack(hs, 1),
                   torch.stack(ents, 1) if need_entropy else None)


def reinforce_loss(samples: Samples, reward: torch.Tensor, values: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """REINFORCE with a per-token baseline -> (policy loss, baseline MSE, stats).

    reward (B,) is a constant (no grad); values (B,L) from the value head. Both losses are
    means over the valid tokens of the batch.
    """
    m = samples.valid.to(samples.logp.dtype)
    n = m.sum().clamp(min=1.0)
    r = reward.detach().to(samples.logp.dtype).unsqueeze(1)
    adv = r - values.detach()
    pg = -(adv * samples.logp * m).sum() / n
    vl = ((values - r) ** 2 * m).sum() / n
    return pg, vl, {"advantage": float((adv * m).sum() / n), "advantage_abs": float((adv.abs() * m).sum() / n)}


RewardFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def model_reward_fn(reward_model: RewardModel, batch: dict) -> RewardFn:
    """reward_fn(words, lengths, item_index) -> R (B',) from the reward model (eval, no grad)."""
    visual = trajectory_visual(batch)

    def fn(words, lengths, idx):
        with torch.no_grad(), eval_mode(reward_model):
            return reward_model(words, lengths, visual[idx])
    return fn


def _tf_objective(model: Speaker, batch: dict, enc: Encoded, cfg: ARLConfig, tf_cfg: TrainConfig,
                  rng: np.random.Generator, it: int) -> tuple[torch.Tensor, dict]:
    if cfg.tf_objective == "speaker":
        loss, st = speaker_loss(model, batch, tf_cfg, rng, it)
        return loss, {k: st[k] for k in ("lm", "tal", "uls") if k in st}
    logits, _, _ = model.decode(batch["tokens_in"], enc)
    loss = lm_loss(logits, batch["targets"], model.cfg.pad_id)
    return loss, {"lm": loss.item()}


def policy_step(model: Speaker, value_head: ValueHead, batch: dict, reward_fn: RewardFn, cfg: ARLConfig,
                tf_cfg: TrainConfig | None = None, rng: np.random.Generator | None = None, iteration: int = 0
                ) -> tuple[torch.Tensor, dict]:
    """The policy objective of one batch -> (loss to minimise, stats). No optimiser step."""
    enc = model.encode(batch)
    B = enc.ctx.shape[0]
    idx = torch.arange(B, device=enc.ctx.device).repeat_interleave(cfg.n_samples)
    encs = enc if cfg.n_samples == 1 else enc.index_select(idx)
    s = sample_instructions(model, encs, cfg.sample_max_len, cfg.temperature, need_entropy=cfg.entropy_weight > 0)
    words, lengths = words_of_samples(s.tokens, s.valid, model.cfg.pad_id, model.cfg.eos_id)
    r = reward_fn(words, lengths, idx).detach()
    values = value_head(s.hidden.detach())
    pg, vl, st = reinforce_loss(s, r, values)
    total = cfg.pg_weight * pg + cfg.value_weight * vl
    stats = {"policy_loss": pg.item(), "baseline_loss": vl.item(), "reward_sampled": float(r.mean()),
             "sample_len": float(lengths.float().mean()), **st}
    if s.entropy is not None:
        m = s.valid.to(s.entropy.dtype)
        ent = (s.entropy * m).sum() / m.sum().clamp(min=1.0)
        total = total - cfg.entropy_weight * ent
        stats["entropy"] = ent.item()
    if cfg.tf_weight > 0:
        if tf_cfg is None and cfg.tf_objective == "speaker":
            raise ValueError("policy_step: tf_objective='speaker' needs the speaker's TrainConfig (tf_cfg)")
        tf, tst = _tf_objective(model, batch, enc, cfg, tf_cfg, rng if rng is not None else
                                np.random.default_rng(iteration), iteration)
        total = total + cfg.tf_weight * tf
        stats["tf_loss"] = tf.item()
        stats.update(tst)
    return total, stats


def reward_model_loss(z_h: torch.Tensor, z_s: torch.Tensor, reward_model: RewardModel, cfg: ARLConfig,
                      z_m: torch.Tensor | None = None) -> torch.Tensor:
    """Reward-model loss from logits of human (B,), sampled (B*n,) and optional mismatched
    (M,) pairs; human scores are repeated per sample for the paired hinge."""
    act = (torch.sigmoid if reward_model.cfg.activation == "sigmoid" else (lambda z: z))
    n = z_s.shape[0] // max(z_h.shape[0], 1)
    if cfg.reward_loss == "boltzmann":
        loss = -act(z_h).mean() + act(z_s).mean()
        neg = (lambda z: act(z).mean())
    elif cfg.reward_loss == "hinge":
        loss = F.relu(cfg.reward_margin - act(z_h).repeat_interleave(n) + act(z_s)).mean()
        neg = None
    else:
        loss = (F.binary_cross_entropy_with_logits(z_h, torch.ones_like(z_h))
                + F.binary_cross_entropy_with_logits(z_s, torch.zeros_like(z_s)))
        neg = (lambda z: F.binary_cross_entropy_with_logits(z, torch.zeros_like(z)))
    if z_m is not None and z_m.numel() and cfg.mismatch_weight > 0:
        if neg is None:  # hinge against the mean human score of the batch
            m = F.relu(cfg.reward_margin - act(z_h).mean() + act(z_m)).mean()
        else:
            m = neg(z_m)
        loss = loss + cfg.mismatch_weight * m
    if cfg.reward_logit_l2 > 0:
        zs = torch.cat([z_h, z_s] + ([z_m] if z_m is not None else []))
        loss = loss + cfg.reward_logit_l2 * (zs ** 2).mean()
    return loss


def reward_step(model: Speaker, reward_model: RewardModel, batch: dict, cfg: ARLConfig
                ) -> tuple[torch.Tensor, dict]:
    """The reward-model objective of one batch (samples drawn without grad) -> (loss, stats)."""
    pad, eos = model.cfg.pad_id, model.cfg.eos_id
    with torch.no_grad():
        enc = model.encode(batch)
        B, dev = enc.ctx.shape[0], enc.ctx.device
        idx = torch.arange(B, device=dev).repeat_interleave(cfg.n_samples)
        s = sample_instructions(model, enc if cfg.n_samples == 1 else enc.index_select(idx), cfg.sample_max_len,
                                cfg.temperature)
    ws, ls = words_of_samples(s.tokens, s.valid, pad, eos)
    wh, lh = words_of_targets(batch["targets"], pad, eos)
    vis = trajectory_visual(batch)
    z_h = reward_model.logits(wh, lh, vis)
    z_s = reward_model.logits(ws, ls, vis[idx])
    z_m = None
    if cfg.mismatch_weight > 0 and B > 1:
        other = torch.roll(torch.arange(B, device=dev), 1)
        pid = list(batch["path_id"])
        keep = torch.tensor([pid[i] != pid[int(j)] for i, j in enumerate(other.tolist())], device=dev)
        if bool(keep.any()):
            z_m = reward_model.logits(wh[keep], lh[keep], vis[other][keep])
    loss = reward_model_loss(z_h, z_s, reward_model, cfg, z_m)
    act = torch.sigmoid if reward_model.cfg.activation == "sigmoid" else (lambda z: z)
    with torch.no_grad():
        r_h, r_s = act(z_h), act(z_s)
        stats = {"reward_loss": loss.item(), "reward_human": float(r_h.mean()), "reward_sampled": float(r_s.mean()),
                 "reward_acc": pairwise_accuracy(r_h.repeat_interleave(cfg.n_samples), r_s),
                 "sample_len": float(ls.float().mean())}
        if z_m is not None:
            stats["reward_mismatched"] = float(act(z_m).mean())
    return loss, stats


# ---------------------------------------------------------------------------- checkpoints
def state_fingerprint(state: Mapping[str, torch.Tensor]) -> str:
    """sha1 of a state dict's names, shapes and values (identifies the initial speaker)."""
    h = hashlib.sha1()
    for k in sorted(state):
        t = state[k].detach().cpu().contiguous()
        h.update(k.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.float().numpy().tobytes())
    return h.hexdigest()


def load_arl_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as e:
        raise InputError(path, None, None, f"an ARL checkpoint ({ARL_FORMAT})", f"unreadable: {e}") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != ARL_FORMAT:
        raise InputError(path, None, "format", ARL_FORMAT,
                         ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__)
    return ckpt


def _flat(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def check_arl_checkpoint(ckpt: dict, path, vocab: Vocab, model_cfg: SpeakerConfig, cfg: ARLConfig,
                         n_train: int, init_fingerprint: str | None = None) -> None:
    """InputError when an ARL checkpoint does not belong to this run (vocabulary, speaker
    config, ARL config apart from :data:`ARL_RESUME_SAFE`, training set size, initial speaker)."""
    check_checkpoint(ckpt, path, vocab, model_cfg, None, n_train)
    mine, theirs = _flat(cfg.to_dict()), _flat(ckpt["arl_config"])
    for k in sorted(set(mine) | set(theirs)):
        if k not in ARL_RESUME_SAFE and mine.get(k) != theirs.get(k):
            raise InputError(path, None, f"arl_config.{k}", repr(mine.get(k)), theirs.get(k))
    if init_fingerprint is not None and ckpt["init"]["fingerprint"] != init_fingerprint:
        raise InputError(path, None, "init.fingerprint",
                         f"a run started from this speaker checkpoint (parameters sha1 {init_fingerprint[:12]})",
                         f"a run started from {ckpt['init']['path']} (sha1 {ckpt['init']['fingerprint'][:12]})")


def load_arl(path: str | Path, vocab: Vocab | None = None
             ) -> tuple[Speaker, RewardModel, Vocab, SpeakerConfig, ARLConfig]:
    """Speaker and reward model of an ARL checkpoint, in eval mode."""
    ckpt = load_arl_checkpoint(path)
    check_checkpoint(ckpt, path, vocab)
    mcfg = SpeakerConfig.from_dict(ckpt["model_config"])
    acfg = ARLConfig.from_dict(ckpt["arl_config"])
    model = Speaker(mcfg)
    model.load_state_dict(ckpt["model"])
    rm = RewardModel.from_spec(acfg.reward, ckpt["reward_spec"])
    rm.load_state_dict(ckpt["reward_model"])
    return model.eval(), rm.eval(), Vocab.from_json(ckpt["vocab"]), mcfg, acfg


# ---------------------------------------------------------------------------- validation
def _pad(rows: Sequence[Sequence[int]], pad: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    L = max([len(r) for r in rows] + [1])
    out = torch.full((len(rows), L), pad, dtype=torch.long)
    for i, r in enumerate(rows):
        out[i, : len(r)] = torch.as_tensor(list(r), dtype=torch.long)
    return out, torch.tensor([len(r) for r in rows], dtype=torch.long)


@torch.no_grad()
def evaluate_rewards(model: Speaker, reward_model: RewardModel, ds: SpeakerDataset, max_paths: int | None,
                     batch_size: int = 32, max_len: int = 80) -> dict[str, float]:
    """Mean reward of the human instruction and of the greedy decoding, one per path."""
    idx = ds.first_item_per_path()
    if max_paths is not None:
        idx = idx[:max_paths]
    r_h, r_g = [], []
    with eval_mode(reward_model):
        for s in range(0, len(idx), batch_size):
            b = collate([ds[int(i)] for i in idx[s:s + batch_size]])
            ids, _ = greedy_decode(model, b, max_len)
            wg, lg = _pad(ids, model.cfg.pad_id)
            wh, lh = words_of_targets(b["targets"], model.cfg.pad_id, model.cfg.eos_id)
            vis = trajectory_visual(b)
            r_h.append(reward_model(wh, lh, vis))
            r_g.append(reward_model(wg, lg, vis))
    if not r_h:
        return {}
    return {"reward_human": float(torch.cat(r_h).mean()), "reward_greedy": float(torch.cat(r_g).mean())}


# ---------------------------------------------------------------------------- plot
def plot_arl(log_df: pd.DataFrame, png_path: str | Path, title: str = "") -> Path:
    """Rewards (human vs sampled, train and val), losses, and validation scores over
    iterations, like the paper's "rewards and scores over training" figure."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    png_path = Path(png_path)
    log = log_df.sort_values("iteration") if len(log_df) else log_df
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))

    def smooth(col):
        d = log[["iteration", col]].dropna()
        w = max(1, len(d) // 30)
        return d["iteration"], d[col].rolling(w, min_periods=1).mean()

    a, b, c = axes
    for col, lab in (("reward_human", "human (train)"), ("reward_sampled", "sampled (train)")):
        if col in log and log[col].notna().any():
            a.plot(*smooth(col), label=lab)
    for col in [k for k in log.columns if k.endswith(("_reward_human", "_reward_greedy"))]:
        d = log[["iteration", col]].dropna()
        a.plot(d["iteration"], d[col], marker="o", ls="--", label=col)
    a.set_title("reward"), a.set_xlabel("iteration")
    for col in ("policy_loss", "baseline_loss", "reward_loss"):
        if col in log and log[col].notna().any():
            b.plot(*smooth(col), label=col)
    if "tf_loss" in log and log["tf_loss"].notna().any():  # larger scale: own axis
        b2 = b.twinx()
        b2.plot(*smooth("tf_loss"), color="tab:red", alpha=0.6, label="tf_loss (right)")
        b2.set_ylabel("tf_loss")
        b2.legend(fontsize=8, loc="lower right")
    b.set_title("losses"), b.set_xlabel("iteration")
    for col in [k for k in log.columns if k.endswith(("_bleu4", "_cider"))]:
        d = log[["iteration", col]].dropna()
        c.plot(d["iteration"], d[col], marker="o", label=col)
    c.set_title("validation scores"), c.set_xlabel("iteration")
    for ax in axes:
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fd, tmp = tempfile.mkstemp(dir=png_path.parent, prefix=f".{png_path.name}.", suffix=".png")
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=100)
        os.replace(tmp, png_path)
    finally:
        plt.close(fig)
        Path(tmp).unlink(missing_ok=True)
    return png_path


def _atomic_parquet(df: pd.DataFrame, path: Path) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        df.to_parquet(tmp, index=False)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# ---------------------------------------------------------------------------- training
def _adamw(params, lr, betas, wd):
    try:
        return torch.optim.AdamW(params, lr=lr, betas=tuple(betas), weight_decay=wd, fused=True)
    except (RuntimeError, TypeError):  # fused kernel unavailable for this build/device
        return torch.optim.AdamW(params, lr=lr, betas=tuple(betas), weight_decay=wd)


def _init_speaker(path: Path, train_ds: SpeakerDataset) -> tuple[dict, SpeakerConfig, TrainConfig]:
    init = load_checkpoint(path)
    check_checkpoint(init, path, vocab=train_ds.vocab)
    model_cfg = SpeakerConfig.from_dict(init["model_config"])
    want = model_cfg.with_dims(train_ds.dims).replace(vocab_size=len(train_ds.vocab))
    if want != model_cfg:
        a, b = want.to_dict(), model_cfg.to_dict()
        k = next(k for k in a if a[k] != b[k])
        raise InputError(path, None, f"model_config.{k}", f"{a[k]!r} (the training set's feature dims)", b[k])
    return init, model_cfg, TrainConfig.from_dict(init["train_config"])


def train_arl(cfg: ARLConfig, speaker_checkpoint: str | Path, train_ds: SpeakerDataset,
              val_ds: SpeakerDataset | Mapping[str, SpeakerDataset] | Sequence[SpeakerDataset] | None,
              out_dir: str | Path, progress: Callable[[int, int, dict], None] | None = None) -> dict:
    """ARL fine-tuning from a TrainSpeaker checkpoint (or resume from ``out_dir/last.pt``).

    ``progress(iteration, total, record)`` is called after every iteration. Returns a dict:
    ``model`` (Speaker after the last iteration), ``reward_model``, ``value_head``, ``vocab``,
    ``model_cfg``, ``config``, ``log`` (DataFrame: iteration, phase, reward_human,
    reward_sampled, reward_loss, reward_acc, policy_loss, baseline_loss, tf_loss, lm, tal,
    uls, sample_len, advantage, grad_norm, sec_per_it and ``<val>_{loss,tal,bleu4,cider,
    reward_human,reward_greedy}``), ``best_metric``, ``best_value``, ``best_iteration``,
    ``last_checkpoint``, ``best_checkpoint``, ``speaker_checkpoint`` (speaker format),
    ``log_path``, ``plot``, ``resumed_from``, ``glove_hits``.

    Log rows: one per ``log_every`` iterations and at every validation; iteration 0 (phase
    "init") holds the validation of the initial speaker when ``val_at_start``. In policy
    rows the rewards come from the reward model in eval mode (what the policy is paid); in
    reward rows from the model being trained (train mode, dropout on).
    """
    from tqdm.auto import tqdm

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    init_path = Path(speaker_checkpoint)
    vocab = train_ds.vocab
    init, model_cfg, tf_train_cfg = _init_speaker(init_path, train_ds)
    # evaluate() reads its limits from a TrainConfig: the ARL run's own limits.
    tf_val_cfg = tf_train_cfg.replace(val_max_paths=cfg.val_max_paths, val_max_instructions=cfg.val_max_instructions,
                                      val_batch_size=cfg.val_batch_size, decode_max_len=cfg.decode_max_len)
    sets = _checked_val_sets(val_ds, train_ds)
    metric, minimise = _selection(cfg.best_metric, sets, SELECT_METRICS, "ARLConfig")
    _seed_all(cfg.seed)
    model = Speaker(model_cfg)
    model.load_state_dict(init["model"])
    init_fp = state_fingerprint(init["model"])
    init_info = {"path": str(init_path), "iteration": int(init["iteration"]), "fingerprint": init_fp}
    del init
    value_head = ValueHead(model_cfg.hidden, cfg.value_hidden)
    last_path, best_path = out_dir / "last.pt", out_dir / "best.pt"
    spk_path, log_path, plot_path = out_dir / "speaker_best.pt", out_dir / "arl_log.parquet", out_dir / "arl_curve.png"
    ckpt = None
    glove_hits = None
    if last_path.exists():
        ckpt = load_arl_checkpoint(last_path)
        check_arl_checkpoint(ckpt, last_path, vocab, model_cfg, cfg, len(train_ds), init_fp)
        reward_model = RewardModel.from_spec(cfg.reward, ckpt["reward_spec"])
        glove_hits = ckpt.get("glove_hits")
    else:
        reward_model, info = RewardModel.build(cfg.reward, vocab, visual_dim(model_cfg.view_dim, model_cfg.action_dim),
                                               seed=cfg.seed)
        glove_hits = info["glove_hits"]
    opt_policy = _adamw([{"params": list(model.parameters()), "lr": cfg.policy_lr, "weight_decay": cfg.weight_decay},
                         {"params": list(value_head.parameters()), "lr": cfg.value_lr, "weight_decay": 0.0}],
                        cfg.policy_lr, cfg.betas, cfg.weight_decay)
    opt_reward = _adamw([p for p in reward_model.parameters() if p.requires_grad], cfg.reward_lr, cfg.betas,
                        cfg.reward_weight_decay)
    sampler = EpochSampler(len(train_ds), cfg.seed)
    train_rng = np.random.default_rng([cfg.seed, 2])
    log: list[dict] = []
    best: dict = {"value": None, "iteration": None}
    start = 0
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        value_head.load_state_dict(ckpt["value_head"])
        reward_model.load_state_dict(ckpt["reward_model"])
        opt_policy.load_state_dict(ckpt["opt_policy"])
        opt_reward.load_state_dict(ckpt["opt_reward"])
        sampler.load_state_dict(ckpt["data_order"])
        _set_rng_states(ckpt["rng"], train_rng)
        if ckpt["best"].get("metric") != metric and ckpt["best"].get("value") is not None:
            raise InputError(last_path, None, "best.metric", f"model selection on {metric!r} (val sets "
                             f"{list(sets)})", ckpt["best"].get("metric"))
        log, best, start = list(ckpt["log"]), dict(ckpt["best"]), int(ckpt["iteration"])
        best.pop("metric", None)
        ckpt = None

    def snapshot(it: int) -> dict:
        return {"format": ARL_FORMAT, "iteration": it, "model": model.state_dict(),
                "value_head": value_head.state_dict(), "reward_model": reward_model.state_dict(),
                "reward_spec": dict(reward_model.spec), "opt_policy": opt_policy.state_dict(),
                "opt_reward": opt_reward.state_dict(), "rng": _rng_states(train_rng),
                "data_order": sampler.state_dict(), "vocab": vocab.to_json(), "model_config": model_cfg.to_dict(),
                "train_config": tf_train_cfg.to_dict(), "arl_config": cfg.to_dict(), "init": dict(init_info),
                "glove_hits": glove_hits, "log": log, "best": dict(best, metric=metric)}

    def speaker_snapshot(it: int) -> dict:
        # TrainSpeaker format, so Generate / load_speaker take the ARL speaker as any other.
        return {"format": CKPT_FORMAT, "iteration": it, "model": model.state_dict(), "vocab": vocab.to_json(),
                "model_config": model_cfg.to_dict(), "train_config": tf_train_cfg.to_dict(),
                "data_order": sampler.state_dict(), "log": [], "best": dict(best, metric=metric),
                "source": "arl", "arl_config": cfg.to_dict(), "init": dict(init_info)}

    def validate(rec: dict) -> None:
        for name, d in sets.items():
            rec.update({f"{name}_{k}": v for k, v in evaluate(model, d, tf_val_cfg).items()})
            if cfg.val_reward_paths is None or cfg.val_reward_paths > 0:
                r = evaluate_rewards(model, reward_model, d, cfg.val_reward_paths, cfg.val_batch_size,
                                     cfg.decode_max_len)
                rec.update({f"{name}_{k}": v for k, v in r.items()})

    def consider_best(rec: dict, it: int) -> None:
        nonlocal best
        value = rec[metric]
        if best["value"] is None or (value < best["value"] if minimise else value > best["value"]):
            best = {"value": value, "iteration": it}
            _atomic_torch_save(snapshot(it), best_path)
            _atomic_torch_save(speaker_snapshot(it), spk_path)

    def write_outputs(it: int) -> None:
        _atomic_torch_save(snapshot(it), last_path)
        df = pd.DataFrame(log)
        _atomic_parquet(df, log_path)
        plot_arl(df, plot_path, f"ARL ({cfg.reward.arch} reward), {model_cfg.arch} speaker")

    if start == 0 and sets and cfg.val_at_start and not log:
        rec = {"iteration": 0, "phase": "init"}
        validate(rec)
        log.append(rec)
        consider_best(rec, 0)

    bar = tqdm(total=cfg.iterations, initial=start, disable=not cfg.progress_bar,
               desc=f"ARL {cfg.reward.arch}")
    it = start
    try:
        while it < cfg.iterations:
            t0 = time.perf_counter()
            batch = collate([train_ds[int(i)] for i in sampler.next(cfg.batch_size)])
            phase = phase_of(it, cfg)
            model.train()
            value_head.train()
            if phase == "policy":
                loss, stats = policy_step(model, value_head, batch, model_reward_fn(reward_model, batch), cfg,
                                          tf_train_cfg, train_rng, it)
                with torch.no_grad(), eval_mode(reward_model):
                    wh, lh = words_of_targets(batch["targets"], model_cfg.pad_id, model_cfg.eos_id)
                    stats["reward_human"] = float(reward_model(wh, lh, trajectory_visual(batch)).mean())
                opt, params = opt_policy, list(model.parameters()) + list(value_head.parameters())
            else:
                reward_model.train()
                loss, stats = reward_step(model, reward_model, batch, cfg)
                opt, params = opt_reward, [p for p in reward_model.parameters() if p.requires_grad]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip > 0:
                stats["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip))
            opt.step()
            it += 1
            rec = {"iteration": it, "phase": phase, **stats, "sec_per_it": time.perf_counter() - t0}
            validated = bool(sets) and (it % cfg.val_every == 0 or it == cfg.iterations)
            if validated:
                validate(rec)
            if validated or it % cfg.log_every == 0 or it == 1 or it == cfg.iterations:
                log.append(rec)
            if validated:
                consider_best(rec, it)
            if it % cfg.ckpt_every == 0 or it == cfg.iterations:
                write_outputs(it)
            bar.update(1)
            bar.set_postfix(phase=phase[0], r_h=f"{stats.get('reward_human', float('nan')):.2f}",
                            r_s=f"{stats['reward_sampled']:.2f}")
            if progress is not None:
                progress(it, cfg.iterations, rec)
    finally:
        bar.close()
    if not last_path.exists() or not log_path.exists() or not plot_path.exists():
        write_outputs(it)
    if not sets and (not best_path.exists() or start < it):  # no val set: best = final
        best = {"value": None, "iteration": it}
        _atomic_torch_save(snapshot(it), best_path)
        _atomic_torch_save(speaker_snapshot(it), spk_path)
    model.eval()
    reward_model.eval()
    return {"model": model, "reward_model": reward_model, "value_head": value_head, "vocab": vocab,
            "model_cfg": model_cfg, "config": cfg, "log": pd.DataFrame(log), "best_metric": metric,
            "best_value": best["value"], "best_iteration": best["iteration"], "last_checkpoint": last_path,
            "best_checkpoint": best_path, "speaker_checkpoint": spk_path, "log_path": log_path,
            "plot": plot_path, "resumed_from": start, "glove_hits": glove_hits}

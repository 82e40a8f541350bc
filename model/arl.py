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
  loss), an L2 penalty on the logits (``reward_logit_l2``: without it the logits run to the
  saturated ends of the sigmoid and the policy's reward loses its spread), and mismatched
  negatives (a human instruction paired with another path of the batch,
  ``mismatch_weight``) which force the model to use the trajectory.
* **Policy step** (beta): REINFORCE on *free-running* samples (multinomial sampling from the
  speaker, <PAD>/<UNK>/<BOS> banned, up to ``sample_max_len`` tokens or <EOS>):
  ``L_pg = -sum_t A_t log p(x_t | x_<t) / #tokens`` with the advantage A_t = R(X) - b_t,
  b_t a learned baseline (a value head, two-layer MLP, on the decoder LSTM state that chose
  x_t), normalised over the batch's tokens to mean 0 and std 1 (``advantage_norm``). The
  speaker's own objective is mixed in: ``L = pg_weight L_pg + tf_weight L_TF -
  entropy_weight H``, with L_TF the checkpoint's TF objective (LM + ULS + TAL with its
  lambdas, ``tf_objective="speaker"``) or LM alone (``"lm"``).

What keeps the adversarial term from vanishing into TF fine-tuning:

* **The reward model is trained first.** Before the first policy phase, up to
  ``reward_pretrain`` reward-only iterations run until the *held-out* accuracy (human
  reference vs a policy sample of the same path, on the selection set val_seen, one pair
  per path) reaches ``reward_pretrain_target`` (checked every ``reward_eval_every``
  iterations; logged as ``heldout_reward_acc``, phase ``"pretrain"``). A reward at chance
  pays noise.
* **No free shortcuts.** Human positives have their ``<UNK>`` tokens dropped (samples can
  never contain one) and samples may run to the training set's longest target
  (``sample_max_len=None``), so neither a token nor a length cap tells them apart.
* **Scales are logged.** Each policy iteration logs the gradient norms of the PG and the TF
  terms (``grad_norm_pg``, ``grad_norm_tf``) and their ratio ``grad_ratio`` (after the
  weights, before clipping): with raw per-token advantages of ~0.05 the PG gradient was ~2 %
  of the TF one; normalised advantages make it comparable.
* **The value head starts trained.** Its output layer starts at zero, and it is fitted in
  every iteration (pre-training and reward phases included) on the samples of that
  iteration, scored by the reward model in eval mode, on *detached* decoder states (it never
  shapes the speaker).

Data: batches come from the training pool with the TF stage's path-mixing share
(``model.train.make_sampler`` with the checkpoint's ``pm_share``). Only human texts are
"human" positives of the reward model (path-mixing texts are machine-made); samples are
always drawn without the synthetic-data tag, as generation decodes, while the TF term keeps
it on path-mixing items as the TF stage trained them.

Alternation: after the pre-training, alternating iteration j (0-based) trains the
``first_phase`` model when ``(j // alternate_every)`` is even, else the other (the paper:
alternately every 100 iterations). Log iterations count all iterations, pre-training
included.

Model selection: on val_seen (never val_unseen: it is the reported split); the selection
set's held-out reward accuracy and rewards are logged at every validation. The reward step
samples with the speaker in training mode (dropout on), so the reward model sees the
distribution the policy gradient optimises; the policy is paid by the reward model in eval
mode; validation decodes greedily (eval mode).

Outputs of :func:`train_arl` in ``out_dir``: ``last.pt`` (full ARL state, for resume),
``best.pt`` (ARL state at the best validation), ``speaker_best.pt`` (that speaker in the
TrainSpeaker checkpoint format: ``model.train.load_speaker`` reads it), ``arl_log.parquet``
and ``arl_curve.png``. Resume after a kill reaches bit-for-bit the result of an
uninterrupted run (CPU, same seed): model, value head, reward model, the three optimisers,
RNG states (python, numpy, torch, the loop's Generator), data order, pre-training state and
iteration are saved. Checkpoints of another format version are refused.
"""
from __future__ import annotations

import dataclasses
import hashlib
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import pandas as pd
import torch
import torch.nn as nn
import torch.nn.functional as F

from pipeline.config import Config
from pipeline.errors import InputError

from model.checkpoint import (atomic_parquet, atomic_torch_save, check_checkpoint, load_format,
                              rng_states, seed_all)
from model.config import SpeakerConfig, TrainConfig
from model.data import SpeakerDataset, collate
from model import device as devices
from model.decode import generate, greedy_decode
from model.losses import eval_mode, lm_loss, speaker_loss
from model.reward import (RewardConfig, RewardModel, pairwise_accuracy, trajectory_visual, visual_dim,
                          words_of_samples, words_of_targets)
from model.speaker import Encoded, Speaker
from model.train import (CKPT_FORMAT, checked_val_sets, evaluate, evenly_spaced, load_checkpoint,
                         make_sampler, plot_learning_curve, quick_bleu4, quick_cider, resume_loop,
                         selection_metric)
from model.instruction_vocab import Vocab

ARL_FORMAT = "sas-arl-checkpoint/2"
# A finite "minus infinity" for banned tokens: exp() is exactly 0, and 0 * logp stays 0
# (with -inf the entropy and masked log-probs would produce NaN gradients).
BANNED_LOGIT = -1e9
# Validation metrics a run may select its best checkpoint on (the rewards are not: the
# reward model moves during training, so they are not comparable across iterations).
SELECT_METRICS = ("loss", "tal", "bleu4", "cider")
# The split model selection and the held-out reward accuracy use; the reported split
# (val_unseen) is never looked at for a choice.
SELECTION_SET, REPORTED_SET = "val_seen", "val_unseen"

# ARLConfig fields that may change between a checkpoint and the run resuming it.
ARL_RESUME_SAFE = frozenset({"iterations", "val_every", "ckpt_every", "log_every", "progress_bar",
                             "val_max_paths", "val_max_instructions", "val_reward_paths", "val_batch_size"})


@dataclass(frozen=True)
class ARLConfig(Config):
    """ARL fine-tuning settings. Defaults: a small CPU run; :meth:`paper` the paper's scale."""

    reward: RewardConfig = field(default_factory=RewardConfig)
    iterations: int = 1000            # alternating iterations, after the reward pre-training
    alternate_every: int = 100        # N: switch between policy and reward training every N iterations
    first_phase: str = "reward"       # "reward" | "policy"
    batch_size: int = 8
    # --- reward pre-training: before the first policy phase ---
    reward_pretrain: int = 400        # at most this many reward-only iterations (0: none)
    reward_pretrain_min: int = 50     # and at least this many (or all of reward_pretrain, if fewer)
    reward_pretrain_target: float = 0.75   # stop once the held-out accuracy reaches it
    reward_eval_every: int = 50       # held-out accuracy every N pre-training iterations
    # --- optimisers (AdamW) ---
    policy_lr: float = 1e-4           # the speaker (fine-tuning: below TF's 5e-4)
    value_lr: float = 1e-3            # value head (own optimiser)
    reward_lr: float = 5e-4
    weight_decay: float = 0.01
    reward_weight_decay: float = 0.01
    betas: tuple = (0.9, 0.999)
    grad_clip: float = 5.0            # per optimiser, max global grad norm; 0 disables
    # --- policy objective ---
    pg_weight: float = 1.0
    tf_weight: float = 1.0            # weight of the teacher-forcing objective
    tf_objective: str = "speaker"     # "speaker" (checkpoint's LM+ULS+TAL) | "lm"
    advantage_norm: bool = True       # advantages to mean 0, std 1 over the batch's sampled tokens
    value_hidden: int = 64
    entropy_weight: float = 0.0
    n_samples: int = 1                # free-running samples per trajectory
    sample_max_len: int | None = None  # None: the training set's longest target (words + <EOS>)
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
    val_reward_paths: int | None = 64  # held-out paths of the reward accuracy / rewards (None: all)
    val_batch_size: int = 32
    decode_max_len: int = 80
    best_metric: str = "bleu4"        # as TrainConfig.best_metric, on val_seen
    # validation's BLEU-4 / CIDEr from beam search of this width (1: greedy), so the checkpoint is
    # chosen under the decoding Generate reports with (docs/DECISIONS.md "ARL on R2R")
    val_beam_width: int = 1
    val_length_penalty: float = 1.0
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
        if self.alternate_every < 1 or self.n_samples < 1 or self.batch_size < 1 or self.reward_eval_every < 1:
            raise ValueError("ARLConfig: alternate_every, n_samples, batch_size, reward_eval_every must be >= 1")
        if self.sample_max_len is not None and self.sample_max_len < 1:
            raise ValueError(f"ARLConfig.sample_max_len: expected >= 1 or None, got {self.sample_max_len}")
        if self.iterations < 0 or self.temperature <= 0 or self.reward_pretrain < 0:
            raise ValueError("ARLConfig: iterations and reward_pretrain must be >= 0 and temperature > 0")
        if self.reward_pretrain_min < 0:
            raise ValueError(f"ARLConfig.reward_pretrain_min: expected >= 0, got {self.reward_pretrain_min}")
        if isinstance(self.reward, dict):  # tolerate a dict (JSON) for the nested config
            object.__setattr__(self, "reward", RewardConfig.from_dict(self.reward))

    @classmethod
    def cpu(cls, arch: str = "gru", **overrides) -> "ARLConfig":
        """The ``cpu`` profile, sized for the embedded DAG on 2 cores: 400 alternating iterations
        after at most 600 of reward pre-training, batch 8, the default reward model. The held-out
        reward accuracy is measured on every val_seen path: on 64 pairs a weak reward cannot be told
        from chance (docs/DECISIONS.md "Reward pre-training")."""
        kw = dict(reward=RewardConfig(arch=arch), iterations=400, alternate_every=100, batch_size=8, policy_lr=1e-4,
                  reward_lr=5e-4, tf_weight=1.0, reward_pretrain=600, reward_pretrain_min=50, reward_eval_every=50,
                  val_every=200, val_max_paths=120, val_reward_paths=None)
        return cls(**{**kw, **overrides})

    @classmethod
    def paper(cls, arch: str = "gru", **overrides) -> "ARLConfig":
        """Paper scale: batch 8, alternation every 100 iterations, AdamW, samples up to the
        longest target (R2R: 80 tokens). The paper gives no ARL iteration count, learning
        rates or pre-training; 20k iterations, 2k pre-training iterations at most and the
        defaults' rates are our choice."""
        kw = dict(reward=RewardConfig.paper(arch), iterations=20_000, alternate_every=100, batch_size=8,
                  reward_pretrain=2000, reward_pretrain_min=200, reward_eval_every=200,
                  val_every=1000, ckpt_every=1000, log_every=50)
        kw.update(overrides)
        return cls(**kw)



def phase_of(iteration: int, cfg: ARLConfig) -> str:
    """Which model 0-based alternating ``iteration`` trains: "reward" or "policy"."""
    other = "policy" if cfg.first_phase == "reward" else "reward"
    return cfg.first_phase if (iteration // cfg.alternate_every) % 2 == 0 else other


# ---------------------------------------------------------------------------- sampling
class ValueHead(nn.Module):
    """Learned baseline b_t = MLP(decoder state h_t) -> (B, L). The output layer starts at
    zero, so an untrained head predicts 0 rather than a random offset per state."""

    def __init__(self, hidden: int, value_hidden: int = 64):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(hidden, value_hidden), nn.ReLU(), nn.Linear(value_hidden, 1))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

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
                        greedy: bool = False, need_entropy: bool = False,
                        generator: torch.Generator | None = None) -> Samples:
    """Sample instructions token by token from ``enc`` (grad flows when grad is enabled).

    Uses the model's public ``step``; runs in whatever mode (train/eval) the model is in.
    Stops early once every row has produced <EOS>. ``generator``: the multinomial draws'
    RNG (default: torch's global one).
    """
    cfg = model.cfg
    first = torch.full((enc.ctx.shape[0],), cfg.bos_id, dtype=torch.long, device=enc.ctx.device)
    u = model.unroll(enc, enc.state, first, max_len, sample=not greedy, temperature=temperature,
                     banned_logit=BANNED_LOGIT, generator=generator, hidden=True, entropy=need_entropy)
    return Samples(u.tokens.masked_fill(~u.alive, cfg.pad_id), u.alive, u.logp, u.hidden, u.entropy)


def untagged(enc: Encoded) -> Encoded:
    """``enc`` without the synthetic-data tag: samples are drawn as generation decodes."""
    return enc if enc.tag is None else dataclasses.replace(enc, tag=None)


def human_rows(batch: dict) -> torch.Tensor:
    """(B,) bool: items whose instruction a person wrote (not path mixing)."""
    syn = batch.get("synthetic")
    n = batch["targets"].shape[0]
    return torch.ones(n, dtype=torch.bool, device=batch["targets"].device) if syn is None else ~syn.bool()


def human_words(batch: dict, cfg: SpeakerConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Reward-model words of the batch's reference instructions (<UNK> dropped)."""
    return words_of_targets(batch["targets"], cfg.pad_id, cfg.eos_id, cfg.unk_id)


def reinforce_loss(samples: Samples, reward: torch.Tensor, values: torch.Tensor, normalise: bool = True,
                   eps: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """REINFORCE with a per-token baseline -> (policy loss, baseline MSE, stats).

    reward (B,) is a constant (no grad); values (B,L) from the value head. The advantage
    ``R - b_t`` (baseline detached) is normalised to mean 0 and std 1 over the batch's valid
    tokens when ``normalise``. Both losses are means over the valid tokens of the batch.
    """
    m = samples.valid.to(samples.logp.dtype)
    n = m.sum().clamp(min=1.0)
    r = reward.detach().to(samples.logp.dtype).unsqueeze(1)
    adv = (r - values.detach()) * m
    mean = adv.sum() / n
    std = (((adv - mean) ** 2 * m).sum() / n).sqrt()
    stats = {"advantage": float(mean), "advantage_abs": float(adv.abs().sum() / n), "advantage_std": float(std)}
    if normalise:
        adv = (adv - mean) / (std + eps) * m
    pg = -(adv * samples.logp * m).sum() / n
    vl = ((values - r) ** 2 * m).sum() / n
    return pg, vl, stats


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


def policy_terms(model: Speaker, value_head: ValueHead, batch: dict, reward_fn: RewardFn, cfg: ARLConfig,
                 tf_cfg: TrainConfig | None = None, rng: np.random.Generator | None = None, iteration: int = 0,
                 max_len: int | None = None) -> tuple[dict[str, torch.Tensor], dict]:
    """The weighted terms of the policy objective of one batch -> ({"pg", "tf", "value"}, stats).

    "pg" is ``pg_weight * L_pg - entropy_weight * H`` (the speaker's adversarial part), "tf"
    ``tf_weight * L_TF`` (absent when the weight is 0), "value" the baseline MSE (only the
    value head's parameters). ``max_len``: the sample length limit (default
    ``cfg.sample_max_len``, else the batch's longest target)."""
    enc = model.encode(batch)
    B = enc.ctx.shape[0]
    L = max_len or cfg.sample_max_len or int(batch["targets"].shape[1])
    idx = torch.arange(B, device=enc.ctx.device).repeat_interleave(cfg.n_samples)
    encs = untagged(enc if cfg.n_samples == 1 else enc.index_select(idx))
    s = sample_instructions(model, encs, L, cfg.temperature, need_entropy=cfg.entropy_weight > 0)
    words, lengths = words_of_samples(s.tokens, s.valid, model.cfg.pad_id, model.cfg.eos_id)
    r = reward_fn(words, lengths, idx).detach()
    values = value_head(s.hidden.detach())
    pg, vl, st = reinforce_loss(s, r, values, cfg.advantage_norm)
    terms = {"pg": cfg.pg_weight * pg, "value": vl}
    stats = {"policy_loss": pg.item(), "baseline_loss": vl.item(), "reward_sampled": float(r.mean()),
             "sample_len": float(lengths.float().mean()), **st}
    if s.entropy is not None:
        m = s.valid.to(s.entropy.dtype)
        ent = (s.entropy * m).sum() / m.sum().clamp(min=1.0)
        terms["pg"] = terms["pg"] - cfg.entropy_weight * ent
        stats["entropy"] = ent.item()
    if cfg.tf_weight > 0:
        if tf_cfg is None and cfg.tf_objective == "speaker":
            raise ValueError("policy_step: tf_objective='speaker' needs the speaker's TrainConfig (tf_cfg)")
        tf, tst = _tf_objective(model, batch, enc, cfg, tf_cfg, rng if rng is not None else
                                np.random.default_rng(iteration), iteration)
        terms["tf"] = cfg.tf_weight * tf
        stats["tf_loss"] = tf.item()
        stats.update(tst)
    return terms, stats


def policy_step(model: Speaker, value_head: ValueHead, batch: dict, reward_fn: RewardFn, cfg: ARLConfig,
                tf_cfg: TrainConfig | None = None, rng: np.random.Generator | None = None, iteration: int = 0,
                max_len: int | None = None) -> tuple[torch.Tensor, dict]:
    """The policy objective of one batch -> (sum of :func:`policy_terms`, stats). No optimiser step."""
    terms, stats = policy_terms(model, value_head, batch, reward_fn, cfg, tf_cfg, rng, iteration, max_len)
    return sum(terms.values()), stats


def reward_model_loss(z_h: torch.Tensor, z_s: torch.Tensor, reward_model: RewardModel, cfg: ARLConfig,
                      z_m: torch.Tensor | None = None, z_x: torch.Tensor | None = None) -> torch.Tensor:
    """Reward-model loss from logits of human (B,), their sampled (B*n,) and optional
    mismatched (M,) pairs; human scores are repeated per sample for the paired hinge.
    ``z_x``: logits of further samples without a human partner (path-mixing items), negatives
    of the unpaired losses (boltzmann, bce); the hinge has no pair for them."""
    act = (torch.sigmoid if reward_model.cfg.activation == "sigmoid" else (lambda z: z))
    n = z_s.shape[0] // max(z_h.shape[0], 1)
    zneg = z_s if z_x is None or not z_x.numel() else torch.cat([z_s, z_x])
    mean = (lambda t: t.mean() if t.numel() else t.sum())  # an empty side adds nothing
    if cfg.reward_loss == "boltzmann":
        loss = -mean(act(z_h)) + mean(act(zneg))
        neg = (lambda z: act(z).mean())
    elif cfg.reward_loss == "hinge":
        loss = mean(F.relu(cfg.reward_margin - act(z_h).repeat_interleave(n) + act(z_s)))
        neg = None
    else:
        loss = (mean(F.binary_cross_entropy_with_logits(z_h, torch.ones_like(z_h), reduction="none"))
                + mean(F.binary_cross_entropy_with_logits(zneg, torch.zeros_like(zneg), reduction="none")))
        neg = (lambda z: F.binary_cross_entropy_with_logits(z, torch.zeros_like(z)))
    if z_m is not None and z_m.numel() and cfg.mismatch_weight > 0:
        if neg is None:  # hinge against the mean human score of the batch
            m = F.relu(cfg.reward_margin - act(z_h).mean() + act(z_m)).mean()
        else:
            m = neg(z_m)
        loss = loss + cfg.mismatch_weight * m
    if cfg.reward_logit_l2 > 0:
        zs = torch.cat([z_h, zneg] + ([z_m] if z_m is not None else []))
        loss = loss + cfg.reward_logit_l2 * (zs ** 2).mean()
    return loss


def reward_step(model: Speaker, reward_model: RewardModel, batch: dict, cfg: ARLConfig,
                value_head: ValueHead | None = None, max_len: int | None = None) -> tuple[torch.Tensor, dict]:
    """The reward-model objective of one batch (samples drawn without grad) -> (loss, stats).

    Positives are the human (non path-mixing) instructions, <UNK> dropped; negatives the
    policy's samples of every item. With ``value_head`` the loss also holds the value head's
    MSE to the samples' rewards (reward model in eval mode, before this step's update):
    disjoint parameters, so one backward serves both optimisers."""
    pad, eos = model.cfg.pad_id, model.cfg.eos_id
    L = max_len or cfg.sample_max_len or int(batch["targets"].shape[1])
    with torch.no_grad():
        enc = model.encode(batch)
        B, dev = enc.ctx.shape[0], enc.ctx.device
        idx = torch.arange(B, device=dev).repeat_interleave(cfg.n_samples)
        s = sample_instructions(model, untagged(enc if cfg.n_samples == 1 else enc.index_select(idx)), L,
                                cfg.temperature)
    ws, ls = words_of_samples(s.tokens, s.valid, pad, eos)
    human = human_rows(batch).to(dev)
    wh, lh = human_words(batch, model.cfg)
    vis = trajectory_visual(batch)
    paired = human[idx]                               # samples whose path has a human text here
    z_h = reward_model.logits(wh[human], lh[human], vis[human])
    z_all = reward_model.logits(ws, ls, vis[idx])
    z_s, z_x = z_all[paired], z_all[~paired]
    z_m = None
    if cfg.mismatch_weight > 0 and int(human.sum()) > 1:
        hidx = human.nonzero().squeeze(1)
        other = torch.roll(hidx, 1)
        pid = list(batch["path_id"])
        keep = torch.tensor([pid[int(i)] != pid[int(j)] for i, j in zip(hidx, other)], device=dev)
        if bool(keep.any()):
            z_m = reward_model.logits(wh[hidx][keep], lh[hidx][keep], vis[other][keep])
    loss = reward_model_loss(z_h, z_s, reward_model, cfg, z_m, z_x)
    act = torch.sigmoid if reward_model.cfg.activation == "sigmoid" else (lambda z: z)
    with torch.no_grad():
        r_h, r_s = act(z_h), act(z_all)
        stats = {"reward_loss": loss.item(), "reward_human": float(r_h.mean()) if r_h.numel() else float("nan"),
                 "reward_sampled": float(r_s.mean()), "sample_len": float(ls.float().mean()),
                 "reward_acc": (pairwise_accuracy(r_h.repeat_interleave(cfg.n_samples), act(z_s))
                                if z_h.numel() else float("nan"))}
        if z_m is not None:
            stats["reward_mismatched"] = float(act(z_m).mean())
    if value_head is not None:
        with torch.no_grad(), eval_mode(reward_model):
            target = reward_model(ws, ls, vis[idx])
        _, vl, _ = reinforce_loss(s, target, value_head(s.hidden.detach()), normalise=False)
        loss = loss + vl
        stats["baseline_loss"] = vl.item()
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
    return load_format(path, ARL_FORMAT, "an ARL checkpoint")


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
def _pad(rows: Sequence[Sequence[int]], pad: int = 0, device: torch.device | None = None
         ) -> tuple[torch.Tensor, torch.Tensor]:
    L = max([len(r) for r in rows] + [1])
    out = torch.full((len(rows), L), pad, dtype=torch.long)
    for i, r in enumerate(rows):
        out[i, : len(r)] = torch.as_tensor(list(r), dtype=torch.long)
    return out.to(device), torch.tensor([len(r) for r in rows], dtype=torch.long, device=device)


@torch.no_grad()
def evaluate_rewards(model: Speaker, reward_model: RewardModel, ds: SpeakerDataset, max_paths: int | None,
                     batch_size: int = 32, max_len: int = 80, temperature: float = 1.0, seed: int = 0,
                     greedy: bool = True) -> dict[str, float]:
    """Held-out reward figures, one pair per path (the path's first instruction):

    ``reward_acc`` the share of paths whose human instruction (<UNK> dropped) scores above a
    policy sample of the same path (multinomial at ``temperature``, eval mode, drawn from a
    Generator seeded with ``seed``, so the figure does not touch the training RNG streams);
    ``reward_human`` / ``reward_sampled`` their mean rewards; with ``greedy`` also
    ``reward_greedy`` and ``reward_acc_greedy`` against the greedy decoding."""
    idx = ds.first_item_per_path()
    idx = idx[evenly_spaced(len(idx), max_paths)]
    if not len(idx):
        return {}
    dev = devices.of(model)
    gen = torch.Generator(device=dev).manual_seed(int(seed))
    cfg = model.cfg
    r_h, r_s, r_g = [], [], []
    with eval_mode(model), eval_mode(reward_model):
        for s in range(0, len(idx), batch_size):
            b = devices.to_device(collate([ds[int(i)] for i in idx[s:s + batch_size]]), dev)
            vis = trajectory_visual(b)
            wh, lh = human_words(b, cfg)
            r_h.append(reward_model(wh, lh, vis))
            enc = model.encode(b)
            smp = sample_instructions(model, untagged(enc), max_len, temperature, generator=gen)
            r_s.append(reward_model(*words_of_samples(smp.tokens, smp.valid, cfg.pad_id, cfg.eos_id), vis))
            if greedy:
                ids, _ = greedy_decode(model, b, max_len, enc=untagged(enc))
                r_g.append(reward_model(*_pad(ids, cfg.pad_id, dev), vis))
    h, sm = torch.cat(r_h), torch.cat(r_s)
    out = {"reward_acc": pairwise_accuracy(h, sm), "reward_human": float(h.mean()), "reward_sampled": float(sm.mean())}
    if greedy:
        g = torch.cat(r_g)
        out.update(reward_greedy=float(g.mean()), reward_acc_greedy=pairwise_accuracy(h, g))
    return out


# ---------------------------------------------------------------------------- plot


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


def selection_set(sets: Sequence[str]) -> str | None:
    """The val set ARL chooses on: val_seen when present, else the first that is not the
    reported val_unseen (None: no such set)."""
    if SELECTION_SET in sets:
        return SELECTION_SET
    return next((s for s in sets if s != REPORTED_SET), None)


def _arl_selection(cfg: ARLConfig, sets: Mapping) -> tuple[str | None, bool]:
    names = list(sets)
    if cfg.best_metric.startswith(f"{REPORTED_SET}_"):
        raise ValueError(f"ARLConfig.best_metric: model selection is on {SELECTION_SET}, never on the reported "
                         f"{REPORTED_SET}; got {cfg.best_metric!r}")
    sel = selection_set(names)
    if sel is None:
        if names:
            raise ValueError(f"ARL: no val set to select on besides {REPORTED_SET} (val sets {names}); "
                             f"give {SELECTION_SET}")
        return None, False
    metric = cfg.best_metric if any(cfg.best_metric.startswith(f"{s}_") for s in names) else f"{sel}_{cfg.best_metric}"
    return selection_metric(metric, sets, SELECT_METRICS, "ARLConfig")


def _grad_norm(grads) -> float:
    sq = [g.detach().float().pow(2).sum() for g in grads if g is not None]
    return float(torch.stack(sq).sum().sqrt()) if sq else 0.0


def train_arl(cfg: ARLConfig, speaker_checkpoint: str | Path, train_ds: SpeakerDataset,
              val_ds: SpeakerDataset | Mapping[str, SpeakerDataset] | Sequence[SpeakerDataset] | None,
              out_dir: str | Path, progress: Callable[[int, int, dict], None] | None = None,
              device: str = "cpu", amp: bool = False) -> dict:
    """ARL fine-tuning from a TrainSpeaker checkpoint (or resume from ``out_dir/last.pt``), on
    ``device`` (``amp``: bfloat16 autocast of the forward passes on CUDA; ``model.device``).

    ``progress(iteration, total, record)`` is called after every iteration (``total`` counts
    the pre-training budget until the pre-training ends). Returns a dict: ``model`` (Speaker
    after the last iteration), ``reward_model``, ``value_head``, ``vocab``, ``model_cfg``,
    ``config``, ``log`` (DataFrame: iteration, phase ("init" | "pretrain" | "reward" |
    "policy"), reward_human, reward_sampled, reward_loss, reward_acc, heldout_reward_acc,
    policy_loss, baseline_loss, tf_loss, lm, tal, uls, grad_norm_pg, grad_norm_tf,
    grad_ratio, sample_len, advantage, advantage_std, grad_norm, sec_per_it and
    ``<val>_{loss,tal,bleu4,cider}``, ``<selection set>_reward_{acc,human,sampled,greedy,acc_greedy}``),
    ``best_metric``, ``best_value``, ``best_iteration``, ``pretrain`` ({iterations, done,
    heldout_reward_acc, chance_interval}), ``last_checkpoint``, ``best_checkpoint``,
    ``speaker_checkpoint`` (speaker format), ``log_path``, ``plot``, ``resumed_from``,
    ``glove_hits``, ``sample_max_len``.

    Log rows: one per ``log_every`` iterations, at every validation and every held-out
    accuracy check; iteration 0 (phase "init") holds the validation of the initial speaker
    when ``val_at_start``. In policy rows the rewards come from the reward model in eval mode
    (what the policy is paid); in reward rows from the model being trained (train mode).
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
    sets = checked_val_sets(val_ds, train_ds)
    metric, minimise = _arl_selection(cfg, sets)
    held_name = selection_set(list(sets))
    held = sets.get(held_name) if held_name else None
    # samples may be as long as the longest human text (words + <EOS>): a shorter cap is a tell
    max_len = cfg.sample_max_len or int(train_ds.items["n_tokens"].max())
    seed_all(cfg.seed)
    dev = devices.resolve(device)
    model = Speaker(model_cfg)
    model.load_state_dict(init["model"])
    init_fp = state_fingerprint(init["model"])
    init_info = {"path": str(init_path), "iteration": int(init["iteration"]), "fingerprint": init_fp}
    del init
    value_head = ValueHead(model_cfg.hidden, cfg.value_hidden)
    last_path, best_path = out_dir / "last.pt", out_dir / "best.pt"
    spk_path, log_path, plot_path = out_dir / "speaker_best.pt", out_dir / "arl_log.parquet", out_dir / "arl_curve.png"
    ckpt = None
    if last_path.exists():
        ckpt = load_arl_checkpoint(last_path)
        check_arl_checkpoint(ckpt, last_path, vocab, model_cfg, cfg, len(train_ds), init_fp)
        reward_model = RewardModel.from_spec(cfg.reward, ckpt["reward_spec"])
        glove_hits = ckpt.get("glove_hits")
    else:
        reward_model, info = RewardModel.build(cfg.reward, vocab, visual_dim(model_cfg.view_dim, model_cfg.action_dim),
                                               seed=cfg.seed)
        glove_hits = info["glove_hits"]
    # on the device before the optimisers exist (their state follows the parameters)
    model, value_head, reward_model = model.to(dev), value_head.to(dev), reward_model.to(dev)
    opt_policy = _adamw(list(model.parameters()), cfg.policy_lr, cfg.betas, cfg.weight_decay)
    opt_value = _adamw(list(value_head.parameters()), cfg.value_lr, cfg.betas, 0.0)
    reward_params = [p for p in reward_model.parameters() if p.requires_grad]
    opt_reward = _adamw(reward_params, cfg.reward_lr, cfg.betas, cfg.reward_weight_decay)
    # the TF stage's data mix: path-mixing items at its pm_share of every batch
    sampler = make_sampler(train_ds, tf_train_cfg.replace(seed=cfg.seed))
    train_rng = np.random.default_rng([cfg.seed, 2])
    log: list[dict] = []
    best: dict = {"value": None, "iteration": None}
    pre = {"iterations": 0, "done": cfg.reward_pretrain == 0, "heldout_reward_acc": None}
    start = 0
    if ckpt is not None:
        log, best, start = resume_loop(ckpt, last_path, {
            "model": model, "value_head": value_head, "reward_model": reward_model, "opt_policy": opt_policy,
            "opt_value": opt_value, "opt_reward": opt_reward}, sampler, train_rng, metric, sets)
        pre = dict(ckpt["pretrain"])
        best.pop("metric", None)
        ckpt = None

    def total() -> int:
        return (pre["iterations"] if pre["done"] else cfg.reward_pretrain) + cfg.iterations

    def snapshot(it: int) -> dict:
        return {"format": ARL_FORMAT, "iteration": it, "model": model.state_dict(),
                "value_head": value_head.state_dict(), "reward_model": reward_model.state_dict(),
                "reward_spec": dict(reward_model.spec), "opt_policy": opt_policy.state_dict(),
                "opt_value": opt_value.state_dict(), "opt_reward": opt_reward.state_dict(),
                "rng": rng_states(train_rng), "data_order": sampler.state_dict(), "vocab": vocab.to_json(),
                "model_config": model_cfg.to_dict(), "train_config": tf_train_cfg.to_dict(),
                "arl_config": cfg.to_dict(), "init": dict(init_info), "glove_hits": glove_hits, "log": log,
                "best": dict(best, metric=metric), "pretrain": dict(pre)}

    def speaker_snapshot(it: int) -> dict:
        # TrainSpeaker format, so Generate / load_speaker take the ARL speaker as any other.
        return {"format": CKPT_FORMAT, "iteration": it, "model": model.state_dict(), "vocab": vocab.to_json(),
                "model_config": model_cfg.to_dict(), "train_config": tf_train_cfg.to_dict(),
                "data_order": sampler.state_dict(), "log": [], "best": dict(best, metric=metric),
                "source": "arl", "arl_config": cfg.to_dict(), "init": dict(init_info)}

    def heldout(rec: dict, greedy: bool) -> None:
        if held is None or cfg.val_reward_paths == 0:
            return
        r = evaluate_rewards(model, reward_model, held, cfg.val_reward_paths, cfg.val_batch_size, max_len,
                             cfg.temperature, cfg.seed, greedy=greedy)
        rec.update({f"{held_name}_{k}": v for k, v in r.items()})
        if "reward_acc" in r:
            rec["heldout_reward_acc"] = r["reward_acc"]

    def validate(rec: dict) -> None:
        for name, d in sets.items():
            r = evaluate(model, d, tf_val_cfg, amp)
            if cfg.val_beam_width > 1:
                r = {**r, "greedy_bleu4": r["bleu4"], "greedy_cider": r["cider"], **beam_scores(d)}
            rec.update({f"{name}_{k}": v for k, v in r.items()})
        heldout(rec, greedy=True)

    def beam_scores(d: SpeakerDataset) -> dict[str, float]:
        idx = d.first_item_per_path()
        idx = idx[evenly_spaced(len(idx), cfg.val_max_paths)]  # the same paths as evaluate()'s cap
        gen = generate(model, d, vocab, "beam", cfg.val_batch_size, cfg.decode_max_len, cfg.val_beam_width,
                       cfg.val_length_penalty, indices=idx, amp=amp)
        refs = d.references()
        hyps, rs = [t.split() for t in gen.text], [refs[p] for p in gen.path_id]
        return {"bleu4": quick_bleu4(hyps, rs), "cider": quick_cider(hyps, rs)}

    def consider_best(rec: dict, it: int) -> None:
        nonlocal best
        value = rec[metric]
        if best["value"] is None or (value < best["value"] if minimise else value > best["value"]):
            best = {"value": value, "iteration": it}
            atomic_torch_save(snapshot(it), best_path)
            atomic_torch_save(speaker_snapshot(it), spk_path)

    def write_outputs(it: int) -> None:
        atomic_torch_save(snapshot(it), last_path)
        df = pd.DataFrame(log)
        atomic_parquet(df, log_path)
        plot_learning_curve(df, plot_path, f"ARL ({cfg.reward.arch} reward), {model_cfg.arch} speaker")

    if start == 0 and sets and cfg.val_at_start and not log:
        rec = {"iteration": 0, "phase": "init"}
        validate(rec)
        log.append(rec)
        consider_best(rec, 0)

    policy_params = list(model.parameters())
    bar = tqdm(total=total(), initial=start, disable=not cfg.progress_bar, desc=f"ARL {cfg.reward.arch}")
    it = start
    try:
        while it < total():
            t0 = time.perf_counter()
            batch = devices.to_device(collate([train_ds[int(i)] for i in sampler.next(cfg.batch_size)]), dev)
            phase = "pretrain" if not pre["done"] else phase_of(it - pre["iterations"], cfg)
            model.train()
            value_head.train()
            opt_policy.zero_grad(set_to_none=True)
            opt_value.zero_grad(set_to_none=True)
            opt_reward.zero_grad(set_to_none=True)
            if phase == "policy":
                with devices.autocast(dev, amp):
                    terms, stats = policy_terms(model, value_head, batch, model_reward_fn(reward_model, batch), cfg,
                                                tf_train_cfg, train_rng, it, max_len)
                with torch.no_grad(), eval_mode(reward_model):
                    h = human_rows(batch)
                    if bool(h.any()):
                        wh, lh = human_words(batch, model_cfg)
                        stats["reward_human"] = float(reward_model(wh[h], lh[h], trajectory_visual(batch)[h]).mean())
                # the PG and TF gradients apart, to log their norms, then summed
                tf = terms.get("tf")
                g_pg = torch.autograd.grad(terms["pg"], policy_params, retain_graph=tf is not None, allow_unused=True)
                if tf is not None:
                    tf.backward()
                stats["grad_norm_pg"] = _grad_norm(g_pg)
                if tf is not None:
                    stats["grad_norm_tf"] = _grad_norm([p.grad for p in policy_params])
                    stats["grad_ratio"] = stats["grad_norm_pg"] / max(stats["grad_norm_tf"], 1e-12)
                for p, g in zip(policy_params, g_pg):
                    if g is not None:
                        p.grad = g if p.grad is None else p.grad + g
                terms["value"].backward()
                opts = [(opt_policy, policy_params), (opt_value, list(value_head.parameters()))]
            else:
                reward_model.train()
                with devices.autocast(dev, amp):
                    loss, stats = reward_step(model, reward_model, batch, cfg, value_head, max_len)
                loss.backward()
                opts = [(opt_reward, reward_params), (opt_value, list(value_head.parameters()))]
            for opt, params in opts:
                if cfg.grad_clip > 0:
                    n = float(torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip))
                    if opt is not opt_value:
                        stats["grad_norm"] = n
                opt.step()
            it += 1
            rec = {"iteration": it, "phase": phase, **stats, "sec_per_it": time.perf_counter() - t0}
            checked = False
            if phase == "pretrain":
                pre["iterations"] += 1
                n_pre = pre["iterations"]
                if n_pre % cfg.reward_eval_every == 0 or n_pre == cfg.reward_pretrain:
                    heldout(rec, greedy=False)
                    checked = True
                    acc = rec.get("heldout_reward_acc")
                    pre["heldout_reward_acc"] = acc
                    reached = acc is not None and acc >= cfg.reward_pretrain_target
                    if n_pre >= cfg.reward_pretrain or (reached and n_pre >= cfg.reward_pretrain_min):
                        pre["done"] = True
                        bar.total = total()
                        bar.refresh()
            validated = bool(sets) and pre["done"] and phase != "pretrain" and (
                it % cfg.val_every == 0 or it == total())
            if validated:
                validate(rec)
            if validated or checked or it % cfg.log_every == 0 or it == 1 or it == total():
                log.append(rec)
            if validated:
                consider_best(rec, it)
            if it % cfg.ckpt_every == 0 or it == total():
                write_outputs(it)
            bar.update(1)
            bar.set_postfix(phase=phase[0], r_h=f"{stats.get('reward_human', float('nan')):.2f}",
                            r_s=f"{stats['reward_sampled']:.2f}")
            if progress is not None:
                progress(it, total(), rec)
    finally:
        bar.close()
    # start == it: resumed at the end, so the log and plot on disk may predate the last
    # checkpoint (a kill between saving last.pt and writing them): write them from the full log
    if start == it or not last_path.exists() or not log_path.exists() or not plot_path.exists():
        write_outputs(it)
    if not sets and (not best_path.exists() or start < it):  # no val set: best = final
        best = {"value": None, "iteration": it}
        atomic_torch_save(snapshot(it), best_path)
        atomic_torch_save(speaker_snapshot(it), spk_path)
    model.eval()
    reward_model.eval()
    n = len(held.first_item_per_path()) if held is not None else 0
    n = min(n, cfg.val_reward_paths) if cfg.val_reward_paths else n
    chance = (0.5 - 1.96 * 0.5 / np.sqrt(n), 0.5 + 1.96 * 0.5 / np.sqrt(n)) if n else None
    return {"model": model, "reward_model": reward_model, "value_head": value_head, "vocab": vocab,
            "model_cfg": model_cfg, "config": cfg, "log": pd.DataFrame(log), "best_metric": metric,
            "best_value": best["value"], "best_iteration": best["iteration"],
            "pretrain": {**pre, "heldout_paths": n, "chance_interval": chance}, "last_checkpoint": last_path,
            "best_checkpoint": best_path, "speaker_checkpoint": spk_path, "log_path": log_path,
            "plot": plot_path, "resumed_from": start, "glove_hits": glove_hits, "sample_max_len": max_len}

"""Training objectives of the speaker (paper section 5.2).

    total = lambda_LM * L_LM + lambda_ULS * L_ULS + lambda_TAL * L_TAL     (default 2 : 1 : 1)

* ``L_LM``  token-level negative log-likelihood of the ground truth (mean over tokens).
* ``L_ULS`` sequence-level unlikelihood (Welleck et al. 2020): from a ground-truth prefix of
  k words (k ~ U[1, min(uls_prefix_max, shortest instruction)], one k per batch) the current
  model (eval mode, no grad) decodes a greedy continuation of ``uls_len`` tokens (stopping
  early once every row has emitted <EOS>); a continuation token is a negative candidate
  when it completes an n-gram (n = 4) that already occurred earlier in the continuation;
  the loss is -log(1 - p(candidate)) with p from a teacher-forced pass over the
  continuation in training mode (dropout on, with grad), summed over candidates and
  divided by the number of continuation tokens, as in the authors' reference code (which
  differs in marking all n tokens of a repeat and in decoding with grad in one pass; the
  two-pass form is cheaper here on CPU). The grad pass stops at the batch's last
  candidate and is skipped when there is none: exact, and cheap once repeats are rare.
* ``L_TAL`` binary cross-entropy between the decoder's attention over trajectory steps A_D
  (B,L,T) and the gold token -> viewpoint-span alignment A_GT, over tokens that have an
  alignment and real steps.

Teacher forcing by default; ``forcing="student"`` feeds the model's own previous token
(sampled or argmax) for L_LM / L_TAL with the probability :func:`student_share` (scheduled
sampling: a ramp to ``TrainConfig.student_share_max``), else the reference token; the targets are
the reference tokens at every position (:func:`student_forced`).
"""
from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import torch
import torch.nn.functional as F

from model.config import SpeakerConfig, TrainConfig
from model.speaker import NEG_INF, Encoded, Speaker
from model.instruction_vocab import EOS, PAD


def lm_loss(logits: torch.Tensor, targets: torch.Tensor, pad_id: int = PAD) -> torch.Tensor:
    """Mean token NLL; logits (B,L,V), targets (B,L) with ``pad_id`` ignored."""
    return F.cross_entropy(logits.flatten(0, 1), targets.flatten(), ignore_index=pad_id)


def tal_loss(attn: torch.Tensor, tal: torch.Tensor, tal_mask: torch.Tensor, step_mask: torch.Tensor,
             eps: float = 1e-6) -> torch.Tensor:
    """BCE(A_D, A_GT) over aligned tokens x real steps. attn/tal (B,L,T), masks (B,L), (B,T)."""
    cell = (tal_mask.unsqueeze(-1) & step_mask.unsqueeze(1)).to(attn.dtype)
    n = cell.sum()
    if n == 0:
        return attn.sum() * 0.0
    a = attn.clamp(eps, 1.0 - eps)
    bce = -(tal * torch.log(a) + (1.0 - tal) * torch.log1p(-a))
    return (bce * cell).sum() / n


def repeated_ngram_mask(seq: torch.Tensor, valid: torch.Tensor, n: int = 4) -> torch.Tensor:
    """(B,S) bool: token t completes an n-gram (tokens t-n+1..t, all valid) seen ending earlier."""
    B, S = seq.shape
    out = torch.zeros(B, S, dtype=torch.bool, device=seq.device)
    if S < n:
        return out
    grams = seq.unfold(1, n, 1)                                   # (B, S-n+1, n): gram ending at t = i+n-1
    ok = valid.unfold(1, n, 1).all(-1)                            # (B, S-n+1)
    same = (grams.unsqueeze(2) == grams.unsqueeze(1)).all(-1)     # (B, G, G): gram i == gram j
    earlier = torch.ones(same.shape[1], same.shape[1], dtype=torch.bool, device=seq.device).tril(-1)
    rep = (same & earlier & ok.unsqueeze(1) & ok.unsqueeze(2)).any(-1)
    out[:, n - 1:] = rep
    return out


@contextmanager
def eval_mode(model: torch.nn.Module):
    was = model.training
    model.train(False)
    try:
        yield
    finally:
        model.train(was)


@contextmanager
def single_thread():
    """Run a latency-bound loop of small ops on one thread. Two OpenMP threads gain little on
    batch-8 matrix-vector steps, and on a shared CPU every op's fork/join waits for the
    other thread's time slice: measured here, 32 greedy steps took 0.07 s on one thread and
    0.6-1.9 s on two while other jobs ran."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


@torch.no_grad()
def greedy_continuation(model: Speaker, enc: Encoded, first: torch.Tensor, state, length: int) -> torch.Tensor:
    """Greedy tokens (B, <= length) after feeding ``first`` (B,) from ``state``, eval mode, no grad;
    stops once every row has produced <EOS> (later tokens of a finished row do not count)."""
    with eval_mode(model), single_thread():
        return model.unroll(enc.detach(), (state[0].detach(), state[1].detach()), first, length).tokens


def uls_candidates(cont: torch.Tensor, n: int = 4, eos_id: int = EOS) -> tuple[torch.Tensor, torch.Tensor]:
    """Negative candidates of a continuation (B,N) -> (candidate mask, valid mask), both (B,N):
    valid = up to and including the first <EOS>; candidate = a valid non-<EOS> token that
    completes an n-gram seen earlier in the continuation."""
    is_eos = cont == eos_id
    valid = (is_eos.cumsum(1) - is_eos.long()) == 0
    return repeated_ngram_mask(cont, valid & ~is_eos, n), valid


def unlikelihood(logits: torch.Tensor, cont: torch.Tensor, cand: torch.Tensor, n_tokens: int) -> torch.Tensor:
    """-sum_candidates log(1 - p(c)) / n_tokens; logits (B,N',V) predict cont[:, :N']."""
    N = logits.shape[1]
    logp = torch.log_softmax(logits, -1).gather(-1, cont[:, :N].unsqueeze(-1)).squeeze(-1)
    one_minus = (1.0 - logp.exp()).clamp(min=1e-5)
    return -(torch.log(one_minus) * cand[:, :N]).sum() / max(n_tokens, 1)


def uls_loss(model: Speaker, enc: Encoded, tokens_in: torch.Tensor, state_k, k: int, n: int = 4,
             cont_len: int = 32) -> tuple[torch.Tensor, dict]:
    """Sequence-level unlikelihood from the decoder state after [<BOS>, w_1..w_{k-1}].

    ``state_k``: decoder (h, c) after those k inputs (with grad); ``tokens_in[:, k]`` is w_k,
    the last prefix word. The grad pass stops at the last candidate of the batch (later
    positions add nothing to the loss) and is skipped when there is none.
    """
    cont = greedy_continuation(model, enc, tokens_in[:, k], state_k, cont_len)
    cand, valid = uls_candidates(cont, n, model.cfg.eos_id)
    n_tok, n_cand = int(valid.sum()), int(cand.sum())
    stats = {"uls_candidates": n_cand / cont.shape[0], "uls_rep_rate": n_cand / max(n_tok, 1)}
    if n_cand == 0:
        return torch.zeros((), device=cont.device), stats
    last = int(cand.any(0).nonzero().max()) + 1
    inp = torch.cat([tokens_in[:, k:k + 1], cont[:, :last - 1]], 1)    # [w_k, c_1..] -> c_1..c_last
    logits, _, _ = model.decode(inp, enc, state_k)
    return unlikelihood(logits, cont, cand, n_tok), stats


def student_forced(model: Speaker, enc: Encoded, tokens_in: torch.Tensor, mode: str = "sample", share: float = 1.0,
                   generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """Decode over the positions of ``tokens_in`` (B,L) feeding the model's own previous token
    (sampled or argmax, <PAD>/<UNK>/<BOS> banned) -> logits (B,L,V), attention (B,L,T), stats.

    ``share``: the probability, per row and position, that the input is the model's token
    rather than the reference one (scheduled sampling, Bengio et al. 2015): 1 is student
    forcing, 0 gives teacher forcing's logits. The targets stay the reference tokens at every
    position, so once a row's inputs leave the reference its later targets no longer follow
    from its prefix. Stats: ``sf_agree`` the share of the real inputs after <BOS> that equal
    the reference token, ``sf_prefix`` the mean share of a row's inputs before its first
    disagreement."""
    cfg = model.cfg
    B, L = tokens_in.shape
    banned = model.banned_ids(tokens_in.device)
    tok, state = tokens_in[:, 0], enc.state
    logits_all, attn_all, fed = [], [], [tok]
    for t in range(L):
        logits, attn, state = model.step(tok, enc, state)
        logits_all.append(logits)
        attn_all.append(attn)
        if t + 1 == L:
            break
        with torch.no_grad():
            masked = logits.detach().index_fill(-1, banned, NEG_INF)
            if mode == "sample":
                own = torch.multinomial(torch.softmax(masked, -1), 1, generator=generator).squeeze(1)
            else:
                own = masked.argmax(-1)
            if share >= 1.0:
                tok = own
            elif share <= 0.0:
                tok = tokens_in[:, t + 1]
            else:
                use = torch.rand(B, generator=generator, device=tokens_in.device) < share
                tok = torch.where(use, own, tokens_in[:, t + 1])
        fed.append(tok)
    with torch.no_grad():
        real = tokens_in[:, 1:] != PAD
        same = (torch.stack(fed, 1)[:, 1:] == tokens_in[:, 1:]) & real
        n = real.sum().clamp(min=1)
        prefix = (same | ~real).long().cumprod(1).logical_and(real).sum(1).float() / real.sum(1).clamp(min=1)
        stats = {"sf_agree": float(same.sum() / n), "sf_prefix": float(prefix.mean())}
    return torch.stack(logits_all, 1), torch.stack(attn_all, 1), stats


# Student forcing's largest share of the model's own tokens among the decoder inputs. Pure
# student forcing (share 1) does not train a speaker: the targets stay the reference tokens,
# and once a row's inputs leave the reference (after a few tokens: 5.6 % of the inputs agree
# with the reference when sampled, 15 % with argmax) its later targets no longer follow from
# its prefix. Measured on the embedded world (bench/bench_forcing.py, 300 iterations, the
# ablation's SAS): teacher-forced val_seen loss 3.61 vs teacher forcing's 1.37, val_seen
# BLEU-4 0; a linear ramp to share 1 trained until ~0.66 and then fell back (loss 2.15 ->
# 3.08, BLEU-4 20.7 -> 4.3); a ramp to 0.25 reached TF (loss 1.50, BLEU-4 28.9 vs 28.5), hence
# the default ``TrainConfig.student_share_max = 0.25``.


def student_share(cfg: TrainConfig, iteration: int) -> float:
    """Probability that student forcing feeds the model's own token at ``iteration``: a
    linear ramp from 0 at the first iteration to ``cfg.student_share_max`` at the last
    (scheduled sampling, Bengio et al. 2015)."""
    return cfg.student_share_max * min(iteration / max(cfg.iterations - 1, 1), 1.0)


def word_dropout(tokens_in: torch.Tensor, share: float, cfg: SpeakerConfig, rng: np.random.Generator) -> torch.Tensor:
    """Replace a ``share`` of the real words among the decoder inputs (B,L) by <UNK>; <BOS>,
    <EOS> and padding stay. The targets are unchanged, so at a dropped position the next word
    must come from the path rather than from the words before it. Drawn from the training
    loop's numpy RNG: the same bits on every device, and resumed from a checkpoint."""
    drop = torch.from_numpy(rng.random(tuple(tokens_in.shape)) < share).to(tokens_in.device)
    drop &= ~torch.isin(tokens_in, torch.tensor(cfg.special_ids, device=tokens_in.device))
    return tokens_in.masked_fill(drop, cfg.unk_id)


def speaker_loss(model: Speaker, batch: dict, cfg: TrainConfig, rng: np.random.Generator | None = None,
                 iteration: int = 0, generator: torch.Generator | None = None, share: float | None = None
                 ) -> tuple[torch.Tensor, dict]:
    """Total objective of one batch -> (loss, {"lm", "uls", "tal", ...} floats).

    ``share``: student forcing's probability of feeding the model's token (default
    :func:`student_share`)."""
    enc = model.encode(batch)
    tokens_in, targets = batch["tokens_in"], batch["targets"]
    rng = rng if rng is not None else np.random.default_rng(iteration)  # callers outside the training loop
    if cfg.word_dropout > 0:
        tokens_in = word_dropout(tokens_in, cfg.word_dropout, model.cfg, rng)
    n_words = (targets != PAD).sum(1) - 1                     # words per item (the <EOS> target excluded)
    do_uls = (cfg.use_uls and cfg.lambda_uls > 0 and iteration >= cfg.uls_start
              and iteration % max(cfg.uls_every, 1) == 0)
    k = None
    if do_uls:
        hi = int(min(cfg.uls_prefix_max, int(n_words.min())))
        if hi >= 1:
            k = int(rng.integers(1, hi + 1))
    state_k, uls = None, None
    if cfg.forcing == "teacher":
        if k is None:
            logits, attn, _ = model.decode(tokens_in, enc)
        else:  # two segments: the state after the prefix seeds ULS (same result as one pass)
            l1, a1, state_k = model.decode(tokens_in[:, :k], enc)
            l2, a2, _ = model.decode(tokens_in[:, k:], enc, state_k)
            logits, attn = torch.cat([l1, l2], 1), torch.cat([a1, a2], 1)
            uls = uls_loss(model, enc, tokens_in, state_k, k, cfg.uls_ngram, cfg.uls_len)
    else:
        logits, attn, sf_stats = student_forced(model, enc, tokens_in, cfg.student_mode,
                                                student_share(cfg, iteration) if share is None else share, generator)
        if k is not None:
            _, _, state_k = model.decode(tokens_in[:, :k], enc)
            uls = uls_loss(model, enc, tokens_in, state_k, k, cfg.uls_ngram, cfg.uls_len)
    stats: dict[str, float] = {} if cfg.forcing == "teacher" else dict(sf_stats)
    l_lm = lm_loss(logits, targets, model.cfg.pad_id)
    total = cfg.lambda_lm * l_lm
    stats["lm"] = l_lm.item()
    if cfg.use_tal and cfg.lambda_tal > 0:
        l_tal = tal_loss(attn, batch["tal"], batch["tal_mask"], batch["step_mask"])
        total = total + cfg.lambda_tal * l_tal
        stats["tal"] = l_tal.item()
    if uls is not None:
        l_uls, s = uls
        total = total + cfg.lambda_uls * l_uls
        stats["uls"] = l_uls.item()
        stats.update(s)
    stats["loss"] = total.item()
    return total, stats

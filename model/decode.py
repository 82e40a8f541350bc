"""Batched decoding: greedy and beam search (length-normalised), <UNK> masked.

Every function runs the model in eval mode under ``torch.no_grad`` and restores the
model's mode afterwards. Token lists returned exclude <BOS> and <EOS>.

Beam search ranks hypotheses by ``sum log p / length ** length_penalty`` (length counts
the <EOS>); ``length_penalty=0`` is plain sum-of-log-prob beam search. A finished beam
keeps its score and stays in the beam; decoding stops when every beam of every item has
finished or after ``max_len`` tokens (an unfinished hypothesis is returned as is).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import pandas as pd
import torch

from model import device as devices
from model.data import collate
from model.losses import eval_mode
from model.speaker import NEG_INF, Encoded, Speaker
from model.instruction_vocab import Vocab


def _strip(rows: torch.Tensor, eos: int) -> list[list[int]]:
    out = []
    for r in rows.tolist():
        out.append(r[: r.index(eos)] if eos in r else r)
    return out


@torch.no_grad()
def greedy_decode(model: Speaker, batch: dict, max_len: int = 80, enc: Encoded | None = None
                  ) -> tuple[list[list[int]], torch.Tensor]:
    """-> (token ids per item, total log-prob (B,))."""
    with eval_mode(model):
        enc = model.encode(batch) if enc is None else enc
        B = enc.ctx.shape[0]
        first = torch.full((B,), model.cfg.bos_id, dtype=torch.long, device=enc.ctx.device)
        u = model.unroll(enc, enc.state, first, max_len)
        score = torch.zeros(B, device=enc.ctx.device)
        for t in range(u.logp.shape[1]):  # step by step: the same float sums as a running total
            score = score + u.logp[:, t].masked_fill(~u.alive[:, t], 0.0)
        return _strip(u.tokens, model.cfg.eos_id), score


@torch.no_grad()
def beam_search(model: Speaker, batch: dict, width: int = 5, max_len: int = 80, length_penalty: float = 1.0,
                enc: Encoded | None = None) -> tuple[list[list[int]], torch.Tensor]:
    """-> (best hypothesis per item, its length-normalised score (B,))."""
    with eval_mode(model):
        enc = model.encode(batch) if enc is None else enc
        B, W = enc.ctx.shape[0], width
        cfg = model.cfg
        V = cfg.vocab_size
        dev = enc.ctx.device
        encw = enc.index_select(torch.arange(B, device=dev).repeat_interleave(W))
        state = encw.state
        tok = torch.full((B * W,), cfg.bos_id, dtype=torch.long, device=dev)
        sum_lp = torch.zeros(B, W, device=dev)
        sum_lp[:, 1:] = NEG_INF                       # all beams start identical: expand only one
        length = torch.zeros(B, W, device=dev)
        finished = torch.zeros(B, W, dtype=torch.bool, device=dev)
        hist = torch.zeros(B, W, 0, dtype=torch.long, device=dev)
        banned = model.banned_ids(dev)
        stay = torch.full((V,), NEG_INF, device=dev)              # a finished beam continues with <PAD> at no cost
        stay[cfg.pad_id] = 0.0
        for _ in range(max_len):
            logits, _, state = model.step(tok, encw, state)
            logp = torch.log_softmax(logits.index_fill(-1, banned, NEG_INF), -1).view(B, W, V)
            logp = torch.where(finished.unsqueeze(-1), stay, logp)
            cand = sum_lp.unsqueeze(-1) + logp                                 # (B,W,V)
            new_len = (length + (~finished).float()).unsqueeze(-1).expand(B, W, V)
            key = cand / new_len.clamp(min=1.0) ** length_penalty
            top = key.reshape(B, -1).topk(W, -1).indices                       # (B,W)
            beam, word = top // V, top % V
            sum_lp = cand.reshape(B, -1).gather(1, top)
            length = new_len.reshape(B, -1).gather(1, top)
            finished = finished.gather(1, beam) | (word == cfg.eos_id)
            hist = torch.cat([hist.gather(1, beam.unsqueeze(-1).expand(-1, -1, hist.shape[-1])),
                              word.unsqueeze(-1)], -1)
            flat = (beam + torch.arange(B, device=dev).unsqueeze(1) * W).reshape(-1)
            state = (state[0][:, flat], state[1][:, flat])
            tok = word.reshape(-1)
            if bool(finished.all()):
                break
        final = sum_lp / length.clamp(min=1.0) ** length_penalty
        best = final.argmax(-1)
        ar = torch.arange(B, device=dev)
        rows = hist[ar, best]
        rows = rows.masked_fill(rows == cfg.pad_id, cfg.eos_id)
        return _strip(rows, cfg.eos_id), final[ar, best]


def decode_batch(model: Speaker, batch: dict, method: str = "greedy", max_len: int = 80, width: int = 5,
                 length_penalty: float = 1.0) -> list[list[int]]:
    if method == "greedy":
        return greedy_decode(model, batch, max_len)[0]
    if method == "beam":
        return beam_search(model, batch, width, max_len, length_penalty)[0]
    raise ValueError(f"decode: method must be 'greedy' or 'beam', got {method!r}")


def generate(model: Speaker, dataset, vocab: Vocab, method: str = "greedy", batch_size: int = 32,
             max_len: int = 80, width: int = 5, length_penalty: float = 1.0,
             indices: Sequence[int] | None = None, amp: bool = False) -> pd.DataFrame:
    """One instruction per path of a SpeakerDataset -> DataFrame(path_id, instr_id, decoding, text),
    decoded on the model's device (``amp``: bfloat16 autocast there, CUDA only).

    ``indices``: items to decode (default: the first instruction of every path).
    """
    idx = dataset.first_item_per_path() if indices is None else np.asarray(indices)
    dev = devices.of(model)
    rows = []
    for s in range(0, len(idx), batch_size):
        items = [dataset[int(i)] for i in idx[s:s + batch_size]]
        b = devices.to_device(collate(items), dev)
        with devices.autocast(dev, amp):
            out = decode_batch(model, b, method, max_len, width, length_penalty)
        for it, ids in zip(items, out):
            rows.append((it["path_id"], it["instr_id"], vocab.decode_text(ids)))
    df = pd.DataFrame(rows, columns=["path_id", "instr_id", "text"])
    df.insert(2, "decoding", method if method == "greedy" else f"beam{width}")
    return df

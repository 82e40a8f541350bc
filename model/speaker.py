"""The Spatially-Aware Speaker (SAS) and two baseline speakers, in one file.

Paper section 4. Shapes: B batch, T trajectory steps (one per viewpoint), V = 36 views,
K objects per view, L tokens. A batch is the dict of ``model.data.collate``.

SAS (``arch="sas"``)::

    a_t    = tanh(W_e E_a)                                  action embedding
    h^a    = BiLSTM_A(a)                                    (B,T,E)
    f_cs   = W [f_c ; E_sm ; E_so] (+ W_r e_room)           per view, E_so = pooled objects
    alpha  = softmax(Q(h^a_t) K(f_cs)^T / sqrt(d))          over the 36 views of step t
    c_t    = sum_i alpha_i (f_p f_cs)_i                     f_p: 36x36 view-patch affinity
    g_t    = tanh(W_g [c_t ; h^a_t]);  h^v = LSTM_v(g)      (B,T,H)
    alpha_w= softmax(Q_a(h^a) K_v(h^v)^T / sqrt(d))         over steps (B,T,T)
    c_w    = alpha_w h^a;  h~ = tanh(W [c_w ; h^v]);  h^va = BiLSTM_VA(h~)   (B,T,E)
    decoder: h^X = LSTM_X(emb(w_<t)) from BiLSTM_VA's final state; scaled-dot
             attention A_D = softmax(Q_X(h^X) h^va^T / sqrt(d)) over steps, values
             F_v(h^va); logits = W_o tanh(W_c [ctx ; h^X]).

Reading of the paper where it is loose:

* The 36 views of a step come in the agent's frame (``model.data.to_agent_frame``): view
  ``12 * row + j`` looks ``30 j`` degrees right of the agent's heading, and the angle
  features are relative to it, like E_a. The paper does not say; Speaker-Follower, EnvDrop
  and the SAS code give the views relative to the agent's current view. Every speaker here
  gets them so from the data, none of them sees the absolute heading.
* The keys of the softmax attentions (K over views, K_v over steps, the decoder's key map)
  have no bias: ``q . b`` is the same for every key, so the softmax ignores it and it gets
  zero gradient. ``Speaker.load_state_dict`` refuses state dicts that have them.

* The paper's values ``V = F_v(h^X)`` would come from the query side; we take the values
  from the vision-action context ``F_v(h^va)`` (the keys are ``h^va`` itself, as written).
* ``c_w = sum alpha_w h^a`` as printed: the step attention's values are the action states.
  Values from h^v cut the actions off the decoder: they reach it only through the tanh gate
  g_t, where the normalised panoramic context outweighs them, and SAS named the first turn of
  a val_unseen path correctly 40 % of the time against Speaker-Follower's 80 % (embedded
  world, greedy; 69-82 % with the printed values).
* ``BiLSTM_VA(c_w, h~)`` is fed h~ (which holds c_w): 14.36M parameters at the paper size,
  the published code's count; [c_w ; h~] (+1.05M) measured the same (val_unseen loss 1.246
  vs 1.245, one seed).
* ``fuse_action`` (default on; our addition, off in the paper profile): h~ = tanh(W[c_w ; h^v_t ;
  h^a_t]). c_w is an attention-weighted mixture of *every* step's action state, so with the
  printed [c_w ; h^v_t] a step's own move reaches the decoder only as far as the step attention
  happens to pick it: SAS named the first turn less often than Speaker-Follower, and one of three
  seeds wrote the same first turn whichever way the path turned (docs/DECISIONS.md, bench/probe_turns.py).
* The view attention's query is Q(h^a_t), as printed (adding the step's action embedding
  measured no better, docs/DECISIONS.md).
* Objects are pooled per view with a masked **mean** (``object_pool="max"``: masked max)
  of the raw encodings [f_o, cx, cy, s_o, d_o]; views without objects give zeros.
* The room encoding is one vector per step: ``W_r e_room`` is the same for all 36 views,
  so it shifts every key equally (no effect on alpha) and enters through the values.
* ``g_t = tanh(W [N(c_t) ; h^a_t])``: a norm on the context (``pano_norm``) is our addition.
  Without one the gate saturated within the CPU budget (|pre-activation| 6.5 on average, 94-100 %
  of units beyond 3, embedded world, 1,200 iterations): c_t is dominated by the part of the
  attended views that is the same for every step, tanh turns it into a constant, and g_t then
  varied across paths by 0.000-0.03 (std), so nothing of the views, objects or rooms reached the
  decoder. ``"layer"`` (LayerNorm, the embedded profile): g_t varies (std 0.3-0.65) and the view
  attention sharpens (mean largest weight 0.44-0.95 vs 0.1-0.5). A LayerNorm scales each step's
  c_t but keeps its part common to every step, and on R2R that part dominates (the 128 angle
  columns of the attended view, the same at every step in the agent frame: |mean| 0.89 against a
  spread of 0.15 after the norm): the gate saturated within 50 iterations (84 % of units beyond
  3, std 0.006) and never recovered. ``"batch"`` (the R2R profile) standardises c_t over the
  batch's valid steps, which removes that common part by construction: std 0.65-0.94 over the
  same 300 iterations (docs/DECISIONS.md). ``SASEncoder.diagnostics`` logs both figures at every
  validation. ``"none"`` is the formula as printed (the paper profile).
* ``va_residual`` (our addition, the R2R profile): the decoder attends over h^va + h~, a
  residual around BiLSTM_VA (Wu et al. 2016). Between the path and SAS's decoder sit two
  recurrent layers and two tanh layers (Speaker-Follower's: one LSTM), and at the R2R budget
  the decoder learnt to ignore them on some seeds (4 distinct instructions for 340 val_seen
  paths); with the residual every seed reads its path (256-289 distinct on the R2R DAG's three
  seeds; docs/DECISIONS.md "Residual around BiLSTM_VA"). The paper's formula is ``va_residual=False``.
* ``decoder_objects`` (default on for SAS; our addition, off in the paper profile): the paper's
  decoder attends over the trajectory steps h^va only, so an object's identity reaches a word
  through pooling over a view's objects, the 3x3 view affinity, the gate, LSTM_v, the fusion
  and BiLSTM_VA. Trained like that (embedded world, 1,200 iterations), SAS named objects from
  the language prior on unseen houses: "past the clock" 23 times on 80 val_unseen paths, where
  the references never name a clock, and 3 of its 26 "past" objects were visible at all. The
  decoder now also attends over every detected object of the path: key = W[E_so ; view angle]
  + W' h^va_(object's step), value = W''[E_so ; view angle], a learnt sentinel key with a zero
  value for words that name no object (Lu et al. 2017), combine W_c[ctx ; h ; ctx_o]. This is
  bottom-up region attention of image captioning (Anderson et al. 2018) under the paper's step
  attention. Measured (seeds 0 / 1 / 2): val_seen loss 1.016 / 1.008 / 1.007 vs 1.123 / 1.111 /
  1.111, val_unseen landmark precision 96.6 / 97.2 / 97.2 % vs 68.9 / 77.9 / 72.5 %.
  ``decoder_objects=False`` is the paper's decoder (the variant ``sas``; ``sas_objattn`` turns
  the object attention on); the baselines ignore the switch.
* f_p: ``affinity="fixed"`` is the row-normalised 8-neighbourhood (+ self) of the 3x12
  view grid, headings wrapping around; ``"learnt"`` is a softmax over learnt 36x36 logits
  initialised to that neighbourhood.

Speed: f_cs is linear in its inputs, so keys and values are folded through W instead of
projecting 36 views per step: scores = x . (W^T K^T q) and c = W (sum_j beta_j x_j) with
beta = alpha f_p. That is exactly the formula above (tested against the direct form) at
O(V D) instead of O(V D d) per step. Nothing loops over views or tokens in training; the
decoder runs nn.LSTM once over the whole teacher-forced sequence.

Baselines:

* ``speaker_follower`` (Fried et al. 2018): views + actions only; soft-dot attention over
  the views with the action embedding as query (not the recurrent state, so all steps are
  batched), LSTM encoder over [action ; attended view], attention decoder.
* ``envdrop`` (Tan et al. 2019): BiLSTM over actions, feature dropout on the views,
  soft-dot attention over views with the BiLSTM state as query, second BiLSTM,
  attention decoder.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn

from model.config import SpeakerConfig

NEG_INF = float("-inf")
# parameters a speaker does not have (softmax shift invariance: zero gradient), refused on loading
DROPPED_KEYS = frozenset({"encoder.pano.key.bias", "encoder.k_v.bias", "decoder.key.bias"})


# ---------------------------------------------------------------------------- helpers
def view_adjacency(n_views: int = 36, n_headings: int = 12) -> torch.Tensor:
    """(V,V) 0/1 adjacency of the view grid: 8-neighbourhood and self, headings wrap."""
    if n_views % n_headings:
        n_headings = n_views  # not a grid: one ring
    rows = n_views // n_headings
    r = torch.arange(n_views) // n_headings
    h = torch.arange(n_views) % n_headings
    dr = (r[:, None] - r[None, :]).abs()
    dh = (h[:, None] - h[None, :]).abs()
    dh = torch.minimum(dh, n_headings - dh)
    adj = (dr <= 1) & (dh <= 1)
    if rows == 1:
        adj = dh <= 1
    return adj.float()


def dropout(x: torch.Tensor, p: float, training: bool) -> torch.Tensor:
    """Inverted dropout from a uniform draw: same as F.dropout, but torch.rand is ~4x faster
    than the Bernoulli sampler on CPU, which showed up in the step time."""
    if not training or p <= 0:
        return x
    keep = torch.rand(x.shape, dtype=x.dtype, device=x.device) >= p
    return x * keep.to(x.dtype).mul_(1.0 / (1.0 - p))


class Dropout(nn.Module):
    def __init__(self, p: float):
        super().__init__()
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return dropout(x, self.p, self.training)

    def extra_repr(self) -> str:
        return f"p={self.p}"


def channel_dropout_mask(x: torch.Tensor, p: float, keep_tail: int, training: bool) -> torch.Tensor | None:
    """Feature-dropout mask for (B,T,V,D) view features, shared by the V views of a step.

    EnvDrop-style: the same image channels are dropped in every view of a viewpoint, and the
    trailing ``keep_tail`` channels (angle / box geometry) are never dropped. Shape (B,T,1,D),
    already scaled by 1/(1-p); None when there is nothing to drop. Because it is constant
    over views it can be applied after the view attention has folded x away.
    """
    if not training or p <= 0:
        return None
    B, T, D = x.shape[0], x.shape[1], x.shape[-1]
    m = (torch.rand(B, T, 1, D - keep_tail, dtype=x.dtype, device=x.device) >= p).to(x.dtype).div_(1.0 - p)
    if keep_tail > 0:
        m = torch.cat([m, torch.ones(B, T, 1, keep_tail, dtype=x.dtype, device=x.device)], -1)
    return m


def run_lstm(lstm: nn.LSTM, x: torch.Tensor, lengths: torch.Tensor, state=None):
    """Run an LSTM over padded (B,T,D) with per-item lengths; returns (out (B,T,H), (h_n, c_n))."""
    T = x.shape[1]
    lengths = lengths.to("cpu")
    if bool((lengths == T).all()):  # no padding: skip packing
        return lstm(x, state)
    packed = nn.utils.rnn.pack_padded_sequence(x, lengths, batch_first=True, enforce_sorted=False)
    out, (h, c) = lstm(packed, state)
    out, _ = nn.utils.rnn.pad_packed_sequence(out, batch_first=True, total_length=T)
    return out, (h, c)


def final_state(h: torch.Tensor, bidirectional: bool) -> torch.Tensor:
    """Last layer's final state of nn.LSTM's h_n/c_n -> (B, H * directions)."""
    return torch.cat([h[-2], h[-1]], -1) if bidirectional else h[-1]


def pool_objects(objects: torch.Tensor, mask: torch.Tensor, how: str) -> torch.Tensor:
    """(B,T,V,K,D) objects with (B,T,V,K) mask -> (B,T,V,D) masked mean or max (zeros if none)."""
    if how == "mean":
        m = mask.to(objects.dtype)
        w = m / m.sum(-1, keepdim=True).clamp(min=1.0)  # normalise the K weights, not the D outputs
        return torch.matmul(w.unsqueeze(-2), objects).squeeze(-2)
    x = objects.masked_fill(~mask.unsqueeze(-1), NEG_INF).amax(-2)
    return torch.where(mask.any(-1, keepdim=True), x, torch.zeros((), dtype=x.dtype))


class StateBridge(nn.Module):
    """Encoder final (h, c) -> decoder initial state: as is when the sizes match (the
    paper: the decoder starts from the encoder's final state), else a tanh/linear map."""

    def __init__(self, enc_dim: int, hidden: int):
        super().__init__()
        self.h = None if enc_dim == hidden else nn.Linear(enc_dim, hidden)
        self.c = None if enc_dim == hidden else nn.Linear(enc_dim, hidden)

    def forward(self, h: torch.Tensor, c: torch.Tensor):
        if self.h is not None:
            h, c = torch.tanh(self.h(h)), self.c(c)
        return h.unsqueeze(0).contiguous(), c.unsqueeze(0).contiguous()


@dataclass
class Encoded:
    """Encoder output the decoder attends to: ``ctx`` (B,T,C), ``mask`` (B,T) bool,
    initial decoder ``state`` ((1,B,H), (1,B,H)), attention ``keys``/``values`` (B,T,Q), and
    ``step`` = (keys folded with the query map (B,T,H), key bias (B,T), values folded with
    the context half of the output combine (B,T,H)) for one-token steps; ``tag`` (B, word_emb)
    or None: the synthetic-data tag added to every input word (``Speaker.encode``)."""

    ctx: torch.Tensor
    mask: torch.Tensor
    state: tuple[torch.Tensor, torch.Tensor]
    keys: torch.Tensor | None = None
    values: torch.Tensor | None = None
    step: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
    tag: torch.Tensor | None = None   # (B, word_emb) added to every input word embedding (synthetic items)
    # decoder_objects: the path's objects (features (B,N,F), step index (B,N), mask (B,N)) from the encoder
    objects: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None

    def _map(self, f, state_f) -> "Encoded":
        g = lambda t: None if t is None else f(t)  # noqa: E731
        tup = lambda x: None if x is None else tuple(f(t) for t in x)  # noqa: E731
        return Encoded(f(self.ctx), f(self.mask),
                       (state_f(self.state[0]), state_f(self.state[1])), g(self.keys), g(self.values),
                       tup(self.step), g(self.tag), tup(self.objects))

    def index_select(self, idx: torch.Tensor) -> "Encoded":
        return self._map(lambda t: t[idx], lambda t: t[:, idx])

    def detach(self) -> "Encoded":
        return self._map(torch.Tensor.detach, torch.Tensor.detach)


# ---------------------------------------------------------------------------- SAS encoder
class PanoramicRoomObjectAttention(nn.Module):
    """f_cs = W[f_c; E_sm; E_so] (+ room), scaled-dot attention from h^a, affinity f_p, tanh gate."""

    def __init__(self, cfg: SpeakerConfig):
        super().__init__()
        H, E, Q = cfg.hidden, cfg.enc_hidden, cfg.qkv
        self.cfg = cfg
        # W acting on the concatenation is kept as one block per input: the same linear map.
        self.w_view = nn.Linear(cfg.view_dim, H)
        self.w_sem = nn.Linear(cfg.sem_dim, H, bias=False) if cfg.use_semantic else None
        self.w_obj = nn.Linear(cfg.obj_dim, H, bias=False) if cfg.use_structural else None
        self.w_room = nn.Linear(cfg.sem_dim, H, bias=False) if cfg.use_room else None
        self.query = nn.Linear(E, Q)
        self.key = nn.Linear(H, Q, bias=False)   # a key bias shifts every view's score alike: no gradient
        self.gate = nn.Linear(H + E, H)
        self.norm = {"layer": nn.LayerNorm(H), "batch": nn.BatchNorm1d(H), "none": nn.Identity()}[cfg.pano_norm]
        adj = view_adjacency(cfg.n_views)
        if cfg.affinity == "fixed":
            self.register_buffer("affinity_fixed", adj / adj.sum(1, keepdim=True), persistent=False)
            self.affinity_logits = None
        else:
            self.affinity_logits = nn.Parameter(torch.where(adj > 0, 0.0, -4.0))

    def normed(self, c: torch.Tensor, step_mask: torch.Tensor) -> torch.Tensor:
        """The context the gate reads; ``pano_norm="batch"`` standardises it over the batch's valid
        steps (running statistics in eval mode), padded steps stay zero."""
        if not isinstance(self.norm, nn.BatchNorm1d):
            return self.norm(c)
        x, bn = c[step_mask], self.norm
        # one valid step has no spread to standardise by: use the running statistics
        train = self.training and x.shape[0] > 1
        out = c.new_zeros(c.shape)
        out[step_mask] = nn.functional.batch_norm(x, bn.running_mean, bn.running_var, bn.weight, bn.bias,
                                                  train, bn.momentum, bn.eps)
        return out

    def affinity(self) -> torch.Tensor:
        """(V,V) row-stochastic f_p: values_i = sum_j f_p[i, j] f_cs_j."""
        if self.affinity_logits is None:
            return self.affinity_fixed
        return torch.softmax(self.affinity_logits, -1)

    def inputs(self, b: dict) -> list[tuple[torch.Tensor, nn.Linear, torch.Tensor | None]]:
        """Per-view inputs of f_cs with their block of W and feature-dropout mask:
        [(x (B,T,V,D), W_block, mask (B,T,1,D) or None)]."""
        cfg, tr = self.cfg, self.training
        x = b["views"]
        parts = [(x, self.w_view, channel_dropout_mask(x, cfg.feat_dropout, cfg.angle_dim, tr))]
        if self.w_sem is not None:  # the mask, not the provider's zeros, decides what is absent
            parts.append((b["view_sem"] * b["view_sem_mask"].unsqueeze(-1).to(x.dtype), self.w_sem, None))
        if self.w_obj is not None:
            pooled = pool_objects(b["objects"], b["object_mask"], cfg.object_pool)
            parts.append((pooled, self.w_obj, channel_dropout_mask(pooled, cfg.feat_dropout, cfg.obj_geo_dim, tr)))
        return parts

    def forward(self, h_a: torch.Tensor, b: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """h^a (B,T,E) -> gated panoramic feature g (B,T,H) and view attention alpha (B,T,V)."""
        parts = self.inputs(b)
        q = self.query(h_a)                                    # (B,T,Q)
        u = q @ self.key.weight                                # K^T q, (B,T,H)
        # q . K(W (m*x) + b) = (m * W^T K^T q) . x + const(view): the const drops out of the softmax.
        scores = 0
        for x, w, m in parts:
            v = (u @ w.weight).unsqueeze(-1)                   # (B,T,D,1)
            scores = scores + torch.matmul(x, v if m is None else v * m.transpose(-1, -2)).squeeze(-1)
        alpha = torch.softmax(scores / math.sqrt(q.shape[-1]), -1)     # (B,T,V)
        beta = (alpha @ self.affinity()).unsqueeze(-2)          # rows sum to 1: W's bias passes through
        c = 0
        for x, w, m in parts:
            z = torch.matmul(beta, x)                          # (B,T,1,D) = sum_j beta_j x_j
            c = c + w((z if m is None else z * m).squeeze(-2))
        if self.w_room is not None:
            c = c + self.w_room(self.room_input(b, c.dtype))
        g = torch.tanh(self.gate(torch.cat([self.normed(c, b["step_mask"]), h_a], -1)))
        return g, alpha

    def room_input(self, b: dict, dtype) -> torch.Tensor:
        """Room encodings (B,T,S), zero where the provider has none; in training a whole
        item's rooms are dropped with ``room_dropout``: on R2R no val_unseen viewpoint has a
        room label, and a SAS that always had them in training stops talking sense without
        them (measured on R2R: pano_g_std 0.76 on val_seen vs 0.11 on val_unseen)."""
        m = b["room_sem_mask"]
        p = self.cfg.room_dropout
        if self.training and p > 0:
            m = m & (torch.rand(m.shape[0], 1, device=m.device) >= p)
        return b["room_sem"] * m.unsqueeze(-1).to(dtype)

    def forward_direct(self, h_a: torch.Tensor, b: dict) -> torch.Tensor:
        """The unfolded formula (f_cs materialised for every view); reference for tests."""
        parts = self.inputs(b)
        f_cs = sum(w(x if m is None else x * m) for x, w, m in parts)
        if self.w_room is not None:
            f_cs = f_cs + self.w_room(self.room_input(b, f_cs.dtype)).unsqueeze(-2)
        q = self.query(h_a).unsqueeze(-2)                      # (B,T,1,Q)
        k = self.key(f_cs)                                     # (B,T,V,Q)
        alpha = torch.softmax((q * k).sum(-1) / math.sqrt(q.shape[-1]), -1)
        values = torch.einsum("ij,btjd->btid", self.affinity(), f_cs)
        c = (alpha.unsqueeze(-1) * values).sum(-2)
        return torch.tanh(self.gate(torch.cat([self.normed(c, b["step_mask"]), h_a], -1)))


class SASEncoder(nn.Module):
    def __init__(self, cfg: SpeakerConfig):
        super().__init__()
        H, E, Q = cfg.hidden, cfg.enc_hidden, cfg.qkv
        self.action = nn.Sequential(nn.Linear(cfg.action_dim, cfg.action_emb), nn.Tanh())
        self.bilstm_a = nn.LSTM(cfg.action_emb, E // 2, num_layers=cfg.enc_layers, bidirectional=True,
                                batch_first=True, dropout=cfg.dropout if cfg.enc_layers > 1 else 0.0)
        self.pano = PanoramicRoomObjectAttention(cfg)
        self.lstm_v = nn.LSTM(H, H, batch_first=True)
        self.q_a = nn.Linear(E, Q)
        self.k_v = nn.Linear(H, Q, bias=False)   # no bias: it would shift every step's score alike
        self.cfg = cfg
        # [c_w ; h^v] (+ h^a_t, fuse_action): c_w = alpha_w h^a is a mixture of every step's action
        # state, so the step's own move reaches h~ only through fuse_action
        self.fuse = nn.Linear(E + H + (E if cfg.fuse_action else 0), H)
        self.bilstm_va = nn.LSTM(H, E // 2, num_layers=cfg.va_layers, bidirectional=True, batch_first=True,
                                 dropout=cfg.dropout if cfg.va_layers > 1 else 0.0)
        # va_residual: h^va + W h~ (identity when E == H), the decoder reads the fused step feature
        # one recurrent layer nearer the views and actions
        self.skip = (nn.Identity() if E == H else nn.Linear(H, E, bias=False)) if cfg.va_residual else None
        self.init = StateBridge(E, H)
        self.drop = Dropout(cfg.dropout)
        self.out_dim = E

    def panoramic(self, b: dict):
        """Action states h^a (B,T,E), gated panoramic features g (B,T,H), view attention (B,T,V)."""
        a = self.action(b["actions"])
        h_a, _ = run_lstm(self.bilstm_a, a, b["n_steps"])
        g, alpha = self.pano(h_a, b)
        return h_a, g, alpha

    def forward(self, b: dict) -> Encoded:
        mask, n = b["step_mask"], b["n_steps"]
        h_a, g, _ = self.panoramic(b)
        h_v, _ = run_lstm(self.lstm_v, self.drop(g), n)
        s = self.q_a(h_a) @ self.k_v(h_v).transpose(1, 2) / math.sqrt(self.q_a.out_features)
        alpha_w = torch.softmax(s.masked_fill(~mask.unsqueeze(1), NEG_INF), -1)   # (B,T,T)
        c_w = alpha_w @ h_a
        h_t = torch.tanh(self.fuse(torch.cat([c_w, h_v] + ([h_a] if self.cfg.fuse_action else []), -1)))
        h_va, (hn, cn) = run_lstm(self.bilstm_va, self.drop(h_t), n)
        if self.skip is not None:
            h_va = h_va + self.skip(h_t) * mask.unsqueeze(-1).to(h_t.dtype)
        return Encoded(h_va, mask, self.init(final_state(hn, True), final_state(cn, True)),
                       objects=self.path_objects(b) if self.cfg.decoder_objects else None)

    def path_objects(self, b: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Every detected object of the path as one slot for the decoder (``decoder_objects``):
        features [E_so ; angle feature of its view] (B,N,F), step index (B,N), mask (B,N), with
        N the batch's largest number of objects on a path (the valid slots first; stable order)."""
        obj, om = b["objects"], b["object_mask"] & b["step_mask"][:, :, None, None]
        B, T, V, K, D = obj.shape
        om = om.reshape(B, -1)
        n = max(int(om.sum(1).max()), 1) if om.numel() else 1
        order = torch.argsort((~om).to(torch.int8), dim=1, stable=True)[:, :n]   # valid slots first
        step = torch.div(order, V * K, rounding_mode="floor")
        # gather the N kept slots first, then join their views' angles (not all T*V*K slots)
        x = obj.reshape(B, T * V * K, D).gather(1, order.unsqueeze(-1).expand(B, n, D))
        if self.cfg.angle_dim:
            ang = b["views"][..., -self.cfg.angle_dim:].reshape(B, T * V, -1)      # (B,T*V,A)
            view = torch.div(order, K, rounding_mode="floor")                     # t * V + v
            x = torch.cat([x, ang.gather(1, view.unsqueeze(-1).expand(B, n, ang.shape[-1]))], -1)
        # Plain dropout on every object's features (each object its own mask). EnvDrop-style
        # channel dropout shared by an item's objects (feat_dropout 0.3) was measured worse on
        # unseen houses: landmark precision 84 % vs 96 %, recall 13.5 vs 29.7 (seed 0;
        # docs/DECISIONS.md "Dropout on the decoder's objects").
        return dropout(x, self.cfg.dropout, self.training), step, om.gather(1, order)

    @torch.no_grad()
    def diagnostics(self, b: dict) -> dict[str, float]:
        """Is the panoramic branch alive? ``pano_g_std``: std of the gated feature g_t across
        the batch's steps (averaged over units; ~0 means the views, objects and rooms do not
        reach the decoder, see ``pano_norm``); ``pano_attn_max``: mean largest view weight
        (1/36 = uniform attention)."""
        _, g, alpha = self.panoramic(b)
        sm = b["step_mask"]
        return {"pano_g_std": float(g[sm].std(0).mean()) if int(sm.sum()) > 1 else float("nan"),
                "pano_attn_max": float(alpha.max(-1).values[sm].mean())}


# ---------------------------------------------------------------------------- baselines
class SpeakerFollowerEncoder(nn.Module):
    def __init__(self, cfg: SpeakerConfig):
        super().__init__()
        H = cfg.hidden
        self.action = nn.Sequential(nn.Linear(cfg.action_dim, cfg.action_emb), nn.Tanh())
        self.att_q = nn.Linear(cfg.action_emb, cfg.view_dim)
        self.lstm = nn.LSTM(cfg.action_emb + cfg.view_dim, H, batch_first=True)
        self.init = StateBridge(H, H)
        self.drop = Dropout(cfg.dropout)
        self.out_dim = H

    def forward(self, b: dict) -> Encoded:
        x, n = b["views"], b["n_steps"]
        a = self.action(b["actions"])
        alpha = torch.softmax(torch.matmul(x, self.att_q(a).unsqueeze(-1)).squeeze(-1), -1)
        ctx = torch.matmul(alpha.unsqueeze(-2), x).squeeze(-2)              # (B,T,Dv)
        out, (hn, cn) = run_lstm(self.lstm, self.drop(torch.cat([a, ctx], -1)), n)
        return Encoded(out, b["step_mask"], self.init(hn[-1], cn[-1]))


class EnvDropEncoder(nn.Module):
    def __init__(self, cfg: SpeakerConfig):
        super().__init__()
        H = cfg.hidden
        self.cfg = cfg
        self.action = nn.Sequential(nn.Linear(cfg.action_dim, cfg.action_emb), nn.Tanh())
        self.lstm = nn.LSTM(cfg.action_emb, H // 2, bidirectional=True, batch_first=True)
        self.att_q = nn.Linear(H, cfg.view_dim)
        self.att_out = nn.Linear(cfg.view_dim + H, H)
        self.post = nn.LSTM(H, H // 2, bidirectional=True, batch_first=True)
        self.init = StateBridge(H, H)
        self.drop = Dropout(cfg.dropout)
        self.out_dim = H

    def forward(self, b: dict) -> Encoded:
        cfg, n = self.cfg, b["n_steps"]
        h_a, _ = run_lstm(self.lstm, self.action(b["actions"]), n)
        x = b["views"]
        m = channel_dropout_mask(x, cfg.feat_dropout, cfg.angle_dim, self.training)
        q = self.att_q(h_a).unsqueeze(-1)                                   # (B,T,Dv,1)
        alpha = torch.softmax(torch.matmul(x, q if m is None else q * m.transpose(-1, -2)).squeeze(-1), -1)
        ctx = torch.matmul(alpha.unsqueeze(-2), x)
        ctx = (ctx if m is None else ctx * m).squeeze(-2)                   # (B,T,Dv)
        att = torch.tanh(self.att_out(torch.cat([ctx, h_a], -1)))
        out, (hn, cn) = run_lstm(self.post, self.drop(att), n)
        return Encoded(out, b["step_mask"], self.init(final_state(hn, True), final_state(cn, True)))


# ---------------------------------------------------------------------------- decoder
class InstructionDecoder(nn.Module):
    """LSTM_X over word embeddings + scaled-dot attention over the encoder steps."""

    def __init__(self, cfg: SpeakerConfig, ctx_dim: int, attn_dim: int, obj_dim: int = 0):
        super().__init__()
        H = cfg.hidden
        self.embedding = nn.Embedding(cfg.vocab_size, cfg.word_emb, padding_idx=cfg.pad_id)
        self.lstm = nn.LSTM(cfg.word_emb, H, batch_first=True)
        self.query = nn.Linear(H, attn_dim)
        # no key bias: q.b is the same for every step, so the softmax ignores it (zero gradient)
        self.key = nn.Identity() if ctx_dim == attn_dim else nn.Linear(ctx_dim, attn_dim, bias=False)
        self.value = nn.Linear(ctx_dim, attn_dim)
        # decoder_objects (obj_dim > 0): a second scaled-dot attention, over the path's objects;
        # an object's key joins its own features and its step's context (which object of which
        # step), its value is the object alone; a learnt sentinel key with a zero value lets a
        # token look at no object (Lu et al. 2017's visual sentinel). combine = W_c[ctx ; h ; ctx_o].
        self.obj_dim = obj_dim
        if obj_dim:
            self.obj_query = nn.Linear(H, attn_dim)
            self.obj_key = nn.Linear(obj_dim, attn_dim)
            self.obj_key_step = nn.Linear(ctx_dim, attn_dim, bias=False)
            self.obj_value = nn.Linear(obj_dim, attn_dim)
            self.obj_sentinel = nn.Parameter(torch.zeros(attn_dim))
        self.combine = nn.Linear(attn_dim * (2 if obj_dim else 1) + H, H)
        self.out = nn.Linear(H, cfg.vocab_size)
        self.drop = Dropout(cfg.dropout)
        self.scale = 1.0 / math.sqrt(attn_dim)

    def memory(self, enc: Encoded) -> Encoded:
        if enc.keys is None:
            enc.keys, enc.values = self.key(enc.ctx), self.value(enc.ctx)
        if self.obj_dim and enc.objects is None:
            raise ValueError("decoder_objects: the encoder gave no objects (Encoded.objects is None)")
        return enc

    def object_context(self, h: torch.Tensor, enc: Encoded) -> torch.Tensor:
        """(B,L,H) decoder states -> (B,L,Q) attended object values (zero for the sentinel).

        Folded like the panoramic attention: q.(W_k x + b_k + W_s c) = (W_k^T q).x + q.b_k +
        (W_s^T q).c and sum_j a_j (W_v x_j + b_v) = W_v (sum_j a_j x_j) + (1 - a_0) b_v, so the
        N objects of a path are never projected (L tokens < the Q outputs of W_k, W_v: at the
        paper's sizes 5x fewer FLOPs; decoding steps use it with L = 1)."""
        x, step, m = enc.objects
        B, L, N = h.shape[0], h.shape[1], x.shape[1]
        q = self.obj_query(self.drop(h))                                            # (B,L,Q)
        s = (q @ self.obj_key.weight) @ x.transpose(1, 2) + (q @ self.obj_key.bias).unsqueeze(-1)
        s_step = (q @ self.obj_key_step.weight) @ enc.ctx.transpose(1, 2)           # (B,L,T)
        s = s + s_step.gather(2, step.unsqueeze(1).expand(B, L, N))
        s = torch.cat([(q @ self.obj_sentinel).unsqueeze(-1), s.masked_fill(~m.unsqueeze(1), NEG_INF)], -1)
        a = torch.softmax(s * self.scale, -1)[..., 1:]                              # objects' weights
        return (a @ x) @ self.obj_value.weight.t() + a.sum(-1, keepdim=True) * self.obj_value.bias

    def forward(self, tokens: torch.Tensor, enc: Encoded, state=None):
        """tokens (B,L) -> logits (B,L,vocab), attention A_D (B,L,T), final LSTM state."""
        enc = self.memory(enc)
        x = self.embedding(tokens)
        if enc.tag is not None:
            x = x + enc.tag.unsqueeze(1)
        h, state = self.lstm(self.drop(x), enc.state if state is None else state)
        s = (self.query(self.drop(h)) @ enc.keys.transpose(1, 2)) * self.scale
        attn = torch.softmax(s.masked_fill(~enc.mask.unsqueeze(1), NEG_INF), -1)
        ctx = attn @ enc.values
        parts = [ctx, h] + ([self.object_context(h, enc)] if self.obj_dim else [])
        o = torch.tanh(self.combine(torch.cat(parts, -1)))
        return self.out(self.drop(o)), attn, state

    def step_memory(self, enc: Encoded) -> Encoded:
        """Fold the query map and the context half of ``combine`` into the per-step memory:
        q.k = h.(W_q^T k) + b_q.k and W_c[ctx; h] = attn (V W_c1^T) + W_c2 h, so a step costs
        two H x H products less (same maths as ``forward``)."""
        enc = self.memory(enc)
        if enc.step is None:
            Q = self.query.out_features
            kq = (enc.keys @ self.query.weight) * self.scale                          # (B,T,H)
            kb = ((enc.keys @ self.query.bias) * self.scale).masked_fill(~enc.mask, NEG_INF)
            vc = enc.values @ self.combine.weight[:, :Q].t()                         # (B,T,H)
            enc.step = (kq, kb, vc)
        return enc

    def step(self, tok: torch.Tensor, enc: Encoded, state):
        """One token (B,) -> logits (B,V), attention (B,T), state: ``forward`` with L = 1, but
        through ``torch.lstm_cell`` (nn.LSTM re-packs its weights on every call, which
        dominates a one-token call) and the folded memory of :meth:`step_memory`."""
        kq, kb, vc = self.step_memory(enc).step
        lstm = self.lstm
        x = self.embedding(tok) if enc.tag is None else self.embedding(tok) + enc.tag
        h, c = torch.lstm_cell(self.drop(x), (state[0][0], state[1][0]), lstm.weight_ih_l0,
                               lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0)
        s = torch.baddbmm(kb.unsqueeze(1), self.drop(h).unsqueeze(1), kq.transpose(1, 2)).squeeze(1)
        attn = torch.softmax(s, -1)                                                   # (B,T)
        Q, H = self.query.out_features, h.shape[-1]
        pre = torch.baddbmm(torch.addmm(self.combine.bias, h, self.combine.weight[:, Q:Q + H].t()).unsqueeze(1),
                            attn.unsqueeze(1), vc)
        if self.obj_dim:
            pre = pre + self.object_context(h.unsqueeze(1), enc) @ self.combine.weight[:, Q + H:].t()
        o = torch.tanh(pre.squeeze(1))
        return self.out(self.drop(o)), attn, (h.unsqueeze(0), c.unsqueeze(0))


# ---------------------------------------------------------------------------- speaker
@dataclass
class Unrolled:
    """Tokens chosen one step at a time (:meth:`Speaker.unroll`): ``tokens`` (B,L) (a row goes
    on choosing after its <EOS>), ``alive`` (B,L) bool (the row had not chosen <EOS> before this
    step: its token counts), ``logp`` (B,L) the log-probability of each chosen token (with grad
    when grad is enabled), ``hidden`` (B,L,H) the decoder state that chose it and ``entropy``
    (B,L) of each step's distribution, when asked for."""

    tokens: torch.Tensor
    alive: torch.Tensor
    logp: torch.Tensor
    hidden: torch.Tensor | None = None
    entropy: torch.Tensor | None = None


class Speaker(nn.Module):
    """Encoder (by ``cfg.arch``) + instruction decoder."""

    def __init__(self, cfg: SpeakerConfig):
        super().__init__()
        self.cfg = cfg
        obj_dim = 0
        if cfg.arch == "sas":
            self.encoder = SASEncoder(cfg)
            attn_dim = cfg.qkv
            obj_dim = cfg.obj_dim + cfg.angle_dim if cfg.decoder_objects else 0
        elif cfg.arch == "speaker_follower":
            self.encoder = SpeakerFollowerEncoder(cfg)
            attn_dim = cfg.hidden
        else:
            self.encoder = EnvDropEncoder(cfg)
            attn_dim = cfg.hidden
        self.decoder = InstructionDecoder(cfg, self.encoder.out_dim, attn_dim, obj_dim)
        # Tagged augmentation: path-mixing texts are joined micro-instructions, longer and
        # flatter than human ones (the embedded world: SAS wrote 42-46 words per instruction
        # with them vs 36-39 without, humans 38). A learnt vector on the decoder input of
        # synthetic items lets the model learn grounding from them without taking on
        # their style; generation never sets it (Caswell et al. 2019, "Tagged back-translation").
        # It is added to every input word, not only the start state: a start-state tag fades
        # along the LSTM (measured: 45.8 words per instruction with it, 42.5 without).
        self.synthetic_tag = nn.Parameter(torch.zeros(cfg.word_emb)) if cfg.tag_synthetic else None

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """``nn.Module.load_state_dict``, refusing state dicts of a different speaker with a
        clear error: the key biases of ``DROPPED_KEYS`` (shift invariance of the softmax
        gave them zero gradient) belong to models that read the views in the panorama's
        frame, not the agent's (``model.data``): such a checkpoint must be retrained, its
        weights mean something else here."""
        stale = sorted(k for k in state_dict if k in DROPPED_KEYS)
        if stale:
            raise ValueError(f"Speaker.load_state_dict: the state dict has {stale}, key biases of a speaker that "
                             "read its views in the panorama's frame; this speaker reads them in the agent's "
                             "frame and has no such biases: retrain the checkpoint")
        return super().load_state_dict(state_dict, strict=strict, assign=assign)

    def num_parameters(self, trainable: bool = True) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable)

    def encode(self, b: dict) -> Encoded:
        enc = self.decoder.memory(self.encoder(b))
        syn = b.get("synthetic")
        if self.synthetic_tag is not None and syn is not None and bool(syn.any()):
            enc.tag = syn.to(self.synthetic_tag.dtype).unsqueeze(-1) * self.synthetic_tag
        return enc

    def decode(self, tokens: torch.Tensor, enc: Encoded, state=None):
        """Teacher-forced: tokens (B,L) -> logits (B,L,V), attention (B,L,T), state."""
        return self.decoder(tokens, enc, state)

    def step(self, tok: torch.Tensor, enc: Encoded, state):
        """One decoding step: tok (B,) -> logits (B,V), attention (B,T), state."""
        return self.decoder.step(tok, enc, state)

    def banned_ids(self, device: torch.device) -> torch.Tensor:
        """Token ids a speaker never writes: <PAD>, <UNK> and <BOS>."""
        return torch.tensor(self.cfg.special_ids[:3], device=device)

    def unroll(self, enc: Encoded, state, first: torch.Tensor, max_len: int, sample: bool = False,
               temperature: float = 1.0, banned_logit: float = NEG_INF, generator: torch.Generator | None = None,
               hidden: bool = False, entropy: bool = False) -> Unrolled:
        """Feed ``first`` (B,) from ``state`` and keep feeding the chosen token: the argmax, or a
        draw (``sample``, RNG ``generator``) from softmax(logits / temperature), with <PAD>,
        <UNK> and <BOS> set to ``banned_logit``. Stops once every row has chosen <EOS>, or after
        ``max_len`` steps. The one decoding loop of greedy decoding, ULS continuations and
        ARL's samples; runs in whatever mode and grad state the caller set. A finite
        ``banned_logit`` keeps the entropy (p log p) of banned tokens at 0 instead of NaN."""
        cfg = self.cfg
        banned = self.banned_ids(first.device)
        tok, alive = first, torch.ones(first.shape[0], dtype=torch.bool, device=first.device)
        toks, alives, lps, hs, ents = [], [], [], [], []
        for _ in range(max_len):
            logits, _, state = self.step(tok, enc, state)
            logp = torch.log_softmax(logits.index_fill(-1, banned, banned_logit) / temperature, -1)
            with torch.no_grad():
                tok = (torch.multinomial(logp.detach().exp(), 1, generator=generator).squeeze(1) if sample
                       else logp.argmax(-1))
            toks.append(tok)
            alives.append(alive)
            lps.append(logp.gather(1, tok.unsqueeze(1)).squeeze(1))
            if hidden:
                hs.append(state[0][0])
            if entropy:
                ents.append(-(logp.exp() * logp).sum(-1))
            alive = alive & (tok != cfg.eos_id)
            if not bool(alive.any()):
                break
        return Unrolled(torch.stack(toks, 1), torch.stack(alives, 1), torch.stack(lps, 1),
                        torch.stack(hs, 1) if hidden else None, torch.stack(ents, 1) if entropy else None)

    def forward(self, b: dict):
        """Teacher forcing over ``b["tokens_in"]``: logits (B,L,V) and decoder attention (B,L,T)."""
        logits, attn, _ = self.decode(b["tokens_in"], self.encode(b))
        return logits, attn


def build_speaker(cfg: SpeakerConfig) -> Speaker:
    return Speaker(cfg)


if __name__ == "__main__":  # print the parameter counts of the paper profiles
    for arch in ("sas", "speaker_follower", "envdrop"):
        m = Speaker(SpeakerConfig.paper(arch))
        print(f"{arch:18s} {m.num_parameters() / 1e6:7.3f}M parameters")

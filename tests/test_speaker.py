"""Speaker model, vocabulary, data items, losses and decoding (tiny configs, CPU)."""
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from model.config import SpeakerConfig, TrainConfig
from model.data import ArrayFeatureProvider, SpeakerDataset, collate, random_batch
from model.decode import beam_search, generate, greedy_decode
from model.losses import (greedy_continuation, lm_loss, repeated_ngram_mask, speaker_loss, tal_loss,
                          uls_candidates, uls_loss, unlikelihood)
from model.speaker import Speaker, view_adjacency
from model.instruction_vocab import BOS, EOS, PAD, SPECIALS, UNK, Vocab, tokenize
from pipeline.errors import InputError

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
needs_data = pytest.mark.skipif(not (DATA / "R2R" / "R2R_train.json").exists(), reason="shared data absent")
torch.set_num_threads(1)  # tiny tensors: threads only add contention on the shared 2-core box
ARCHS = ("sas", "speaker_follower", "envdrop")
# sas+objects: SAS with the object-level decoder attention; sas+residual: with the residual around BiLSTM_VA
CASES = ARCHS + ("sas+objects", "sas+residual")


# ---------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def real():
    """Two val_seen scans of FGR2R (sub-instructions + chunk_view) and their graphs."""
    if not (DATA / "FGR2R" / "FGR2R_val_seen.json").exists():
        pytest.skip("shared data absent")
    from pipeline.dataset.connectivity import read_connectivity
    from pipeline.dataset.r2r_json import read_fgr2r

    paths, instr = read_fgr2r(DATA / "FGR2R" / "FGR2R_val_seen.json", "val_seen")
    scans = sorted(paths["scan"].unique())[:2]
    paths = paths[paths["scan"].isin(scans)].reset_index(drop=True)
    instr = instr[instr["path_id"].isin(paths["path_id"])].reset_index(drop=True)
    viewpoints, edges = read_connectivity(DATA / "connectivity", scans=scans)
    keys = sorted({(s, v) for s, p in zip(paths["scan"], paths["path"]) for v in p})
    provider = ArrayFeatureProvider.random(keys, seed=0)
    vocab = Vocab.build(instr["text"], min_count=1)
    return dict(paths=paths, instr=instr, viewpoints=viewpoints, edges=edges, provider=provider, vocab=vocab)


def make_ds(real, **kw):
    args = dict(max_steps=20, max_len=80)
    args.update(kw)
    return SpeakerDataset(real["paths"], real["instr"], real["edges"], real["viewpoints"], real["provider"],
                          real["vocab"], **args)


def tiny_cfg(arch="sas", vocab_size=40, **kw):
    if arch == "sas+objects":
        arch, kw = "sas", {"decoder_objects": True, **kw}
    if arch == "sas+residual":
        arch, kw = "sas", {"va_residual": True, **kw}
    return SpeakerConfig(arch=arch, vocab_size=vocab_size, **kw)


# ---------------------------------------------------------------------------- vocabulary
def test_tokenize_r2r_convention():
    assert tokenize("Walk past the TV, then turn left!? Wait... at the door's end.") == [
        "walk", "past", "the", "tv", ",", "then", "turn", "left", "!", "?", "wait", "...", "at", "the",
        "door", "'", "s", "end", "."]


def test_tokenize_is_the_uncached_rule():
    """tokenize caches the tokens of each piece of the split; the rule written out per character
    gives the same tokens on every kind of piece (words, runs of dots, mixed punctuation, spaces)."""
    import re
    import string

    def rule(text):
        out = []
        for piece in re.split(r"(\W+)", text.strip().lower()):
            piece = piece.strip()
            if piece and all(c in string.punctuation for c in piece) and any(c != "." for c in piece):
                out.extend(piece)
            elif piece:
                out.append(piece)
        return out

    rng = np.random.default_rng(0)
    alphabet = list("abcXYZ019 .,!?'-_()\t\n") + ["...", "  ", "e\u0301", "\u00e9", "--"]
    texts = ["".join(rng.choice(alphabet, rng.integers(0, 30))) for _ in range(3000)]
    for t in texts + texts:  # twice: the second pass is served from the cache
        assert tokenize(t) == rule(t), t


@needs_data
def test_vocab_r2r_train_matches_published():
    v = Vocab.from_r2r_json(DATA / "R2R" / "R2R_train.json")
    ref = (DATA / "glove" / "train_vocab.txt").read_text().splitlines()
    ref_words = [w for w in ref if w not in ("<PAD>", "<UNK>", "<EOS>")]
    assert len(ref_words) == 988 and len(v) == 988 + len(SPECIALS) == 992
    assert set(v.words) == set(ref_words)
    assert v.itos[:4] == list(SPECIALS) and (PAD, UNK, BOS, EOS) == (0, 1, 2, 3)
    assert v.words[:3] == ["the", ".", "and"]
    # most frequent first
    texts = [t for r in json.loads((DATA / "R2R" / "R2R_train.json").read_text()) for t in r["instructions"]]
    counts = pd.Series([w for t in texts for w in tokenize(t)]).value_counts()
    c = counts[v.words].to_numpy()
    assert (np.diff(c) <= 0).all() and c.min() >= 5
    assert Vocab.from_json(v.to_json()) == v and v.fingerprint() == Vocab.from_json(v.to_json()).fingerprint()
    assert v.encode("walk to the zzzqqq") == [v.stoi["walk"], v.stoi["to"], v.stoi["the"], UNK]
    assert v.decode([BOS, v.stoi["walk"], EOS, v.stoi["the"]]) == ["walk"]


# ---------------------------------------------------------------------------- model
def test_paper_parameter_counts():
    n = Speaker(SpeakerConfig.paper()).num_parameters()
    print(f"SAS paper config: {n:,} parameters")
    assert abs(n - 14.3e6) / 14.3e6 < 0.03
    for arch in ("speaker_follower", "envdrop"):
        assert 5e6 < Speaker(SpeakerConfig.paper(arch)).num_parameters() < 14.3e6


def test_view_affinity_grid():
    adj = view_adjacency(36)
    assert adj.shape == (36, 36) and torch.equal(adj, adj.T)
    assert set(torch.nonzero(adj[0]).flatten().tolist()) == {0, 1, 11, 12, 13, 23}
    assert int(adj[18].sum()) == 9  # middle row: 8 neighbours + self
    m = Speaker(tiny_cfg(affinity="learnt")).encoder.pano.affinity()
    assert torch.allclose(m.sum(1), torch.ones(36)) and (m[0, 1] > m[0, 6])


@pytest.mark.parametrize("variant", [dict(), dict(affinity="learnt"), dict(object_pool="max"),
                                     dict(use_structural=False, use_semantic=False, use_room=False),
                                     dict(pano_norm="none"), dict(pano_norm="batch"), dict(room_dropout=0.5)])
def test_folded_panoramic_attention_equals_direct_formula(variant):
    cfg = tiny_cfg(**variant)
    m = Speaker(cfg)
    b = random_batch(cfg, 3, 4, 6, seed=1, ragged=True)
    pano = m.encoder.pano
    h_a = torch.randn(3, 4, cfg.enc_hidden)
    for training in (False, True):
        m.train(training)
        torch.manual_seed(5)
        g_fold, alpha = pano(h_a, b)
        torch.manual_seed(5)  # same feature-dropout masks
        g_direct = pano.forward_direct(h_a, b)
        assert torch.allclose(g_fold, g_direct, atol=1e-5), (training, (g_fold - g_direct).abs().max())
        assert torch.allclose(alpha.sum(-1), torch.ones(3, 4))


def test_pano_diagnostics_detect_a_dead_gate():
    cfg = tiny_cfg(dropout=0.0, feat_dropout=0.0)
    torch.manual_seed(0)
    m = Speaker(cfg).eval()
    b = random_batch(cfg, 4, 5, 6, seed=2, ragged=True)
    alive = m.encoder.diagnostics(b)
    assert alive["pano_g_std"] > 0.02 and 1 / cfg.n_views <= alive["pano_attn_max"] <= 1
    with torch.no_grad():  # a saturated tanh gate: g_t is the same for every step and path
        m.encoder.pano.gate.bias.fill_(50.0)
    assert m.encoder.diagnostics(b)["pano_g_std"] < 1e-6


def test_actions_reach_the_decoder_without_the_panoramic_gate():
    """With g_t constant (a dead gate) and a uniform step attention, the printed formula
    c_w = alpha_w h^a still carries the actions to BiLSTM_VA (values from h^v would not:
    h^v is then the same for every path)."""
    cfg = tiny_cfg(dropout=0.0, feat_dropout=0.0)
    torch.manual_seed(0)
    m = Speaker(cfg).eval()
    with torch.no_grad():
        m.encoder.pano.gate.weight.zero_()
        m.encoder.q_a.weight.zero_()
        m.encoder.q_a.bias.zero_()
    b = random_batch(cfg, 2, 4, 6, seed=4)
    b2 = dict(b, actions=torch.flip(b["actions"], [0]))   # same views, other actions
    with torch.no_grad():
        h_v = [m.encoder.lstm_v(m.encoder.panoramic(x)[1])[0] for x in (b, b2)]
        x, y = m.encoder(b).ctx, m.encoder(b2).ctx
    assert torch.allclose(*h_v, atol=1e-6)  # the gate is dead: h^v knows nothing of the actions
    assert (x - y).abs().max() > 1e-3


@pytest.mark.parametrize("enc_hidden", [64, 32])
def test_va_residual_adds_the_fused_step_feature_to_the_decoder_memory(enc_hidden):
    """va_residual: the memory is h^va + W h~ on the valid steps (W = identity when the sizes
    match, so the state dict is the paper's), padding stays zero, and the initial decoder state
    is BiLSTM_VA's as without it."""
    cfg = tiny_cfg(dropout=0.0, feat_dropout=0.0, enc_hidden=enc_hidden)
    torch.manual_seed(0)
    plain = Speaker(cfg).eval()
    res = Speaker(cfg.replace(va_residual=True)).eval()
    extra = set(res.state_dict()) - set(plain.state_dict())
    assert extra == (set() if enc_hidden == cfg.hidden else {"encoder.skip.weight"})
    res.load_state_dict({**res.state_dict(), **plain.state_dict()})
    b = random_batch(cfg, 3, 5, 6, seed=7, ragged=True)
    fused = []
    hook = res.encoder.fuse.register_forward_hook(lambda mod, inp, out: fused.append(torch.tanh(out)))
    with torch.no_grad():
        e0, e1 = plain.encode(b), res.encode(b)
    hook.remove()
    m = b["step_mask"]
    diff = e1.ctx - e0.ctx
    assert float(diff[~m].abs().max()) == 0.0
    assert torch.allclose(diff[m], res.encoder.skip(fused[0])[m], atol=1e-6)
    assert float(diff[m].abs().max()) > 1e-2
    assert torch.equal(e0.state[0], e1.state[0]) and torch.equal(e0.state[1], e1.state[1])


def test_room_dropout_drops_whole_items_in_training_only():
    cfg = tiny_cfg(dropout=0.0, feat_dropout=0.0, room_dropout=0.5)
    torch.manual_seed(0)
    m = Speaker(cfg)
    b = random_batch(cfg, 16, 4, 6, seed=5)
    b["room_sem_mask"] = torch.ones_like(b["room_sem_mask"])
    pano = m.encoder.pano
    h_a = torch.randn(16, 4, cfg.enc_hidden)
    none = dict(b, room_sem_mask=torch.zeros_like(b["room_sem_mask"]))
    m.eval()
    g_full, _ = pano(h_a, b)
    g_none, _ = pano(h_a, none)
    assert torch.allclose(pano(h_a, b)[0], g_full)          # no dropout at evaluation
    m.train()
    torch.manual_seed(1)
    g, _ = pano(h_a, b)
    dropped = [bool(torch.allclose(g[i], g_none[i], atol=1e-6)) for i in range(16)]
    kept = [bool(torch.allclose(g[i], g_full[i], atol=1e-6)) for i in range(16)]
    assert all(d != k for d, k in zip(dropped, kept)) and 0 < sum(dropped) < 16
    with pytest.raises(ValueError, match="room_dropout"):
        tiny_cfg(room_dropout=1.0)


def test_synthetic_tag_changes_only_tagged_items():
    cfg = tiny_cfg(dropout=0.0, feat_dropout=0.0)
    torch.manual_seed(0)
    m = Speaker(cfg).eval()
    b = random_batch(cfg, 3, 4, 6, seed=3)
    plain, _ = m(b)
    with torch.no_grad():
        m.synthetic_tag.fill_(0.5)
    b["synthetic"] = torch.tensor([True, False, False])
    tagged, _ = m(b)
    assert not torch.allclose(tagged[0], plain[0]) and torch.allclose(tagged[1:], plain[1:], atol=1e-6)
    # step-wise decoding sees the same tag as teacher forcing
    enc = m.encode(b)
    logits, _, _ = m.step(b["tokens_in"][:, 0], enc, enc.state)
    assert torch.allclose(logits, tagged[:, 0], atol=1e-5)
    del b["synthetic"]  # generation never tags
    assert torch.allclose(m(b)[0], plain)
    # the tag learns from tagged items only
    b["synthetic"] = torch.tensor([True, False, False])
    m.train()
    logits, _ = m(b)
    lm_loss(logits, b["targets"]).backward()
    assert m.synthetic_tag.grad is not None and m.synthetic_tag.grad.abs().sum() > 0
    assert Speaker(tiny_cfg(tag_synthetic=False)).synthetic_tag is None


def test_switches_change_parameters():
    full = Speaker(tiny_cfg()).num_parameters()
    for sw in ("use_structural", "use_semantic", "use_room"):
        assert Speaker(tiny_cfg(**{sw: False})).num_parameters() < full


@pytest.mark.parametrize("arch", CASES)
def test_forward_shapes_and_padding_invariance(arch):
    cfg = tiny_cfg(arch)
    torch.manual_seed(0)
    m = Speaker(cfg).eval()
    b = random_batch(cfg, 4, 6, 9, seed=2, ragged=True)
    torch.set_grad_enabled(False)
    try:
        _padding_checks(m, b, cfg)
    finally:
        torch.set_grad_enabled(True)


def _padding_checks(m, b, cfg):
    logits, attn = m(b)
    assert logits.shape == (4, 9, cfg.vocab_size) and attn.shape == (4, 9, 6)
    assert torch.isfinite(logits).all()
    pad = ~b["step_mask"]
    assert float(attn.masked_select(pad.unsqueeze(1).expand_as(attn)).abs().sum()) == 0.0
    # an item decoded alone equals the same item padded inside the batch
    j = int(torch.argmin(b["n_steps"]))
    T, L = int(b["n_steps"][j]), int((b["targets"][j] != PAD).sum())
    step_keys = ("actions", "step_mask", "views", "objects", "object_mask", "view_sem", "view_sem_mask",
                 "room_sem", "room_sem_mask")
    one = {k: b[k][j:j + 1, :T] for k in step_keys}
    one.update({k: b[k][j:j + 1, :L] for k in ("tokens_in", "targets", "tal_mask")})
    one.update(tal=b["tal"][j:j + 1, :L, :T], n_steps=b["n_steps"][j:j + 1])
    l1, a1 = m(one)
    assert torch.allclose(l1[0], logits[j, :L], atol=1e-5)
    assert torch.allclose(a1[0], attn[j, :L, :T], atol=1e-6)


@pytest.mark.parametrize("arch", CASES)
def test_stepwise_decoder_equals_teacher_forcing(arch):
    cfg = tiny_cfg(arch)
    torch.manual_seed(0)
    m = Speaker(cfg).eval()
    b = random_batch(cfg, 3, 5, 7, seed=8, ragged=True)
    with torch.no_grad():
        enc = m.encode(b)
        logits, attn, _ = m.decode(b["tokens_in"], enc)
        state = enc.state
        for t in range(7):
            lt, at, state = m.step(b["tokens_in"][:, t], enc, state)
            assert torch.allclose(lt, logits[:, t], atol=1e-5) and torch.allclose(at, attn[:, t], atol=1e-6)


@pytest.mark.parametrize("arch", CASES)
def test_training_step_reduces_loss(arch):
    cfg = tiny_cfg(arch, dropout=0.0, feat_dropout=0.0)
    torch.manual_seed(0)
    m = Speaker(cfg)
    b = random_batch(cfg, 4, 5, 8, seed=3, ragged=True)
    opt = torch.optim.AdamW(m.parameters(), lr=3e-3)
    tc = TrainConfig(uls_len=6)
    rng = np.random.default_rng(0)
    first = None
    for i in range(25):
        loss, stats = speaker_loss(m, b, tc, rng, i)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = stats["lm"] if first is None else first
        assert set(stats) >= {"lm", "tal", "uls", "loss"}
    assert stats["lm"] < 0.8 * first


def test_decoder_objects_read_single_objects_and_survive_a_path_without_any():
    cfg = tiny_cfg("sas+objects", dropout=0.0, feat_dropout=0.0)
    torch.manual_seed(4)
    m = Speaker(cfg).eval()
    b = random_batch(cfg, 3, 4, 6, seed=9, ragged=True)
    with torch.no_grad():
        enc = m.encode(b)
        feat, step, mask = enc.objects
        n_valid = (b["object_mask"] & b["step_mask"][:, :, None, None]).sum((1, 2, 3))
        assert torch.equal(mask.sum(1), n_valid) and feat.shape[1] == int(n_valid.max())
        assert bool((step[mask] < b["n_steps"].unsqueeze(1).expand_as(step)[mask]).all())
        base, _ = m(b)
        # the folded attention equals the formula: keys W_k x + W_s h^va_step, values W_v x, sentinel
        d = m.decoder
        h = torch.randn(3, 5, cfg.hidden)
        k = d.obj_key(feat) + d.obj_key_step(enc.ctx.gather(1, step.unsqueeze(-1).expand(*step.shape, enc.ctx.shape[-1])))
        sc = torch.cat([(d.obj_query(h) @ d.obj_sentinel).unsqueeze(-1),
                        (d.obj_query(h) @ k.transpose(1, 2)).masked_fill(~mask.unsqueeze(1), float("-inf"))], -1)
        a = torch.softmax(sc * d.scale, -1)
        direct = a[..., 1:] @ d.obj_value(feat)       # the sentinel's value is zero
        assert torch.allclose(d.object_context(h, enc), direct, atol=1e-5)
        # one object's features change -> that item's words change, the others' do not
        i = int(n_valid.argmax())
        t, v, k = [int(x[0]) for x in torch.nonzero(b["object_mask"][i] & b["step_mask"][i, :, None, None])[:1].T]
        b2 = {**b, "objects": b["objects"].clone()}
        b2["objects"][i, t, v, k, :-cfg.obj_geo_dim] += 3.0
        moved, _ = m(b2)
        assert not torch.allclose(moved[i], base[i], atol=1e-4)
        others = [j for j in range(3) if j != i]
        assert torch.allclose(moved[others], base[others], atol=1e-6)
        # no object anywhere: only the sentinel is there, the output stays finite
        b3 = {**b, "object_mask": torch.zeros_like(b["object_mask"])}
        assert torch.isfinite(m(b3)[0]).all()
    # the baselines have no objects: the switch is SAS's only
    sf = tiny_cfg("speaker_follower")
    assert Speaker(sf.replace(decoder_objects=True)).num_parameters() == Speaker(sf.replace(decoder_objects=False)).num_parameters()


# ---------------------------------------------------------------------------- data
@needs_data
def test_dataset_items_actions_tokens_alignment(real):
    ds = make_ds(real)
    assert len(ds) == len(real["instr"]) and ds.n_truncated == 0
    i = 0
    it = ds[i]
    row = real["instr"].iloc[i]
    path = real["paths"].set_index("path_id").loc[row["path_id"]]
    T = len(path["path"])
    assert it["views"].shape == (T, 36, 64) and it["actions"].shape == (T, 4)
    # E_a from the edges table, heading relative to the previous move (first: the path heading)
    e = real["edges"].set_index(["src", "dst"])
    prev = path["heading"]
    for t in range(T - 1):
        g = e.loc[(path["path"][t], path["path"][t + 1])]
        want = [math.cos(g["elevation"]), math.sin(g["elevation"]), math.cos(g["heading"] - prev),
                math.sin(g["heading"] - prev)]
        np.testing.assert_allclose(it["actions"][t], want, atol=1e-6)
        prev = g["heading"]
    assert not it["actions"][-1].any()  # STOP = zeros
    # tokens = the instruction text's tokens (punctuation kept, unlike FGR2R's sub-instructions);
    # each word's span = the chunk_view of the sub-instruction holding it, punctuation = the
    # previous word's (checked by walking the sub-instructions' words in step with the text)
    subs, chunks = row["sub_instructions"], row["chunk_view"]
    words = tokenize(row["text"])
    assert ds.vocab.decode(it["tokens"]) == words and it["tokens"][0] == BOS and it["tokens"][-1] == EOS
    sub_words = [(w, k) for k, sub in enumerate(subs) for w in tokenize(sub) if w.isalnum()]
    assert [w for w in words if w.isalnum()] == [w for w, _ in sub_words]  # the fixture's row has the same words
    owner, pos = [], 0
    for w in words:
        if w.isalnum():
            owner.append(sub_words[pos][1])
            pos += 1
        else:
            owner.append(owner[-1])
    want = (np.asarray(chunks) - 1)[owner]
    np.testing.assert_array_equal(it["tal_span"][:-1], want)
    assert (it["tal_span"][-1] == -1).all()
    b = collate([ds[0], ds[3], ds[7]])
    Tm = int(b["n_steps"].max())
    assert b["views"].shape[:2] == (3, Tm) and b["tal"].shape == (3, b["targets"].shape[1], Tm)
    tal0 = b["tal"][0].numpy()
    for j, (s, e_) in enumerate(want):
        assert tal0[j, s:e_ + 1].all() and tal0[j].sum() == e_ - s + 1
    assert not b["tal_mask"][0, len(words)]  # <EOS> target has no alignment
    assert b["targets"][0, len(words)] == EOS and (b["targets"][0, len(words) + 1:] == PAD).all()


def test_sub_instruction_of_each_word_survives_dropped_and_changed_words():
    from model.data import _sub_of_words

    subs = [["walk", "into", "bedroom"], ["walk", "past", "bedroom", "door"]]
    words = "walk into the bedroom . then walk past bedroom door .".split()
    np.testing.assert_array_equal(_sub_of_words(words, subs), [0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(_sub_of_words(", go right".split(), [["go", "right"]]), [0, 0, 0])
    np.testing.assert_array_equal(_sub_of_words("a b".split(), [["x"], ["y"]]), [0, 0])  # nothing matches


@needs_data
def test_dataset_without_chunks_masks_alignment(real):
    instr = real["instr"].assign(sub_instructions=[[] for _ in range(len(real["instr"]))], chunk_view=None)
    ds = SpeakerDataset(real["paths"], instr, real["edges"], real["viewpoints"], real["provider"], real["vocab"])
    it = ds[0]
    assert ds.vocab.decode(it["tokens"]) == tokenize(instr["text"].iloc[0])
    assert (it["tal_span"] == -1).all()


@needs_data
def test_dataset_truncation_counted(real):
    ds = make_ds(real, max_len=12)
    long = (ds.items["n_tokens"] >= 12) & ds.items["truncated"]
    assert ds.n_truncated == int(ds.items["truncated"].sum()) > 0
    assert (ds.items["n_tokens"] <= 12).all() and long.any()
    i = int(np.flatnonzero(ds.items["truncated"])[0])
    assert len(ds[i]["tokens"]) == 13 and ds[i]["tokens"][-1] == EOS


@needs_data
def test_dataset_bad_input_errors(real):
    with pytest.raises(InputError, match="max_steps=3"):
        make_ds(real, max_steps=3)
    bad_edges = real["edges"].iloc[1:]  # drop one edge a path may use: use a path's own first hop
    p0 = real["paths"]["path"].iloc[0]
    bad_edges = real["edges"][~((real["edges"]["src"] == p0[0]) & (real["edges"]["dst"] == p0[1]))]
    with pytest.raises(InputError, match="edge"):
        SpeakerDataset(real["paths"], real["instr"], bad_edges, real["viewpoints"], real["provider"], real["vocab"])
    bad_chunks = real["instr"].copy()
    bad_chunks.at[0, "chunk_view"] = [[1, 2], [2, 99], [3, 4]][: len(bad_chunks.at[0, "sub_instructions"])]
    with pytest.raises(InputError, match="chunk_view"):
        SpeakerDataset(real["paths"], bad_chunks, real["edges"], real["viewpoints"], real["provider"], real["vocab"])
    # NaN in a feature array: clear error naming the viewpoint and field
    arrays = {k: dict(v) for k, v in real["provider"]._arrays.items()}
    key = (real["paths"]["scan"].iloc[0], p0[1])
    arrays[key]["views"] = arrays[key]["views"].copy()
    arrays[key]["views"][3, 5] = np.nan
    prov = ArrayFeatureProvider(arrays, real["provider"].dims)
    ds = SpeakerDataset(real["paths"], real["instr"], real["edges"], real["viewpoints"], prov, real["vocab"])
    with pytest.raises(InputError, match=r"views.*finite"):
        ds[0]


# ---------------------------------------------------------------------------- losses
def test_repeated_ngram_mask():
    seq = torch.tensor([[1, 2, 3, 4, 1, 2, 3, 4, 5]])
    valid = torch.ones_like(seq, dtype=torch.bool)
    assert repeated_ngram_mask(seq, valid, 4)[0].nonzero().flatten().tolist() == [7]
    assert repeated_ngram_mask(seq, valid, 2)[0].nonzero().flatten().tolist() == [5, 6, 7]
    assert repeated_ngram_mask(torch.tensor([[7, 7, 7, 7, 7]]), torch.ones(1, 5, dtype=torch.bool), 2)[0].tolist() \
        == [False, False, True, True, True]
    valid[0, 6] = False
    assert repeated_ngram_mask(seq, valid, 2)[0].nonzero().flatten().tolist() == [5]


def test_lm_and_tal_losses_by_hand():
    logits = torch.randn(2, 3, 5)
    tgt = torch.tensor([[1, 2, PAD], [3, PAD, PAD]])
    lp = torch.log_softmax(logits, -1)
    want = -(lp[0, 0, 1] + lp[0, 1, 2] + lp[1, 0, 3]) / 3
    assert torch.allclose(lm_loss(logits, tgt), want)
    attn = torch.tensor([[[0.7, 0.3]], [[0.5, 0.5]]])
    gold = torch.tensor([[[1.0, 0.0]], [[0.0, 1.0]]])
    tal_mask = torch.tensor([[True], [False]])
    step_mask = torch.ones(2, 2, dtype=torch.bool)
    assert torch.allclose(tal_loss(attn, gold, tal_mask, step_mask), -(math.log(0.7) + math.log(0.7)) / 2 * torch.ones(()))


def test_uls_penalises_repetition_with_gradient():
    cfg = tiny_cfg(vocab_size=12, dropout=0.0, feat_dropout=0.0)
    torch.manual_seed(0)
    m = Speaker(cfg)
    with torch.no_grad():  # make the decoder love one token: greedy output repeats it
        m.decoder.out.bias.zero_()
        m.decoder.out.bias[7] = 8.0
    b = random_batch(cfg, 2, 4, 10, seed=0)
    enc = m.encode(b)
    _, _, st = m.decode(b["tokens_in"][:, :3], enc)
    loss, stats = uls_loss(m, enc, b["tokens_in"], st, 3, n=4, cont_len=8)
    assert stats["uls_rep_rate"] > 0.4 and loss.item() > 1.0
    loss.backward()
    assert m.decoder.out.bias.grad[7] > 0  # gradient pushes the repeated token down
    # the truncated grad pass equals scoring the whole continuation
    with torch.no_grad():
        cont = greedy_continuation(m, enc, b["tokens_in"][:, 3], st, 8)
        cand, valid = uls_candidates(cont, 4)
        full, _, _ = m.decode(torch.cat([b["tokens_in"][:, 3:4], cont[:, :-1]], 1), enc, st)
        assert loss.item() == pytest.approx(unlikelihood(full, cont, cand, int(valid.sum())).item(), rel=1e-5)
    # no repeats (the model ends at once): no candidates, zero loss
    with torch.no_grad():
        m.decoder.out.bias[EOS] = 50.0
    zero, stats = uls_loss(m, enc, b["tokens_in"], st, 3, n=4, cont_len=8)
    assert zero.item() == 0.0 and stats["uls_candidates"] == 0


def test_student_forcing_runs():
    cfg = tiny_cfg()
    m = Speaker(cfg)
    b = random_batch(cfg, 3, 4, 7, seed=4, ragged=True)
    tc = TrainConfig(forcing="student", student_mode="argmax", uls_len=5)
    loss, stats = speaker_loss(m, b, tc, np.random.default_rng(0))
    loss.backward()
    assert math.isfinite(stats["loss"]) and m.decoder.embedding.weight.grad is not None


# ---------------------------------------------------------------------------- decoding
@pytest.mark.parametrize("arch", CASES)
def test_greedy_equals_beam_width_one_and_unk_masked(arch):
    cfg = tiny_cfg(arch, vocab_size=30)
    torch.manual_seed(1)
    m = Speaker(cfg)
    with torch.no_grad():
        m.decoder.out.bias[UNK] = 50.0  # the model "wants" <UNK>: it must never come out
    b = random_batch(cfg, 4, 5, 6, seed=5, ragged=True)
    g, gs = greedy_decode(m, b, max_len=12)
    bm, bs = beam_search(m, b, width=1, max_len=12, length_penalty=0.0)
    assert g == bm and torch.allclose(gs, bs, atol=1e-5)
    b5, _ = beam_search(m, b, width=5, max_len=12)
    for seqs in (g, b5):
        assert len(seqs) == 4
        assert all(len(s) <= 12 and UNK not in s and PAD not in s and BOS not in s and EOS not in s for s in seqs)
    assert m.training  # decoding restores the mode


def _rescore(m, b, seqs, finished):
    """Sum log p of decoded sequences under teacher forcing (same masked softmax as decoding)."""
    out = []
    with torch.no_grad():
        m.eval()
        enc = m.encode(b)
        for i, (s, fin) in enumerate(zip(seqs, finished)):
            tgt = s + ([EOS] if fin else [])
            inp = torch.tensor([[BOS] + tgt[:-1]])
            logits, _, _ = m.decode(inp, enc.index_select(torch.tensor([i])))
            logits[..., [PAD, UNK, BOS]] = float("-inf")
            lp = torch.log_softmax(logits[0], -1)
            out.append(float(lp[torch.arange(len(tgt)), torch.tensor(tgt)].sum()))
    return torch.tensor(out)


@pytest.mark.parametrize("arch", ["sas", "sas+objects"])
def test_decoding_scores_match_teacher_forced_rescoring(arch):
    cfg = tiny_cfg(arch, vocab_size=25)
    torch.manual_seed(3)
    m = Speaker(cfg)
    with torch.no_grad():
        m.decoder.out.bias[EOS] = 2.0  # finish within max_len
    b = random_batch(cfg, 5, 4, 5, seed=7, ragged=True)
    g, gs = greedy_decode(m, b, max_len=30)
    bm, bs = beam_search(m, b, width=4, max_len=30, length_penalty=0.0)
    fin = [len(s) < 30 for s in g]
    assert torch.allclose(_rescore(m, b, g, fin), gs, atol=1e-4)
    assert torch.allclose(_rescore(m, b, bm, [len(s) < 30 for s in bm]), bs, atol=1e-4)
    assert (bs >= gs - 1e-4).sum() >= 4  # beam search usually finds at least greedy's likelihood


@needs_data
def test_generate_one_per_path(real):
    ds = make_ds(real)
    cfg = tiny_cfg(vocab_size=len(ds.vocab)).with_dims(ds.dims)
    m = Speaker(cfg)
    df = generate(m, ds, ds.vocab, "beam", batch_size=8, max_len=10, width=3)
    assert list(df.columns) == ["path_id", "instr_id", "decoding", "text"]
    assert len(df) == real["paths"]["path_id"].nunique() and (df["decoding"] == "beam3").all()


def test_checkpoint_of_another_config_layout_is_refused_naming_the_file(tmp_path):
    """No layout is converted: a stored config with a switch this version has not (the step
    attention's values from h^v), or without one it has, is refused with an InputError that
    names the file and the fields, before any model is built."""
    from model.train import CKPT_FORMAT, load_speaker

    cfg = tiny_cfg()
    m = Speaker(cfg)
    good = {"format": CKPT_FORMAT, "model": m.state_dict(), "model_config": cfg.to_dict(),
            "train_config": TrainConfig().to_dict(), "vocab": Vocab.build(["walk ahead"], min_count=1).to_json()}
    torch.save(good, tmp_path / "good.pt")
    assert load_speaker(tmp_path / "good.pt")[2] == cfg
    cases = {"removed.pt": ("model_config", {**cfg.to_dict(), "temporal_values": "panoramic"}, "temporal_values"),
             "added.pt": ("model_config", {k: v for k, v in cfg.to_dict().items() if k != "pano_norm"}, "pano_norm"),
             "train.pt": ("train_config", {**TrainConfig().to_dict(), "uls_rate": 0.5}, "uls_rate"),
             "invalid.pt": ("model_config", {**cfg.to_dict(), "arch": "transformer"}, "transformer")}
    for name, (key, stored, named) in cases.items():
        torch.save({**good, key: stored}, tmp_path / name)
        with pytest.raises(InputError, match=rf"{name}: field '{key}': expected .*{named}") as e:
            load_speaker(tmp_path / name)
        assert e.value.file == str(tmp_path / name) and e.value.field == key
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['affinity_self'\]"):
        SpeakerConfig.from_dict({**cfg.to_dict(), "affinity_self": 1.0})


@pytest.mark.parametrize("arch", ["sas", "speaker_follower", "envdrop"])
def test_unroll_is_the_one_decoding_loop(arch):
    """Greedy decoding, ULS continuations and ARL samples all come from Speaker.unroll: a row's
    tokens count up to its first <EOS>, banned tokens never come out, and a draw with a seeded
    generator repeats."""
    cfg = tiny_cfg(arch)
    torch.manual_seed(0)
    m = Speaker(cfg).eval()
    b = random_batch(cfg, 5, 4, 8, seed=2, ragged=True)
    enc = m.encode(b)
    first = torch.full((5,), BOS, dtype=torch.long)
    with torch.no_grad():
        u = m.unroll(enc, enc.state, first, 30)
        ids, score = greedy_decode(m, b, max_len=30)
        assert ids == [r[: r.index(EOS)] if EOS in r else r for r in u.tokens.tolist()]
        assert torch.allclose(score, (u.logp * u.alive).sum(1), atol=1e-5)
        assert torch.equal(greedy_continuation(m, enc, first, enc.state, 30), u.tokens)
        # alive: True up to and including each row's first <EOS>, False after it
        is_eos = u.tokens == EOS
        assert torch.equal(u.alive, (is_eos.cumsum(1) - is_eos.long()) == 0)
        draws = [m.unroll(enc, enc.state, first, 30, sample=True, temperature=2.0, banned_logit=-1e9,
                          generator=torch.Generator().manual_seed(3), entropy=True) for _ in range(2)]
    assert torch.equal(draws[0].tokens, draws[1].tokens)
    assert not torch.isin(draws[0].tokens, torch.tensor([PAD, UNK, BOS])).any()
    assert torch.isfinite(draws[0].entropy).all() and (draws[0].entropy > 0).all()

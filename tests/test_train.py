"""Speaker training loop: quick metrics, exact resume, checkpoint checks, logs."""

import numpy as np
import pandas as pd
import pytest
import torch

from model.config import SpeakerConfig, TrainConfig
from model.data import SpeakerDataset, collate
from model.train import (EpochSampler, MixedSampler, load_checkpoint, load_speaker, lr_lambda, quick_bleu4, quick_cider,
                         train_speaker)
from model.instruction_vocab import Vocab
from pipeline.errors import InputError
from speaker_data import fgr2r_speaker_data

torch.set_num_threads(1)


class Killed(Exception):
    pass


@pytest.fixture(scope="module")
def data():
    return fgr2r_speaker_data(lambda paths: sorted(paths["scan"].unique())[:2],
                              {"n_views": 36, "view": 24, "max_objects": 3, "object": 10, "sem": 12},
                              n_val_paths=4, max_len=40)


MODEL = SpeakerConfig(hidden=24, enc_hidden=24, qkv=16, word_emb=16, action_emb=8)


def tcfg(**kw):
    args = dict(iterations=20, batch_size=4, lr=2e-3, schedule="cosine", warmup=3, val_every=10, ckpt_every=5,
                val_max_paths=4, val_max_instructions=8, uls_len=6, decode_max_len=12, progress_bar=False,
                log_every=1)
    args.update(kw)
    return TrainConfig(**args)


# ---------------------------------------------------------------------------- metrics
def test_quick_metrics_match_pycocoevalcap():
    Bleu = pytest.importorskip("pycocoevalcap.bleu.bleu").Bleu
    Cider = pytest.importorskip("pycocoevalcap.cider.cider").Cider
    rng = np.random.default_rng(0)
    words = "walk turn left right the door stop at into room go past".split()
    hyps = [list(rng.choice(words, rng.integers(12, 25))) for _ in range(15)]
    refs = [[list(rng.choice(words, rng.integers(12, 25))) for _ in range(3)] for _ in range(15)]
    gts = {i: [" ".join(r) for r in rs] for i, rs in enumerate(refs)}
    res = {i: [" ".join(h)] for i, h in enumerate(hyps)}
    assert quick_bleu4(hyps, refs) == pytest.approx(Bleu(4).compute_score(gts, res, verbose=0)[0][3], rel=1e-9)
    assert quick_cider(hyps, refs) == pytest.approx(Cider().compute_score(gts, res)[0], rel=1e-9)
    same = [["walk", "to", "the", "door", "and", "stop"]]
    assert quick_bleu4(same, [same]) == pytest.approx(1.0)


def test_epoch_sampler_replays_from_state():
    a = EpochSampler(10, seed=3)
    first = [a.next(4) for _ in range(3)]           # crosses the epoch boundary
    assert sorted(np.concatenate(first)[:10].tolist()) == list(range(10))
    b = EpochSampler(10, seed=3)
    b.next(4)
    c = EpochSampler(10, seed=3)
    c.load_state_dict(b.state_dict())
    np.testing.assert_array_equal(c.next(8), np.concatenate(first[1:]))


def test_mixed_sampler_keeps_the_share_and_replays_from_state():
    main, aux = np.arange(0, 30), np.arange(30, 40)
    a = MixedSampler(main, aux, share=0.25, seed=5)
    batches = [a.next(6) for _ in range(20)]        # 1.5 aux items per batch: carried over
    n_aux = [int((b >= 30).sum()) for b in batches]
    assert sum(n_aux) == 30 and set(n_aux) == {1, 2}
    assert all(len(b) == 6 for b in batches)
    flat = np.concatenate(batches)
    # each pool cycles through a full permutation before repeating
    assert sorted(flat[flat >= 30][:10].tolist()) == aux.tolist()
    assert sorted(flat[flat < 30][:30].tolist()) == main.tolist()
    b = MixedSampler(main, aux, share=0.25, seed=5)
    for _ in range(7):
        b.next(6)
    c = MixedSampler(main, aux, share=0.25, seed=5)
    c.load_state_dict(b.state_dict())
    np.testing.assert_array_equal(np.concatenate([c.next(6) for _ in range(13)]), np.concatenate(batches[7:]))
    assert (np.concatenate([MixedSampler(main, aux, 0.0, 1).next(8) for _ in range(3)]) < 30).all()
    with pytest.raises(ValueError, match="share"):
        MixedSampler(main, aux, share=1.5, seed=0)


def test_lr_schedules():
    f = lr_lambda(TrainConfig(iterations=100, warmup=10, schedule="linear"))
    assert f(0) == pytest.approx(0.1) and f(9) == pytest.approx(1.0) and f(55) == pytest.approx(0.5)
    g = lr_lambda(TrainConfig(iterations=100, schedule="cosine"))
    assert g(0) == pytest.approx(1.0) and g(50) == pytest.approx(0.5) and g(100) == pytest.approx(0.0)
    assert TrainConfig.paper().iterations == 100_000 and TrainConfig.paper().batch_size == 8


# ---------------------------------------------------------------------------- training
def test_resume_is_bitwise_identical(data, tmp_path):
    full = train_speaker(tcfg(), MODEL, data["train"], data["val"], tmp_path / "full")

    def kill_at_12(it, total, rec):
        if it == 12:  # checkpoint at 10; iterations 11-12 are lost, as in a real kill
            raise Killed()

    with pytest.raises(Killed):
        train_speaker(tcfg(), MODEL, data["train"], data["val"], tmp_path / "resumed", progress=kill_at_12)
    assert load_checkpoint(tmp_path / "resumed" / "last.pt")["iteration"] == 10
    res = train_speaker(tcfg(), MODEL, data["train"], data["val"], tmp_path / "resumed")
    assert res.resumed_from == 10
    a, b = full.model.state_dict(), res.model.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    pd.testing.assert_frame_equal(full.train_log.drop(columns="sec_per_it"), res.train_log.drop(columns="sec_per_it"))
    # and training did something
    assert not torch.equal(a["decoder.out.weight"], train_speaker(
        tcfg(iterations=0), MODEL, data["train"], None, tmp_path / "zero").model.state_dict()["decoder.out.weight"])


def test_resume_with_pm_share_and_uls_start_is_bitwise_identical(data, tmp_path):
    """A training set with path-mixing items ("pm") mixed at a fixed share, ULS from iteration 8,
    word dropout."""
    paths, instr = data["paths"].copy(), data["instr"].copy()
    val_paths = paths["path_id"].unique()[:4]
    pm = paths["path_id"].unique()[4:9]
    paths.loc[paths["path_id"].isin(pm), "split"] = "pm"
    instr.loc[instr["path_id"].isin(pm), "split"] = "pm"
    train = SpeakerDataset(paths, instr[~instr["path_id"].isin(val_paths)], data["edges"], data["viewpoints"],
                           data["provider"], data["vocab"], max_len=40, name="train")
    pm_items = np.flatnonzero(train.items["split"].to_numpy() == "pm")
    assert len(pm_items) > 0 and train[int(pm_items[0])]["synthetic"]
    assert collate([train[int(pm_items[0])], train[0]])["synthetic"].tolist() == [True, train[0]["synthetic"]]
    cfg = tcfg(pm_share=0.25, uls_start=8, word_dropout=0.2)   # word dropout draws from the resumed RNG
    full = train_speaker(cfg, MODEL, train, data["val"], tmp_path / "full")
    log = full.train_log.set_index("iteration")
    assert log.loc[:8, "uls_rep_rate"].isna().all() and log.loc[9:, "uls_rep_rate"].notna().any()
    state = load_checkpoint(tmp_path / "full" / "last.pt")["data_order"]
    assert state["share"] == 0.25 and state["n"] == len(train)

    def kill_at_12(it, total, rec):
        if it == 12:
            raise Killed()

    with pytest.raises(Killed):
        train_speaker(cfg, MODEL, train, data["val"], tmp_path / "resumed", progress=kill_at_12)
    res = train_speaker(cfg, MODEL, train, data["val"], tmp_path / "resumed")
    assert res.resumed_from == 10
    a, b = full.model.state_dict(), res.model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_outputs_logs_and_best_checkpoint(data, tmp_path):
    r = train_speaker(tcfg(iterations=12, val_every=6, best_metric="loss"), MODEL, data["train"],
                      {"val_seen": data["val"]}, tmp_path)
    log = r.train_log
    assert {"iteration", "loss", "lm", "tal", "uls", "lr", "val_seen_loss", "val_seen_bleu4",
            "val_seen_cider"} <= set(log.columns)
    assert log["iteration"].tolist() == list(range(1, 13))
    assert log["val_seen_loss"].notna().sum() == 2 and r.best_metric == "val_seen_loss"
    assert r.best_value == log["val_seen_loss"].min()
    assert r.learning_curve.stat().st_size > 1000 and r.learning_curve.read_bytes()[:4] == b"\x89PNG"
    model, vocab, cfg = load_speaker(r.best_checkpoint)
    assert vocab == data["vocab"] and cfg == r.model_cfg and not model.training
    assert load_checkpoint(r.best_checkpoint)["iteration"] == r.best_iteration
    assert not list(tmp_path.glob(".*tmp"))  # atomic writes leave no temp files
    # a finished run called again does nothing and returns the same log
    again = train_speaker(tcfg(iterations=12, val_every=6, best_metric="loss"), MODEL, data["train"],
                          {"val_seen": data["val"]}, tmp_path)
    assert again.resumed_from == 12
    pd.testing.assert_frame_equal(again.train_log, log)


def test_resume_rejects_other_vocab_or_config(data, tmp_path):
    train_speaker(tcfg(iterations=5), MODEL, data["train"], None, tmp_path)
    with pytest.raises(InputError, match=r"model_config\.hidden"):
        train_speaker(tcfg(iterations=5), MODEL.replace(hidden=32), data["train"], None, tmp_path)
    with pytest.raises(InputError, match=r"train_config\.lr"):
        train_speaker(tcfg(iterations=5, lr=1e-3), MODEL, data["train"], None, tmp_path)
    other_vocab = Vocab(data["vocab"].words[::-1])
    ds = SpeakerDataset(data["paths"], data["train"].items[["split", "instr_id", "path_id"]].merge(data["instr"]),
                        data["edges"], data["viewpoints"], data["provider"], other_vocab, max_len=40)
    with pytest.raises(InputError, match="vocab"):
        train_speaker(tcfg(iterations=5), MODEL, ds, None, tmp_path)
    with pytest.raises(InputError, match="vocab"):
        load_speaker(tmp_path / "last.pt", vocab=other_vocab)
    with pytest.raises(ValueError, match="best_metric"):
        train_speaker(tcfg(iterations=5, best_metric="blue"), MODEL, data["train"], data["val"], tmp_path / "x")
    # a longer run with the same settings is allowed (iterations is resume-safe)
    assert train_speaker(tcfg(iterations=7), MODEL, data["train"], None, tmp_path).resumed_from == 5


def test_student_forcing_training_runs(data, tmp_path):
    r = train_speaker(tcfg(iterations=3, forcing="student", use_uls=False), MODEL, data["train"], None, tmp_path)
    assert np.isfinite(r.train_log["loss"]).all() and "uls" not in r.train_log


def test_student_forcing_matches_teacher_forcing_at_share_0_and_feeds_own_tokens_at_1():
    from model.data import random_batch
    from model.losses import student_forced
    from model.speaker import Speaker

    torch.manual_seed(0)
    cfg = SpeakerConfig(vocab_size=30, view_dim=16, angle_dim=4, obj_dim=6, obj_geo_dim=2, max_objects=2, sem_dim=6,
                        hidden=24, enc_hidden=24, qkv=16, word_emb=16, action_emb=8)
    model = Speaker(cfg).eval()
    b = random_batch(cfg, batch_size=4, n_steps=3, n_tokens=7, seed=0, ragged=True)
    enc = model.encode(b)
    tf_logits, tf_attn, _ = model.decode(b["tokens_in"], enc)
    lg, at, st = student_forced(model, enc, b["tokens_in"], share=0.0)
    torch.testing.assert_close(lg, tf_logits, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(at, tf_attn, rtol=1e-5, atol=1e-5)
    assert st["sf_agree"] == 1.0 and st["sf_prefix"] == 1.0
    # share 1: every input after the first is the model's own draw (seeded: reproducible)
    lg1, _, st1 = student_forced(model, enc, b["tokens_in"], "sample", 1.0, torch.Generator().manual_seed(3))
    again, _, _ = student_forced(model, enc, b["tokens_in"], "sample", 1.0, torch.Generator().manual_seed(3))
    torch.testing.assert_close(lg1, again)
    assert st1["sf_agree"] < 0.3                               # an untrained model rarely guesses the reference
    # argmax: the input after each step is that step's best non-banned token
    lg2, _, _ = student_forced(model, enc, b["tokens_in"], "argmax", 1.0)
    _, _, s0 = model.decode(b["tokens_in"][:, :1], enc)
    first = lg2[:, 0].index_fill(-1, torch.tensor([0, 1, 2]), -1e9).argmax(-1)
    step1, _, _ = model.step(first, enc, s0)
    torch.testing.assert_close(lg2[:, 1], step1, rtol=1e-5, atol=1e-5)


def test_student_forcing_training_lowers_the_loss_on_a_tiny_case():
    from model.data import random_batch
    from model.losses import speaker_loss
    from model.speaker import Speaker

    torch.manual_seed(0)
    cfg = SpeakerConfig(vocab_size=12, view_dim=16, angle_dim=4, obj_dim=6, obj_geo_dim=2, max_objects=2, sem_dim=6,
                        hidden=32, enc_hidden=32, qkv=16, word_emb=16, action_emb=8, dropout=0.0, feat_dropout=0.0)
    model = Speaker(cfg)
    b = random_batch(cfg, batch_size=8, n_steps=3, n_tokens=6, seed=1)
    tc = TrainConfig(forcing="student", use_uls=False, use_tal=False)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for it in range(60):  # every input the model's own (share 1): the loss still falls on a memorisable case
        loss, st = speaker_loss(model, b, tc, iteration=it, share=1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(st["lm"])
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:5]), (losses[:5], losses[-5:])
    assert "sf_agree" in st and 0.0 <= st["sf_agree"] <= 1.0
    # the default schedule: teacher forcing at the start, student_share_max at the last iteration
    from model.losses import student_share

    run = TrainConfig(iterations=101, forcing="student")
    assert student_share(run, 0) == 0.0 and student_share(run, 50) == pytest.approx(0.25 / 2)
    assert student_share(run, 100) == pytest.approx(0.25) == run.student_share_max
    assert student_share(run.replace(student_share_max=1.0), 100) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="student_share_max"):
        TrainConfig(student_share_max=1.5)


def test_word_dropout_masks_only_real_words_and_changes_the_loss_not_the_targets():
    from model.data import random_batch
    from model.losses import speaker_loss, word_dropout
    from model.speaker import Speaker

    cfg = SpeakerConfig(vocab_size=30, view_dim=16, angle_dim=4, obj_dim=6, obj_geo_dim=2, max_objects=2, sem_dim=6,
                        hidden=24, enc_hidden=24, qkv=16, word_emb=16, action_emb=8, dropout=0.0, feat_dropout=0.0)
    b = random_batch(cfg, batch_size=64, n_steps=3, n_tokens=20, seed=0, ragged=True)
    t = b["tokens_in"]
    words = ~torch.isin(t, torch.tensor([cfg.pad_id, cfg.unk_id, cfg.bos_id, cfg.eos_id]))
    out = word_dropout(t, 0.3, cfg, np.random.default_rng(5))
    changed = out != t
    assert not (changed & ~words).any()                       # <BOS>, <EOS>, padding, <UNK> stay
    assert (out[changed] == cfg.unk_id).all()
    assert 0.25 < changed.sum().item() / words.sum().item() < 0.35
    assert torch.equal(out, word_dropout(t, 0.3, cfg, np.random.default_rng(5)))   # seeded
    # in the objective: same targets, other inputs; share 0 draws nothing from the RNG
    torch.manual_seed(0)
    model = Speaker(cfg).eval()
    rng0, rng1 = np.random.default_rng(1), np.random.default_rng(1)
    base = dict(use_uls=False, use_tal=False)
    l0, _ = speaker_loss(model, b, TrainConfig(**base), rng0)
    l1, _ = speaker_loss(model, b, TrainConfig(word_dropout=0.3, **base), rng1)
    assert rng0.bit_generator.state == np.random.default_rng(1).bit_generator.state
    assert rng1.bit_generator.state != rng0.bit_generator.state
    assert not torch.isclose(l0, l1)
    with pytest.raises(ValueError, match="word_dropout"):
        TrainConfig(word_dropout=1.0)

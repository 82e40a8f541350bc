"""Truncated training checkpoints: a ``last.pt`` cut short (a kill during a save on a
filesystem without atomic rename) is detected when training resumes; the run continues from
``best.pt`` or starts over, says which, and ends where an uninterrupted run ends."""
import logging
from pathlib import Path

import pandas as pd
import pytest
import torch

from model.config import SpeakerConfig, TrainConfig
from model.train import load_checkpoint, train_speaker
from pipeline.errors import InputError
from speaker_data import fgr2r_speaker_data

torch.set_num_threads(1)
MODEL = SpeakerConfig(hidden=16, enc_hidden=16, qkv=8, word_emb=8, action_emb=4, enc_layers=1)


class Killed(Exception):
    pass


@pytest.fixture(scope="module")
def data():
    # the house with the most val_seen paths (11)
    return fgr2r_speaker_data(lambda paths: [paths["scan"].value_counts().sort_index().idxmax()],
                              {"n_views": 36, "view": 16, "max_objects": 2, "object": 8, "sem": 6},
                              n_val_paths=3, max_len=30)


def cfg(**kw):
    args = dict(iterations=16, batch_size=4, lr=2e-3, val_every=4, ckpt_every=5, val_max_paths=3,
                val_max_instructions=6, uls_len=4, decode_max_len=8, progress_bar=False, log_every=1,
                best_metric="loss")
    args.update(kw)
    return TrainConfig(**args)


def kill_at(n):
    def progress(it, total, rec):
        if it == n:
            raise Killed()
    return progress


def cut_in_half(p: Path) -> None:
    b = p.read_bytes()
    p.write_bytes(b[: len(b) // 2])


def same_result(a, b) -> None:
    sa, sb = a.model.state_dict(), b.model.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    pd.testing.assert_frame_equal(a.train_log.drop(columns="sec_per_it"), b.train_log.drop(columns="sec_per_it"))


@pytest.fixture(scope="module")
def full(data, tmp_path_factory):
    return train_speaker(cfg(), MODEL, data["train"], data["val"], tmp_path_factory.mktemp("full"))


def test_truncated_last_resumes_from_best_and_ends_like_an_uninterrupted_run(data, full, tmp_path, caplog):
    with pytest.raises(Killed):
        train_speaker(cfg(), MODEL, data["train"], data["val"], tmp_path, progress=kill_at(13))
    best_it = load_checkpoint(tmp_path / "best.pt")["iteration"]
    assert load_checkpoint(tmp_path / "last.pt")["iteration"] == 10 and best_it in (4, 8, 12)
    cut_in_half(tmp_path / "last.pt")
    with pytest.raises(InputError, match="unreadable"):
        load_checkpoint(tmp_path / "last.pt")
    with caplog.at_level(logging.WARNING, logger="model.train"):
        res = train_speaker(cfg(), MODEL, data["train"], data["val"], tmp_path)
    assert res.resumed_from == best_it
    msg = " ".join(r.getMessage() for r in caplog.records)
    assert "last.pt is unreadable" in msg and f"resuming from {tmp_path / 'best.pt'} at iteration {best_it}" in msg
    same_result(full, res)
    assert load_checkpoint(tmp_path / "last.pt")["iteration"] == 16  # rewritten whole


def test_truncated_last_and_best_start_over_and_say_so(data, full, tmp_path, caplog):
    with pytest.raises(Killed):
        train_speaker(cfg(), MODEL, data["train"], data["val"], tmp_path, progress=kill_at(11))
    cut_in_half(tmp_path / "last.pt")
    cut_in_half(tmp_path / "best.pt")
    with caplog.at_level(logging.WARNING, logger="model.train"):
        res = train_speaker(cfg(), MODEL, data["train"], data["val"], tmp_path)
    assert res.resumed_from == 0
    assert "training starts over from iteration 0" in " ".join(r.getMessage() for r in caplog.records)
    same_result(full, res)


def test_truncated_last_without_best_starts_over(data, tmp_path, caplog):
    """No validation set: best.pt is only written at the end, so a kill leaves last.pt alone."""
    ref = train_speaker(cfg(iterations=8), MODEL, data["train"], None, tmp_path / "ref")
    with pytest.raises(Killed):
        train_speaker(cfg(iterations=8), MODEL, data["train"], None, tmp_path / "run", progress=kill_at(7))
    assert not (tmp_path / "run" / "best.pt").exists()
    cut_in_half(tmp_path / "run" / "last.pt")
    with caplog.at_level(logging.WARNING, logger="model.train"):
        res = train_speaker(cfg(iterations=8), MODEL, data["train"], None, tmp_path / "run")
    assert res.resumed_from == 0 and "starts over" in caplog.text
    same_result(ref, res)


def test_a_readable_checkpoint_of_another_kind_or_run_is_an_error_not_damage(data, tmp_path):
    train_speaker(cfg(iterations=4), MODEL, data["train"], data["val"], tmp_path)
    torch.save({"format": "some-other-model/1"}, tmp_path / "last.pt")
    with pytest.raises(InputError, match=r"last\.pt: field 'format'"):
        train_speaker(cfg(iterations=8), MODEL, data["train"], data["val"], tmp_path)
    # last.pt damaged, best.pt from another configuration: refused, naming best.pt
    cut_in_half(tmp_path / "last.pt")
    with pytest.raises(InputError, match=r"best\.pt: field 'model_config\.hidden'"):
        train_speaker(cfg(iterations=8), MODEL.replace(hidden=24), data["train"], data["val"], tmp_path)

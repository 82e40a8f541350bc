"""``device = auto | cpu | cuda``: one code path for every device (model/device.py). On a machine
without a GPU the CPU path is what runs; these tests pin what the CPU run must keep and what a
wrong request must say. The CUDA path itself runs only where torch sees a GPU."""
import pandas as pd
import pytest
import torch

from model import device as devices
from model.config import SpeakerConfig, TrainConfig
from model.train import train_speaker
from speaker_data import fgr2r_speaker_data
from tasks.torch_params import device_fingerprint

torch.set_num_threads(1)
MODEL = SpeakerConfig(hidden=16, enc_hidden=16, qkv=8, word_emb=8, action_emb=4, enc_layers=1)
HAS_CUDA = torch.cuda.is_available()


def test_resolve_and_refuse():
    assert devices.resolve("cpu") == torch.device("cpu")
    assert devices.resolve("auto").type == ("cuda" if HAS_CUDA else "cpu")
    with pytest.raises(ValueError, match="expected one of"):
        devices.resolve("tpu")
    if not HAS_CUDA:
        with pytest.raises(ValueError, match="sees no CUDA device here"):
            devices.resolve("cuda")


def test_cpu_batches_are_not_copied_and_autocast_is_off_there():
    b = {"views": torch.ones(2, 3), "instr_id": ["a", "b"]}
    moved = devices.to_device(b, torch.device("cpu"))
    assert moved["views"] is b["views"] and moved["instr_id"] is b["instr_id"]
    with devices.autocast(torch.device("cpu"), amp=True):
        assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.float32


def test_the_fingerprint_holds_the_resolved_device():
    class T:
        device, amp = "auto", True
    fp = device_fingerprint(T())
    assert fp == ({"device": "cuda", "amp": True} if HAS_CUDA else {"device": "cpu", "amp": False})
    T.device = "cpu"
    assert device_fingerprint(T()) == {"device": "cpu", "amp": False}


@pytest.fixture(scope="module")
def data():
    return fgr2r_speaker_data(lambda paths: [paths["scan"].value_counts().sort_index().idxmax()],
                              {"n_views": 36, "view": 16, "max_objects": 2, "object": 8, "sem": 6},
                              n_val_paths=3, max_len=30)


def _cfg():
    return TrainConfig(iterations=6, batch_size=4, lr=2e-3, val_every=3, ckpt_every=3, val_max_paths=3,
                       val_max_instructions=6, uls_len=4, decode_max_len=8, progress_bar=False, log_every=1,
                       best_metric="loss")


def test_training_on_an_explicit_cpu_is_the_default_run(data, tmp_path):
    a = train_speaker(_cfg(), MODEL, data["train"], data["val"], tmp_path / "a")
    b = train_speaker(_cfg(), MODEL, data["train"], data["val"], tmp_path / "b", device="cpu", amp=True)
    sa, sb = a.model.state_dict(), b.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    pd.testing.assert_frame_equal(a.train_log.drop(columns="sec_per_it"), b.train_log.drop(columns="sec_per_it"))


@pytest.mark.skipif(not HAS_CUDA, reason="no CUDA device here: the GPU path is not exercised")
def test_training_on_cuda_learns_and_reloads_on_the_cpu(data, tmp_path):
    from model.train import load_speaker

    r = train_speaker(_cfg(), MODEL, data["train"], data["val"], tmp_path / "g", device="cuda", amp=True)
    assert devices.of(r.model).type == "cuda"
    m, _, _ = load_speaker(tmp_path / "g" / "best.pt")
    assert devices.of(m).type == "cpu"

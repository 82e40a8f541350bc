"""The speakers see the views in the agent's frame (model.data.to_agent_frame).

Rotating a scene and its path together (every panorama rolled by k heading columns, every
heading turned by k * 30 degrees) must leave the batch and the logits unchanged; turning the
agent alone (same panoramas, other headings) must change them, for every speaker.
"""

import numpy as np
import pytest
import torch

from model.config import SpeakerConfig
from model.data import (ArrayFeatureProvider, SpeakerDataset, agent_frame_index, collate, to_agent_frame,
                        view_angle_features)
from model.instruction_vocab import Vocab
from model.speaker import DROPPED_KEYS, Speaker
from pipeline.errors import InputError
from speaker_data import fgr2r_houses

torch.set_num_threads(1)
CASES = ("sas", "speaker_follower", "envdrop", "sas+objects", "sas+learnt")
DIMS = {"n_views": 36, "view": 24, "max_objects": 3, "object": 10, "sem": 12, "angle": 8}
VIEW_KEYS = ("views", "objects", "object_mask", "view_sem", "view_sem_mask")
STEP = np.deg2rad(30.0)


@pytest.fixture(scope="module")
def world():
    """One val_seen scan of FGR2R (its real graph and path headings) with random features
    whose angle part is the views' real angle features."""
    w = fgr2r_houses(lambda paths: sorted(paths["scan"].unique())[:1], DIMS)
    return {**w, "vocab": Vocab.build(w["instr"]["text"], min_count=1)}


def dataset(w, provider=None, paths=None, edges=None):
    return SpeakerDataset(w["paths"] if paths is None else paths, w["instr"], w["edges"] if edges is None else edges,
                          w["viewpoints"], w["provider"] if provider is None else provider, w["vocab"], max_len=40)


def rolled_provider(provider, k):
    """The scene turned by k * 30 degrees clockwise: what a view showed at heading column c
    shows at column c + k. The angle columns stay those of the view index."""
    A = DIMS["angle"]
    col = np.arange(36) % 12
    src = (np.arange(36) // 12) * 12 + (col - k) % 12          # new view v shows old view src[v]
    arrays = {}
    for key, a in provider._arrays.items():
        b = {n: (x[src] if n in VIEW_KEYS else x) for n, x in a.items()}
        b["views"] = b["views"].copy()
        b["views"][:, -A:] = a["views"][:, -A:]
        arrays[key] = b
    return ArrayFeatureProvider(arrays, provider.dims)


def turned(df, k):
    return df.assign(heading=df["heading"] + k * STEP)


def model(case, ds):
    arch, kw = case, {}
    if case == "sas+objects":
        arch, kw = "sas", {"decoder_objects": True}
    if case == "sas+learnt":
        arch, kw = "sas", {"affinity": "learnt"}
    cfg = SpeakerConfig(arch=arch, vocab_size=len(ds.vocab), hidden=24, enc_hidden=24, qkv=16, word_emb=16,
                        action_emb=8, **kw).with_dims(ds.dims)
    torch.manual_seed(0)
    return Speaker(cfg).eval()


def batch(ds, n=6):
    return collate([ds[i] for i in range(min(n, len(ds)))])


# ---------------------------------------------------------------------------- the frame itself
def test_angle_layout_is_the_perception_stages():
    from pipeline.perception.features import angle_features

    for dim in (4, 8, 128):
        np.testing.assert_array_equal(view_angle_features(dim), angle_features(dim))
    # an agent facing a view column exactly sees the panorama's own layout
    for k in range(12):
        np.testing.assert_allclose(view_angle_features(8, np.array([k * STEP]))[0], view_angle_features(8), atol=1e-6)
    with pytest.raises(ValueError, match="multiple of 4"):
        view_angle_features(6)


def test_agent_frame_index_rolls_each_elevation_row():
    idx, resid = agent_frame_index(np.deg2rad([0.0, 95.0, -40.0, 350.0, 30.0 * 13]))
    assert idx[0].tolist() == list(range(36))
    # 95 deg -> column 3 (90 deg) ahead, 5 deg left over; -40 -> column 11; 350 -> column 0
    assert [idx[i, 12] for i in range(5)] == [12, 15, 23, 12, 13]
    assert idx[1, :12].tolist() == [(3 + j) % 12 for j in range(12)]
    assert idx[1, 24:].tolist() == [24 + (3 + j) % 12 for j in range(12)]
    np.testing.assert_allclose(np.rad2deg(resid), [0.0, 5.0, -10.0, -10.0, 0.0], atol=1e-9)
    assert all(sorted(r) == list(range(36)) for r in idx)   # a permutation of the views


def test_items_are_in_the_agent_frame(world):
    """Per step, view 12 row + j of an item is the provider's view the agent sees 30 j
    degrees to its right, and its angle features say so, relative to the agent's heading."""
    ds = dataset(world)
    prov, A = world["provider"], DIMS["angle"]
    h_abs = np.arange(36) % 12 * STEP
    for i in range(len(ds)):
        it = ds[i]
        vps = world["paths"]["path"].iloc[ds.path_index(i)]
        idx, _ = agent_frame_index(it["heading"])
        for t, vp in enumerate(vps):
            raw = prov.get(world["paths"]["scan"].iloc[0], vp)
            np.testing.assert_array_equal(it["views"][t, :, :-A], raw["views"][idx[t], :-A])
            np.testing.assert_array_equal(it["objects"][t], raw["objects"][idx[t]])
            np.testing.assert_array_equal(it["view_sem_mask"][t], raw["view_sem_mask"][idx[t]])
            rel = np.arctan2(it["views"][t, :, -A], it["views"][t, :, -A + 1])   # [sin h, cos h, ...]
            want = h_abs[idx[t]] - it["heading"][t]
            np.testing.assert_allclose(np.angle(np.exp(1j * (rel - want))), 0.0, atol=1e-5)
        # the agent faces the way it last moved: the action of step t is relative to heading t
        a = it["actions"][:-1]
        assert np.allclose(np.hypot(a[:, 2], a[:, 3]), 1.0, atol=1e-5)


def test_a_provider_angle_part_that_is_not_angle_features_is_refused(world):
    bad = ArrayFeatureProvider(world["provider"]._arrays, {**DIMS, "angle": 12})   # 4 image columns claimed
    ds = dataset(world, provider=bad)
    with pytest.raises(InputError, match="angle features"):
        ds[0]


# ---------------------------------------------------------------------------- invariance / sensitivity
@pytest.mark.parametrize("k", [3, 7])
def test_rotating_scene_and_path_together_changes_nothing(world, k):
    ds = dataset(world)
    rot = dataset(world, provider=rolled_provider(world["provider"], k), paths=turned(world["paths"], k),
                  edges=turned(world["edges"], k))
    b, r = batch(ds), batch(rot)
    for key in VIEW_KEYS + ("room_sem", "actions"):
        torch.testing.assert_close(r[key], b[key], atol=1e-6, rtol=0)
    assert not torch.allclose(r["heading"], b["heading"])       # the absolute headings did turn
    for case in CASES:
        m = model(case, ds)
        with torch.no_grad():
            torch.testing.assert_close(m(r)[0], m(b)[0], atol=1e-5, rtol=0)


def test_turning_the_agent_alone_changes_inputs_and_logits(world):
    """Same panoramas, every heading (path and edges) turned by 90 degrees: the actions are
    the same (they are relative) but the agent faces other views, at every step."""
    ds = dataset(world)
    turn = dataset(world, paths=turned(world["paths"], 3), edges=turned(world["edges"], 3))
    b, r = batch(ds), batch(turn)
    torch.testing.assert_close(r["actions"], b["actions"], atol=1e-6, rtol=0)
    sm = b["step_mask"]
    diff = (r["views"] - b["views"]).abs().amax((-1, -2))                 # (B,T)
    assert bool((diff[sm] > 1e-3).all())
    for case in CASES:
        m = model(case, ds)
        with torch.no_grad():
            assert (m(r)[0] - m(b)[0]).abs().max() > 1e-4, case
    # the start heading alone: only the first step's views move
    start = batch(dataset(world, paths=turned(world["paths"], 3)))
    d0 = (start["views"] - b["views"]).abs().amax((-1, -2))
    assert bool((d0[:, 0] > 1e-3).all()) and bool((d0[:, 1:] == 0).all())
    assert not torch.allclose(start["actions"][:, 0], b["actions"][:, 0])


def test_an_item_read_again_is_the_item_first_read(world):
    """A viewpoint's features are checked at their first read and served unchecked after it: the
    second read of every item (and a fresh dataset's first) gives the same arrays."""
    ds = dataset(world)
    first = [ds[i] for i in range(len(ds))]
    again = [ds[i] for i in range(len(ds))]
    fresh = dataset(world)
    for a, b, c in zip(first, again, [fresh[i] for i in range(len(fresh))]):
        assert a.keys() == b.keys() == c.keys()
        for k in a:
            for x in (b[k], c[k]):
                assert np.array_equal(np.asarray(a[k]), np.asarray(x)) and np.asarray(a[k]).dtype == np.asarray(x).dtype, k
    assert len(ds._checked) == len({(s, v) for s, p in zip(world["paths"]["scan"], world["paths"]["path"]) for v in p})


def test_a_bad_feature_is_refused_at_its_first_read(world):
    prov = world["provider"]
    key = next(iter(prov._arrays))
    arrays = {k: dict(v) for k, v in prov._arrays.items()}
    arrays[key]["views"] = arrays[key]["views"].copy()
    arrays[key]["views"][0, 0] = np.nan
    ds = dataset(world, provider=ArrayFeatureProvider(arrays, prov.dims))
    p = int(np.flatnonzero([key[1] in path for path in ds._vps])[0])
    i = int(np.flatnonzero(ds._pidx == p)[0])
    with pytest.raises(InputError, match="finite"):
        ds[i]
    with pytest.raises(InputError, match="finite"):  # not cached as checked after a refusal
        ds[i]


def test_to_agent_frame_keeps_keys_without_a_view_axis():
    rng = np.random.default_rng(0)
    steps = [{"views": rng.standard_normal((36, 12), dtype=np.float32), "view_sem_mask": rng.random(36) < 0.5,
              "room_sem": rng.standard_normal(5, dtype=np.float32)} for _ in range(2)]
    out = to_agent_frame(steps, np.array([STEP * 2, -STEP]), angle_dim=4)
    np.testing.assert_array_equal(out["room_sem"], np.stack([s["room_sem"] for s in steps]))
    np.testing.assert_array_equal(out["views"][0, 0, :8], steps[0]["views"][2, :8])
    np.testing.assert_array_equal(out["views"][1, 35, :8], steps[1]["views"][34, :8])
    np.testing.assert_array_equal(out["view_sem_mask"][1, :12], np.roll(steps[1]["view_sem_mask"][:12], 1))
    np.testing.assert_allclose(out["views"][:, :, 8:], np.broadcast_to(view_angle_features(4), (2, 36, 4)), atol=1e-6)
    assert not np.shares_memory(out["views"], steps[0]["views"])    # the provider's arrays stay as they are
    with pytest.raises(ValueError, match="headings"):
        to_agent_frame(steps, np.zeros(3))


# ---------------------------------------------------------------------------- the smaller fixes
def test_no_key_biases_and_checkpoints_with_them_are_refused():
    for cfg in (SpeakerConfig.paper(), SpeakerConfig.paper("speaker_follower"), SpeakerConfig.paper("envdrop"),
                SpeakerConfig(), SpeakerConfig(qkv=32)):
        assert not DROPPED_KEYS & set(Speaker(cfg).state_dict()), cfg.arch
    m = Speaker(SpeakerConfig(qkv=32))   # enc_hidden 64 != qkv: the decoder has a key map
    assert m.decoder.key.weight.shape == (32, 64) and m.decoder.key.bias is None
    sd = m.state_dict()
    Speaker(SpeakerConfig(qkv=32)).load_state_dict(sd)
    for k, shape in (("encoder.pano.key.bias", (32,)), ("encoder.k_v.bias", (32,)), ("decoder.key.bias", (32,))):
        with pytest.raises(ValueError, match=k.replace(".", r"\.") + ".*retrain"):
            Speaker(SpeakerConfig(qkv=32)).load_state_dict({**sd, k: torch.zeros(shape)})


def test_paper_profile_is_the_printed_formula():
    for arch in ("sas", "speaker_follower", "envdrop"):
        cfg = SpeakerConfig.paper(arch)
        assert cfg.pano_norm == "none" and not (cfg.tag_synthetic or cfg.decoder_objects)
    m = Speaker(SpeakerConfig.paper())
    assert isinstance(m.encoder.pano.norm, torch.nn.Identity) and m.synthetic_tag is None
    assert SpeakerConfig.paper(pano_norm="layer", tag_synthetic=True).pano_norm == "layer"

"""View-feature backends: the R2R TSV reader, HDF5 import, the render descriptor, ResNet errors."""
import base64

import h5py
import numpy as np
import pytest

from pipeline.perception import features
from pipeline.errors import InputError


def test_tsv_reader_on_a_file_in_the_real_format(tmp_path):
    rng = np.random.default_rng(0)
    items = [("17DRP5sb8fy", "10c252c90fa24ef3b698c6f54d984c5c", rng.random((36, 2048), np.float32)),
             ("17DRP5sb8fy", "0e92a69a50414253a23043758f111cec", rng.random((36, 2048), np.float32))]
    f = tmp_path / "ResNet-152-imagenet.tsv"
    features.write_tsv(f, items)
    # the real file has exactly these 6 tab-separated fields and no header
    first = f.read_text().splitlines()[0].split("\t")
    assert first[:5] == ["17DRP5sb8fy", "10c252c90fa24ef3b698c6f54d984c5c", "640", "480", "60"]
    got = list(features.read_tsv(f))
    assert [(s, v) for s, v, _ in got] == [(s, v) for s, v, _ in items]
    np.testing.assert_array_equal(got[1][2], items[1][2])


def test_tsv_reader_rejects_wrong_size_and_columns(tmp_path):
    f = tmp_path / "bad.tsv"
    f.write_text("scan\tvp\t640\t480\t60\t" + base64.b64encode(np.zeros(10, np.float32).tobytes()).decode() + "\n")
    with pytest.raises(InputError, match=r"bad.tsv.*line 1.*features.*36x2048"):
        list(features.read_tsv(f))
    f.write_text("scan\tvp\t640\n")
    with pytest.raises(InputError, match=r"line 1.*columns"):
        list(features.read_tsv(f))


def test_h5_import_checks_shape(tmp_path):
    f = tmp_path / "feats.h5"
    with h5py.File(f, "w") as h:
        h["s_v1"] = np.ones((36, 8), np.float32)
    assert [k for k, _ in features.read_h5(f)] == ["s_v1"]
    with h5py.File(f, "a") as h:
        h["s_v2"] = np.ones((12, 8), np.float32)
    with pytest.raises(InputError, match=r"s_v2.*shape"):
        list(features.read_h5(f))


def test_descriptor_is_deterministic_and_sees_colour_and_depth():
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 255, (2, 24, 32, 3), dtype=np.uint8)
    depth = rng.random((2, 24, 32)).astype(np.float32) * 4
    a = features.descriptor(rgb, depth)
    assert a.shape == (2, features.DESCRIPTOR_DIM) and a.dtype == np.float32
    np.testing.assert_array_equal(a, features.descriptor(rgb, depth))
    red = np.zeros_like(rgb)
    red[..., 0] = 255
    blue = np.zeros_like(rgb)
    blue[..., 2] = 255
    assert not np.allclose(features.descriptor(red, depth), features.descriptor(blue, depth))
    assert not np.allclose(features.descriptor(red, depth), features.descriptor(red, depth * 2))


def test_resnet_backend_requires_a_weights_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="no.*hub|never downloads"):
        features.ResNetFeatures(tmp_path / "missing.pth")


def test_angle_features_layout():
    a = features.angle_features(128)
    assert a.shape == (36, 128)
    np.testing.assert_allclose(a[12, :4], [0, 1, 0, 1], atol=1e-6)  # heading 0, elevation 0


def test_resnet_backend_runs_a_user_weights_file_on_real_views(tmp_path):
    """The resnet152 path end to end on two real 640x480 Matterport views: a torchvision
    resnet152 state dict from a file (random weights here: no ImageNet file offline; the
    loading, preprocessing and pooling are what is tested), (V, 2048) finite and repeatable,
    and a state dict of another architecture is refused naming the file."""
    torch = pytest.importorskip("torch")
    torchvision = pytest.importorskip("torchvision")
    from pathlib import Path

    from pipeline.perception.detection.data import load_real_views

    views = Path(__file__).resolve().parents[2] / "shared" / "data" / "views" / "17DRP5sb8fy_10c252c90fa24ef3b698c6f54d984c5c"
    if not views.is_dir():
        pytest.skip("../shared/data/views not present")
    torch.manual_seed(0)
    w = tmp_path / "resnet152.pth"
    torch.save(torchvision.models.resnet152(weights=None).state_dict(), w)
    rgb = np.stack(load_real_views(views, indices=[12, 13]))
    assert rgb.shape == (2, 480, 640, 3)
    net = features.ResNetFeatures(w, batch_size=2)
    a, b = net(rgb), net(rgb)
    assert a.shape == (2, 2048) and a.dtype == np.float32 and np.isfinite(a).all()
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a[0], a[1])  # two different views give different features
    bad = tmp_path / "resnet18.pth"
    torch.save(torchvision.models.resnet18(weights=None).state_dict(), bad)
    with pytest.raises(InputError, match="resnet18.pth.*resnet152 state dict"):
        features.ResNetFeatures(bad)


# -- writers: the two formats the field uses, read back through the pipeline's importers ----------

def _items(dim, n=3, seed=0):
    rng = np.random.default_rng(seed)
    return [("17DRP5sb8fy", f"{i:032x}", rng.standard_normal((36, dim)).astype(np.float32)) for i in range(n)]


def test_h5_writer_round_trips_through_read_h5(tmp_path):
    """HAMT/DUET layout: root datasets {scan}_{viewpoint} -> (36, D) float32 with the scan /
    viewpoint / camera attributes; read_h5 gives back exactly what was written."""
    for dim in (2048, 768 + 1000):
        items = _items(dim, seed=dim)
        f = tmp_path / f"feats_{dim}.hdf5"
        assert features.write_h5(f, items) == len(items)
        got = dict(features.read_h5(f))
        assert sorted(got) == sorted(features.key(s, v) for s, v, _ in items)
        for s, v, a in items:
            np.testing.assert_array_equal(got[features.key(s, v)], a)
        with h5py.File(f) as h:
            d = h[features.key(*items[0][:2])]
            assert d.dtype == np.float32 and d.shape == (36, dim)
            assert (d.attrs["scanId"], d.attrs["viewpointId"]) == items[0][:2]
            assert (d.attrs["image_w"], d.attrs["image_h"], d.attrs["vfov"]) == (640, 480, 60)


def test_tsv_writer_round_trips_at_any_width(tmp_path):
    items = _items(768)
    f = tmp_path / "vit.tsv"
    features.write_tsv(f, items)
    got = list(features.read_tsv(f, dim=768))
    assert [(s, v) for s, v, _ in got] == [(s, v) for s, v, _ in items]
    for (_, _, a), (_, _, b) in zip(got, items):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("writer", [features.write_tsv, features.write_h5])
def test_writers_refuse_bad_rows_and_leave_the_old_file(tmp_path, writer):
    f = tmp_path / "out.feats"
    f.write_bytes(b"an older complete file")
    good = _items(16, n=2)
    for bad, msg in ((np.zeros((12, 16), np.float32), r"expected \(36, 16\)"),
                     (np.zeros((36, 8), np.float32), r"expected \(36, 16\)"),
                     (np.full((36, 16), np.nan, np.float32), "NaN")):
        with pytest.raises(ValueError, match=msg):
            writer(f, good + [("17DRP5sb8fy", "f" * 32, bad)])
        assert f.read_bytes() == b"an older complete file"
        assert [p.name for p in tmp_path.iterdir()] == ["out.feats"]  # no temporary left behind


def test_resnet_weights_come_from_a_path_or_the_torch_cache(tmp_path, monkeypatch):
    """No path: torchvision's file in $TORCH_HOME/hub/checkpoints; absent, the error names
    that folder and the file to put there."""
    pytest.importorskip("torch")
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    cache = tmp_path / "torch" / "hub" / "checkpoints"
    with pytest.raises(FileNotFoundError, match=rf"{cache}.*resnet152-394f9c45.pth.*never downloads"):
        features.resnet152_weights(None)
    with pytest.raises(FileNotFoundError, match=rf"{cache}"):
        features.ResNetFeatures(None)
    cache.mkdir(parents=True)
    (cache / "resnet152-f82ba261.pth").write_bytes(b"")
    assert features.resnet152_weights("") == cache / "resnet152-f82ba261.pth"
    own = tmp_path / "my_resnet.pth"
    own.write_bytes(b"")
    assert features.resnet152_weights(own) == own  # a path given wins over the cache

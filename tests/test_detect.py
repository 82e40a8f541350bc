"""Detection: samples from renders, training, batched inference on renders and real views,
checkpoint errors, ground-truth backend and IoU evaluation."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from pipeline.perception.detection import (
    BACKGROUND, DETECTION_COLUMNS, DetectorError, TrainConfig, box_features, box_iou, build_detector, build_kwargs,
    class_of_objects, compact_vocab, detect_rendered_views, detect_views, evaluate_detections, groundtruth_detections, gt_from_renders,
    gt_objects_table, load_detector, load_real_views, load_vocab, load_vocab_synonyms, samples_from_renders,
    save_detector, train_detector,
)
from pipeline.perception.detection.train import _batch
from pipeline.errors import InputError
from pipeline.world.house import Box, House, Obj, Room, Viewpoint
from pipeline.world.render import gt_boxes_table, read_views, render_house

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
VOCAB = DATA / "genome" / "objects_vocab.txt"
REAL_VIEWS = DATA / "views" / "17DRP5sb8fy_10c252c90fa24ef3b698c6f54d984c5c"
W, H = 64, 48
# small, fast model settings for tests (inputs resized to 96 px high, few sampled ROIs)
SMALL = dict(min_size=96, max_size=128, representation_size=128)
SMALL_TRAIN = dict(SMALL, num_threads=1,
                   model_kwargs=dict(box_batch_size_per_image=32, rpn_pre_nms_top_n_train=200, rpn_post_nms_top_n_train=100))


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One intra-op thread: on a CPU shared with other jobs, OpenMP's spin-waiting makes
    two threads much slower than one (see TrainConfig.num_threads)."""
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)


def walls_around(x0, y0, x1, y1, t=0.1, h=2.6):
    cx, cy, ex, ey = (x0 + x1) / 2, (y0 + y1) / 2, x1 - x0 + 2 * t, y1 - y0 + 2 * t
    return [Box((cx, y0 - t / 2, h / 2), (ex, t, h)), Box((cx, y1 + t / 2, h / 2), (ex, t, h)),
            Box((x0 - t / 2, cy, h / 2), (t, ey, h)), Box((x1 + t / 2, cy, h / 2), (t, ey, h))]


@pytest.fixture(scope="module")
def house():
    """A 4 x 4 m bedroom: bed, lamp and a chair around two viewpoints."""
    objs = [Obj(1, "bed", 0, Box((2.0, 3.1, 0.3), (1.6, 1.4, 0.6)), (150, 40, 40)),
            Obj(2, "lamp", 0, Box((3.4, 2.0, 0.8), (0.3, 0.3, 1.6)), (230, 220, 60)),
            Obj(3, "chair", 0, Box((0.7, 1.0, 0.45), (0.5, 0.5, 0.9)), (40, 80, 200))]
    vps = [Viewpoint(f"{1:032x}", 2.0, 1.2, 1.5, 0), Viewpoint(f"{2:032x}", 1.3, 2.2, 1.5, 0)]
    return House("detecthouse", [Room(0, "bedroom", 0, 0, 4, 4)], [], walls_around(0, 0, 4, 4), objs, vps)


@pytest.fixture(scope="module")
def vocab(house):
    return compact_vocab(o.class_name for o in house.objects)  # [bg, bed, chair, lamp]


@pytest.fixture(scope="module")
def h5(house, tmp_path_factory):
    p = tmp_path_factory.mktemp("det") / "views.h5"
    render_house(house, p, W, H)
    return p


@pytest.fixture(scope="module")
def cls_map(house, vocab):
    return class_of_objects([house], vocab)


@pytest.fixture(scope="module")
def samples(h5, cls_map):
    return samples_from_renders([h5], cls_map, min_pixels=10)


# -- vocabularies -------------------------------------------------------------------

def test_vocab_files_and_compact_vocab(house):
    if not VOCAB.is_file():
        pytest.skip("shared data absent")
    names = load_vocab(VOCAB)
    syn = load_vocab_synonyms(VOCAB)
    assert len(names) == 1601 and names[0] == BACKGROUND
    # line i holds class i + 1; every synonym on a line maps to that line's class
    line0 = VOCAB.read_text().splitlines()[0].split(",")
    assert names[1] == line0[0].strip() and all(syn[s.strip()] == 1 for s in line0)
    assert class_of_objects([house], syn)[("detecthouse", 1)] == syn["bed"]
    cv = compact_vocab(["lamp", "bed", "lamp"])
    assert cv == [BACKGROUND, "bed", "lamp"]
    bad = House("x", house.rooms, [], [], [Obj(9, "spaceship", 0, Box((1, 1, 1), (1, 1, 1)), (1, 1, 1))], [])
    with pytest.raises(InputError, match="spaceship"):
        class_of_objects([bad], cv)


# -- samples and ground truth --------------------------------------------------------

def test_samples_from_renders_match_instance_boxes(h5, samples, cls_map, vocab):
    views = read_views(h5, f"{1:032x}")
    assert len(samples) == 72  # 2 viewpoints x 36 views, empty views kept
    pool = samples[0][0].base  # the images are rows of one preallocated uint8 array
    assert pool is not None and pool.shape == (72, H, W, 3) and all(s[0].base is pool for s in samples)
    gt = gt_boxes_table(views["instance"], min_pixels=10)
    for v in range(36):
        rgb, boxes, labels = samples[v]
        np.testing.assert_array_equal(rgb, views["rgb"][v])
        g = gt[gt["view"] == v]
        np.testing.assert_array_equal(boxes, g[["x1", "y1", "x2", "y2"]].to_numpy(np.float32))
        want = [cls_map[("detecthouse", int(o))] for o in g["object_id"]]
        np.testing.assert_array_equal(labels, want)
    assert sum(len(s[1]) for s in samples) > 20  # the objects are actually visible
    # bed is class 1 in the compact vocabulary and is seen
    assert any((s[2] == vocab.index("bed")).any() for s in samples)


def test_samples_subset_meta_ignore_and_missing(h5, cls_map):
    a, meta = samples_from_renders([h5], cls_map, min_pixels=10, max_views=10, seed=4, return_meta=True)
    b = samples_from_renders([h5], cls_map, min_pixels=10, max_views=10, seed=4)
    assert len(a) == 10 and list(meta.columns) == ["sample", "h5", "scan", "viewpoint", "view"]
    assert all(np.array_equal(x[0], y[0]) for x, y in zip(a, b))
    for (rgb, _, _), (_, row) in zip(a, meta.iterrows()):
        np.testing.assert_array_equal(rgb, read_views(h5, row["viewpoint"])["rgb"][row["view"]])
    no_lamp = {k: (0 if k[1] == 2 else v) for k, v in cls_map.items()}  # 0 = not a target
    s = samples_from_renders([h5], no_lamp, min_pixels=10, keep_empty=False)
    assert all(len(x[1]) > 0 for x in s) and all((x[2] != cls_map[("detecthouse", 2)]).all() for x in s)
    partial = {k: v for k, v in cls_map.items() if k[1] != 3}
    with pytest.raises(InputError, match=r"object_id 3.*class_of_object"):
        samples_from_renders([h5], partial)
    with pytest.raises(InputError, match="rendered-views HDF5"):
        samples_from_renders([h5.parent / "nope.h5"], cls_map)


def test_groundtruth_backend(h5, cls_map, vocab):
    inst = read_views(h5, f"{1:032x}")["instance"]
    det = groundtruth_detections(inst, cls_map, vocab, scan="detecthouse", min_pixels=10)
    assert list(det.columns) == DETECTION_COLUMNS
    gt = gt_objects_table(inst, cls_map, 10, scan="detecthouse")
    assert len(det) == len(gt) and (det["score"] == 1).all()
    r = evaluate_detections(det, gt)
    assert r["precision"] == 1.0 and r["recall"] == 1.0
    top1 = groundtruth_detections(inst, cls_map, vocab, scan="detecthouse", min_pixels=10, top_k=1)
    assert top1.groupby("view").size().max() == 1 and len(top1) == gt["view"].nunique()
    with pytest.raises(ValueError, match="rng"):
        groundtruth_detections(inst, cls_map, vocab, scan="detecthouse", jitter_px=2)
    rng = np.random.default_rng(0)
    jit = groundtruth_detections(inst, cls_map, vocab, scan="detecthouse", min_pixels=10, jitter_px=1.0, rng=rng)
    assert ((jit["x2"] - jit["x1"]) >= 1).all() and (jit["x1"] >= 0).all() and (jit["x2"] <= W).all()
    assert not np.allclose(jit[["x1", "y1"]].to_numpy(), det[["x1", "y1"]].to_numpy())
    none = groundtruth_detections(inst, cls_map, vocab, scan="detecthouse", miss_rate=1.0, rng=rng)
    assert len(none) == 0 and list(none.columns) == DETECTION_COLUMNS
    g2 = gt_from_renders([h5], cls_map, min_pixels=10)
    assert set(g2["viewpoint"]) == {f"{1:032x}", f"{2:032x}"} and (g2["scan"] == "detecthouse").all()


# -- evaluation ----------------------------------------------------------------------

def test_box_iou_hand_computed():
    a = np.array([[0, 0, 10, 10]])
    b = np.array([[5, 0, 15, 10], [0, 0, 10, 10], [20, 20, 30, 30]])
    np.testing.assert_allclose(box_iou(a, b), [[50 / 150, 1.0, 0.0]])


def test_evaluate_greedy_matching_by_score():
    gt = pd.DataFrame({"view": [0, 0, 1], "class_id": [1, 1, 2],
                       "x1": [0, 20, 0], "y1": [0, 0, 0], "x2": [10, 30, 10], "y2": [10, 10, 10]})
    dets = pd.DataFrame({
        "view":     [0,   0,   0,   0,   1,   1],
        "class_id": [1,   1,   1,   2,   2,   2],
        "score":    [0.9, 0.8, 0.7, 0.6, 0.5, 0.4],
        # d0 hits GT0 (IoU 0.81); d1 also overlaps GT0 best (IoU 1.0) but GT0 is taken by the
        # higher-scoring d0, so d1 falls back to nothing (GT1 too far) -> FP; d2 hits GT1;
        # d3 is on GT0 with the wrong class -> FP; d4 hits GT2; d5 duplicates it -> FP.
        "x1": [1, 0, 21, 0, 0, 0], "y1": [1, 0, 0, 0, 0, 1], "x2": [10, 10, 30, 10, 10, 10],
        "y2": [10, 10, 10, 10, 10, 10]})
    r = evaluate_detections(dets, gt, iou=0.5)
    np.testing.assert_array_equal(r["det_tp"], [True, False, True, False, True, False])
    assert r["tp"] == 3 and r["precision"] == 0.5 and r["recall"] == 1.0
    pc = r["per_class"].set_index("class_id")
    assert pc.loc[1, "tp"] == 2 and pc.loc[1, "n_det"] == 3 and pc.loc[2, "precision"] == pytest.approx(1 / 3)
    # class 1: ranked TP, FP, TP over 2 GT -> AP = 0.5 * 1 + 0.5 * 2/3
    assert pc.loc[1, "ap"] == pytest.approx(0.5 + 0.5 * 2 / 3)
    # class-agnostic: d3 (wrong class on GT0) is still a duplicate of d0 -> FP
    ra = evaluate_detections(dets, gt, iou=0.5, class_agnostic=True)
    assert ra["tp"] == 3
    # stricter IoU: d0 (0.81) no longer matches, so d1 takes GT0
    rs = evaluate_detections(dets, gt, iou=0.9)
    np.testing.assert_array_equal(rs["det_tp"], [False, True, True, False, True, False])
    with pytest.raises(ValueError, match="score"):
        evaluate_detections(dets.drop(columns="score"), gt)


# -- checkpoints ---------------------------------------------------------------------

def test_checkpoint_errors(tmp_path):
    names = [BACKGROUND, "bed", "lamp"]
    build = build_kwargs(3, **SMALL)
    path = save_detector(build_detector(**build), tmp_path / "det.pt", names, build)
    model, info = load_detector(path, names)
    assert info["class_names"] == names and info["arch"] == build["arch"] and not model.training
    with pytest.raises(DetectorError) as e:
        load_detector(path, names + ["chair"])
    msg = str(e.value)
    assert str(path) in msg and "class_names" in msg and "4 classes" in msg and "3 classes" in msg
    with pytest.raises(DetectorError, match="'lamp'"):
        load_detector(path, [BACKGROUND, "bed", "sofa"])
    with pytest.raises(DetectorError, match="no hub download") as e:
        load_detector(tmp_path / "missing.pt", names)
    assert "missing.pt" in str(e.value)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(DetectorError, match="junk.pt"):
        load_detector(tmp_path / "junk.pt")
    assert not list(tmp_path.glob(".*tmp*"))  # atomic write left no temporary


def test_build_detector_anchors_and_head():
    assert build_kwargs(5, "fasterrcnn_mobilenet_v3_large_fpn", min_size=240, max_size=320)["anchor_scale"] == 0.5
    m = build_detector(5, "fasterrcnn_mobilenet_v3_large_fpn", min_size=120, max_size=160, representation_size=256)
    assert m.rpn.anchor_generator.sizes[0] == (8, 16, 32, 64, 128)  # torchvision's 32..512 x 0.25
    assert m.roi_heads.box_predictor.cls_score.out_features == 5 and m.roi_heads.box_head.fc7.out_features == 256
    with pytest.raises(ValueError, match="arch"):
        build_detector(5, arch="yolo")


def test_tiny_arch_is_a_torchvision_faster_rcnn():
    from torchvision.models.detection import FasterRCNN

    kw = build_kwargs(5)  # the default arch; None arguments resolved for the checkpoint
    assert kw["arch"] == "fasterrcnn_tiny" and kw["anchor_scale"] == 1.0 and kw["representation_size"] == 256
    assert kw["rpn_post_nms_top_n_test"] == 50 and all(v is not None for k, v in kw.items() if k != "trainable_backbone_layers")
    m = build_detector(**kw)
    assert isinstance(m, FasterRCNN) and m.roi_heads.box_predictor.cls_score.out_features == 5
    assert m.rpn.anchor_generator.sizes == ((8, 16, 32), (48, 80, 128))
    assert m.rpn.post_nms_top_n() == 150 and not m.eval().rpn.training and m.rpn.post_nms_top_n() == 50
    # anchors follow the model input: at 240 px (renders upsampled 2x) they double
    assert build_detector(5, min_size=240, max_size=320).rpn.anchor_generator.sizes[0] == (16, 32, 64)
    feats = m.backbone(torch.zeros(2, 3, 128, 160))
    assert list(feats) == ["0", "1"] and feats["0"].shape[-2:] == (16, 20) and feats["1"].shape[-2:] == (8, 10)


def test_fast_roi_align_matches_torchvision():
    """The gather-based pooling of the tiny arch is torchvision's RoIAlign (aligned=False,
    sampling ratio 2), forward and backward, for boxes inside the image."""
    from torchvision.ops import MultiScaleRoIAlign

    from pipeline.perception.detection.tiny import FastRoIAlign

    g = torch.Generator().manual_seed(0)
    feat = torch.randn(3, 8, 16, 20, generator=g, requires_grad=True)
    shapes = [(120, 160), (120, 160), (100, 150)]
    boxes = []
    for n in (5, 0, 7):  # an image with no box too
        xy = torch.rand(n, 2, generator=g) * torch.tensor([140.0, 90.0])
        wh = torch.rand(n, 2, generator=g) * 40 + 0.3  # some boxes under 1 feature pixel
        boxes.append(torch.cat([xy, (xy + wh).minimum(torch.tensor([160.0, 120.0]))], 1))
    ref = MultiScaleRoIAlign(["0"], 7, 2)({"0": feat, "1": feat[:, :, ::2, ::2]}, boxes, shapes)
    out = FastRoIAlign("0", 7, 2)({"0": feat}, boxes, shapes)
    assert out.shape == ref.shape == (12, 8, 7, 7)
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-5)
    w = torch.randn(ref.shape, generator=g)
    (g_ref,) = torch.autograd.grad((ref * w).sum(), feat)
    (g_out,) = torch.autograd.grad((out * w).sum(), feat)
    torch.testing.assert_close(g_out, g_ref, rtol=1e-4, atol=1e-4)
    empty = FastRoIAlign("0", 7, 2)({"0": feat}, [boxes[1]] * 3, shapes)
    assert empty.shape == (0, 8, 7, 7)


# -- training ------------------------------------------------------------------------

def test_flip_augmentation_flips_boxes(samples):
    i = next(k for k, s in enumerate(samples) if len(s[1]))
    imgs, t = _batch(samples, [i, i], [False, True])
    assert torch.equal(imgs[1], imgs[0].flip(-1))
    b0, b1 = t[0]["boxes"], t[1]["boxes"]
    torch.testing.assert_close(b1[:, [0, 2]], W - b0[:, [2, 0]])
    torch.testing.assert_close(b1[:, [1, 3]], b0[:, [1, 3]])


def test_short_training_lowers_loss_and_saves(samples, vocab, tmp_path):
    cfg = TrainConfig(iterations=16, batch_size=4, lr=2e-3, warmup_iters=2, **SMALL_TRAIN)
    out = tmp_path / "det.pt"
    seen = []
    st = train_detector(samples, vocab, cfg, out, progress=lambda i, n: seen.append((i, n)), seed=0)
    assert st["iterations"] == 16 and seen[-1] == (16, 16) and not st["over_time_budget"]
    assert st["loss_last"] < 0.8 * st["loss_first"], st["losses"]
    model, info = load_detector(out, vocab)
    assert info["training"]["iterations"] == 16 and info["training"]["config"]["lr"] == 2e-3
    sd = st["model"].state_dict()
    assert all(torch.equal(v, sd[k]) for k, v in model.state_dict().items())


def test_training_is_deterministic_and_validates(samples, vocab):
    cfg = TrainConfig(iterations=2, batch_size=2, warmup_iters=1, **SMALL_TRAIN)
    a = train_detector(samples, vocab, cfg, seed=3)
    b = train_detector(samples, vocab, cfg, seed=3)
    assert a["losses"] == b["losses"]
    bad = [(samples[0][0], np.array([[5, 5, 2, 9]], np.float32), np.array([1]))]
    with pytest.raises(InputError, match=r"sample 0 box 0.*boxes"):
        train_detector(bad, vocab, cfg)
    with pytest.raises(InputError, match="labels"):
        train_detector([(samples[0][0], np.array([[1, 1, 9, 9]], np.float32), np.array([7]))], vocab, cfg)


# -- inference -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def small_model():
    torch.manual_seed(0)
    return build_detector(4, **SMALL).eval()


def test_detect_views_deterministic_and_counts_empty(small_model, h5, vocab):
    rgb = read_views(h5, f"{1:032x}")["rgb"][:6]
    a = detect_views(small_model, rgb, batch_size=4, top_k=3, score_threshold=0.0, class_names=vocab)
    b = detect_views(small_model, rgb, batch_size=4, top_k=3, score_threshold=0.0, class_names=vocab)
    pd.testing.assert_frame_equal(a.table, b.table)
    np.testing.assert_array_equal(a.roi_features, b.roi_features)
    assert list(a.table.columns) == DETECTION_COLUMNS and len(a.table) == 18
    assert a.table.groupby("view")["det"].apply(list).map(lambda d: d == [0, 1, 2]).all()
    assert (a.table.groupby("view")["score"].diff().dropna() <= 0).all()  # score order per view
    assert set(a.table["class_name"]) <= set(vocab[1:])
    # batching does not change the result beyond float noise
    c = detect_views(small_model, rgb, batch_size=1, top_k=3, score_threshold=0.0, class_names=vocab)
    np.testing.assert_allclose(c.table[["x1", "y1", "x2", "y2"]].to_numpy(), a.table[["x1", "y1", "x2", "y2"]].to_numpy(),
                               atol=1e-3)
    empty = detect_views(small_model, rgb, score_threshold=1.0)
    assert len(empty.table) == 0 and empty.roi_features.shape == (0, 128)
    assert empty.stats["n_views"] == 6 and empty.stats["n_empty_views"] == 6
    assert not small_model.training


def test_detect_rendered_views_shard(small_model, h5, vocab):
    vp2 = f"{2:032x}"
    seen = []
    r = detect_rendered_views(small_model, h5, vocab, viewpoints=[vp2], top_k=2, score_threshold=0.0,
                              progress=lambda d, n: seen.append((d, n)))
    assert list(r.table.columns) == ["scan", "viewpoint", *DETECTION_COLUMNS] and seen == [(1, 1)]
    assert (r.table["scan"] == "detecthouse").all() and (r.table["viewpoint"] == vp2).all()
    assert r.stats["n_viewpoints"] == 1 and r.stats["n_views"] == 36 and len(r.table) == 72
    direct = detect_views(small_model, read_views(h5, vp2)["rgb"], batch_size=12, top_k=2, score_threshold=0.0,
                          class_names=vocab)
    pd.testing.assert_frame_equal(r.table.drop(columns=["scan", "viewpoint"]), direct.table)
    np.testing.assert_array_equal(r.roi_features, direct.roi_features)
    none = detect_rendered_views(small_model, h5, vocab, viewpoints=[])
    assert len(none.table) == 0 and none.table["view"].dtype == np.int64 and none.roi_features.shape == (0, 128)


def test_real_views_end_to_end(tmp_path):
    if not REAL_VIEWS.is_dir():
        pytest.skip("shared data absent")
    imgs = load_real_views(REAL_VIEWS, [0, 13, 25])
    assert [im.shape for im in imgs] == [(480, 640, 3)] * 3 and all(im.dtype == np.uint8 for im in imgs)
    with pytest.raises(InputError, match="99.jpg"):
        load_real_views(REAL_VIEWS, [99])
    names = [BACKGROUND, "chair", "table", "picture"]
    build = build_kwargs(len(names), **SMALL)
    torch.manual_seed(1)
    path = save_detector(build_detector(**build), tmp_path / "real.pt", names, build)
    model, _ = load_detector(path, names)
    res = detect_views(model, imgs, batch_size=2, top_k=6, score_threshold=0.0, class_names=names)
    t = res.table
    assert res.stats["n_views"] == 3 and len(t) == 18 and res.roi_features.shape == (18, 128)
    assert res.roi_features.dtype == np.float32 and np.isfinite(res.roi_features).all()
    assert (t["x1"] >= 0).all() and (t["x2"] <= 640).all() and (t["y1"] >= 0).all() and (t["y2"] <= 480).all()
    assert ((t["x2"] > t["x1"]) & (t["y2"] > t["y1"])).all()
    # the features belong to the rows' boxes, given in 640x480 pixels: pooling those boxes
    # again (scaled into the model's 96x128 input by box_features) gives the same vectors
    per_view = [t.loc[t["view"] == v, ["x1", "y1", "x2", "y2"]].to_numpy() for v in range(3)]
    again = box_features(model, imgs, per_view, batch_size=3)
    np.testing.assert_allclose(again, res.roi_features, rtol=1e-3, atol=1e-4)
    # boxes are in 640x480 input pixels, not in the model's resized 128x96 frame
    assert t["x2"].max() > 200 and t["y2"].max() > 150


# -- torchvision's COCO detectors, from their own files ------------------------------

def _torchvision_file(arch: str, path: Path, frozen_bn: bool = False) -> Path:
    """A bare state dict as torchvision publishes it (random values: the published weights
    cannot be downloaded here); ``frozen_bn`` drops num_batches_tracked like the v1 files."""
    import torchvision.models.detection as tvd

    torch.manual_seed(0)
    state = getattr(tvd, arch)(weights=None, weights_backbone=None, num_classes=91).state_dict()
    if frozen_bn:
        state = {k: v for k, v in state.items() if not k.endswith("num_batches_tracked")}
    torch.save(state, path)
    return path


def test_torchvision_coco_files_load_by_path(tmp_path):
    from pipeline.perception.detection import TORCHVISION_COCO_FILES, coco_class_names, torchvision_arch

    names = coco_class_names()
    assert len(names) == 91 and names[0] == BACKGROUND and names[62] == "chair" and names[67] == "dining table"
    for arch, frozen in (("fasterrcnn_resnet50_fpn_v2", False), ("fasterrcnn_resnet50_fpn", True)):
        p = _torchvision_file(arch, tmp_path / TORCHVISION_COCO_FILES[arch], frozen_bn=frozen)
        assert torchvision_arch(torch.load(p, weights_only=True)) == arch
        model, info = load_detector(p, names)
        assert info["arch"] == arch and info["format"] == "torchvision" and info["class_names"] == names
        assert info["build"]["min_size"] == 800 and not model.training and str(p) == info["path"]
        p.unlink()
    # another class count: a bare state dict names no classes
    import torchvision.models.detection as tvd

    bad = tmp_path / "five.pth"
    torch.save(tvd.fasterrcnn_mobilenet_v3_large_fpn(weights=None, weights_backbone=None, num_classes=5).state_dict(), bad)
    with pytest.raises(DetectorError, match=r"five.pth.*91 COCO classes.*5 classes"):
        load_detector(bad)
    # a dict that is neither format: our format's first missing key is named
    torch.save({"model": 1}, bad)
    with pytest.raises(DetectorError, match=r"five.pth.*format"):
        load_detector(bad)


def test_torchvision_coco_detector_on_the_real_panorama(tmp_path):
    """The COCO path on real 640x480 views: a mobilenet file (random values) loads, runs and
    names its boxes with COCO classes. With torchvision's published v2 weights in the torch
    cache, the boxes of the classes the panorama's semantic images share with COCO land on
    pixels of that class; without them that check is skipped: the pretrained run is untested."""
    from pipeline.perception.detection import TORCHVISION_COCO_FILES, coco_class_names

    if not REAL_VIEWS.is_dir():
        pytest.skip("shared data absent")
    imgs = load_real_views(REAL_VIEWS, [13])
    p = _torchvision_file("fasterrcnn_mobilenet_v3_large_fpn", tmp_path / "mobilenet.pth")
    model, info = load_detector(p)
    res = detect_views(model, imgs, top_k=6, score_threshold=0.0, class_names=info["class_names"])
    t = res.table
    assert len(t) == 6 and set(t["class_name"]) <= set(coco_class_names()) and res.roi_features.shape == (6, 1024)
    assert (t["x1"] >= 0).all() and (t["x2"] <= 640).all() and (t["y2"] <= 480).all()

    import torch.hub

    weights = Path(torch.hub.get_dir()) / "checkpoints" / TORCHVISION_COCO_FILES["fasterrcnn_resnet50_fpn_v2"]
    if not weights.is_file():
        pytest.skip(f"COCO-pretrained weights absent ({weights}): the pretrained run on the real panorama is untested")
    import json

    from PIL import Image

    colours = json.loads((REAL_VIEWS.parent / "label2color.json").read_text())
    coco_to_mp = {"chair": "chair", "couch": "sofa", "bed": "bed", "dining table": "table", "toilet": "toilet",
                  "tv": "tv_monitor", "potted plant": "plant", "sink": "sink"}
    model, info = load_detector(weights)
    views = list(range(12, 24))
    res = detect_views(model, load_real_views(REAL_VIEWS, views), top_k=6, score_threshold=0.5,
                       class_names=info["class_names"])
    hits = n = 0
    for r in res.table[res.table["class_name"].isin(list(coco_to_mp))].itertuples():
        sem = np.asarray(Image.open(REAL_VIEWS / "semantic" / f"{views[r.view]}.png").convert("RGB"))
        c = colours[coco_to_mp[r.class_name]]
        box = sem[int(r.y1):int(r.y2) + 1, int(r.x1):int(r.x2) + 1]
        share = (box == [c["R"], c["G"], c["B"]]).all(-1).mean()
        n += 1
        hits += share >= 0.2
    assert n >= 3 and hits / n >= 0.6, f"{hits} of {n} COCO boxes on pixels of their class"

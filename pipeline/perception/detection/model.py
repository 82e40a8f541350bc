"""Faster R-CNN (torchvision) construction and checkpoint I/O.

Weights never come from the network: every builder is called with ``weights=None`` and
``weights_backbone=None`` (the machines are offline, and a hub download would make a run
depend on something outside the pipeline). A trained detector is a user file written by
:func:`save_detector` (usually by ``train_detector``) and read by :func:`load_detector`, which
also reads torchvision's published COCO detectors as they sit in the torch cache (bare state
dicts such as ``fasterrcnn_resnet50_fpn_v2_coco-dd69338a.pth``, a user's file).

The defaults are sized for CPU runs on 160x120 renders: the ``fasterrcnn_tiny`` arch
(:mod:`.tiny`: a seven-layer backbone with stride-8/16 maps, anchors 8..128 px) at the
renders' native 120 px (``min_size``; upsampling to 240 px costs ~3x per iteration and
did not buy quality within CPU budgets), 64 sampled ROIs per training image, and few RPN
proposals (300 -> 150 in training, 200 -> 50 at test time, instead of torchvision's
2000/1000: a view holds <= 19 objects and keeps 6, and every proposal costs a box-head
pass). torchvision's mobilenet_v3 / resnet50 FPN archs remain for real images and user
checkpoints, with their anchors scaled to a quarter at 120 px and 150 test proposals.
"""
from __future__ import annotations

import os
from pathlib import Path

import torch
from torch import nn

from pipeline.atomic import atomic_write
from pipeline.errors import InputError

TINY = "fasterrcnn_tiny"
ARCHS = (TINY, "fasterrcnn_mobilenet_v3_large_fpn", "fasterrcnn_resnet50_fpn")
# Per-arch values of the build_detector arguments left at None. The torchvision archs keep
# torchvision's 320-px mobile settings scaled to 120 px; the tiny one keeps fewer test
# proposals (<= 19 objects per view, top_k 6) and a narrower box head (ROI features D).
_ARCH_DEFAULTS = {
    TINY: dict(representation_size=256, rpn_pre_nms_top_n_train=300, rpn_post_nms_top_n_train=150,
               rpn_pre_nms_top_n_test=200, rpn_post_nms_top_n_test=50),
    "fasterrcnn_mobilenet_v3_large_fpn": dict(representation_size=1024, rpn_pre_nms_top_n_train=1000,
                                              rpn_post_nms_top_n_train=500, rpn_pre_nms_top_n_test=300,
                                              rpn_post_nms_top_n_test=150),
    "fasterrcnn_resnet50_fpn": dict(representation_size=1024, rpn_pre_nms_top_n_train=1000, rpn_post_nms_top_n_train=500,
                                    rpn_pre_nms_top_n_test=300, rpn_post_nms_top_n_test=150),
}
CHECKPOINT_FORMAT = 1
_REQUIRED_KEYS = ("format", "model_state", "arch", "class_names", "build")
# torchvision's COCO-trained Faster R-CNNs, as their files are named in the torch cache
# (``torch.hub.get_dir()/checkpoints``); :func:`load_detector` takes any of them by path
TORCHVISION_COCO_FILES = {
    "fasterrcnn_resnet50_fpn_v2": "fasterrcnn_resnet50_fpn_v2_coco-dd69338a.pth",
    "fasterrcnn_resnet50_fpn": "fasterrcnn_resnet50_fpn_coco-258fb6c6.pth",
    "fasterrcnn_mobilenet_v3_large_fpn": "fasterrcnn_mobilenet_v3_large_fpn-fb6a3cc7.pth",
}
_COCO_CLASSES = 91  # COCO's 80 categories under their original ids 1..90, "N/A" for the unused


class DetectorError(InputError):
    """Bad detector checkpoint or configuration; ``file`` is the checkpoint path."""


def build_detector(num_classes: int, arch: str = TINY, min_size: int = 120,
                   max_size: int = 160, anchor_scale: float | None = None, representation_size: int | None = None,
                   rpn_pre_nms_top_n_train: int | None = None, rpn_post_nms_top_n_train: int | None = None,
                   rpn_pre_nms_top_n_test: int | None = None, rpn_post_nms_top_n_test: int | None = None,
                   rpn_batch_size_per_image: int = 128, box_batch_size_per_image: int = 64,
                   box_nms_thresh: float = 0.5, trainable_backbone_layers: int | None = None,
                   tiny_width: int = 24, tiny_pool: int = 5) -> nn.Module:
    """A randomly initialised torchvision Faster R-CNN with ``num_classes`` classes
    (background included). No weights are downloaded (``weights=None``,
    ``weights_backbone=None``); the backbone uses ordinary (trainable) BatchNorm.

    ``arch``: ``fasterrcnn_tiny`` (the embedded world's default: :mod:`.tiny`, a small
    conv backbone for 160x120 renders, ``tiny_width`` scaling its layers, ``tiny_pool`` the
    ROI pooling grid) or torchvision's
    mobilenet_v3 / resnet50 FPN builders (for real images and user checkpoints).
    ``min_size``/``max_size``: the model's own resize of every input (boxes come back in
    input pixels). ``anchor_scale`` multiplies the arch's anchor sizes; None means
    ``min_size / 120`` for tiny (its anchors are sized for 120-px renders) and
    ``min_size / 480`` for torchvision's (32..512 px, sized for ~480-800 px inputs), so
    anchors follow the objects when the input is resized. ``representation_size``: width
    of the box head, i.e. the dimension D of the ROI features. Arguments left at None take
    the arch's value from ``_ARCH_DEFAULTS``.
    """
    if arch not in ARCHS:
        raise ValueError(f"arch must be one of {ARCHS}, got {arch!r}")
    if int(num_classes) < 2:
        raise ValueError(f"num_classes must be >= 2 (background + at least one class), got {num_classes}")
    if min_size <= 0 or max_size < min_size:
        raise ValueError(f"need 0 < min_size <= max_size, got min_size={min_size}, max_size={max_size}")
    d = _ARCH_DEFAULTS[arch]
    representation_size = int(d["representation_size"] if representation_size is None else representation_size)
    anchor_scale = default_anchor_scale(min_size, arch) if anchor_scale is None else float(anchor_scale)
    if anchor_scale <= 0:
        raise ValueError(f"anchor_scale must be > 0, got {anchor_scale}")
    given = dict(rpn_pre_nms_top_n_train=rpn_pre_nms_top_n_train, rpn_post_nms_top_n_train=rpn_post_nms_top_n_train,
                 rpn_pre_nms_top_n_test=rpn_pre_nms_top_n_test, rpn_post_nms_top_n_test=rpn_post_nms_top_n_test)
    common = dict(
        min_size=int(min_size), max_size=int(max_size),
        **{k: int(d[k] if v is None else v) for k, v in given.items()},
        rpn_batch_size_per_image=rpn_batch_size_per_image, box_batch_size_per_image=box_batch_size_per_image,
        box_nms_thresh=box_nms_thresh,
    )
    from torchvision.models.detection import faster_rcnn  # noqa: PLC0415 - heavy import

    if arch == TINY:
        from pipeline.perception.detection.tiny import tiny_parts  # noqa: PLC0415

        return faster_rcnn.FasterRCNN(**tiny_parts(int(num_classes), anchor_scale, representation_size,
                                                   width=int(tiny_width), pool_size=int(tiny_pool)), **common)
    model = getattr(faster_rcnn, arch)(weights=None, weights_backbone=None, num_classes=int(num_classes),
                                       trainable_backbone_layers=trainable_backbone_layers, **common)
    if anchor_scale != 1.0:
        # Same number of anchors per location, so the RPN head built for the defaults fits.
        from torchvision.models.detection.anchor_utils import AnchorGenerator  # noqa: PLC0415

        old = model.rpn.anchor_generator
        sizes = tuple(tuple(max(1, int(round(s * anchor_scale))) for s in lvl) for lvl in old.sizes)
        model.rpn.anchor_generator = AnchorGenerator(sizes, old.aspect_ratios)
    if representation_size != model.roi_heads.box_predictor.cls_score.in_features:
        in_ch = model.roi_heads.box_head.fc6.in_features
        model.roi_heads.box_head = faster_rcnn.TwoMLPHead(in_ch, representation_size)
        model.roi_heads.box_predictor = faster_rcnn.FastRCNNPredictor(representation_size, int(num_classes))
    return model


def default_anchor_scale(min_size: int, arch: str = TINY) -> float:
    """Anchor scale for a model input height: the tiny arch's anchors are sized for the
    120-px renders; torchvision's 32..512 px anchors suit ~480-800 px inputs, and our
    120-px renders hold objects ~4x smaller."""
    return float(min_size) / (120.0 if arch == TINY else 480.0)


def build_kwargs(num_classes: int, arch: str = ARCHS[0], **kw) -> dict:
    """The full keyword set :func:`build_detector` is called with (defaults filled in),
    stored in checkpoints so a load rebuilds exactly the trained architecture."""
    import inspect  # noqa: PLC0415

    sig = inspect.signature(build_detector)
    bound = sig.bind(num_classes, arch, **kw)
    bound.apply_defaults()
    out = dict(bound.arguments)
    # record the resolved values: checkpoints are explicit
    if out["anchor_scale"] is None:
        out["anchor_scale"] = default_anchor_scale(out["min_size"], out["arch"])
    for k, v in _ARCH_DEFAULTS.get(out["arch"], {}).items():
        if out[k] is None:
            out[k] = v
    return out


def roi_feature_dim(model: nn.Module) -> int:
    """D of the ROI features :func:`~pipeline.perception.detection.infer.detect_views` returns."""
    return int(model.roi_heads.box_predictor.cls_score.in_features)


def save_detector(model: nn.Module, path: str | os.PathLike, class_names: list[str], build: dict,
                  training: dict | None = None) -> Path:
    """Write a checkpoint atomically (:func:`pipeline.atomic.atomic_write`): a dict with
    ``format``, ``model_state``, ``arch``, ``class_names``, ``min_size``, ``max_size``,
    ``build`` (the :func:`build_detector` kwargs) and ``training`` (config and stats)."""
    path = Path(path)
    if len(class_names) != int(build["num_classes"]):
        raise ValueError(f"{len(class_names)} class names for a {build['num_classes']}-class model")
    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "model_state": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "arch": build["arch"],
        "class_names": list(class_names),
        "min_size": int(build["min_size"]),
        "max_size": int(build["max_size"]),
        "build": dict(build),
        "training": dict(training or {}),
        "torch_version": str(torch.__version__),
    }
    return atomic_write(path, lambda tmp: torch.save(ckpt, tmp))


def _load_file(path: Path):
    if not path.is_file():
        raise DetectorError(path, None, None,
                            "an existing detector checkpoint written by train_detector, or a torchvision COCO "
                            "detector file (weights from a user file; no hub download)", "no such file")
    try:
        # weights_only: a checkpoint is tensors + plain Python; never unpickle arbitrary code.
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same user error
        raise DetectorError(path, None, None, "a torch.save'd detector checkpoint", f"{type(e).__name__}: {e}") from e
    if not isinstance(ckpt, dict):
        raise DetectorError(path, None, None, "a dict checkpoint", type(ckpt).__name__)
    return ckpt


def torchvision_arch(state: dict) -> str | None:
    """The torchvision Faster R-CNN builder a bare state dict belongs to, told by its keys
    (v2's two-conv RPN head, the ResNet or MobileNet trunk), or None for anything else."""
    if "roi_heads.box_predictor.cls_score.weight" not in state or "format" in state:
        return None
    if "backbone.body.conv1.weight" in state:
        return "fasterrcnn_resnet50_fpn_v2" if "rpn.head.conv.1.0.weight" in state else "fasterrcnn_resnet50_fpn"
    if "backbone.body.0.0.weight" in state:
        return "fasterrcnn_mobilenet_v3_large_fpn"
    return None


def coco_class_names() -> list[str]:
    """torchvision's COCO_V1 category names by class id (``__background__`` first, "N/A" for
    the ids COCO leaves unused): the class ids of every torchvision COCO detector."""
    from torchvision.models.detection import FasterRCNN_ResNet50_FPN_V2_Weights  # noqa: PLC0415

    return list(FasterRCNN_ResNet50_FPN_V2_Weights.COCO_V1.meta["categories"])


def _load_torchvision(path: Path, state: dict, arch: str) -> tuple[nn.Module, dict]:
    """A torchvision COCO detector from its published state dict, at torchvision's own input
    size (800 px on the short side) and settings, class names from its COCO_V1 meta."""
    from torchvision.models.detection import faster_rcnn  # noqa: PLC0415

    key = "roi_heads.box_predictor.cls_score.weight"
    n = int(state[key].shape[0])
    if n != _COCO_CLASSES:
        raise DetectorError(path, None, key, f"{_COCO_CLASSES} COCO classes (a bare torchvision state dict names no "
                            "classes: save another class set with save_detector(class_names=...))", f"{n} classes")
    model = getattr(faster_rcnn, arch)(weights=None, weights_backbone=None, num_classes=n)
    # the v1 files were saved with frozen BatchNorm, which has no num_batches_tracked; in
    # eval mode an ordinary BatchNorm with the same statistics computes the same
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.endswith("num_batches_tracked")]
    if missing or unexpected:
        raise DetectorError(path, None, "state dict", f"the keys of torchvision's {arch}",
                            f"missing {missing[:3]}, unexpected {unexpected[:3]}")
    t = model.transform
    info = {"format": "torchvision", "arch": arch, "class_names": coco_class_names(),
            "build": {"arch": arch, "num_classes": n, "min_size": int(t.min_size[0]), "max_size": int(t.max_size)},
            "training": {"source": "torchvision COCO_V1 weights"}}
    return model, info


def read_checkpoint(checkpoint_path: str | os.PathLike) -> dict:
    """The checkpoint dict of our format, validated for its keys (no model built)."""
    path = Path(checkpoint_path)
    ckpt = _load_file(path)
    for k in _REQUIRED_KEYS:
        if k not in ckpt:
            raise DetectorError(path, None, k, "a key of the detector checkpoint format", "missing")
    if ckpt["format"] != CHECKPOINT_FORMAT:
        raise DetectorError(path, None, "format", f"checkpoint format {CHECKPOINT_FORMAT}", ckpt["format"])
    return ckpt


def load_detector(checkpoint_path: str | os.PathLike, vocab: list[str] | None = None,
                  device: str | torch.device = "cpu") -> tuple[nn.Module, dict]:
    """Rebuild and load a detector; returns ``(model in eval mode, checkpoint dict without
    the state)``. When ``vocab`` (class names by id, background first) is given, the
    checkpoint's ``class_names`` must have the same count and the same names, so class
    ids mean what the caller thinks they mean. A torchvision COCO file (:func:`torchvision_arch`)
    loads as that model with :func:`coco_class_names`."""
    path = Path(checkpoint_path)
    raw = _load_file(path)
    arch = torchvision_arch(raw)
    if arch is not None:
        model, info = _load_torchvision(path, raw, arch)
        ckpt = {**info, "model_state": None}
    else:
        model, ckpt = None, read_checkpoint(path)
    names = list(ckpt["class_names"])
    if vocab is not None:
        vocab = list(vocab)
        if len(names) != len(vocab):
            raise DetectorError(path, None, "class_names",
                                f"{len(vocab)} classes (the vocabulary's count, background included)",
                                f"{len(names)} classes in the checkpoint")
        diff = next((i for i, (a, b) in enumerate(zip(names, vocab)) if a != b), None)
        if diff is not None:
            raise DetectorError(path, f"class id {diff}", "class_names",
                                f"{vocab[diff]!r} (the vocabulary's name for this id)", names[diff])
    if model is not None:
        return _finish(model, ckpt, path, device)
    build = dict(ckpt["build"])
    if int(build.get("num_classes", -1)) != len(names):
        raise DetectorError(path, None, "build.num_classes", f"{len(names)} (len(class_names))",
                            build.get("num_classes"))
    model = build_detector(**build)
    try:
        model.load_state_dict(ckpt["model_state"])
    except RuntimeError as e:
        raise DetectorError(path, None, "model_state", f"weights of a {build['arch']} as built from 'build'",
                            str(e).splitlines()[0]) from e
    return _finish(model, ckpt, path, device)


def _finish(model: nn.Module, ckpt: dict, path: Path, device) -> tuple[nn.Module, dict]:
    model.to(device).eval()
    info = {k: v for k, v in ckpt.items() if k != "model_state"}
    info["path"] = str(path)
    return model, info

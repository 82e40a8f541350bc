"""Object detection for the perception stages (TrainDetector, PrecomputeBoxes).

torchvision Faster R-CNN, randomly initialised (no hub download: weights come from a
user file written by :func:`train_detector`, or a torchvision COCO detector's own file) and
trained on the embedded world's renders with instance-buffer boxes, run batched over the 36 views of a viewpoint or over real
images of any size; plus an explicit ``groundtruth`` backend and IoU evaluation.

Modules: ``vocab`` (class lists), ``model`` (build / save / load), ``data`` (samples,
ground truth, real views), ``train``, ``infer`` (detect_views, box_features),
``evaluate``.
"""
from pipeline.perception.detection.data import (
    GT_COLUMNS, groundtruth_detections, gt_from_renders, gt_objects_table, load_real_views, samples_from_renders,
)
from pipeline.perception.detection.evaluate import box_iou, evaluate_detections
from pipeline.perception.detection.infer import (
    DETECTION_COLUMNS, DetectionResult, box_features, detect_rendered_views, detect_views,
)
from pipeline.perception.detection.model import (
    ARCHS, TORCHVISION_COCO_FILES, DetectorError, build_detector, build_kwargs, coco_class_names, load_detector,
    read_checkpoint, roi_feature_dim, save_detector, torchvision_arch,
)
from pipeline.perception.detection.train import TrainConfig, train_detector
from pipeline.perception.detection.classes import BACKGROUND, class_of_objects, compact_vocab, load_vocab, load_vocab_synonyms

__all__ = [
    "ARCHS", "BACKGROUND", "DETECTION_COLUMNS", "TORCHVISION_COCO_FILES", "coco_class_names", "torchvision_arch", "GT_COLUMNS", "DetectionResult", "DetectorError", "TrainConfig",
    "box_features", "box_iou", "detect_rendered_views", "build_detector", "build_kwargs", "class_of_objects", "compact_vocab",
    "detect_views", "evaluate_detections", "groundtruth_detections", "gt_from_renders", "gt_objects_table",
    "load_detector", "load_real_views", "load_vocab", "load_vocab_synonyms", "read_checkpoint",
    "roi_feature_dim", "samples_from_renders", "save_detector", "train_detector",
]

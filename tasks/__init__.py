"""Luigi tasks of the SAS pipeline: thin wrappers around `pipeline/` and `model/`.

`luigi --module tasks All --local-scheduler` runs the whole DAG. Every stage's tunables are
read from the section of `luigi.cfg` named after its class.

Task modules import their logic (`pipeline.*`, `model.*`) inside the methods that use it, so
loading the DAG and checking a complete tree never imports torch, spaCy or matplotlib; the
code fingerprints find those imports all the same (dag/stage.py, code closure).
"""
import os

import luigi.configuration

# LUIGI_CONFIG_PATH names one file for luigi itself; we also accept several profiles
# separated by ':' (e.g. configs/r2r.cfg:configs/paper.cfg), later ones overriding earlier ones.
_paths = os.environ.get("LUIGI_CONFIG_PATH", "")
if os.pathsep in _paths:
    for _p in _paths.split(os.pathsep):
        if _p:
            luigi.configuration.add_config_path(_p)

from dag.stage import Stage, dataset  # noqa: E402,F401
from tasks.world import BuildWorld, RenderViews, RenderViewsScan  # noqa: E402,F401
from tasks.dataset import ImportDataset  # noqa: E402,F401
from tasks.perception import (  # noqa: E402,F401
    LiftBoxes, LiftBoxesScan, PrecomputeBoxes, PrecomputeBoxesScan, ReverieBoxesScan, ReverieLiftScan, TrainDetector,
    ViewFeatures, ViewFeaturesScan,
)
from tasks.language import AlignSubInstructions, ParseActions  # noqa: E402,F401
from tasks.derived_paths import DeriveR4R, MixPaths  # noqa: E402,F401
from tasks.knowledge import KnowledgeTriples  # noqa: E402,F401
from tasks.speaker import TrainSpeaker  # noqa: E402,F401
from tasks.arl import TrainARL  # noqa: E402,F401
from tasks.generate import Generate  # noqa: E402,F401
from tasks.floors import Floors  # noqa: E402,F401
from tasks.evaluation import Ablation, ExportAugmentation, Score  # noqa: E402,F401
from tasks.report import Report  # noqa: E402,F401
from tasks.all import All  # noqa: E402,F401

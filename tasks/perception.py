"""Perception stages 3-5: ViewFeatures, TrainDetector, PrecomputeBoxes, LiftBoxes.

Per-scan shards (``<stage>_shards/<scan>/``) so ``--workers N`` (or several machines against
one luigid) compute scans in parallel; the merge task writes the single artifact.
"""
from pathlib import Path

import h5py
import luigi
import numpy as np
import pandas as pd

from pipeline import camera, features
from tasks.base import ShardedStage, Stage, dataset
from tasks.import_dataset import ImportDataset

FEATURE_BACKENDS = ["descriptor", "resnet152", "tsv", "h5", "blind"]


def render_shard(scan: str):
    """The RenderViews shard of one scan, at the configured resolution."""
    from tasks.world import RenderViews, RenderViewsScan

    r = RenderViews()
    return RenderViewsScan(scan=scan, width=r.width, height=r.height)


class ViewFeaturesScan(Stage):
    """ViewFeatures for one scan of rendered views (descriptor / resnet152 backends)."""

    stage = "view_features"
    shard_key = "scan"
    code = (features, camera)
    scan = luigi.Parameter()
    backend = luigi.Parameter()
    resnet_weights = luigi.Parameter(default="")

    def requires(self):
        return {"render": render_shard(self.scan)}

    def build(self, out):
        from pipeline.world import render

        h5 = self.input_dirs()["render"] / "views.h5"
        vps = sorted(pd.read_parquet(self.input_dirs()["render"] / "views.manifest.parquet").viewpoint.unique())
        net = features.ResNetFeatures(self.resnet_weights) if self.backend == "resnet152" else None
        with h5py.File(out.path("features.h5"), "w") as f:
            for n, vp in enumerate(vps):
                v = render.read_views(h5, vp)
                x = net(v["rgb"]) if net is not None else features.descriptor(v["rgb"], v["depth"])
                f.create_dataset(features.key(self.scan, vp), data=x)
                self.progress(n + 1, len(vps), f"{self.scan} viewpoints")


class ViewFeatures(ShardedStage):
    """Per-view visual features f_c: ``view_features/features.h5`` ({scan}_{viewpoint} -> (36, D))."""

    stage = "view_features"
    code = (features, camera)
    backend = luigi.ChoiceParameter(choices=FEATURE_BACKENDS, default="",
                                    description="empty = descriptor on the embedded world, blind on r2r")
    resnet_weights = luigi.Parameter(default="", description="torchvision resnet152 ImageNet state dict (.pth)")
    features_file = luigi.Parameter(default="", description="R2R ResNet-152-imagenet.tsv or an HDF5 feature file")
    angle_dim = luigi.IntParameter(default=128, description="R2R angle features appended to every view (0 = none)")

    def chosen_backend(self) -> str:
        if self.backend:
            return self.backend
        return "descriptor" if dataset().name == "synthetic" else "blind"

    def upstream(self):
        return {"import": ImportDataset()}

    def external_inputs(self):
        return [Path(p) for p in (self.resnet_weights, self.features_file) if p]

    def shards(self):
        b = self.chosen_backend()
        if b not in ("descriptor", "resnet152"):
            return []  # imported or blind features: computed in one pass by the merge
        if dataset().name != "synthetic":
            raise ValueError(f"[ViewFeatures] backend={b} needs rendered views, which only the embedded world has; "
                             "for real R2R use backend=tsv (ResNet-152-imagenet.tsv), h5, or blind")
        from tasks.world import world_scans

        return [ViewFeaturesScan(scan=s, backend=b, resnet_weights=self.resnet_weights) for s in world_scans()]

    def merge(self, out, shards):
        vps = pd.read_parquet(self.input_dirs()["import"] / "viewpoints.parquet")
        keys = (vps.scan + "_" + vps.viewpoint).tolist()
        b = self.chosen_backend()
        ang = features.angle_features(self.angle_dim) if self.angle_dim else None
        found = set()
        with h5py.File(out.path("features.h5"), "w") as f:
            def put(k, x):
                if ang is not None:
                    x = np.concatenate([x, ang], 1)
                f.create_dataset(k, data=x.astype(np.float32))
                found.add(k)

            if shards:  # rendered-view backends: gather the per-scan shards
                for t in shards:
                    with h5py.File(t.path("features.h5"), "r") as s:
                        for k in s:
                            put(k, s[k][()])
            elif b == "tsv":
                for n, (scan, vp, x) in enumerate(features.read_tsv(self.features_file)):
                    put(features.key(scan, vp), x)
                    self.progress(n + 1, len(keys), "viewpoints")
            elif b == "h5":
                for k, x in features.read_h5(self.features_file):
                    put(k, x)
            else:  # blind
                edges = pd.read_parquet(self.input_dirs()["import"] / "edges.parquet")
                for k, x in features.navigability_features(vps, edges).items():
                    put(k, x)
        missing = sorted(set(keys) - found)
        out.write_json("coverage.json", {"backend": b, "viewpoints": len(keys), "with_features": len(found & set(keys)),
                                         "missing": len(missing), "missing_examples": missing[:20]})

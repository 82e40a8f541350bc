"""The embedded world: BuildWorld (stage 0) and RenderViews (stage 2, sharded per scan).

BuildWorld writes, under ``artifacts/synthetic/world/``, exactly what a user of the real
data has, in the same layout as a real download — ``connectivity/<scan>_connectivity.json``,
``R2R/R2R_<split>.json``, ``FGR2R/FGR2R_<split>.json`` — plus what no real dataset has: ``houses/<scan>.json`` (the scene)
and ``ground_truth/{objects,rooms,viewpoint_rooms}.parquet`` (used only to *measure*
perception stages, never as model input; viewpoint room labels play the role of the
Matterport region labels on real data).

RenderViews ray-casts 36 RGB-D + instance views per viewpoint, one shard per scan
(``render_shards/<scan>/views.h5`` + manifest) and a merged index
``render/views.parquet`` (scan, viewpoint, h5 path relative to ``artifacts/synthetic/``).
"""
import dataclasses

import luigi
import pandas as pd

from pipeline.perception import camera
from pipeline.world import generate, house, instructions, render, write
from dag.stage import ShardedStage, Stage, dataset


def _world_params():
    """One luigi parameter per WorldConfig field, so every tunable lives in [BuildWorld]."""
    params = {}
    for f in dataclasses.fields(generate.WorldConfig):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if isinstance(default, bool):
            params[f.name] = luigi.BoolParameter(default=default)
        elif isinstance(default, int):
            params[f.name] = luigi.IntParameter(default=default)
        elif isinstance(default, float):
            params[f.name] = luigi.FloatParameter(default=default)
        elif isinstance(default, (tuple, list)):
            params[f.name] = luigi.ListParameter(default=list(default))
        else:
            params[f.name] = luigi.Parameter(default=default)
    return params


def world_scans() -> list[str]:
    """Scan ids of the configured world, known before it is built (sorted)."""
    return sorted(write.scan_ids(BuildWorld().world_config()))


class BuildWorld(Stage):
    """Generate the embedded world's houses, paths and instructions in the real file formats."""

    stage = "world"
    code = (generate, house, instructions, write)
    locals().update(_world_params())

    def world_config(self) -> "generate.WorldConfig":
        kw = {}
        for f in dataclasses.fields(generate.WorldConfig):
            v = getattr(self, f.name)
            kw[f.name] = tuple(v) if isinstance(v, (list, tuple)) else v
        return generate.WorldConfig(**kw)

    def build(self, out):
        write.write_world(self.world_config(), out.dir,
                          progress=lambda done, total: self.progress(done, total, "houses"))


class RenderViewsScan(Stage):
    """One shard of RenderViews: all viewpoints of one scan."""

    stage = "render"
    shard_key = "scan"
    code = (render, camera, house)
    scan = luigi.Parameter()
    width = luigi.IntParameter(default=render.DEFAULT_WIDTH)
    height = luigi.IntParameter(default=render.DEFAULT_HEIGHT)

    def requires(self):
        return {"world": BuildWorld()}

    def build(self, out):
        h = write.load_house(self.input_dirs()["world"], self.scan)
        manifest = render.render_house(h, out.path("views.h5"), self.width, self.height,
                                       progress=lambda d, t: self.progress(d, t, f"{self.scan} viewpoints"))
        out.write_parquet("views.manifest.parquet", manifest)


class RenderViews(ShardedStage):
    """36-view RGB-D + instance renders of every viewpoint of the embedded world."""

    stage = "render"
    code = (render, camera, house)
    width = luigi.IntParameter(default=render.DEFAULT_WIDTH, description="view width in pixels (4:3 like Matterport)")
    height = luigi.IntParameter(default=render.DEFAULT_HEIGHT, description="view height in pixels")

    def upstream(self):
        if dataset().name != "synthetic":
            raise RuntimeError("RenderViews renders the embedded world; [dataset] name is "
                               f"{dataset().name!r}: real views are imported, not rendered")
        return {"world": BuildWorld()}

    def shards(self):
        return [RenderViewsScan(scan=s, width=self.width, height=self.height) for s in world_scans()]

    def merge(self, out, shards):
        root = dataset().dataset_dir()
        frames = []
        for t in shards:
            m = pd.read_parquet(t.path("views.manifest.parquet"))
            vps = sorted(m["viewpoint"].unique())
            frames.append(pd.DataFrame({"scan": t.scan, "viewpoint": vps,
                                        "h5": str(t.path("views.h5").relative_to(root)),
                                        "width": self.width, "height": self.height}))
        out.write_parquet("views.parquet", pd.concat(frames, ignore_index=True))

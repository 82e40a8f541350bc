"""The embedded world: BuildWorld (stage 0) and RenderViews (stage 2, sharded per scan).

BuildWorld writes, under ``artifacts/synthetic/world/``, exactly what a user of the real
data has, in the same layout as a real download — ``connectivity/<scan>_connectivity.json``,
``R2R/R2R_<split>.json``, ``FGR2R/FGR2R_<split>.json`` — plus what no real dataset has: ``houses/<scan>.json`` (the scene)
and ``ground_truth/{objects,rooms,viewpoint_rooms}.parquet`` (used only to *measure*
perception stages, never as model input; viewpoint room labels play the role of the
Matterport region labels on real data).

RenderViews writes 36 RGB-D + instance views per viewpoint, one shard per scan
(``render_shards/<scan>/views.h5`` + manifest) and a merged index
``render/views.parquet`` (scan, viewpoint, h5 path relative to ``artifacts/<dataset>/``).
``[RenderViews] source`` says where the views come from:

- ``direct`` (default, embedded world): ray-cast from the scene;
- ``skybox``: rendered from Matterport3D skyboxes (:mod:`pipeline.perception.skybox`) -- a
  user's download (``skybox_dir`` = the folder holding ``<scan>/matterport_skybox_images/``,
  ``[dataset] name = r2r`` or the embedded world), or, with ``skybox_dir`` empty on the
  embedded world, the skyboxes WriteSkyboxes writes in the same layout. Same ``views.h5``, so
  every downstream stage runs unchanged; on the embedded world the instance buffer (ground
  truth, measurement only) is still ray-cast, and ``render/skybox_quality.json`` compares the
  skybox views with the direct renders.

WriteSkyboxes (embedded world only, run only when something needs it) writes every
viewpoint's six cube faces (JPEG) and the depth strip (uint16 PNG range) under
``skybox_shards/<scan>/<scan>/matterport_skybox_images/`` with Matterport3D's file names, in
the frame of the connectivity pose (a level camera frame at a random heading, tilted by up to
2 degrees).
"""
import dataclasses
import json
from pathlib import Path

import luigi
import numpy as np
import pandas as pd

from pipeline.world import render
from dag.stage import ShardedStage, Stage, dataset


def _world_params():
    """One luigi parameter per WorldConfig field, so every tunable lives in [BuildWorld]."""
    from pipeline.world import generate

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
    from pipeline.world import write

    return sorted(write.scan_ids(BuildWorld().world_config()))


class BuildWorld(Stage):
    """Generate the embedded world's houses, paths and instructions in the real file formats."""

    stage = "world"
    locals().update(_world_params())

    def world_config(self) -> "generate.WorldConfig":
        from pipeline.world import generate

        kw = {}
        for f in dataclasses.fields(generate.WorldConfig):
            v = getattr(self, f.name)
            kw[f.name] = tuple(v) if isinstance(v, (list, tuple)) else v
        return generate.WorldConfig(**kw)

    def build(self, out):
        from pipeline.world import write

        write.write_world(self.world_config(), out.dir,
                          progress=lambda done, total: self.progress(done, total, "houses"))


class WriteSkyboxesScan(Stage):
    """One shard of WriteSkyboxes: the skyboxes of one scan."""

    stage = "skybox"
    shard_key = "scan"
    scan = luigi.Parameter()
    face_size = luigi.IntParameter(default=256)
    depth_size = luigi.IntParameter(default=256)
    quality = luigi.IntParameter(default=95)
    supersample = luigi.IntParameter(default=1)

    def requires(self):
        return {"world": BuildWorld()}

    def build(self, out):
        from pipeline.dataset import connectivity
        from pipeline.perception import skybox
        from pipeline.world import write

        world = self.input_dirs()["world"]
        h = write.load_house(world, self.scan)
        poses = skybox.load_poses(connectivity.connectivity_file(world / "connectivity", self.scan))
        files = write.write_skyboxes(h, poses, out.dir, self.face_size, self.depth_size, self.quality,
                                     self.supersample,
                                     progress=lambda d, t: self.progress(d, t, f"{self.scan} skyboxes"))
        out.write_json("skyboxes.json", {"scan": self.scan, "viewpoints": len(h.viewpoints), "files": len(files),
                                         "face_size": self.face_size, "depth_size": self.depth_size})


class WriteSkyboxes(ShardedStage):
    """The embedded world's panoramas as Matterport3D skyboxes (six JPEG faces + MatterSim's uint16 depth strip per viewpoint)."""

    stage = "skybox"
    face_size = luigi.IntParameter(default=256, description="RGB face size in pixels (Matterport: 1024; "
                                   "256 for 160x120 views: about 36 dB PSNR against the direct renders)")
    depth_size = luigi.IntParameter(default=256, description="depth face size (MatterSim: 512)")
    quality = luigi.IntParameter(default=95, description="JPEG quality of the faces")
    supersample = luigi.IntParameter(default=1, description="rays per face pixel along each axis (anti-aliasing)")

    def upstream(self):
        if dataset().name != "synthetic":
            raise RuntimeError("WriteSkyboxes renders the embedded world; real skyboxes are read from "
                               "[RenderViews] skybox_dir")
        return {"world": BuildWorld()}

    def shards(self):
        return [skybox_shard(s) for s in world_scans()]

    def merge(self, out, shards):
        rows = [(t.scan, str(t.stage_dir().relative_to(dataset().dataset_dir()))) for t in shards]
        out.write_parquet("skyboxes.parquet", pd.DataFrame(rows, columns=["scan", "skybox_dir"]))


def skybox_shard(scan: str) -> WriteSkyboxesScan:
    w = WriteSkyboxes()
    return WriteSkyboxesScan(scan=scan, face_size=w.face_size, depth_size=w.depth_size, quality=w.quality,
                             supersample=w.supersample)


# RenderViewsScan parameters a shard takes from [RenderViews] when not given, so a shard built
# with only scan, width and height (as downstream stages build it) follows the configured source.
_FROM_RENDER_VIEWS = ("source", "skybox_dir", "skybox_rgb", "require_depth", "missing", "device", "threads")
_SKYBOX_ONLY = ("skybox_dir", "skybox_rgb", "require_depth", "missing", "device")


def _direct_params(d: dict) -> dict:
    """Fingerprint parameters of a direct render: the skybox settings do not change it."""
    return {k: v for k, v in d.items() if k not in _SKYBOX_ONLY} if d.get("source") == "direct" else d


class RenderViewsScan(Stage):
    """One shard of RenderViews: all viewpoints of one scan."""

    stage = "render"
    shard_key = "scan"
    scan = luigi.Parameter()
    width = luigi.IntParameter(default=render.DEFAULT_WIDTH)
    height = luigi.IntParameter(default=render.DEFAULT_HEIGHT)
    source = luigi.ChoiceParameter(choices=["direct", "skybox"], default="direct")
    skybox_dir = luigi.Parameter(default="")
    skybox_rgb = luigi.ChoiceParameter(choices=["auto", "faces", "small"], default="auto")
    require_depth = luigi.BoolParameter(default=True, parsing=luigi.BoolParameter.EXPLICIT_PARSING)
    missing = luigi.ChoiceParameter(choices=["error", "skip"], default="error")
    device = luigi.Parameter(default="cpu")
    threads = luigi.IntParameter(default=1, significant=False)

    @classmethod
    def get_param_values(cls, params, args, kwargs):
        if any(n not in kwargs for n in _FROM_RENDER_VIEWS):
            rv = RenderViews()
            kwargs = {**{n: getattr(rv, n) for n in _FROM_RENDER_VIEWS}, **kwargs}
        return super().get_param_values(params, args, kwargs)

    def params_dict(self) -> dict:
        return _direct_params(super().params_dict())

    def _own_skyboxes(self) -> bool:
        return self.source == "skybox" and dataset().name == "synthetic" and not self.skybox_dir

    def requires(self):
        if dataset().name != "synthetic":
            return {}
        req = {"world": BuildWorld()}
        if self._own_skyboxes():
            req["skybox"] = skybox_shard(self.scan)
        return req

    def external_inputs(self):
        from pipeline.perception import skybox

        if self.source != "skybox" or not self.skybox_dir:
            return []
        ins = [skybox.scan_skybox_dir(self.skybox_dir, self.scan)]
        if dataset().name != "synthetic":
            ins.append(self._connectivity_file())
        return ins

    def _connectivity_file(self) -> Path:
        from pipeline.dataset import connectivity

        base = self.input_dirs()["world"] if dataset().name == "synthetic" else Path(dataset().data_dir)
        return connectivity.connectivity_file(base / "connectivity", self.scan)

    def build(self, out):
        from pipeline.world import write

        if self.source == "direct":
            if dataset().name != "synthetic":
                raise RuntimeError("[RenderViews] source = direct ray-casts the embedded world; on real data set "
                                   "source = skybox and skybox_dir = <your Matterport3D scans folder>")
            h = write.load_house(self.input_dirs()["world"], self.scan)
            manifest = render.render_house(h, out.path("views.h5"), self.width, self.height,
                                           progress=lambda d, t: self.progress(d, t, f"{self.scan} viewpoints"))
            out.write_parquet("views.manifest.parquet", manifest)
            return
        self._build_from_skyboxes(out)

    def _build_from_skyboxes(self, out):
        from pipeline.perception import skybox
        from pipeline.world import write

        import torch  # noqa: PLC0415

        torch.set_num_threads(max(1, self.threads))
        sky_dir = self.input_dirs()["skybox"] if self._own_skyboxes() else Path(self.skybox_dir)
        if not self._own_skyboxes() and not sky_dir.is_dir():
            raise FileNotFoundError(f"[RenderViews] skybox_dir = {self.skybox_dir!r}: no such folder (it should hold "
                                    f"<scan>/{skybox.SKYBOX_SUBDIR}/ of a Matterport3D download)")
        poses = skybox.load_poses(self._connectivity_file())
        instance = vattrs = None
        quality = []
        if dataset().name == "synthetic":
            # ground truth for measurement only: the instance buffer, and the direct render
            # the skybox views are compared with
            h = write.load_house(self.input_dirs()["world"], self.scan)
            hr = render.HouseRenderer(h)
            vattrs = {v.viewpoint: {"room_id": int(v.room_id)} for v in h.viewpoints}
            direct = {}

            def instance(pano):
                direct[pano] = hr.render_viewpoint(pano, self.width, self.height)
                return direct[pano]["instance"]

        def progress(d, t):
            self.progress(d, t, f"{self.scan} viewpoints")

        manifest, stats = skybox.render_scan(
            sky_dir, self.scan, poses, out.path("views.h5"), self.width, self.height, device=self.device,
            rgb=self.skybox_rgb, require_depth=self.require_depth, missing=self.missing, instance=instance,
            viewpoint_attrs=vattrs, threads=self.threads, progress=progress)
        if instance is not None:
            for pano, ref in direct.items():
                got = render.read_views(out.path("views.h5"), pano)
                quality.append({"viewpoint": pano, **skybox.compare_views(got, ref)})
            out.write_parquet("skybox_quality.parquet", pd.DataFrame(quality))
        out.write_parquet("views.manifest.parquet", manifest)
        out.write_json("stats.json", stats)


class RenderViews(ShardedStage):
    """36-view RGB-D + instance renders of every viewpoint: ray-cast from the embedded world, or rendered from Matterport3D skyboxes."""

    stage = "render"
    width = luigi.IntParameter(default=render.DEFAULT_WIDTH, description="view width in pixels (4:3 like Matterport)")
    height = luigi.IntParameter(default=render.DEFAULT_HEIGHT, description="view height in pixels")
    source = luigi.ChoiceParameter(choices=["direct", "skybox"], default="direct",
                                   description="direct = ray-cast the embedded world; skybox = render from "
                                               "Matterport3D skyboxes (skybox_dir, or the embedded world's own)")
    skybox_dir = luigi.Parameter(default="", description="folder with <scan>/matterport_skybox_images/ (a "
                                 "Matterport3D download's scans folder); empty = the embedded world's WriteSkyboxes")
    skybox_rgb = luigi.ChoiceParameter(choices=["auto", "faces", "small"], default="auto",
                                       description="RGB files: the six _sami faces, MatterSim's _skybox_small strip, "
                                                   "or auto (faces when present)")
    require_depth = luigi.BoolParameter(default=True, parsing=luigi.BoolParameter.EXPLICIT_PARSING,
                                        description="a viewpoint without <pano>_skybox_depth_small.png is an error "
                                                    "(false: its depth is 0 = no reading)")
    missing = luigi.ChoiceParameter(choices=["error", "skip"], default="error",
                                    description="a viewpoint without skybox files: error, or skip (left out, counted)")
    device = luigi.Parameter(default="cpu", description="skybox source: cpu (numba) or cuda (torch grid_sample)")
    threads = luigi.IntParameter(default=1, significant=False, description="skybox source: CPU threads per shard")

    def params_dict(self) -> dict:
        return _direct_params(super().params_dict())

    def upstream(self):
        if dataset().name != "synthetic":
            if self.source != "skybox" or not self.skybox_dir:
                raise RuntimeError("RenderViews on real data renders Matterport3D skyboxes: set [RenderViews] "
                                   "source = skybox and skybox_dir = <your Matterport3D scans folder> "
                                   f"([dataset] name is {dataset().name!r})")
            return {}
        return {"world": BuildWorld()}

    def scans(self) -> list[str]:
        from pipeline.dataset import connectivity

        if dataset().name == "synthetic":
            return world_scans()
        return connectivity.list_scans(Path(dataset().data_dir) / "connectivity")

    def shards(self):
        return [RenderViewsScan(scan=s, width=self.width, height=self.height, source=self.source,
                                skybox_dir=self.skybox_dir, skybox_rgb=self.skybox_rgb,
                                require_depth=self.require_depth, missing=self.missing, device=self.device,
                                threads=self.threads) for s in self.scans()]

    def merge(self, out, shards):
        root = dataset().dataset_dir()
        frames, quality, skipped = [], [], 0
        for t in shards:
            m = pd.read_parquet(t.path("views.manifest.parquet"))
            vps = sorted(m["viewpoint"].unique())
            frames.append(pd.DataFrame({"scan": t.scan, "viewpoint": vps,
                                        "h5": str(t.path("views.h5").relative_to(root)),
                                        "width": self.width, "height": self.height}))
            if self.source == "skybox":
                skipped += len(json.loads(t.path("stats.json").read_text())["skipped"])
                if t.path("skybox_quality.parquet").exists():
                    quality.append(pd.read_parquet(t.path("skybox_quality.parquet")).assign(scan=t.scan))
        out.write_parquet("views.parquet", pd.concat(frames, ignore_index=True))
        if self.source == "skybox":
            summary = {"source": "skybox", "skipped_viewpoints": skipped}
            if quality:
                q = pd.concat(quality, ignore_index=True)
                summary.update({"viewpoints": len(q), "psnr_mean": float(q["psnr"].mean()),
                                "psnr_min": float(q["psnr"].min()),
                                "depth_rel_median": float(np.median(q["depth_rel_median"])),
                                "reference": "direct ray-cast renders of the same views"})
            out.write_json("skybox_quality.json", summary)

"""Stage 15 — Report: ``report/report.md`` + self-contained ``report/report.html``.

Tables laid out like the paper's (Table 1 R2R / embedded, Table 2 R4R, ablation, referral)
with this run's numbers beside the published ones (labelled), learning curves, detection and
lifting quality, alignment, path-mixing statistics and example trajectories as maps.
"""
from __future__ import annotations

import json

import luigi
import numpy as np
import pandas as pd

from dag.stage import Stage, dataset
from tasks.evaluation import DEFAULT_MODELS, Ablation, ExportAugmentation, Score


def _json(p):
    return json.loads(p.read_text()) if p.exists() else None


class Report(Stage):
    stage = "report"
    models = luigi.ListParameter(default=DEFAULT_MODELS)
    include_ablation = luigi.BoolParameter(default=False, description="also train and score the 7 ablation rows "
                                                                      "(5 extra trainings)")
    n_examples = luigi.IntParameter(default=4)
    seed = luigi.IntParameter(default=0)

    def requires(self):
        from tasks.derived_paths import DeriveR4R, MixPaths
        from tasks.dataset import ImportDataset
        from tasks.language import AlignSubInstructions
        from tasks.perception import ViewFeatures
        from tasks.generate import Generate

        reqs = {"score": Score(models=self.models), "import": ImportDataset(), "align": AlignSubInstructions(),
                "mix": MixPaths(), "r4r": DeriveR4R(), "features": ViewFeatures(),
                "gen": {m: Generate(variant=m) for m in self.models},
                "train": {m: Generate(variant=m).model_task() for m in self.models},
                "augment": ExportAugmentation()}
        if self.floor_models():
            from tasks.floors import Floors

            reqs["floors"] = Floors()
        if self.include_ablation:
            reqs["ablation"] = Ablation()
        if dataset().name == "synthetic":
            from tasks.perception import LiftBoxes, PrecomputeBoxes
            from tasks.world import BuildWorld

            reqs.update(boxes=PrecomputeBoxes(), lift=LiftBoxes(), world=BuildWorld())
        return reqs

    def floor_models(self) -> list[str]:
        """The non-learnt floor rows Score adds (its ``floors``), labelled apart in every table."""
        return list(Score(models=self.models).floors)

    def build(self, out):
        from pipeline import report
        from pipeline.report import results as results_doc

        d = self.input_dirs()
        root = dataset().dataset_dir()
        rel = lambda p: str(p.relative_to(root))  # noqa: E731
        reasons, sources = {}, {}
        logs, arl_logs = {}, {}
        for m in self.models:
            t = d[f"train.{m}"]
            if m.startswith("arl_"):
                p = t / "arl_log.parquet"
                if p.exists():
                    arl_logs[m] = pd.read_parquet(p)
                    sources[f"arl_logs.{m}"] = rel(p)
            else:
                logs[m] = pd.read_parquet(t / "train_log.parquet")
                sources[f"train_logs.{m}"] = rel(t / "train_log.parquet")
        sources["examples"] = f"`{rel(d['import'] / 'paths.parquet')}` and each model's `generations.parquet`"
        picked = []  # how each checkpoint was selected (train summaries)
        for m in self.models:
            summ = _json(d[f"train.{m}"] / "summary.json") or {}
            if summ.get("best_metric"):
                picked.append(f"{m}: {summ['best_metric']} (iteration {summ.get('best_iteration')})")
        selection = ("checkpoints selected by " + "; ".join(picked)) if picked else ""
        feats = _json(d["features"] / "coverage.json") or {}
        synthetic = dataset().name == "synthetic"
        if synthetic:
            det_q = _json(d["boxes"] / "quality.json")
            detection = {**det_q, "per_class": pd.read_parquet(d["boxes"] / "per_class.parquet")}
            lifting = _json(d["lift"] / "quality.json")
            rooms = pd.read_parquet(d["world"] / "ground_truth" / "rooms.parquet")
            boxes = f"detector backend '{det_q['backend']}'"
            description = (f"Embedded procedural world (seeded). View features: '{feats.get('backend')}' backend "
                           f"(+ R2R angle features). Objects: {boxes} over all 36 views, lifted to 3-D with open3d "
                           "from the rendered depth. Semantic triples: shipped household knowledge + geometry, GloVe "
                           "6B 50d. The published rows used ResNet-152 ImageNet features and a Visual Genome "
                           "Faster R-CNN on Matterport3D imagery, which this run does not have")
        else:
            detection = lifting = rooms = None
            reasons.update(detection="no Matterport3D imagery here: the R2R objects are REVERIE's annotated "
                                     "boxes, there is no detector to evaluate",
                           lifting="REVERIE gives the objects' 3-D centres: nothing is lifted from depth")
            description = (f"Real R2R ({dataset().data_dir}). View features: '{feats.get('backend')}' backend "
                           "(no imagery: R2R angle features + what the view's REVERIE objects are). Objects: "
                           "REVERIE's boxes and 3-D centres of every viewpoint (objects within about 2 m); "
                           "triples from their geometry and ConceptNet; rooms inferred from the objects. "
                           "The published rows used ResNet-152 features and a VG detector on the imagery")
        align = _json(d["align"] / "alignment.json") or {}
        ev = align.get("evaluation", {})
        alignment = ev.get("val_seen") or (next(iter(ev.values())) if ev else None)
        mix = pd.read_parquet(d["mix"] / "stats.parquet")
        path_mixing = {r.metric: {"ours": r.ours, "paper": r.paper} for r in mix.itertuples()}
        inputs = report.ReportInputs(
            dataset=dataset().name, description=description, selection=selection,
            scores=d["score"] / "scores.parquet", referral=d["score"] / "referral.parquet",
            train_logs=logs, arl_logs=arl_logs or None, detection=detection, lifting=lifting,
            path_mixing=path_mixing, r4r_counts=_json(d["r4r"] / "counts.json"), alignment=alignment,
            augmentation=_json(d["augment"] / "summary.json"),
            ablation=(d["ablation"] / "ablation.parquet") if "ablation" in d else None,
            bootstrap=(d["score"] / "bootstrap.parquet") if (d["score"] / "bootstrap.parquet").exists() else None,
            examples=self._examples(d), viewpoints=d["import"] / "viewpoints.parquet",
            edges=d["import"] / "edges.parquet", rooms=rooms,
            model_labels={m: f"{m} — floor (not learnt)" for m in self.floor_models()},
            sources={"path_mixing": rel(d["mix"] / "stats.parquet"), "alignment": rel(d["align"] / "alignment.json"),
                     "r4r_counts": rel(d["r4r"] / "counts.json"), "augmentation": rel(d["augment"] / "summary.json"),
                     **({"rooms": rel(d["world"] / "ground_truth" / "rooms.parquet")} if synthetic else {}),
                     **({"detection": rel(d["boxes"] / "quality.json"), "lifting": rel(d["lift"] / "quality.json")}
                        if synthetic else {}), **sources},
            reasons={**reasons, **({} if "ablation" in d else {
                "ablation": "not run by default on CPU (5 extra trainings): set [Report] include_ablation = true "
                            "or run `luigi --module tasks Ablation`"})})
        self.progress(1, 2, "writing report")
        report.build_report(inputs, out.dir)
        # the results document (docs/RESULTS.md is this file of a default run; see pipeline/report/results.py)
        out.path("results.md").write_text(results_doc.results_markdown(root))

    def _examples(self, d) -> list[dict]:
        paths = pd.read_parquet(d["import"] / "paths.parquet")
        ins = pd.read_parquet(d["import"] / "instructions.parquet")
        split = "val_unseen" if (paths.split == "val_unseen").any() else paths.split.iloc[0]
        p = paths[paths.split == split]
        pick = p.sample(min(self.n_examples, len(p)), random_state=self.seed)
        gens = {m: pd.read_parquet(d[f"gen.{m}"] / "generations.parquet") for m in self.models}
        if "floors" in d:
            g = pd.read_parquet(d["floors"] / "generations.parquet")
            gens.update({m: g[g.model == m] for m in self.floor_models()})
        out = []
        objects = None
        if "world" in d:
            objects = pd.read_parquet(d["world"] / "ground_truth" / "objects.parquet")
        for r in pick.itertuples():
            ex = {"scan": r.scan, "path_id": r.path_id, "path": list(r.path), "split": split,
                  "human": ins[ins.path_id == r.path_id].text.tolist(),
                  "generated": {m: g[(g.split == split) & (g.path_id == r.path_id)].text.iloc[0]
                                for m, g in gens.items() if ((g.split == split) & (g.path_id == r.path_id)).any()}}
            if objects is not None:
                o = objects[objects.scan == r.scan]
                # landmarks: objects within 1.5 m of the path's viewpoints (ground truth, for the picture)
                vps = pd.read_parquet(d["import"] / "viewpoints.parquet")
                pv = vps[(vps.scan == r.scan) & vps.viewpoint.isin(list(r.path))]
                dist = np.hypot(o.cx.to_numpy()[:, None] - pv.x.to_numpy()[None], o.cy.to_numpy()[:, None]
                                - pv.y.to_numpy()[None]).min(1)
                near = o[(dist < 1.5) & (o.ez > 0.3)]
                ex["landmarks"] = pd.DataFrame({"x": near.cx, "y": near.cy, "label": near.class_name})
            out.append(ex)
        return out

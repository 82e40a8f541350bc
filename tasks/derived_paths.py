"""Stages 9-10 — MixPaths (the paper's path mixing) and DeriveR4R (R4R from R2R).

MixPaths writes ``mix/paths.parquet``, ``mix/instructions.parquet`` (canonical schema +
provenance: source path / instruction ids and spans per unit), ``mix/R2R_pm.json`` (R2R format,
with FGR2R fields, for instruction followers) and ``mix/stats.parquet`` (ours vs the paper's).
DeriveR4R writes ``r4r/paths.parquet`` and ``r4r/instructions.parquet`` with splits named
``r4r_<split>`` and the R4R provenance columns (first/second path ids, connecting path).
"""
import luigi
import pandas as pd

from pipeline.language import path_mixing
from dag.stage import Stage
from tasks.dataset import ImportDataset


class MixPaths(Stage):
    stage = "mix"

    # 500 on the embedded world's 1,080 train instructions: at the CPU budget (1,200 iterations)
    # 3,000 pairs (74 % of the samples) left the human data 4.6 epochs and cost SAS 2 BLEU-4 /
    # 2 CIDEr on val_seen (measured, docs/DECISIONS.md "Share of path-mixing items"); the real-data profile keeps 3,000.
    n_pairs = luigi.IntParameter(default=500, description="pairs to generate (paper: 162k from FGR2R train)")
    seed = luigi.IntParameter(default=0)
    source_split = luigi.Parameter(default="train")
    min_length = luigi.FloatParameter(default=5.0)
    max_length = luigi.FloatParameter(default=20.0)
    max_step = luigi.FloatParameter(default=3.0, description="max metres between consecutive inner nodes")
    max_turn_deg = luigi.FloatParameter(default=150.0, description="sharpest turn allowed at a unit junction")
    id_offset = luigi.IntParameter(default=1_000_000, description="mixed path ids start here (distinct from R2R ids)")
    text_join = luigi.ChoiceParameter(choices=list(path_mixing.TEXT_JOINS), default="r2r",
                                      description="micro-instructions -> text: r2r (commas, final period) or space")

    def requires(self):
        from tasks.language import AlignSubInstructions

        return {"import": ImportDataset(), "align": AlignSubInstructions()}

    def build(self, out):
        d = self.input_dirs()
        vps = pd.read_parquet(d["import"] / "viewpoints.parquet")
        edges = pd.read_parquet(d["import"] / "edges.parquet")
        paths = pd.read_parquet(d["import"] / "paths.parquet")
        ins = pd.read_parquet(d["align"] / "instructions.parquet")
        paths, ins = paths[paths.split == self.source_split], ins[ins.split == self.source_split]
        P, I, stats = path_mixing.mix_paths(
            paths, ins, vps, edges, self.n_pairs, self.seed, split="pm", id_offset=self.id_offset,
            min_length=self.min_length, max_length=self.max_length, max_step=self.max_step,
            max_turn_deg=self.max_turn_deg, progress=self.progress_fraction, text_join=self.text_join)
        out.write_parquet("paths.parquet", P, schema=path_mixing.ARROW_SCHEMAS.get("paths"))
        out.write_parquet("instructions.parquet", I, schema=path_mixing.ARROW_SCHEMAS.get("instructions"))
        path_mixing.write_r2r_json(P, I, out.path("R2R_pm.json"))
        table = path_mixing.stats_table(stats["summary"])
        out.write_parquet("stats.parquet", table)
        out.write_json("generation.json", {k: v for k, v in stats.items() if k != "summary"})


class DeriveR4R(Stage):
    stage = "r4r"

    splits = luigi.ListParameter(default=["val_seen", "val_unseen"],
                                 description="R2R splits to derive R4R from (train is large: 233k instructions)")
    distance_threshold = luigi.FloatParameter(default=3.0, description="max shortest-path metres from A's end to B's start")
    max_paths = luigi.IntParameter(
        default=200, description="R4R paths kept per split, a seeded uniform sample (0 = all, as published R4R "
                                 "numbers; every profile samples 200)")
    seed = luigi.IntParameter(default=0, description="seed of the max_paths sample")

    def requires(self):
        return {"import": ImportDataset()}

    def build(self, out):
        from pipeline.dataset import graph
        from pipeline.dataset import r4r

        d = self.input_dirs()["import"]
        paths = pd.read_parquet(d / "paths.parquet")
        ins = pd.read_parquet(d / "instructions.parquet")
        g = graph.Graphs(pd.read_parquet(d / "edges.parquet"), pd.read_parquet(d / "viewpoints.parquet"))
        P, I, counts = [], [], {}
        for n, split in enumerate(self.splits):
            p, i = r4r.derive_r4r(paths, ins, g, split, distance_threshold=self.distance_threshold)
            full = r4r.r4r_summary(p, i)
            p, i = r4r.sample_paths(p, i, self.max_paths, seed=self.seed + n)
            p, i = p.assign(split=f"r4r_{split}"), i.assign(split=f"r4r_{split}")
            P.append(p)
            I.append(i)
            counts[f"r4r_{split}"] = {**r4r.r4r_summary(p, i), "max_paths": int(self.max_paths),
                                      "all_paths": full["total_paths"], "all_instructions": full["total_instructions"]}
            self.progress(n + 1, len(self.splits), "splits")
        out.write_parquet("paths.parquet", pd.concat(P, ignore_index=True), schema=r4r.ARROW_SCHEMAS.get("paths"))
        out.write_parquet("instructions.parquet", pd.concat(I, ignore_index=True),
                          schema=r4r.ARROW_SCHEMAS.get("instructions"))
        out.write_json("counts.json", counts)

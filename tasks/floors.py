"""Floors — two non-learnt speakers every scores table shows beside the trained ones.

Writes ``floors/generations.parquet`` (the Generate schema: model, split, path_id, instr_id,
decoding, text; models ``floor_constant`` and ``floor_retrieval``) for every evaluation split
Generate decodes (val_seen / val_unseen / test when present, and the R4R splits),
``floors/retrieval.parquet`` (which train path and instruction each path retrieved, edit
distance, distance difference) and ``floors/summary.json`` (the constant instruction and how
it was chosen, counts). The rules are documented in :mod:`pipeline.evaluation.floors`.
"""
from __future__ import annotations

import time

import luigi
import pandas as pd

from dag.stage import Stage
from tasks.speaker import evaluation_splits


class Floors(Stage):
    """Non-learnt floor speakers (constant medoid instruction; turn-pattern retrieval) for every evaluation split."""

    stage = "floors"
    train_split = luigi.Parameter(default="train", description="split the floors draw their instructions from")
    sample_size = luigi.IntParameter(default=1000, description="train instructions the constant candidate is "
                                                               "compared with (seeded sample)")
    seed = luigi.IntParameter(default=0)

    def requires(self):
        from tasks.derived_paths import DeriveR4R
        from tasks.dataset import ImportDataset

        return {"import": ImportDataset(), "r4r": DeriveR4R()}

    def build(self, out):
        from pipeline.evaluation import floors

        d = self.input_dirs()
        cols_p = ["split", "path_id", "scan", "path", "heading", "distance"]
        cols_i = ["split", "instr_id", "path_id", "text"]
        imp_paths = pd.read_parquet(d["import"] / "paths.parquet")
        r4r_paths = pd.read_parquet(d["r4r"] / "paths.parquet")
        paths = pd.concat([imp_paths[cols_p], r4r_paths[cols_p]], ignore_index=True)
        ins = pd.concat([pd.read_parquet(d["import"] / "instructions.parquet")[cols_i],
                         pd.read_parquet(d["r4r"] / "instructions.parquet")[cols_i]], ignore_index=True)
        splits = evaluation_splits(imp_paths) + sorted(s for s in r4r_paths.split.unique() if s.startswith("r4r_"))
        t0 = time.perf_counter()
        res = floors.floor_generations(paths, ins, pd.read_parquet(d["import"] / "edges.parquet"), splits,
                                       self.train_split, self.sample_size, self.seed)
        seconds = time.perf_counter() - t0
        gen, hit = res["generations"], res["retrieval"]
        out.write_parquet("generations.parquet", gen)
        out.write_parquet("retrieval.parquet", hit)
        out.write_json("summary.json", {
            "constant": {**res["constant"], "rule": "highest mean (unigram-type F1 + bigram-type F1) / 2 of R2R "
                                                    "tokens to a seeded sample of other train instructions"},
            "retrieval": {"rule": "min edit distance of turn symbols, then |distance difference|, then train path id",
                          "edit_distance_mean": {s: float(g.edit_distance.mean()) for s, g in hit.groupby("split")},
                          "exact_pattern_share": {s: float((g.edit_distance == 0).mean()) for s, g in hit.groupby("split")}},
            "counts": {f"{m}/{s}": int(n) for (m, s), n in gen.groupby(["model", "split"]).size().items()},
            "splits": splits, "seconds": seconds})

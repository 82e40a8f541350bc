"""Stage 1 — ImportDataset: R2R/FGR2R/connectivity (or the embedded world, which writes the
same formats) -> the canonical tables.

Outputs (``artifacts/<dataset>/import/``): ``viewpoints.parquet``, ``edges.parquet``,
``paths.parquet``, ``instructions.parquet`` with the columns of DESIGN.md.
"""
from pathlib import Path

import luigi

from dag.stage import Stage, dataset

SPLITS = {"synthetic": ["train", "val_seen", "val_unseen", "test"],
          "r2r": ["train", "val_seen", "val_unseen"]}


class ImportDataset(Stage):
    stage = "import"

    splits = luigi.ListParameter(default=[], description="splits to import; empty = all splits of the dataset")
    check_hops = luigi.BoolParameter(default=True, parsing=luigi.BoolParameter.EXPLICIT_PARSING,
                                     description="require consecutive path viewpoints to share an edge (true|false)")

    def requires(self):
        if dataset().name == "synthetic":
            from tasks.world import BuildWorld

            return {"world": BuildWorld()}
        return {}

    def source_dir(self) -> Path:
        return self.input_dirs()["world"] if dataset().name == "synthetic" else Path(dataset().data_dir)

    def split_list(self) -> list[str]:
        return list(self.splits) or SPLITS[dataset().name]

    def external_inputs(self):
        if dataset().name == "synthetic":
            return []
        d = Path(dataset().data_dir)
        return [d / sub for sub in ("R2R", "FGR2R", "connectivity", "rooms")]

    def build(self, out):
        from pipeline.dataset import importer as dataset_io

        src = self.source_dir()
        rooms = src / "ground_truth" / "viewpoint_rooms.parquet" if dataset().name == "synthetic" else None
        tables = dataset_io.import_dataset(
            src, self.split_list(), rooms=rooms, check_hops=self.check_hops,
            progress=self.progress_fraction)
        for name, df in tables.items():
            out.write_parquet(f"{name}.parquet", df, schema=dataset_io.ARROW_SCHEMAS.get(name))

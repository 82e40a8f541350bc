"""`All`: the whole DAG. Each issue that adds a stage adds it here."""
import luigi

from tasks.base import dataset


class All(luigi.WrapperTask):
    """Every stage that exists, for the configured [dataset]."""

    def requires(self):
        from tasks.import_dataset import ImportDataset

        reqs = [ImportDataset()]
        if dataset().name == "synthetic":
            from tasks.world import RenderViews

            reqs.append(RenderViews())
        return reqs

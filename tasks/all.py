"""`All`: the whole DAG. Each issue that adds a stage adds it here."""
import luigi

from tasks.base import dataset


class All(luigi.WrapperTask):
    """Every stage that exists, for the configured [dataset]."""

    def requires(self):
        from tasks.derive import DeriveR4R, MixPaths
        from tasks.import_dataset import ImportDataset
        from tasks.language import ParseActions
        from tasks.perception import ViewFeatures

        reqs = [ImportDataset(), ViewFeatures(), ParseActions(), MixPaths(), DeriveR4R()]
        if dataset().name == "synthetic":
            from tasks.world import RenderViews

            reqs.append(RenderViews())
        return reqs

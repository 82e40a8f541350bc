"""`All`: the whole DAG. Each issue that adds a stage adds it here."""
import luigi


class All(luigi.WrapperTask):
    """Every stage that exists, for the configured [dataset]."""

    def requires(self):
        from tasks.import_dataset import ImportDataset

        return [ImportDataset()]

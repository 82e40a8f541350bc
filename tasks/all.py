"""`All`: the whole DAG. Each issue that adds a stage adds it here."""
import luigi



class All(luigi.WrapperTask):
    """Every stage that exists, for the configured [dataset]."""

    def requires(self):
        from tasks.report import Report

        # Report requires every other stage (import, perception, language, training, ARL,
        # generation, scoring, augmentation export)
        return [Report()]

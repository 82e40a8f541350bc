"""Three tiny stages (A -> B -> C) used by the framework tests.

The tests copy this file into a temp dir and edit it to check that a code change reruns exactly
the changed stage and its downstream.
"""
import luigi
import pandas as pd

from dag.stage import Stage


class A(Stage):
    stage = "a"
    n = luigi.IntParameter(default=3)

    def build(self, out):
        out.write_parquet("a.parquet", pd.DataFrame({"x": range(self.n)}))


class B(Stage):
    stage = "b"
    factor = luigi.IntParameter(default=2)

    def requires(self):
        return {"a": A()}

    def build(self, out):
        df = pd.read_parquet(self.input_dirs()["a"] / "a.parquet")
        out.write_parquet("b.parquet", df.assign(y=df.x * self.factor))


class C(Stage):
    stage = "c"
    fail = luigi.BoolParameter(default=False)

    def requires(self):
        return {"b": B()}

    def build(self, out):
        df = pd.read_parquet(self.input_dirs()["b"] / "b.parquet")
        out.write_parquet("c.parquet", df.assign(z=df.y + 1))
        if self.fail:
            raise RuntimeError("C was asked to fail after writing")


class ToyAll(luigi.WrapperTask):
    def requires(self):
        return C()

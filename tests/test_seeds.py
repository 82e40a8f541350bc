"""Scores over seeds: mean, spread and the 95 % t-interval of the mean."""
import numpy as np
import pandas as pd
import pytest

from pipeline.evaluation.seeds import aggregate, t975


def test_mean_and_t_interval_over_seeds():
    per = pd.DataFrame({"model": ["sas"] * 3 + ["floor_constant"], "split": "val_unseen", "metric": "BLEU-4",
                        "seed": pd.array([0, 1, 2, pd.NA], dtype="Int64"), "value": [0.30, 0.33, 0.36, 0.2],
                        "n": 80, "note": ""})
    out = aggregate(per).set_index("model")
    v = np.array([0.30, 0.33, 0.36])
    half = 4.303 * v.std(ddof=1) / np.sqrt(3)
    assert out.loc["sas", "value"] == pytest.approx(v.mean())
    assert out.loc["sas", "std"] == pytest.approx(v.std(ddof=1))
    assert (out.loc["sas", "ci_low"], out.loc["sas", "ci_high"]) == pytest.approx((v.mean() - half, v.mean() + half))
    assert out.loc["sas", "n_seeds"] == 3 and out.loc["sas", "seeds"] == "0,1,2"
    # a floor is not trained: one value, no interval
    assert out.loc["floor_constant", "value"] == 0.2 and out.loc["floor_constant", "n_seeds"] == 1
    assert np.isnan(out.loc["floor_constant", "ci_low"]) and out.loc["floor_constant", "seeds"] == ""
    assert list(out.index) == ["sas", "floor_constant"]  # first-appearance order


def test_t_quantiles():
    assert t975(1) == 12.706 and t975(2) == 4.303 and t975(100) == 1.96 and np.isnan(t975(0))

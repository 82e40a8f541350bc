"""``python -m dag.verify A --compare B``: two trees compared by content, run measurements aside."""
import json

import pandas as pd

from dag import verify


def _tree(root, value, seconds):
    sd = root / "synthetic" / "score"
    sd.mkdir(parents=True)
    pd.DataFrame({"metric": ["BLEU-4"], "value": [value]}).to_parquet(sd / "scores.parquet")
    marker = {"run_id": f"run-{seconds}", "build_seconds": seconds,
              "outputs": [{"path": "scores.parquet", "bytes": (sd / "scores.parquet").stat().st_size}]}
    (sd / "_stage.json").write_text(json.dumps(marker))
    pd.DataFrame({"path": ["score/scores.parquet"]}).to_parquet(root / "synthetic" / "manifest.parquet")
    return root / "synthetic"


def test_compare_equal_trees_and_a_changed_value(tmp_path, capsys):
    a = _tree(tmp_path / "a", 0.361, 10.0)
    b = _tree(tmp_path / "b", 0.361, 99.0)   # other wall time, run id: same result
    c = _tree(tmp_path / "c", 0.362, 10.0)
    assert verify.main([str(a), "--compare", str(b)]) == 0
    assert "2 artifacts by content: 0 differ" in capsys.readouterr().out
    assert verify.main([str(a), "--compare", str(c)]) == 1
    out = capsys.readouterr().out
    assert "content differs: score/scores.parquet" in out and "1 differ" in out
    assert verify.main([str(a), "--compare"]) == 2

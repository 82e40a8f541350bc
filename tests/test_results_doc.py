"""docs/RESULTS*.md and the README headline blocks come from a tree's artifacts, one per dataset."""
from pathlib import Path

import pandas as pd
import pytest

from pipeline.report import results


def _tree(root: Path, dataset: str, bleu: float) -> Path:
    d = root / "artifacts" / dataset
    (d / "score").mkdir(parents=True)
    rows = [{"split": "val_unseen", "model": m, "metric": k, "value": v, "n_seeds": 3,
             "ci_low": v - 0.01, "ci_high": v + 0.01}
            for m, v in (("speaker_follower", bleu), ("sas", bleu + 0.02)) for k in results.MAIN]
    pd.DataFrame(rows).to_parquet(d / "score" / "scores.parquet")
    return d


def _repo(tmp_path: Path, datasets) -> Path:
    repo = tmp_path / "repo"
    (repo / "docs").mkdir(parents=True)
    blocks = ["\n".join(results.headline_markers(ds)) for ds in datasets]
    (repo / "README.md").write_text("# x\n\n" + "\n\ntext\n\n".join(blocks) + "\n")
    return repo


def test_each_dataset_writes_its_own_block_and_document(tmp_path):
    repo = _repo(tmp_path, ["synthetic", "r2r"])
    results.write_docs(_tree(tmp_path, "r2r", 0.20), repo)
    text = (repo / "README.md").read_text()
    b, e = results.headline_markers("r2r")
    block = text[text.index(b):text.index(e)]
    assert "r2r val_unseen" in block and "| sas | 3 | 22.0 ± 1.0" in block
    sb, se = results.headline_markers("synthetic")
    assert text[text.index(sb) + len(sb):text.index(se)].strip() == ""   # the other block is untouched
    assert (repo / "docs" / "RESULTS_r2r.md").exists() and not (repo / "docs" / "RESULTS.md").exists()
    results.write_docs(_tree(tmp_path / "b", "synthetic", 0.30), repo)
    text = (repo / "README.md").read_text()
    assert "| sas | 3 | 32.0 ± 1.0" in text and "| sas | 3 | 22.0 ± 1.0" in text
    assert (repo / "docs" / "RESULTS.md").read_text().startswith("# Results")


def test_a_readme_without_the_dataset_block_is_refused_and_left_alone(tmp_path):
    repo = _repo(tmp_path, ["synthetic"])
    before = (repo / "README.md").read_text()
    with pytest.raises(SystemExit, match="no headline markers for r2r"):
        results.write_docs(_tree(tmp_path, "r2r", 0.2), repo)
    assert (repo / "README.md").read_text() == before
    assert not (repo / "docs" / "RESULTS_r2r.md").exists()

"""The real `tasks` DAG through the `luigi` command line: the embedded world, the R2R import,
rerun semantics on real stages, and (slow) the whole embedded DAG on a tiny world."""
import json

import pandas as pd
import pytest

from pipeline_env import REPO, TINY_WORLD, luigi_cmd, write_cfg


def _run_id(root, stage):
    return json.loads((root / "artifacts" / "synthetic" / stage / "_stage.json").read_text())["run_id"]


def test_embedded_world_import_and_rerun_semantics(tmp_path):
    write_cfg(tmp_path, TINY_WORLD)
    luigi_cmd(tmp_path, "ImportDataset")
    ds = tmp_path / "artifacts" / "synthetic"
    man = pd.read_parquet(ds / "manifest.parquet")
    assert {"world", "import"} <= set(man.stage)
    for p in man.path[man.path.str.endswith(".parquet")]:
        pd.read_parquet(ds / p)  # every table in the manifest opens with pandas
    paths = pd.read_parquet(ds / "import" / "paths.parquet")
    assert set(paths.split) == {"train", "val_seen", "val_unseen", "test"}
    world, imp = _run_id(tmp_path, "world"), _run_id(tmp_path, "import")
    # a parameter of ImportDataset changes: it reruns, BuildWorld (upstream) does not
    luigi_cmd(tmp_path, "ImportDataset", "--ImportDataset-check-hops", "false")
    assert _run_id(tmp_path, "world") == world and _run_id(tmp_path, "import") != imp
    # a parameter of BuildWorld changes: both rerun
    imp = _run_id(tmp_path, "import")
    luigi_cmd(tmp_path, "ImportDataset", "--BuildWorld-seed", "1")
    assert _run_id(tmp_path, "world") != world and _run_id(tmp_path, "import") != imp


def test_r2r_profile_imports_the_real_data(tmp_path):
    # exactly as a user runs it: from the repository root with configs/r2r.cfg (data_dir
    # ../shared/data); a second profile only moves the artifact root into tmp
    (tmp_path / "root.cfg").write_text(f"[dataset]\nroot = {tmp_path / 'artifacts'}\n")
    luigi_cmd(tmp_path, "ImportDataset", cwd=REPO, profile=f"configs/r2r.cfg:{tmp_path / 'root.cfg'}")
    d = tmp_path / "artifacts" / "r2r" / "import"
    paths = pd.read_parquet(d / "paths.parquet")
    ins = pd.read_parquet(d / "instructions.parquet")
    assert paths.groupby("split").size().to_dict() == {"train": 4675, "val_seen": 340, "val_unseen": 783}
    assert ins.groupby("split").size().to_dict() == {"train": 14039, "val_seen": 1021, "val_unseen": 2349}


def test_failing_stage_exits_nonzero_and_names_the_input(tmp_path):
    bad = tmp_path / "data"
    (bad / "connectivity").mkdir(parents=True)
    (bad / "R2R").mkdir()
    (bad / "R2R" / "R2R_train.json").write_text("[{not json")
    write_cfg(tmp_path)
    cfg = tmp_path / "bad.cfg"
    cfg.write_text(f"[dataset]\nname = r2r\ndata_dir = {bad}\n[ImportDataset]\nsplits = [\"train\"]\n")
    p = luigi_cmd(tmp_path, "ImportDataset", profile=str(cfg), check=False)
    assert p.returncode == 30, p.stdout + p.stderr  # [retcode] task_failed
    assert not (tmp_path / "artifacts" / "r2r" / "import").exists()


TINY_BUDGET = TINY_WORLD + """
[TrainDetector]
iterations = 4
max_views = 40
[TrainSpeaker]
iterations = 8
val_every = 4
ckpt_every = 4
[TrainARL]
iterations = 6
reward_pretrain = 10
reward_pretrain_min = 5
alternate_every = 3
val_every = 3
[MixPaths]
n_pairs = 40
[ExportAugmentation]
n_paths = 10
[Score]
seeds = [0, 1]
bootstrap = 50
bootstrap_meteor = 5
"""


@pytest.mark.slow
def test_whole_embedded_dag_on_a_tiny_world(tmp_path):
    write_cfg(tmp_path, TINY_BUDGET)
    luigi_cmd(tmp_path, "All", timeout=1800)
    ds = tmp_path / "artifacts" / "synthetic"
    man = pd.read_parquet(ds / "manifest.parquet")
    for p in man.path[man.path.str.endswith(".parquet")]:
        pd.read_parquet(ds / p)
    assert (ds / "report" / "report.html").stat().st_size > 10_000
    scores = pd.read_parquet(ds / "score" / "scores.parquet")
    assert {"sas", "speaker_follower", "arl_cnn", "arl_gru"} <= set(scores.model)  # the default models
    learnt = scores[scores.model.isin(["sas", "speaker_follower"]) & (scores.metric == "BLEU-4")]
    assert (learnt.n_seeds == 2).all() and (learnt.seeds == "0,1").all()
    per_seed = pd.read_parquet(ds / "score" / "scores_per_seed.parquet")
    assert set(per_seed[per_seed.model == "sas"].seed) == {0, 1}
    assert (ds / "report" / "results.md").read_text().startswith("# Results")
    # a no-op rerun runs nothing
    again = luigi_cmd(tmp_path, "All")
    assert "ran successfully" not in again.stdout + again.stderr
    # a second run from scratch, in another root, gives the same scores (same machine and threads:
    # torch on CPU is bit-reproducible there; see docs/DESIGN.md, determinism)
    other = tmp_path / "again"
    other.mkdir()
    write_cfg(other, TINY_BUDGET)
    luigi_cmd(other, "All", timeout=1800)
    b = pd.read_parquet(other / "artifacts" / "synthetic" / "score" / "scores_per_seed.parquet")
    a = per_seed
    pd.testing.assert_frame_equal(a.reset_index(drop=True), b.reset_index(drop=True))

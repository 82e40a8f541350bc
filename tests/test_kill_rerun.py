"""Kill and rerun: SIGKILL the DAG inside cheap stages, rerun it, compare with an uninterrupted
run (the small version of ``bench/bench_kill.py``, which does this inside every stage kind,
training included, for many trials); and the debris a kill can leave in the moments the
harness cannot aim at reliably (after a directory swap, after a commit, during a manifest
write), each left by hand and gone after the next run.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pyarrow.compute as pc
import pyarrow.parquet as pq

from pipeline_env import REPO, TINY_WORLD

sys.path.insert(0, str(REPO / "bench"))

import bench_kill  # noqa: E402

from dag import verify  # noqa: E402


def test_kills_in_world_render_shards_and_commits_then_rerun_equals_an_uninterrupted_run(tmp_path):
    target = "RenderViews"  # world, one render shard per scan (rendering, HDF5), the HDF5 merge
    ref = bench_kill.reference(tmp_path, target, TINY_WORLD, source="checkout")
    assert any(bench_kill.kind_of(s) == "render shard (rendering, HDF5)" for s in ref["stages"])
    aims = [("world generation", 1),
            ("render shard (rendering, HDF5)", 2),  # two workers: the other shard dies mid-build too
            ("just after a commit", 1),
            ("manifest update", 2)]
    r = bench_kill.trial(0, tmp_path, target, TINY_WORLD, ref, kills=len(aims), seed=0, aims=aims)
    assert r["failures"] == [], r["failures"]
    # the kills came (the last ones may find the run finished), at least one inside a build
    # (where the others landed depends on the machine's load: the bench reports it)
    assert len(r["kills"]) >= 2, r["kills"]
    inside = {"world generation", "render shard (rendering, HDF5)", "shard merge (HDF5)", "tables"}
    assert any(inside & set(k["running"]) for k in r["kills"]), r["kills"]


# ----------------------------------------------------------------------------- debris by hand

TOY = '''
import os

import luigi
import pandas as pd

from dag.stage import Stage, dataset


class A(Stage):
    stage = "a"

    def build(self, out):
        out.write_parquet("a.parquet", pd.DataFrame({"x": range(3)}))


class W(Stage):
    """A stage with a scratch dir (as training stages have), named like theirs."""
    stage = "w"

    def requires(self):
        return {"a": A()}

    def work_dir(self):
        return dataset().dataset_dir() / ".work" / f"w-{self.fingerprint()[:16]}"

    def build(self, out):
        self.work_dir().mkdir(parents=True, exist_ok=True)
        (self.work_dir() / "last.pt").write_bytes(b"checkpoint")
        out.write_parquet("w.parquet", pd.DataFrame({"y": range(4)}))


class Everything(luigi.WrapperTask):
    def requires(self):
        return W()
'''


def _toy(tmp: Path) -> Path:
    (tmp / "kill_toy.py").write_text(TOY)
    (tmp / "luigi.cfg").write_text(f"[dataset]\nroot = {tmp / 'artifacts'}\n")
    return tmp / "artifacts" / "synthetic"


def _run(tmp: Path, task: str = "Everything") -> str:
    env = {"PYTHONPATH": f"{tmp}{os.pathsep}{REPO}", "PATH": "/usr/bin:/bin", "LUIGI_CONFIG_PATH": str(tmp / "luigi.cfg")}
    p = subprocess.run([sys.executable, "-m", "luigi", "--module", "kill_toy", task, "--local-scheduler", "--no-lock"],
                       cwd=tmp, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    return p.stdout + p.stderr


def _dead_pid() -> int:
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


def test_debris_of_a_kill_after_the_swap_or_the_commit_goes_with_the_next_run(tmp_path):
    ds = _toy(tmp_path)
    _run(tmp_path)
    fp = json.loads((ds / "w" / "_stage.json").read_text())["fingerprint"]
    dead = _dead_pid()
    # killed after the swap renamed the new dir in, before it removed the previous artifact
    old = ds / f".tmp-old-a-{dead}-0123abcd"
    (old / "sub").mkdir(parents=True)
    (old / "sub" / "a.parquet").write_bytes(b"previous")
    # a build dir of a killed process, and one of a live process (this one), which stays
    (ds / f".tmp-w-{dead}-89abcdef").mkdir()
    live = ds / f".tmp-w-{os.getpid()}-fedcba98"
    live.mkdir()
    # killed after W committed, before its scratch dir was removed; and a scratch dir of another
    # fingerprint (a training killed before a code change), which this W can never resume
    for name in (f"w-{fp[:16]}", "w-0000000000000000"):
        (ds / ".work" / name).mkdir(parents=True)
        (ds / ".work" / name / "last.pt").write_bytes(b"checkpoint")
    (ds / ".work" / "wx-0000000000000000").mkdir()  # another stage's: not W's to remove
    out = _run(tmp_path)
    assert "ran successfully" not in out  # nothing was rebuilt
    assert not old.exists() and not (ds / f".tmp-w-{dead}-89abcdef").exists()
    assert live.exists()
    assert sorted(p.name for p in (ds / ".work").iterdir()) == ["wx-0000000000000000"]


def test_a_build_removes_the_scratch_dirs_of_its_stage_and_no_others(tmp_path):
    ds = _toy(tmp_path)
    (ds / ".work" / "w-0000000000000000").mkdir(parents=True)
    (ds / ".work" / "wx-1111111111111111").mkdir(parents=True)
    _run(tmp_path)
    assert sorted(p.name for p in (ds / ".work").iterdir()) == ["wx-1111111111111111"]


def test_a_kill_during_the_manifest_write_is_repaired_by_a_run_of_a_wrapper_target(tmp_path):
    ds = _toy(tmp_path)
    _run(tmp_path)
    committed = set(pq.read_table(ds / "manifest.parquet").column("path").to_pylist())
    # W committed, then the kill came while its manifest update wrote the temporary file:
    # the manifest on disk is the one written after A (older than W's marker)
    t = pq.read_table(ds / "manifest.parquet")
    pq.write_table(t.filter(pc.invert(pc.starts_with(t.column("path"), "w/"))), ds / "manifest.parquet")
    os.utime(ds / "manifest.parquet", ns=(0, 0))
    (ds / ".manifest.parquet.0123456789ab.tmp").write_bytes(b"PAR1")
    (ds / "manifest.parquet.part").write_bytes(b"PAR1")
    # the rerun asks for a wrapper task: luigi sees the wrapper complete and checks no stage by
    # event, so the repair is the stages' completeness check's to do
    out = _run(tmp_path, "Everything")
    assert "ran successfully" not in out
    assert set(pq.read_table(ds / "manifest.parquet").column("path").to_pylist()) == committed
    assert verify.debris(ds) == [] and verify.problems(ds) == []


# ----------------------------------------------------------------------------- training killed at its end
# A kill between saving a training's final last.pt and writing what is drawn from its log (the
# speaker's learning curve; ARL's log table and plot) left those from the checkpoint before,
# and the resumed run, which has no iteration left to do, copied them into the artifact.

import pytest  # noqa: E402


class Killed(Exception):
    pass


@pytest.fixture(scope="module")
def resume_data():
    import torch

    from model.data import SpeakerDataset
    from test_arl import _tables

    torch.set_num_threads(1)
    paths, instr, edges, viewpoints, provider, vocab = _tables(2)
    val_paths = paths["path_id"].unique()[:4]
    mk = lambda i, name: SpeakerDataset(paths, i, edges, viewpoints, provider, vocab, max_len=40, name=name)  # noqa: E731
    return {"train": mk(instr[~instr["path_id"].isin(val_paths)], "train"),
            "val": mk(instr[instr["path_id"].isin(val_paths)], "val_seen")}


def test_speaker_killed_after_its_last_checkpoint_redraws_the_curve_on_resume(resume_data, tmp_path, monkeypatch):
    from model import train as mt
    from model.config import TrainConfig
    from test_arl import MODEL

    cfg = TrainConfig(iterations=6, batch_size=4, val_every=3, ckpt_every=3, val_max_paths=4, val_max_instructions=8,
                      uls_len=6, decode_max_len=12, progress_bar=False, log_every=1)
    d = resume_data
    mt.train_speaker(cfg, MODEL, d["train"], d["val"], tmp_path / "full")
    real = mt.plot_learning_curve

    def plot(log, path, title=""):
        if int(log["iteration"].max()) == cfg.iterations:
            raise Killed()  # last.pt at the final iteration is on disk, the curve is the one of iteration 3
        real(log, path, title)

    monkeypatch.setattr(mt, "plot_learning_curve", plot)
    with pytest.raises(Killed):
        mt.train_speaker(cfg, MODEL, d["train"], d["val"], tmp_path / "killed")
    monkeypatch.undo()
    assert mt.load_checkpoint(tmp_path / "killed" / "last.pt")["iteration"] == cfg.iterations
    res = mt.train_speaker(cfg, MODEL, d["train"], d["val"], tmp_path / "killed")
    assert res.resumed_from == cfg.iterations
    assert (tmp_path / "killed" / "learning_curve.png").read_bytes() == (tmp_path / "full" / "learning_curve.png").read_bytes()


def test_arl_killed_after_its_last_checkpoint_rewrites_log_and_plot_on_resume(resume_data, tmp_path, monkeypatch):
    import pandas as pd

    from model import arl as ma
    from model.config import TrainConfig
    from model.train import train_speaker
    from test_arl import MODEL, acfg

    d = resume_data
    spk = train_speaker(TrainConfig(iterations=2, batch_size=4, val_every=10, ckpt_every=10, uls_len=6,
                                    decode_max_len=12, progress_bar=False), MODEL, d["train"], None,
                        tmp_path / "tf").last_checkpoint
    cfg = acfg(iterations=3, alternate_every=3, ckpt_every=2, val_every=3)
    full = ma.train_arl(cfg, spk, d["train"], d["val"], tmp_path / "full")
    real = ma.atomic_parquet

    def write_log(df, path):
        if int(df["iteration"].max()) == len(full["log"]) - 1:
            raise Killed()  # last.pt of the final iteration is on disk, the log is the one of iteration 2
        return real(df, path)

    monkeypatch.setattr(ma, "atomic_parquet", write_log)
    with pytest.raises(Killed):
        ma.train_arl(cfg, spk, d["train"], d["val"], tmp_path / "killed")
    monkeypatch.undo()
    res = ma.train_arl(cfg, spk, d["train"], d["val"], tmp_path / "killed")
    assert res["resumed_from"] == len(full["log"]) - 1
    got, want = (pd.read_parquet(r["log_path"]).drop(columns="sec_per_it") for r in (res, full))
    pd.testing.assert_frame_equal(got, want)

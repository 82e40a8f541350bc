"""The DAG framework: fingerprints, rerun semantics, atomicity, metadata, manifest.

Each scenario runs the real `luigi` command line in a subprocess (local scheduler) over a
temp copy of `toy_stages.py`, the way a user runs the pipeline.
"""
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq
import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture()
def toy(tmp_path):
    shutil.copy(REPO / "tests" / "toy_stages.py", tmp_path / "toy_stages.py")
    (tmp_path / "luigi.cfg").write_text(
        "[core]\nautoload_range=false\n[retcode]\nalready_running=10\nmissing_data=20\n"
        "not_run=25\ntask_failed=30\nscheduling_error=35\nunhandled_exception=40\n"
        f"[dataset]\nroot={tmp_path / 'artifacts'}\n"
    )
    return tmp_path


def luigi_run(cwd: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": f"{cwd}{os.pathsep}{REPO}"}
    env.pop("LUIGI_CONFIG_PATH", None)
    p = subprocess.run([sys.executable, "-m", "luigi", "--module", "toy_stages", *args, "--local-scheduler"],
                       cwd=cwd, env=env, capture_output=True, text=True, timeout=120)
    if check:
        assert p.returncode == 0, p.stdout + p.stderr
    return p


def run_ids(root: Path) -> dict[str, str]:
    ids = {}
    for s in "abc":
        m = root / "artifacts" / "synthetic" / s / "_stage.json"
        ids[s] = json.loads(m.read_text())["run_id"] if m.exists() else None
    return ids


def changed(before: dict, after: dict) -> set[str]:
    return {k for k in before if before[k] != after[k]}


def test_build_writes_metadata_and_manifest(toy):
    luigi_run(toy, "ToyAll")
    ds = toy / "artifacts" / "synthetic"
    c = pq.read_table(ds / "c" / "c.parquet")
    meta = json.loads(c.schema.metadata[b"pipeline"])
    assert meta["task"] == "C" and meta["params"] == {"fail": False}
    assert set(meta["input_fingerprints"]) == {"b"} and len(meta["code_fingerprint"]) == 64
    assert list(pd.read_parquet(ds / "c" / "c.parquet").z) == [1, 3, 5]
    man = pd.read_parquet(ds / "manifest.parquet")
    assert set(man.stage) == {"a", "b", "c"}
    assert man.set_index("path").loc["c/c.parquet", "rows"] == 3
    for p in man.path:  # every artifact in the manifest opens with pandas
        if p.endswith(".parquet"):
            pd.read_parquet(ds / p)


def test_noop_rerun_is_fast_and_runs_nothing(toy):
    luigi_run(toy, "ToyAll")
    before = run_ids(toy)
    t0 = time.time()
    luigi_run(toy, "ToyAll")
    assert changed(before, run_ids(toy)) == set()
    assert time.time() - t0 < 20  # generous: interpreter start-up; the check itself is milliseconds


def test_parameter_change_reruns_stage_and_downstream_only(toy):
    luigi_run(toy, "ToyAll")
    before = run_ids(toy)
    luigi_run(toy, "ToyAll", "--B-factor", "5")
    assert changed(before, run_ids(toy)) == {"b", "c"}
    assert list(pd.read_parquet(toy / "artifacts/synthetic/c/c.parquet").z) == [1, 6, 11]


def test_code_change_reruns_stage_and_downstream_only(toy):
    luigi_run(toy, "ToyAll")
    before = run_ids(toy)
    src = (toy / "toy_stages.py").read_text()
    # edit B's code: B and its downstream C rerun, A (same module, upstream) does not
    (toy / "toy_stages.py").write_text(src.replace("df.assign(y=df.x * self.factor)", "df.assign(y=df.x * self.factor * 1)"))
    luigi_run(toy, "ToyAll")
    assert changed(before, run_ids(toy)) == {"b", "c"}
    # edit C's code: only C
    mid = run_ids(toy)
    src = (toy / "toy_stages.py").read_text()
    (toy / "toy_stages.py").write_text(src.replace("df.assign(z=df.y + 1)", "df.assign(z=df.y + 2)"))
    luigi_run(toy, "ToyAll")
    assert changed(mid, run_ids(toy)) == {"c"}
    # a module-level change (an import, a helper) counts for every stage of the module
    mid = run_ids(toy)
    (toy / "toy_stages.py").write_text("import os  # noqa\n" + (toy / "toy_stages.py").read_text())
    luigi_run(toy, "ToyAll")
    assert changed(mid, run_ids(toy)) == {"a", "b", "c"}


def test_code_change_in_library_module_reruns_only_its_users(toy):
    (toy / "toylib.py").write_text("def bump(v):\n    return v + 1\n")
    src = (toy / "toy_stages.py").read_text()
    src = src.replace("import pandas as pd\n", "import pandas as pd\nimport toylib\n")
    src = src.replace('    stage = "c"\n', '    stage = "c"\n    code = (toylib,)\n')
    src = src.replace("df.assign(z=df.y + 1)", "df.assign(z=toylib.bump(df.y))")
    (toy / "toy_stages.py").write_text(src)
    luigi_run(toy, "ToyAll")
    before = run_ids(toy)
    (toy / "toylib.py").write_text("def bump(v):\n    return v + 10\n")
    luigi_run(toy, "ToyAll")
    assert changed(before, run_ids(toy)) == {"c"}
    assert list(pd.read_parquet(toy / "artifacts/synthetic/c/c.parquet").z) == [10, 12, 14]


def test_rerun_flag_forces_stage_and_downstream(toy):
    luigi_run(toy, "ToyAll")
    before = run_ids(toy)
    luigi_run(toy, "ToyAll", "--B-rerun")
    assert changed(before, run_ids(toy)) == {"b", "c"}
    # forcing a root task alone, then All: the downstream sees a new upstream run and reruns
    mid = run_ids(toy)
    luigi_run(toy, "A", "--rerun")
    assert changed(mid, run_ids(toy)) == {"a"}
    luigi_run(toy, "ToyAll")
    assert changed(mid, run_ids(toy)) == {"a", "b", "c"}


def test_failed_stage_exits_nonzero_and_leaves_nothing(toy):
    luigi_run(toy, "ToyAll")
    before = run_ids(toy)
    p = luigi_run(toy, "ToyAll", "--C-fail", check=False)
    assert p.returncode == 30, p.stdout + p.stderr  # [retcode] task_failed
    ds = toy / "artifacts" / "synthetic"
    # the previous complete C is untouched, no temp directory is left behind
    assert run_ids(toy) == before
    assert not list(ds.glob(".tmp-*"))


def test_killed_stage_leaves_no_complete_artifact(toy):
    """SIGKILL a stage mid-write: the stage is not complete and reruns cleanly."""
    src = (toy / "toy_stages.py").read_text()
    src = src.replace('        out.write_parquet("c.parquet", df.assign(z=df.y + 1))\n',
                      '        out.write_parquet("c.parquet", df.assign(z=df.y + 1))\n'
                      '        import os, signal, pathlib\n'
                      '        if pathlib.Path("KILL").exists():\n'
                      '            os.kill(os.getpid(), signal.SIGKILL)\n')
    (toy / "toy_stages.py").write_text(src)
    (toy / "KILL").write_text("")
    luigi_run(toy, "ToyAll", check=False)
    ds = toy / "artifacts" / "synthetic"
    assert (ds / "b" / "_stage.json").exists()
    assert not (ds / "c").exists()  # half-written output exists only in a .tmp- dir
    assert list(ds.glob(".tmp-c-*"))
    (toy / "KILL").unlink()
    luigi_run(toy, "ToyAll")
    assert (ds / "c" / "_stage.json").exists() and not list(ds.glob(".tmp-*"))


def test_speaker_variant_table_is_fingerprinted_per_entry(monkeypatch):
    """Adding a variant to VARIANTS must not retrain the others; editing one's entry must."""
    from luigi.task_register import Register

    from tasks import speaker
    from dag.stage import stage_source

    src = stage_source(speaker.TrainSpeaker)
    assert "sas_lm_only" not in src and "VARIANTS[self.variant]" in src  # the table is out, its use is in

    def fp(variant):
        Register.clear_instance_cache()
        return speaker.TrainSpeaker(variant=variant).fingerprint()

    before = fp("sas"), fp("speaker_follower")
    monkeypatch.setitem(speaker.VARIANTS, "sas", {**speaker.VARIANTS["sas"], "use_uls": False})
    after = fp("sas"), fp("speaker_follower")
    assert after[0] != before[0] and after[1] == before[1]
    Register.clear_instance_cache()


def test_variant_entry_wins_over_a_profile_setting_of_the_same_field():
    """[TrainSpeaker] use_room = true with variant sas_no_room: no rooms, and no TypeError
    for the field being given twice."""
    from luigi.task_register import Register

    from tasks import speaker
    Register.clear_instance_cache()
    tc, mc = speaker.TrainSpeaker(variant="sas_no_room", use_room=True, room_dropout=0.25).configs()
    assert mc.use_room is False and mc.room_dropout == 0.25
    tc, mc = speaker.TrainSpeaker(variant="sas_room_drop", room_dropout=0.1).configs()
    assert mc.room_dropout == 0.5
    Register.clear_instance_cache()


def test_variant_settings_set_one_variant_and_fingerprint_only_it():
    """[TrainSpeaker] variant_settings: a profile's field for one variant, over the section's
    value of the field, under the variant's own entry; the other variants keep their
    fingerprints, and a wrong variant, field or a contradiction of the entry is refused."""
    from luigi.task_register import Register

    from tasks import speaker

    def make(variant, **kw):
        Register.clear_instance_cache()
        return speaker.TrainSpeaker(variant=variant, word_dropout=0.25, **kw)

    vs = {"speaker_follower": {"word_dropout": 0.4, "feat_dropout": 0.2}}
    assert make("speaker_follower", variant_settings=vs).configs()[0].word_dropout == 0.4
    assert make("speaker_follower", variant_settings=vs).configs()[1].feat_dropout == 0.2
    assert make("sas", variant_settings=vs).configs()[0].word_dropout == 0.25
    assert make("sas", variant_settings=vs).fingerprint() == make("sas").fingerprint()
    assert make("speaker_follower", variant_settings=vs).fingerprint() != make("speaker_follower").fingerprint()
    for bad, says in (({"sf": {"word_dropout": 0.4}}, "not variants"),
                      ({"sas": {"word_drop": 0.4}}, "fields of neither"),
                      ({"sas_no_room": {"use_room": True}}, "contradict")):
        variant = next(iter(bad))
        with pytest.raises(ValueError, match=says):
            make(variant if variant in speaker.VARIANTS else "sas", variant_settings=bad).configs()
    Register.clear_instance_cache()


def test_val_splits_refuse_val_unseen_as_the_choosing_split():
    """[TrainSpeaker] / [TrainARL] val_splits: the first split chooses the checkpoint, so
    val_unseen (the reported split) first, an empty list or a repeat is refused, naming the
    section; a valid list is taken in order."""
    from luigi.task_register import Register

    from tasks.torch_params import checked_val_splits

    assert checked_val_splits("TrainSpeaker", ("val_seen",)) == ["val_seen"]
    assert checked_val_splits("TrainARL", ["val_seen", "val_unseen"]) == ["val_seen", "val_unseen"]
    for bad in (["val_unseen", "val_seen"], [], ["val_seen", "val_seen"]):
        with pytest.raises(ValueError, match=r"\[TrainARL\] val_splits"):
            checked_val_splits("TrainARL", bad)
    from tasks import speaker
    Register.clear_instance_cache()
    a, b = speaker.TrainSpeaker(variant="sas"), speaker.TrainSpeaker(variant="sas", val_splits=["val_seen"])
    assert a.fingerprint() != b.fingerprint()  # the train log's columns differ
    Register.clear_instance_cache()


def test_trainings_are_scheduled_longest_first():
    """Luigi runs SAS's trainings (the longest; seed 0 first, ARL waits on it), then ARL, then the
    baselines', so two workers do not end on one training alone."""
    from luigi.task_register import Register

    from tasks.arl import TrainARL
    from tasks.speaker import TrainSpeaker
    Register.clear_instance_cache()
    order = [TrainSpeaker(variant="sas", seed=0), TrainSpeaker(variant="sas", seed=1),
             TrainSpeaker(variant="sas", seed=2), TrainARL(reward="cnn"),
             TrainSpeaker(variant="speaker_follower", seed=0), TrainSpeaker(variant="speaker_follower", seed=2)]
    prios = [t.priority for t in order]
    assert prios == sorted(prios, reverse=True) and len(set(prios)) == len(prios)
    # the parsing that only Score reads runs before them, not beside the last training
    from tasks.language import ParseActions
    assert ParseActions().priority > prios[0]
    Register.clear_instance_cache()


def test_task_modules_import_each_other_without_a_cycle():
    """tasks/ modules form a DAG of imports, lazy ones included (a stage's module never needs one
    that needs it back)."""
    import ast

    root = Path(__file__).resolve().parents[1] / "tasks"
    mods = {p.stem for p in root.glob("*.py")} - {"__init__"}
    graph = {}
    for m in mods:
        deps = set()
        for n in ast.walk(ast.parse((root / f"{m}.py").read_text())):
            if isinstance(n, ast.ImportFrom) and n.module and n.module.startswith("tasks."):
                deps.add(n.module.split(".")[1])
            elif isinstance(n, ast.Import):
                deps.update(a.name.split(".")[1] for a in n.names if a.name.startswith("tasks."))
        graph[m] = (deps & mods) - {m}
    assert graph["generate"] >= {"speaker", "arl"}  # the parser sees lazy imports too
    done: set[str] = set()

    def visit(m: str, path: tuple[str, ...]) -> None:
        assert m not in path, f"import cycle: {' -> '.join(path[path.index(m):] + (m,))}"
        if m not in done:
            for d in sorted(graph[m]):
                visit(d, path + (m,))
            done.add(m)

    for m in sorted(graph):
        visit(m, ())

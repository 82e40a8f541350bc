"""Two processes, one artifact root: no stage is built twice (at once or one after the other),
no artifact is mixed or corrupted, and the tree equals a single run's.

Luigi's ``--local-scheduler`` knows nothing of another process, and ``--no-lock`` (or two
different command lines) lets two start together: the framework's per-stage lock
(``dag.stage.StageLock``) is what keeps them apart. The first test makes the overlap certain
with a toy stage that holds its build open until the second process is seen waiting; the slow
ones run the real DAG (two local schedulers; two workers of one ``luigid``).
"""
from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

from pipeline_env import REPO, TINY_WORLD, luigi_cmd, write_cfg

TOY = '''
import os
import time
from pathlib import Path

import luigi
import pandas as pd

from dag.stage import Stage


def _note(what):
    with open(os.environ["BUILD_LOG"], "a") as f:
        f.write(f"{os.getpid()} {what}\\n")


class Held(Stage):
    """Builds only once the test creates the release file."""
    stage = "held"

    def build(self, out):
        _note("held")
        while not Path(os.environ["RELEASE"]).exists():
            time.sleep(0.05)
        out.write_parquet("x.parquet", pd.DataFrame({"x": range(5)}))


class Down(Stage):
    stage = "down"

    def requires(self):
        return {"held": Held()}

    def build(self, out):
        _note("down")
        df = pd.read_parquet(self.input_dirs()["held"] / "x.parquet")
        out.write_parquet("y.parquet", df.assign(y=df.x * 2))
'''


def _toy_cmd(tmp: Path, log: Path) -> subprocess.Popen:
    env = {"PYTHONPATH": f"{tmp}:{REPO}", "PATH": "/usr/bin:/bin", "BUILD_LOG": str(tmp / "builds.txt"),
           "RELEASE": str(tmp / "release"), "LUIGI_CONFIG_PATH": str(tmp / "luigi.cfg")}
    return subprocess.Popen([sys.executable, "-m", "luigi", "--module", "two_toy", "Down", "--local-scheduler",
                             "--no-lock"], cwd=tmp, env=env, stdout=open(log, "w"), stderr=subprocess.STDOUT)


def _wait(cond, what: str, timeout: float = 120) -> None:
    end = time.time() + timeout
    while time.time() < end:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def test_second_process_waits_for_the_stage_lock_and_does_not_rebuild(tmp_path):
    (tmp_path / "two_toy.py").write_text(TOY)
    (tmp_path / "luigi.cfg").write_text(f"[dataset]\nroot = {tmp_path / 'artifacts'}\n")
    builds = tmp_path / "builds.txt"
    a = _toy_cmd(tmp_path, tmp_path / "a.log")
    try:
        _wait(lambda: builds.exists() and "held" in builds.read_text(), "the first process to start building")
        b = _toy_cmd(tmp_path, tmp_path / "b.log")
        try:
            # the second process schedules Held (incomplete: the first has not committed) and must wait
            _wait(lambda: "waiting for" in (tmp_path / "b.log").read_text() or b.poll() is not None
                  or f"{b.pid} held" in builds.read_text(), "the second process to wait for the lock")
            assert f"{b.pid} held" not in builds.read_text(), "both processes build Held at once"
            (tmp_path / "release").touch()
            assert b.wait(timeout=120) == 0, (tmp_path / "b.log").read_text()[-3000:]
        finally:
            b.kill()
        assert a.wait(timeout=120) == 0, (tmp_path / "a.log").read_text()[-3000:]
    finally:
        a.kill()
    blog = (tmp_path / "b.log").read_text()
    m = re.search(r"Held\(\): waiting for pid (\d+) on \S+ \(building Held__\w+ since [\d: -]+\) to finish \S+held",
                  blog)
    assert m and int(m.group(1)) == a.pid, blog[-3000:]  # says whom it waits for, and for what
    assert "Held(): committed by pid" in blog and "not rebuilding" in blog
    lines = Counter(builds.read_text().split("\n")[:-1])
    assert lines == {f"{a.pid} held": 1, f"{a.pid} down": 1} or lines == {f"{a.pid} held": 1, f"{b.pid} down": 1}, lines
    # the downstream stage was built on the committed run of Held (no rebuild replaced it)
    ds = tmp_path / "artifacts" / "synthetic"
    held, down = (json.loads((ds / s / "_stage.json").read_text()) for s in ("held", "down"))
    assert down["input_runs"] == {"held": held["run_id"]}
    assert not list(ds.glob(".tmp-*"))
    assert not (ds / ".lock-held").read_text()  # the holder record is cleared on release


# ----------------------------------------------------------------------------- the real DAG

TARGET = "RenderViews"  # world, import, one render shard per scan, the HDF5 merge


@pytest.fixture(scope="module")
def single_run(tmp_path_factory):
    from dag import verify

    tmp = tmp_path_factory.mktemp("single")
    write_cfg(tmp, TINY_WORLD)
    luigi_cmd(tmp, TARGET, "--no-lock")
    return verify.digest(tmp / "artifacts" / "synthetic")


def _luigi(tmp: Path, *args: str) -> subprocess.Popen:
    env = {"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}
    return subprocess.Popen([sys.executable, "-m", "luigi", "--module", "tasks", TARGET, "--no-lock", *args],
                            cwd=tmp, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _check_shared_tree(tmp: Path, logs: list[str], single: dict) -> None:
    from dag import verify

    ds = tmp / "artifacts" / "synthetic"
    built = Counter(Path(p).relative_to(ds).as_posix()
                    for log in logs for p in re.findall(r"finished in [\d.]+ s -> (\S+)", log))
    committed = {p.parent.relative_to(ds).as_posix() for p in verify.stage_markers(ds)}
    assert set(built) == committed and set(built.values()) == {1}, built  # every stage built once, in all
    assert verify.problems(ds) == []  # readable outputs, input run ids that exist, a true manifest
    assert verify.debris(ds) == []
    assert verify.compare(single, verify.digest(ds)) == []  # the artifacts of a single run


@pytest.mark.slow
def test_two_local_schedulers_on_one_root(tmp_path, single_run):
    write_cfg(tmp_path, TINY_WORLD)
    procs = [_luigi(tmp_path, "--local-scheduler") for _ in range(2)]
    logs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], "\n".join(x[-3000:] for x in logs)
    _check_shared_tree(tmp_path, logs, single_run)
    joined = "\n".join(logs)
    # started together, both scheduled the same incomplete stages: the lock decided who builds
    assert "waiting for pid" in joined or "not rebuilding" in joined, "the two runs did not overlap"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_hosts_through_one_luigid(tmp_path, single_run):
    write_cfg(tmp_path, TINY_WORLD)
    port = _free_port()
    (tmp_path / "luigid-logs").mkdir()
    luigid = subprocess.Popen(
        [str(Path(sys.executable).parent / "luigid"), "--address", "127.0.0.1", "--port", str(port),
         "--state-path", str(tmp_path / "luigid.state"), "--logdir", str(tmp_path / "luigid-logs")],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait(lambda: _connects(port), "luigid")
        procs = [_luigi(tmp_path, "--scheduler-host", "127.0.0.1", "--scheduler-port", str(port),
                        "--worker-keep-alive") for _ in range(2)]
        logs = [p.communicate(timeout=600)[0] for p in procs]
        # 10 / 25: the other worker ran what was left (see test_luigid_workers)
        assert all(p.returncode in (0, 10, 25) for p in procs), "\n".join(x[-3000:] for x in logs)
    finally:
        luigid.terminate()
        luigid.wait(timeout=10)
    _check_shared_tree(tmp_path, logs, single_run)


def _connects(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
        return True
    except OSError:
        return False

"""Sharded perception stage run by two worker processes against a real luigid on loopback."""
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd

from pipeline_env import REPO, TINY_WORLD, luigi_cmd, write_cfg


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_workers_against_luigid_compute_each_scan_once(tmp_path):
    write_cfg(tmp_path, TINY_WORLD)
    # build the world first so both workers start on the sharded stage at the same time
    luigi_cmd(tmp_path, "BuildWorld")
    port = _free_port()
    (tmp_path / "luigid-logs").mkdir()  # luigid does not create its log directory
    luigid = subprocess.Popen(
        [str(Path(sys.executable).parent / "luigid"), "--address", "127.0.0.1", "--port", str(port),
         "--state-path", str(tmp_path / "luigid.state"), "--logdir", str(tmp_path / "luigid-logs")],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(600):  # luigid start-up can take seconds on a loaded machine
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.1)
        env_args = ["RenderViews", "--scheduler-host", "127.0.0.1", "--scheduler-port", str(port), "--workers", "1",
                    "--no-lock",
                    # a worker whose remaining task (the merge) waits on a shard another worker runs must wait, not exit
                    "--worker-keep-alive"]  # two clients with the same command line: luigi's pid lock would refuse one
        cmd = [sys.executable, "-m", "luigi", "--module", "tasks", *env_args]
        env = {"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}
        procs = [subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True) for _ in range(2)]
        logs = [p.communicate(timeout=300)[0] for p in procs]
        # A client whose remaining tasks were taken by the *other* client reports them as "being run
        # by another worker" (retcode already_running = 10) or "not granted run permission"
        # (not_run = 25): that is sharing, not failure. Failure codes (30+) are not accepted, and
        # completeness is checked below from the artifacts themselves.
        assert all(p.returncode in (0, 10, 25) for p in procs), "\n".join(x[-3000:] for x in logs)
    finally:
        luigid.terminate()
        luigid.wait(timeout=10)
    scans = sorted(p.stem for p in (tmp_path / "artifacts/synthetic/world/houses").glob("*.json"))
    ran = [m for log in logs for m in re.findall(r"RenderViewsScan\(scan=(\w+)[^)]*\) finished", log)]
    assert sorted(ran) == scans  # every scan exactly once, across both workers
    merged = pd.read_parquet(tmp_path / "artifacts/synthetic/render/views.parquet")
    assert sorted(merged.scan.unique()) == scans
    vps = pd.read_parquet(tmp_path / "artifacts/synthetic/world/ground_truth/viewpoint_rooms.parquet")
    assert len(merged) == len(vps)
    # and the DAG is complete: a fresh local run has nothing to do
    again = luigi_cmd(tmp_path, "RenderViews")
    assert "complete ones were encountered" in again.stdout + again.stderr
    assert "ran successfully" not in again.stdout + again.stderr

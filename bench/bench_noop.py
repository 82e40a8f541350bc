"""Wall-clock cost of a no-op ``All`` on a complete tree: what a user pays to learn that nothing
needs rebuilding (import, fingerprints, completeness checks, luigi's scheduling).

    python bench/bench_noop.py                 # the tree of the default configuration
    python bench/bench_noop.py --config my.cfg --runs 5

Each run is a fresh ``python -m luigi --module tasks All --local-scheduler`` process, as a user
types it; the first run also fills the code-summary cache (``<root>/.cache``), so it is
reported apart. The tree must be complete: a run that builds anything is reported as an error.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def one_run(env: dict) -> tuple[float, str]:
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "luigi", "--module", "tasks", "All", "--local-scheduler"],
                       cwd=ROOT, env=env, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"All failed (exit {p.returncode}):\n{p.stderr[-3000:]}")
    return dt, p.stderr


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", help="LUIGI_CONFIG_PATH profile(s) on top of luigi.cfg")
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    env = dict(os.environ)
    if args.config:
        env["LUIGI_CONFIG_PATH"] = args.config
    times = []
    for i in range(args.runs + 1):
        dt, log = one_run(env)
        if "running   " in log:
            raise SystemExit("the tree is not complete: this run built stages (run All to completion first)")
        times.append(dt)
        print(f"run {i}: {dt:.2f} s" + ("  (fills the code-summary cache if empty)" if i == 0 else ""), flush=True)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import tasks"], cwd=ROOT, check=True)
    imp = time.perf_counter() - t0
    print(f"no-op All: median {statistics.median(times[1:]):.2f} s over {args.runs} runs "
          f"(min {min(times[1:]):.2f}, max {max(times[1:]):.2f}); `python -c 'import tasks'` {imp:.2f} s")


if __name__ == "__main__":
    main()

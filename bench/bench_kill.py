"""Kill-and-rerun: SIGKILL the DAG at seeded moments inside every kind of stage, rerun it to
completion, and compare the tree with an uninterrupted run.

Usage::

    .venv/bin/python bench/bench_kill.py --trials 10            # what a shared 2-core VM allows
    .venv/bin/python bench/bench_kill.py --trials 100           # the full figure, on an idle machine

Each trial builds ``--target`` (default TrainSpeaker: world, rendering, detector training,
box / lift / feature shards and their HDF5 merges, language tables, speaker training) on the
tiny embedded world of the slow DAG test, in a fresh artifact root. Up to ``--kills`` runs of
the trial are killed (``os.killpg(SIGKILL)``: the luigi process and its forked workers), each
at a moment aimed at one stage kind (a stage's ``.tmp-*`` build directory appearing, a training
checkpoint written, the manifest lock held, two shard builds at once under ``--workers 2``, a
stage's marker committed (its scratch-dir removal and manifest update pending), or a uniform
time), the aims taken in turn in a seeded order across trials; half the runs use ``--workers 2``.
What was running is read from the tree at the kill: the ``.tmp-*`` directories present, the
manifest lock held. After every kill no ``_stage.json`` may list missing or unreadable outputs.
A last run completes the target; then the trial fails unless

* every artifact equals the reference run's by content (Parquet data without its metadata,
  HDF5 datasets, checkpoint tensors, JSON values; run measurements excluded, see
  ``dag.verify.VOLATILE``), and the same artifacts exist;
* ``dag.verify.problems`` is empty (markers, outputs, input run ids, manifest) and
  ``dag.verify.debris`` is empty (no ``.tmp-*``, no temporary files, no ``.work`` left);
* a speaker training killed after a checkpoint resumed from that checkpoint's iteration.

Prints one line per trial, then trials, kills per stage kind and failures.
"""
from __future__ import annotations

import argparse
import fcntl
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from dag import verify  # noqa: E402
from dag.stage import pid_alive  # noqa: E402

# The runs use a copy of the source taken when the bench starts (``--work``/src): the checkout
# may change while it runs, and a changed stage module changes fingerprints between the
# reference and a trial.
SRC = REPO

POLL_S = 0.005
RUN_TIMEOUT_S = 1800


def snapshot_source(dest: Path) -> str:
    """Copy the tracked and untracked-but-not-ignored files of the checkout to ``dest``;
    returns a hash of their contents."""
    import hashlib

    files = subprocess.run(["git", "-C", str(REPO), "ls-files", "-co", "--exclude-standard"], check=True,
                           capture_output=True, text=True).stdout.split("\n")
    h = hashlib.sha256()
    tmp = dest.with_name(dest.name + ".new")
    shutil.rmtree(tmp, ignore_errors=True)
    # bench/ (this script included) is not what the runs execute: editing it keeps the reference
    for f in sorted(x for x in files if x and not x.startswith(("artifacts/", "bench/"))):
        src = REPO / f
        if not src.is_file():
            continue
        data = src.read_bytes()
        h.update(f.encode() + b"\0" + data)
        (tmp / f).parent.mkdir(parents=True, exist_ok=True)
        (tmp / f).write_bytes(data)
    shutil.rmtree(dest, ignore_errors=True)
    os.rename(tmp, dest)
    return h.hexdigest()


def tiny_config() -> str:
    sys.path.insert(0, str(SRC / "tests"))
    from test_dag import TINY_BUDGET

    return TINY_BUDGET


def write_root(root: Path, extra: str) -> Path:
    from pipeline_env import write_cfg

    root.mkdir(parents=True, exist_ok=True)
    write_cfg(root, extra)
    return root / "artifacts" / "synthetic"


def start(root: Path, target: str, workers: int, log: Path) -> subprocess.Popen:
    """The luigi command line in its own process group (so a kill reaches its workers)."""
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    env.pop("LUIGI_CONFIG_PATH", None)
    # --no-lock: luigi's pid lock is keyed by the command line, which other jobs on this machine share
    cmd = [sys.executable, "-m", "luigi", "--module", "tasks", target, "--local-scheduler", "--no-lock",
           "--workers", str(workers)]
    return subprocess.Popen(cmd, cwd=root, env=env, stdout=open(log, "ab"), stderr=subprocess.STDOUT,
                            start_new_session=True)


# ----------------------------------------------------------------------------- what runs now


def kind_of(rel: str) -> str:
    """The stage kind of a stage directory (relative to the dataset dir)."""
    top, _, _ = rel.partition("/")
    if top.endswith("_shards"):
        base = top[: -len("_shards")]
        return {"render": "render shard (rendering, HDF5)", "boxes": "boxes shard (detector inference, HDF5)",
                "lift": "lift shard", "view_features": "view-features shard (HDF5)",
                "skybox": "skybox shard"}.get(base, f"{base} shard")
    if top in ("render", "boxes", "lift", "view_features", "skybox"):
        return "shard merge (HDF5)"
    if top == "detector":
        return "detector training"
    if top.startswith("train_"):
        return "speaker training"
    if top.startswith("arl_"):
        return "ARL training"
    if top.startswith("generate_"):
        return "decoding"
    if top == "world":
        return "world generation"
    return "tables"


def _live_tmp_dirs(ds: Path) -> list[tuple[Path, str]]:
    """(temp dir, stage dir relative to ds) of the build and swap dirs of live processes (a
    killed run's are debris until the stage is built again)."""
    out = []
    for parent in [ds] + [p for p in _scandirs(ds) if p.name.endswith("_shards")]:
        for d in _scandirs(parent, hidden=True):
            if d.name.startswith(".tmp-"):
                name = d.name[len(".tmp-"):]
                name = name[len("old-"):] if name.startswith("old-") else name
                stage, pid, _ = name.rsplit("-", 2)
                if pid.isdigit() and pid_alive(int(pid)):
                    out.append((d, str((parent / stage).relative_to(ds))))
    return out




def building(ds: Path) -> list[str]:
    """Stage dirs (relative) that a live process is building or committing now."""
    return [s for _, s in _live_tmp_dirs(ds)]


def _scandirs(p: Path, hidden: bool = False) -> list[Path]:
    try:
        with os.scandir(p) as it:
            return [Path(e.path) for e in it if e.is_dir() and (hidden or not e.name.startswith("."))]
    except (FileNotFoundError, NotADirectoryError):
        return []


def manifest_locked(ds: Path) -> bool:
    """True while a process holds the manifest lock (a manifest update is under way)."""
    try:
        with open(ds / ".manifest.lock", "a") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return True
            fcntl.flock(f, fcntl.LOCK_UN)
    except FileNotFoundError:
        pass
    return False


def swap_pending(ds: Path) -> bool:
    """A build dir that holds its marker: the commit's renames are under way."""
    return any((d / verify.MARKER).exists() for d, _ in _live_tmp_dirs(ds))


def running_now(ds: Path) -> list[str]:
    kinds = sorted({kind_of(s) for s in building(ds)})
    if swap_pending(ds):
        kinds.append("commit (marker written, swap pending)")
    if manifest_locked(ds):
        kinds.append("manifest update")
    return kinds or ["between stages (start-up, scheduling, completeness checks)"]


def committed(ds: Path) -> set[str]:
    return {str(p.parent.relative_to(ds)) for p in verify.stage_markers(ds)}


def work_checkpoints(ds: Path) -> dict[str, int]:
    """{training scratch dir: iteration of its last.pt} for the checkpoints present now."""
    import torch

    out = {}
    for d in _scandirs(ds / ".work", hidden=True):
        last = d / "last.pt"
        if not d.name.startswith("train_"):
            continue
        if last.exists():
            try:
                out[d.name] = int(torch.load(last, map_location="cpu", weights_only=True)["iteration"])
            except Exception:  # noqa: BLE001 - a checkpoint the training itself will refuse
                pass
    return out


# ----------------------------------------------------------------------------- one killed run


def wait_for(proc: subprocess.Popen, cond, deadline: float) -> bool:
    while time.time() < deadline:
        if proc.poll() is not None:
            return False
        if cond():
            return True
        time.sleep(POLL_S)
    return False


def killed_run(root: Path, ds: Path, target: str, aim: str, ref: dict, rng: random.Random, workers: int,
               log: Path) -> tuple[dict | None, int | None]:
    """Start the target, kill it at a moment aimed at ``aim``: (what was killed, None), or
    (None, exit code) when it finished first."""
    done = committed(ds)
    todo = {s: t for s, t in ref["stages"].items() if s not in done}
    proc = start(root, target, workers, log)
    t0 = time.time()
    deadline = t0 + RUN_TIMEOUT_S
    hit = True
    if aim == "uniform":
        hit = not _sleep_or_exit(proc, rng.uniform(0, ref["wall"]))
    elif aim == "manifest update":
        hit = wait_for(proc, lambda: manifest_locked(ds), deadline)
        if hit:
            time.sleep(rng.uniform(0, 0.01))
    elif aim == "just after a commit":  # the scratch-dir removal and the manifest update come next
        hit = wait_for(proc, lambda: len(committed(ds)) > len(done), deadline)
    elif aim == "two shards at once":
        hit = wait_for(proc, lambda: sum(s.endswith("_shards") or "_shards/" in s for s in building(ds)) >= 2,
                       deadline)
        if hit:
            time.sleep(rng.uniform(0, 0.5))
    elif aim == "speaker training after a checkpoint":
        hit = wait_for(proc, lambda: any((d / "last.pt").exists() for d in _scandirs(ds / ".work", hidden=True)
                                         if d.name.startswith("train_")), deadline)
        if hit:
            time.sleep(rng.uniform(0, 1.0))
    else:  # a stage kind: one of its stages not built yet, killed inside its build
        cands = sorted(s for s in todo if kind_of(s) == aim)
        if not cands:
            raise ValueError(f"no stage of kind {aim!r} left to build")
        stage = rng.choice(cands)
        hit = wait_for(proc, lambda: stage in building(ds), deadline)
        if hit:  # a moment inside the build (its reference duration); at once if it commits sooner
            _sleep_or_exit(proc, rng.uniform(0, max(todo[stage], 0.05)), until_gone=lambda: stage not in building(ds))
    if proc.poll() is not None:
        return None, proc.wait()
    what = running_now(ds)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    _reap(proc)
    return {"aim": aim, "at_s": round(time.time() - t0, 2), "running": what, "workers": workers}, None


def _sleep_or_exit(proc: subprocess.Popen, seconds: float, until_gone=None) -> bool:
    """Sleep (or less: until ``until_gone()``); True when the process exited meanwhile."""
    end = time.time() + seconds
    while time.time() < end:
        if proc.poll() is not None:
            return True
        if until_gone is not None and until_gone():
            break
        time.sleep(min(POLL_S, max(end - time.time(), 0)))
    return proc.poll() is not None


def _reap(proc: subprocess.Popen) -> None:
    """Wait until no process of the killed group is left (forked workers die with it)."""
    for _ in range(500):
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.01)


# ----------------------------------------------------------------------------- reference


def reference(work: Path, target: str, extra: str, source: str) -> dict:
    """An uninterrupted run: its digest, wall time and per-stage build seconds."""
    root = work / "reference"
    info_path = work / "reference.json"
    if info_path.exists():
        info = json.loads(info_path.read_text())
        if info.get("target") == target and info.get("config") == extra and info.get("source") == source:
            return info
    shutil.rmtree(root, ignore_errors=True)
    ds = write_root(root, extra)
    t0 = time.time()
    p = start(root, target, 1, root / "luigi.log")
    if p.wait(timeout=RUN_TIMEOUT_S) != 0:
        raise SystemExit(f"reference run failed: see {root / 'luigi.log'}")
    wall = time.time() - t0
    stages = {}
    for mp in verify.stage_markers(ds):
        m = json.loads(mp.read_text())
        stages[str(mp.parent.relative_to(ds))] = float(m.get("build_seconds") or 0.0)
    bad = verify.problems(ds) + [f"debris {d}" for d in verify.debris(ds)]
    if bad:
        raise SystemExit("the uninterrupted run is not clean:\n" + "\n".join(bad))
    info = {"target": target, "config": extra, "source": source, "wall": wall, "stages": stages, "digest": verify.digest(ds),
            "summaries": _train_summaries(ds)}
    info_path.write_text(json.dumps(info, indent=1))
    return info


def _train_summaries(ds: Path) -> dict[str, dict]:
    return {d.name: json.loads((d / "summary.json").read_text()) for d in _scandirs(ds)
            if d.name.startswith("train_") and (d / "summary.json").exists()}


# ----------------------------------------------------------------------------- one trial

AIMS_FIXED = ["uniform", "manifest update", "just after a commit", "two shards at once",
              "speaker training after a checkpoint"]


def aims_for(ref: dict, todo: set[str]) -> list[str]:
    kinds = sorted({kind_of(s) for s in todo})
    fixed = [a for a in AIMS_FIXED if a != "speaker training after a checkpoint"
             or any(kind_of(s) == "speaker training" for s in todo)]
    if not any(s.endswith("_shards") or "_shards/" in s for s in todo):
        fixed = [a for a in fixed if a != "two shards at once"]
    return kinds + fixed


class AimCycle:
    """Aims in seeded rounds across trials, so that every kind gets its share of the kills: a
    kill takes the first aim of the round that still has a stage to build in the run at hand;
    the others wait for a later kill (stages of the DAG's start for a trial's first kill)."""

    def __init__(self, ref: dict, seed: int):
        self.all = aims_for(ref, set(ref["stages"]))
        self.rng = random.Random(seed)
        self.pending: list[str] = []

    def __call__(self, ref: dict, todo: set[str]) -> str:
        if not self.pending:
            self.pending = self.rng.sample(self.all, len(self.all))
        ok = set(aims_for(ref, todo))
        for k, aim in enumerate(self.pending):
            if aim in ok:
                return self.pending.pop(k)
        return "uniform"


def trial(i: int, work: Path, target: str, extra: str, ref: dict, kills: int, seed: int,
          aims: list[tuple[str, int]] | None = None, cycle: AimCycle | None = None) -> dict:
    """Trial ``i``: ``kills`` killed runs at seeded aims (or the given (aim, workers) list), then
    a run to completion; the record lists the kills and every failure found."""
    rng = random.Random(seed * 1_000_003 + i)
    if aims is not None:
        kills = len(aims)
    root = work / f"trial{i:03d}"
    shutil.rmtree(root, ignore_errors=True)
    ds = write_root(root, extra)
    log = root / "luigi.log"
    events, failures = [], []
    resume_expect: dict[str, int] = {}  # training dir -> iteration its next build must resume from
    for k in range(kills):
        todo = set(ref["stages"]) - committed(ds)
        if not todo:
            break
        if aims is not None:
            aim, workers = aims[k]
        else:
            aim = cycle(ref, todo) if cycle is not None else rng.choice(aims_for(ref, todo))
            workers = 2 if aim == "two shards at once" else rng.choice([1, 2])
        before = committed(ds)
        ckpts = work_checkpoints(ds)
        ev, rc = killed_run(root, ds, target, aim, ref, rng, workers, log)
        _note_resume(ds, before, ckpts, resume_expect)
        if ev is None:  # finished before the moment came
            if rc != 0:
                failures.append(f"a run that was not killed exited {rc} (see {log})")
            break
        events.append(ev)
        bad = [p for p in verify.problems(ds) if "manifest" not in p and "no committed stage has" not in p]
        failures += [f"after kill {len(events)} ({ev['aim']}): {p}" for p in bad]
    before, ckpts = committed(ds), work_checkpoints(ds)
    p = start(root, target, rng.choice([1, 2]), log)
    rc = p.wait(timeout=RUN_TIMEOUT_S)
    _note_resume(ds, before, ckpts, resume_expect)
    if rc != 0:
        failures.append(f"the rerun exited {rc} (see {log})")
    failures += verify.problems(ds)
    failures += [f"left behind: {d}" for d in verify.debris(ds)]
    failures += verify.compare(ref["digest"], verify.digest(ds))
    summaries = _train_summaries(ds)
    for name, it in resume_expect.items():
        stage = name.rsplit("-", 1)[0]
        got = summaries.get(stage, {}).get("resumed_from")
        if got != it:
            failures.append(f"{stage}: resumed from iteration {got}, the checkpoint left by the kill was at {it}")
    return {"trial": i, "kills": events, "failures": failures, "root": str(root),
            "resumed": {k.rsplit("-", 1)[0]: v for k, v in resume_expect.items()}}


def _note_resume(ds: Path, before: set[str], ckpts: dict[str, int], expect: dict[str, int]) -> None:
    """A training that committed in this run started from the checkpoint present before it."""
    now = committed(ds)
    for name, it in ckpts.items():
        if name.rsplit("-", 1)[0] in now - before:
            expect[name] = it


# ----------------------------------------------------------------------------- main


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--kills", type=int, default=3, help="killed runs per trial before the run that completes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--target", default="TrainSpeaker", help="luigi task to build (All: the whole DAG)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_kill"), help="trial roots go here")
    ap.add_argument("--keep", action="store_true", help="keep the roots of passing trials")
    ap.add_argument("--json", type=Path, help="write every trial's record here")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    args.work.mkdir(parents=True, exist_ok=True)
    global SRC
    SRC = args.work / "src"
    source = snapshot_source(SRC)
    extra = tiny_config()
    t0 = time.time()
    ref = reference(args.work, args.target, extra, source)
    print(f"reference: {args.target} on the tiny world, {len(ref['stages'])} stages, {len(ref['digest'])} "
          f"artifacts, {ref['wall']:.0f} s", flush=True)
    records = []
    cycle = AimCycle(ref, args.seed)
    for i in range(args.trials):
        r = trial(i, args.work, args.target, extra, ref, args.kills, args.seed, cycle=cycle)
        records.append(r)
        kills = "; ".join(f"{k['aim']} @{k['at_s']}s w{k['workers']} -> {', '.join(k['running'])}" for k in r["kills"])
        print(f"trial {i}: {len(r['kills'])} kills [{kills}] resumed {r['resumed'] or '-'}: "
              f"{'FAIL' if r['failures'] else 'ok'}", flush=True)
        for f in r["failures"][:20]:
            print(f"    {f}", flush=True)
        if len(r["failures"]) > 20:
            print(f"    ... {len(r['failures']) - 20} more", flush=True)
        if not r["failures"] and not args.keep:
            shutil.rmtree(r["root"], ignore_errors=True)
        if args.json:
            args.json.write_text(json.dumps(records, indent=1))
    n_kills = sum(len(r["kills"]) for r in records)
    by_kind = Counter(k for r in records for ev in r["kills"] for k in ev["running"])
    by_aim = Counter(ev["aim"] for r in records for ev in r["kills"])
    failed = [r for r in records if r["failures"]]
    resumed = sum(len(r["resumed"]) for r in records)
    print(f"\ntrials {len(records)}, kills {n_kills} ({sum(ev['workers'] == 2 for r in records for ev in r['kills'])} "
          f"under --workers 2), trainings resumed from a kill's checkpoint {resumed}, "
          f"failures {len(failed)}  [{time.time() - t0:.0f} s]")
    print("kills by what was running at the kill (a kill may hit several):")
    for k, n in sorted(by_kind.items(), key=lambda kv: -kv[1]):
        print(f"  {n:4d}  {k}")
    print("kills by aim:")
    for k, n in sorted(by_aim.items(), key=lambda kv: -kv[1]):
        print(f"  {n:4d}  {k}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

"""SPICE 1.0 through pycocoevalcap's jar, when the Stanford CoreNLP 3.6.0 jars exist.

pycocoevalcap downloads CoreNLP into its own ``spice/lib`` on first use and runs SPICE
with temp and cache folders inside the package. Offline that download fails, so here the
two jars are looked up (a configured folder, ``$SAS_CORENLP_DIR``, then pycocoevalcap's
``spice/lib``); when they are missing the metric is reported as missing with the reason,
never as 0. When present, SPICE runs with an explicit class path from a private working
folder; its parse cache (LMDB) lives in a user cache folder guarded by a file lock, so
parallel workers share it safely.

Not exercised here: the CoreNLP jars are not obtainable offline, so the run path has only
been checked up to the missing CoreNLP classes (FST and LMDB initialise on Java 17 with
the ``--add-opens`` flags below).
"""
from __future__ import annotations

import fcntl
import json
import math
import os
import subprocess
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Sequence

from pipeline.evaluation.scoring._java import ScoringError, base_java_args, java_executable, java_major, pycocoevalcap_dir, tail

CORENLP_JARS = ("stanford-corenlp-3.6.0.jar", "stanford-corenlp-3.6.0-models.jar")
CORENLP_URL = "http://nlp.stanford.edu/software/stanford-corenlp-full-2015-12-09.zip"
ENV_CORENLP_DIR = "SAS_CORENLP_DIR"
ENV_SPICE_CACHE = "SAS_SPICE_CACHE"
SPICE_JAR = "spice-1.0.jar"
SPICE_MAIN = "edu.anu.spice.SpiceScorer"
# SPICE's cache serialises with FST 2.47, which reflects into JDK internals; Java >= 16
# refuses that unless the packages are opened (InaccessibleObjectException otherwise).
_ADD_OPENS = [f"--add-opens=java.base/{p}=ALL-UNNAMED" for p in (
    "java.lang", "java.util", "java.util.concurrent", "java.math", "java.io",
    "java.net", "java.text")]


def corenlp_search_dirs(corenlp_dir: str | os.PathLike | None = None,
                        resources_dir: Path | None = None) -> list[Path]:
    """Folders searched for the CoreNLP jars, in order."""
    dirs = []
    if corenlp_dir is not None:
        dirs.append(Path(corenlp_dir))
    if os.environ.get(ENV_CORENLP_DIR):
        dirs.append(Path(os.environ[ENV_CORENLP_DIR]))
    dirs.append(Path(resources_dir or pycocoevalcap_dir()) / "spice" / "lib")
    return dirs


def locate_corenlp(dirs: Sequence[Path]) -> tuple[dict[str, Path], list[str]]:
    """Each CoreNLP jar's first location along ``dirs``, and the names found nowhere."""
    found, missing = {}, []
    for name in CORENLP_JARS:
        hit = next((d / name for d in dirs if (d / name).is_file()), None)
        if hit is None:
            missing.append(name)
        else:
            found[name] = hit
    return found, missing


def missing_note(missing: Sequence[str], dirs: Sequence[Path]) -> str:
    """The ``scores`` note for a SPICE that could not run: what, where, how to fix."""
    return (f"SPICE not computed: missing {', '.join(missing)} (Stanford CoreNLP 3.6.0); "
            f"looked in {', '.join(str(d) for d in dirs)}. To enable it, take both "
            f"{' and '.join(CORENLP_JARS)} from {CORENLP_URL} and put them in one of those "
            f"folders (or pass corenlp_dir= / set {ENV_CORENLP_DIR}), or run "
            "`python -m pycocoevalcap.spice.get_stanford_models` with network access "
            "(it downloads them into pycocoevalcap's spice/lib).")


def default_cache_dir() -> Path:
    """``$SAS_SPICE_CACHE``, else ``$XDG_CACHE_HOME`` (or ~/.cache)/sas-pipeline/spice-1.0."""
    if os.environ.get(ENV_SPICE_CACHE):
        return Path(os.environ[ENV_SPICE_CACHE])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "sas-pipeline" / "spice-1.0-corenlp-3.6.0"


@contextmanager
def _locked(cache_dir: Path):
    cache_dir.mkdir(parents=True, exist_ok=True)
    with open(cache_dir / ".lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)  # one SPICE per cache: LMDB writers must not race
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def run_spice(hyps: Sequence[str], refs: Sequence[Sequence[str]], corenlp: dict[str, Path],
              workdir: Path, cache_dir: Path | None, memory: str = "8G",
              resources_dir: Path | None = None) -> tuple[float | None, str]:
    """Corpus SPICE (mean of per-path F-scores, as pycocoevalcap reports it) and a note.

    Paths whose F-score SPICE leaves undefined (no tuples on either side) are excluded from
    the mean and counted in the note; pycocoevalcap would return NaN for the whole corpus.
    """
    spice_dir = Path(resources_dir or pycocoevalcap_dir()) / "spice"
    jars = [spice_dir / SPICE_JAR, *sorted((spice_dir / "lib").glob("*.jar")),
            *(corenlp[n] for n in CORENLP_JARS)]
    java = java_executable()
    tag = uuid.uuid4().hex
    src, out, log = (Path(workdir) / f"spice-{tag}.{ext}" for ext in ("json", "out.json", "log"))
    src.write_text(json.dumps([{"image_id": i, "test": h, "refs": list(r)}
                               for i, (h, r) in enumerate(zip(hyps, refs))]), encoding="utf-8")
    cmd = base_java_args(java, Path(workdir), memory)
    if java_major(java) >= 9:
        cmd += _ADD_OPENS
    cmd += ["-cp", os.pathsep.join(str(j) for j in jars), SPICE_MAIN, str(src),
            "-out", str(out), "-subset", "-silent"]
    if cache_dir is not None:
        cmd += ["-cache", str(cache_dir)]
    try:
        with open(log, "wb") as err:
            if cache_dir is not None:
                with _locked(cache_dir):
                    rc = subprocess.run(cmd, cwd=workdir, stdout=err, stderr=err).returncode
            else:
                rc = subprocess.run(cmd, cwd=workdir, stdout=err, stderr=err).returncode
        if rc != 0:
            raise ScoringError(f"SPICE exited with {rc}: {tail(log)}")
        results = json.loads(out.read_text(encoding="utf-8"))
    finally:
        for p in (src, out, log):
            p.unlink(missing_ok=True)
    f = []
    for item in results:
        try:
            f.append(float(item["scores"]["All"]["f"]))
        except (TypeError, ValueError, KeyError):
            f.append(math.nan)
    defined = [x for x in f if not math.isnan(x)]
    note = f"SPICE 1.0 with CoreNLP 3.6.0 from {corenlp[CORENLP_JARS[0]].parent}"
    if len(f) != len(hyps):
        raise ScoringError(f"SPICE returned {len(f)} results for {len(hyps)} paths")
    if len(defined) < len(f):
        note += f"; {len(f) - len(defined)} paths with undefined F excluded from the mean"
    return (sum(defined) / len(defined) if defined else None), note

"""Where pycocoevalcap's jars are, and how we start Java without touching its folder.

pycocoevalcap runs its jars with the package folder as working directory and writes
temporary files there (PTBTokenizer, SPICE). That breaks on a read-only site-packages
and races when several workers score at once. We only ever *read* the jars, by absolute
path, and give every Java process a private working / temp directory.
"""
from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
from functools import lru_cache
from pathlib import Path


class ScoringError(RuntimeError):
    """A scorer's Java process failed or is unavailable (not a problem with the input)."""


@lru_cache(maxsize=1)
def pycocoevalcap_dir() -> Path:
    """The installed pycocoevalcap package folder (it is a namespace package: no __file__)."""
    spec = importlib.util.find_spec("pycocoevalcap.bleu.bleu")
    if spec is None or spec.origin is None:
        raise ScoringError("pycocoevalcap is not installed (pip install pycocoevalcap==1.2)")
    return Path(spec.origin).resolve().parents[1]


def java_executable() -> str:
    """``$JAVA_HOME/bin/java`` if set, else ``java`` on PATH."""
    home = os.environ.get("JAVA_HOME")
    if home and (Path(home) / "bin" / "java").is_file():
        return str(Path(home) / "bin" / "java")
    found = shutil.which("java")
    if found is None:
        raise ScoringError(
            "METEOR, SPICE and the PTB tokenizer need Java (8 or newer) on PATH or in "
            "JAVA_HOME; none found (Debian: apt-get install default-jre-headless)")
    return found


@lru_cache(maxsize=4)
def java_major(java: str) -> int:
    """Major version of ``java`` (``1.8.0_312`` -> 8, ``17.0.15`` -> 17)."""
    out = subprocess.run([java, "-version"], capture_output=True, text=True, check=False)
    m = re.search(r'version "(\d+)(?:\.(\d+))?', out.stderr + out.stdout)
    if not m:
        raise ScoringError(f"cannot read the version of {java}: {out.stderr.strip()[:200]}")
    major = int(m.group(1))
    return int(m.group(2) or 0) if major == 1 else major


def base_java_args(java: str, workdir: Path, memory: str | None = None) -> list[str]:
    """Java command prefix: UTF-8 I/O whatever the locale, temp files in ``workdir``."""
    args = [java]
    if memory:
        args.append(f"-Xmx{memory}")
    # pycocoevalcap sends UTF-8 bytes; make Java read/write them as such regardless of LANG.
    args += ["-Dfile.encoding=UTF-8", f"-Djava.io.tmpdir={workdir}"]
    return args


def tail(path: Path, limit: int = 2000) -> str:
    """Last ``limit`` characters of a log file, for error messages."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return ""
    return text[-limit:].strip()

"""Tokenisation before scoring: the R2R convention (default) or pycocoevalcap's PTB.

Every scorer compares whitespace-separated tokens, so the tokeniser is part of the
result: R2R-style numbers and COCO-style (PTB) numbers are not comparable. The choice is
therefore carried into every note of the ``scores`` table.
"""
from __future__ import annotations

import re
import subprocess
import uuid
from pathlib import Path
from typing import Sequence

from pipeline.language.nlp import r2r_tokenize

from pipeline.evaluation.scoring._java import ScoringError, base_java_args, java_executable, pycocoevalcap_dir

TOKENIZERS = ("r2r", "ptb")

PTB_JAR = "stanford-corenlp-3.4.1.jar"
PTB_CLASS = "edu.stanford.nlp.process.PTBTokenizer"
# The tokens pycocoevalcap's PTBTokenizer drops after tokenising (its PUNCTUATIONS list).
PTB_PUNCTUATION = frozenset(
    ["''", "'", "``", "`", "-LRB-", "-RRB-", "-LCB-", "-RCB-",
     ".", "?", "!", ",", ":", "-", "--", "...", ";"])
# Anything Java's line reader may treat as a line end would shift every later line.
_LINE_BREAKS = re.compile("[\r\n\u2028\u2029\u000b\u000c\u0085]")


def r2r_join(texts: Sequence[str]) -> list[str]:
    """R2R tokens of each text, joined by single spaces (the form the scorers expect)."""
    return [" ".join(r2r_tokenize(t)) for t in texts]


def ptb_tokenize(texts: Sequence[str], workdir: Path, resources_dir: Path | None = None) -> list[str]:
    """pycocoevalcap's PTB tokenisation of each text, in one Java call.

    Same command line and punctuation filter as ``pycocoevalcap.tokenizer.PTBTokenizer``,
    but the input file goes to ``workdir`` instead of the package folder, so a read-only
    install or a concurrent worker cannot break it.
    """
    if not texts:
        return []
    jar = Path(resources_dir or pycocoevalcap_dir()) / "tokenizer" / PTB_JAR
    if not jar.is_file():
        raise ScoringError(f"PTB tokenizer jar not found: {jar}")
    src = Path(workdir) / f"ptb-{uuid.uuid4().hex}.txt"
    src.write_text("\n".join(_LINE_BREAKS.sub(" ", t) for t in texts), encoding="utf-8")
    cmd = base_java_args(java_executable(), Path(workdir)) + [
        "-cp", str(jar), PTB_CLASS, "-preserveLines", "-lowerCase", str(src)]
    try:
        proc = subprocess.run(cmd, cwd=workdir, capture_output=True, check=False)
    finally:
        src.unlink(missing_ok=True)
    if proc.returncode != 0:
        raise ScoringError(f"PTBTokenizer exited with {proc.returncode}: "
                           f"{proc.stderr.decode('utf-8', 'replace')[-2000:]}")
    lines = proc.stdout.decode("utf-8").split("\n")
    if len(lines) == len(texts) + 1 and lines[-1] == "":
        lines.pop()  # a trailing newline after a non-empty last line
    if len(lines) != len(texts):
        raise ScoringError(f"PTBTokenizer returned {len(lines)} lines for {len(texts)} texts; "
                           "a text probably holds a character Java reads as a line break")
    return [" ".join(w for w in line.rstrip().split(" ") if w not in PTB_PUNCTUATION)
            for line in lines]


def tokenize_texts(texts: Sequence[str], tokenizer: str, workdir: Path,
                   resources_dir: Path | None = None) -> list[str]:
    """Tokenise with ``tokenizer`` ('r2r' or 'ptb'); returns space-joined token strings."""
    if tokenizer == "r2r":
        return r2r_join(texts)
    if tokenizer == "ptb":
        return ptb_tokenize(texts, workdir, resources_dir)
    raise ValueError(f"tokenizer must be one of {TOKENIZERS}, got {tokenizer!r}")

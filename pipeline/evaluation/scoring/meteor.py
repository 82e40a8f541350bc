"""One long-lived METEOR 1.5 process, spoken to with pycocoevalcap's stdio protocol.

Starting METEOR costs ~9-15 s (JVM + the 60 MB paraphrase table) against a few seconds
of actual scoring, so a run keeps one process for all its splits and models. The protocol
is stateless per request (``SCORE`` lines give sufficient statistics, ``EVAL`` aggregates
them), so reuse cannot change a result.
"""
from __future__ import annotations

import subprocess
import tempfile
import threading
import weakref
from pathlib import Path
from typing import Sequence

from pipeline.evaluation.scoring._java import ScoringError, base_java_args, java_executable, pycocoevalcap_dir, tail

METEOR_JAR = "meteor-1.5.jar"


def _clean_hyp(text: str) -> str:
    # Exactly pycocoevalcap's hypothesis sanitising, so values match a fresh Meteor().
    return text.replace("|||", "").replace("  ", " ").replace("\n", " ")


def _clean_ref(text: str) -> str:
    # pycocoevalcap leaves references alone; a '|||' in one would corrupt the request.
    return text.replace("|||", "").replace("\n", " ")


def _stop(proc: subprocess.Popen, log) -> None:
    if proc.poll() is None:
        try:
            proc.stdin.close()
            proc.wait(timeout=5)
        except (OSError, subprocess.TimeoutExpired):
            proc.kill()
            proc.wait()
    for f in (proc.stdout, log):
        try:
            f.close()
        except OSError:
            pass


def _is_float(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


class MeteorProcess:
    """``java -jar meteor-1.5.jar - - -stdio -l en -norm``, run from ``workdir``.

    ``corpus_score(hyps, refs)`` returns METEOR's corpus-level score (the ``EVAL``
    aggregate of all segments' statistics, as pycocoevalcap reports it).
    """

    def __init__(self, workdir: Path | None = None, memory: str = "2G",
                 resources_dir: Path | None = None):
        jar = Path(resources_dir or pycocoevalcap_dir()) / "meteor" / METEOR_JAR
        if not jar.is_file():
            raise ScoringError(f"METEOR jar not found: {jar}")
        self.workdir = Path(workdir or tempfile.gettempdir())
        self._log_path = Path(tempfile.mkstemp(prefix="meteor-", suffix=".log", dir=self.workdir)[1])
        log = open(self._log_path, "wb")  # a file, not a pipe: an unread pipe could block Java
        cmd = base_java_args(java_executable(), self.workdir, memory) + [
            "-jar", str(jar), "-", "-", "-stdio", "-l", "en", "-norm"]
        self._proc = subprocess.Popen(cmd, cwd=self.workdir, stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, stderr=log)
        self._lock = threading.Lock()
        self._finalizer = weakref.finalize(self, _stop, self._proc, log)

    @property
    def alive(self) -> bool:
        return self._proc.poll() is None

    def close(self) -> None:
        self._finalizer()
        self._log_path.unlink(missing_ok=True)

    def _died(self, what: str) -> ScoringError:
        self._proc.poll()
        return ScoringError(f"METEOR process {what} (exit code {self._proc.returncode}); "
                            f"its stderr: {tail(self._log_path) or '(empty)'}")

    def _readline(self) -> str:
        line = self._proc.stdout.readline()
        if not line:
            raise self._died("closed its output")
        return line.decode("utf-8").strip()

    def _write(self, payload: bytes, errors: list) -> None:
        try:
            self._proc.stdin.write(payload)
            self._proc.stdin.flush()
        except OSError as exc:  # broken pipe: reported by the reader as a dead process
            errors.append(exc)

    def _exchange(self, requests: bytes, read):
        """Send ``requests`` and return ``read()`` of the answers, under the process lock.
        The requests are streamed from a thread while ``read`` consumes the answers here:
        writing them all first could fill both pipes and deadlock."""
        with self._lock:
            if not self.alive:
                raise self._died("is not running")
            errors: list = []
            writer = threading.Thread(target=self._write, args=(requests, errors), daemon=True)
            writer.start()
            try:
                return read()
            finally:
                writer.join()

    def corpus_score(self, hyps: Sequence[str], refs: Sequence[Sequence[str]]) -> float:
        return self.eval_stats(self.segment_stats(hyps, refs))

    def segment_stats(self, hyps: Sequence[str], refs: Sequence[Sequence[str]]) -> list[str]:
        """METEOR's sufficient statistics, one line per hypothesis (its SCORE answers):
        the corpus score of any multiset of segments is ``eval_stats`` of their lines, which
        is what a paired bootstrap resamples (``bootstrap.py``)."""
        if len(hyps) != len(refs) or not hyps:
            raise ValueError("corpus_score needs as many reference lists as hypotheses (>= 1)")
        requests = "".join(
            "SCORE ||| " + " ||| ".join(_clean_ref(r) for r in rs) + " ||| " + _clean_hyp(h) + "\n"
            for h, rs in zip(hyps, refs)).encode("utf-8")
        return self._exchange(requests, lambda: [self._readline() for _ in hyps])

    def eval_stats(self, stats: Sequence[str]) -> float:
        """Corpus METEOR of the segments whose ``segment_stats`` lines are given."""
        return self.eval_many([stats])[0]

    def eval_many(self, groups: Sequence[Sequence[str]]) -> list[float]:
        """``eval_stats`` of each group, the requests streamed in one go (a bootstrap sends
        a thousand: one round trip each would wait on the pipe a thousand times)."""
        if not groups or any(len(g) == 0 for g in groups):
            raise ValueError("eval_many needs groups of at least one segment")
        requests = "".join("EVAL ||| " + " ||| ".join(g) + "\n" for g in groups).encode("utf-8")

        def read() -> list[str]:
            finals = []
            for g in groups:
                for _ in g:  # per-segment scores: not needed for the corpus figure
                    self._readline()
                finals.append(self._readline())
            return finals
        finals = self._exchange(requests, read)
        try:
            return [float(f) for f in finals]
        except ValueError:
            bad = next(f for f in finals if not _is_float(f))
            raise ScoringError(f"METEOR answered {bad!r} where a score was expected") from None

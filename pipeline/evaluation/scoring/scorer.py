"""Corpus-level caption metrics for generated instructions (the DESIGN evaluation protocol).

One generated instruction per path, scored against all human references of that path,
with pycocoevalcap 1.2's scorers called one by one. BLEU, ROUGE-L and CIDEr are
pycocoevalcap's own Python classes; METEOR, SPICE and the PTB tokeniser run its jars via
our own small clients (see ``meteor.py``, ``spice.py``, ``tokenizers.py``) so that nothing
is written into the package folder and one METEOR process serves a whole run.

Bad input policy (decided here, see ``_prepare``):
- a generation for a path with no references     -> InputError
- a path id given twice (also 1 vs "1")           -> InputError
- a path with references but no generation        -> InputError, unless ``allow_missing``:
                                                     then scored without it, counted in the note
- a reference list that is empty / not strings, an
  empty reference text, a non-string generation   -> InputError
- an empty generation (also: empty after tokenising) -> scored as empty (it is a legitimate,
                                                     bad, model output) and counted in the note
"""
from __future__ import annotations

import shutil
import tempfile
import threading
import time
import weakref
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import NamedTuple

from pipeline.errors import InputError

from pipeline.evaluation.scoring._java import ScoringError, java_executable
from pipeline.evaluation.scoring.meteor import MeteorProcess
from pipeline.evaluation.scoring.spice import (corenlp_search_dirs, default_cache_dir, locate_corenlp, missing_note,
                    run_spice)
from pipeline.evaluation.scoring.tokenizers import TOKENIZERS, tokenize_texts

BLEU = ("BLEU-1", "BLEU-2", "BLEU-3", "BLEU-4")
METRICS = BLEU + ("METEOR", "ROUGE-L", "CIDEr", "SPICE")
SCORES_COLUMNS = ("model", "split", "metric", "value", "n", "note")


class MetricScore(NamedTuple):
    value: float | None  # None only when the metric could not be computed (see note)
    note: str


class Scores(dict):
    """``metric -> MetricScore(value, note)`` plus what a ``scores`` row also needs.

    ``n``: paths scored; ``n_refs``: references used; ``tokenizer``: 'r2r' or 'ptb';
    ``seconds``: wall time per step ('tokenize', 'BLEU', 'METEOR', ...).
    """

    def __init__(self, items, n: int, n_refs: int, tokenizer: str, seconds: dict):
        super().__init__(items)
        self.n, self.n_refs, self.tokenizer, self.seconds = n, n_refs, tokenizer, seconds

    def rows(self, model: str, split: str) -> list[dict]:
        """Rows for the ``scores`` table (columns model, split, metric, value, n, note)."""
        return [{"model": model, "split": split, "metric": m, "value": s.value,
                 "n": self.n, "note": s.note} for m, s in self.items()]


def _expand_metrics(metrics: Iterable[str]) -> tuple[str, ...]:
    out = []
    for m in metrics:
        names = BLEU if m == "BLEU" else (m,)
        for name in names:
            if name not in METRICS:
                raise ValueError(f"unknown metric {m!r}; expected some of {METRICS} or 'BLEU'")
            if name not in out:
                out.append(name)
    return tuple(out)


def _items(obj, source: str):
    if isinstance(obj, Mapping):
        return obj.items()
    if isinstance(obj, (str, bytes)) or not isinstance(obj, Iterable):
        raise InputError(source, expected="a mapping path_id -> value or (path_id, value) pairs",
                         got=type(obj).__name__)
    return obj


def _keyed(obj, source: str, what: str) -> dict[str, object]:
    """Path ids normalised to str (Parquet ints vs JSON strings), duplicates refused."""
    out: dict[str, object] = {}
    for item in _items(obj, source):
        try:
            pid, value = item
        except (TypeError, ValueError):
            raise InputError(source, expected=f"(path_id, {what}) pairs", got=item) from None
        key = str(pid)
        if key in out:
            raise InputError(source, record=pid, field="path_id",
                             expected=f"one {what} per path id; path id {pid!r} given twice",
                             got=value)
        out[key] = value
    return out


def _prepare(hyps, refs, hyps_source: str, refs_source: str, allow_missing: bool):
    """Validated, aligned (ids, hypothesis texts, reference lists, notes)."""
    h = _keyed(hyps, hyps_source, "generation")
    r = _keyed(refs, refs_source, "reference list")
    if not h:
        raise InputError(hyps_source, expected="at least one generation", got="none")
    for pid, text in h.items():
        if not isinstance(text, str):
            raise InputError(hyps_source, record=pid, field="text", expected="a string", got=text)
    orphans = [pid for pid in h if pid not in r]
    if orphans:
        raise InputError(hyps_source, record=orphans[0], field="path_id",
                         expected=f"path ids that have references in {refs_source}; "
                                  f"{len(orphans)} of {len(h)} generations have none",
                         got=orphans[:5])
    ids = sorted(h)  # order-independent results for the same set of inputs
    notes = []
    missing = [pid for pid in r if pid not in h]
    if missing and not allow_missing:
        raise InputError(hyps_source, field="path_id",
                         expected=f"a generation for every path of {refs_source} "
                                  f"({len(r)} paths); {len(missing)} have none "
                                  "(pass allow_missing=True to score the others)",
                         got=missing[:5])
    if missing:
        notes.append(f"{len(missing)} of {len(r)} reference paths had no generation and are not scored")
    ref_lists = []
    for pid in ids:
        rs = r[pid]
        if isinstance(rs, str) or not isinstance(rs, Iterable):
            raise InputError(refs_source, record=pid, field="references",
                             expected="a list of reference strings", got=rs)
        rs = list(rs)
        if not rs:
            raise InputError(refs_source, record=pid, field="references",
                             expected="at least one reference", got=rs)
        for k, text in enumerate(rs):
            if not isinstance(text, str) or not text.strip():
                raise InputError(refs_source, record=pid, field=f"references[{k}]",
                                 expected="a non-empty string", got=text)
        ref_lists.append(rs)
    return ids, [h[pid] for pid in ids], ref_lists, notes


class Scorer:
    """Scores generations against references; a context manager owning one METEOR process.

    >>> with Scorer() as s:                                # doctest: +SKIP
    ...     for split in splits:
    ...         result = s.score(hyps[split], refs[split])  # METEOR starts once
    ...         rows += result.rows(model, split)

    ``metrics``: any of METRICS, or 'BLEU' for BLEU-1..4 (default: all).
    ``tokenizer``: 'r2r' (lower-case, split on non-word characters; default) or 'ptb'
    (pycocoevalcap's Java PTBTokenizer, as COCOEvalCap uses).
    ``corenlp_dir``: extra folder holding the CoreNLP 3.6.0 jars for SPICE.
    ``spice_cache_dir``: SPICE parse cache (default: user cache folder); ``spice_cache=False``
    disables it. ``resources_dir``: a pycocoevalcap package folder to take the jars from
    (default: the installed one; only read). ``allow_missing``: see the module docstring.
    ``rouge``: 'fast' (pycocoevalcap's ROUGE-L with a compiled LCS, equal values; default) or
    'pycocoevalcap' (its own pure-Python ``Rouge``).
    """

    def __init__(self, metrics: Iterable[str] = METRICS, *, tokenizer: str = "r2r",
                 corenlp_dir=None, spice_cache: bool = True, spice_cache_dir=None,
                 meteor_memory: str = "2G", spice_memory: str = "8G",
                 resources_dir=None, allow_missing: bool = False, rouge: str = "fast"):
        if tokenizer not in TOKENIZERS:
            raise ValueError(f"tokenizer must be one of {TOKENIZERS}, got {tokenizer!r}")
        if rouge not in ("fast", "pycocoevalcap"):
            raise ValueError(f"rouge must be 'fast' (exact, compiled LCS) or 'pycocoevalcap', got {rouge!r}")
        self.rouge = rouge
        self.metrics = _expand_metrics(metrics)
        self.tokenizer = tokenizer
        self.allow_missing = allow_missing
        self.resources_dir = Path(resources_dir) if resources_dir else None
        self.spice_memory = spice_memory
        self.spice_cache_dir = (Path(spice_cache_dir) if spice_cache_dir else default_cache_dir()) \
            if spice_cache else None
        self._spice_dirs = corenlp_search_dirs(corenlp_dir, self.resources_dir)
        self._lock = threading.Lock()
        if "METEOR" in self.metrics or "SPICE" in self.metrics or tokenizer == "ptb":
            java_executable()  # fail now, not after the cheap metrics
        # Private folder for every file a Java scorer writes: parallel Scorers never meet.
        self._workdir = Path(tempfile.mkdtemp(prefix="sas-scoring-"))
        self._cleanup = weakref.finalize(self, shutil.rmtree, self._workdir, True)
        self._meteor = None
        if "METEOR" in self.metrics:
            # Started now so its ~10 s start-up overlaps tokenising and the Python metrics.
            try:
                self._meteor = MeteorProcess(self._workdir, meteor_memory, self.resources_dir)
            except BaseException:
                self._cleanup()
                raise

    # -- lifetime -----------------------------------------------------------------------
    def __enter__(self) -> "Scorer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop METEOR and remove the private working folder (idempotent)."""
        if self._meteor is not None:
            self._meteor.close()
            self._meteor = None
        self._cleanup()

    def spice_status(self) -> tuple[bool, str]:
        """(True, where) if the CoreNLP jars were found, else (False, the missing-note)."""
        found, missing = locate_corenlp(self._spice_dirs)
        if missing:
            return False, missing_note(missing, self._spice_dirs)
        return True, f"CoreNLP jars: {', '.join(str(p) for p in found.values())}"

    # -- scoring ------------------------------------------------------------------------
    def score(self, hyps, refs, *, hyps_source: str = "hypotheses",
              refs_source: str = "references") -> Scores:
        """Corpus scores of ``hyps`` (path_id -> text, or pairs) against ``refs``
        (path_id -> list of texts). ``*_source`` name the inputs in error messages
        (e.g. the Parquet files they came from). Values are on pycocoevalcap's scale
        (BLEU/METEOR/ROUGE-L/SPICE in 0..1, CIDEr in 0..10)."""
        if self._workdir is None or not self._workdir.exists():
            raise ScoringError("Scorer is closed")
        ids, hyp_texts, ref_lists, notes = _prepare(hyps, refs, hyps_source, refs_source,
                                                    self.allow_missing)
        seconds = {}
        with self._lock:
            t0 = time.perf_counter()
            # One tokeniser call for everything: one JVM start for PTB instead of two.
            flat = tokenize_texts(hyp_texts + [t for rs in ref_lists for t in rs],
                                  self.tokenizer, self._workdir, self.resources_dir)
            seconds["tokenize"] = time.perf_counter() - t0
            tok_h, pos = flat[:len(ids)], len(ids)
            tok_r = []
            for rs in ref_lists:
                tok_r.append(flat[pos:pos + len(rs)])
                pos += len(rs)
            n_refs = pos - len(ids)
            empty = sum(1 for t in tok_h if not t)
            if empty:
                notes.append(f"{empty} empty generations scored as empty")
            base = "; ".join([f"tokenizer={self.tokenizer}; {len(ids)} paths, {n_refs} references"]
                             + notes)
            values = self._compute(ids, tok_h, tok_r, seconds)
        out = {}
        for m in self.metrics:
            value, extra = values[m]
            out[m] = MetricScore(value, base + (f"; {extra}" if extra else ""))
        return Scores(out, len(ids), n_refs, self.tokenizer, seconds)

    def compare(self, hyps_a, hyps_b, refs, *, n_boot: int = 1000, seed: int = 0, meteor_boot: int | None = None,
                sources: tuple[str, str, str] = ("system A", "system B", "references")):
        """Paired bootstrap of B - A (``bootstrap.paired_bootstrap``) on the paths both systems
        generated for: BLEU-4, METEOR (when this Scorer runs it), ROUGE-L, CIDEr, tokenised
        as in :meth:`score`. Raises InputError when A and B cover different paths."""
        if self._workdir is None or not self._workdir.exists():
            raise ScoringError("Scorer is closed")
        from pipeline.evaluation.scoring.bootstrap import paired_bootstrap

        ids_a, texts_a, ref_lists, _ = _prepare(hyps_a, refs, sources[0], sources[2], self.allow_missing)
        ids_b, texts_b, _, _ = _prepare(hyps_b, refs, sources[1], sources[2], self.allow_missing)
        if ids_a != ids_b:
            diff = sorted(set(ids_a) ^ set(ids_b), key=str)
            raise InputError(sources[1], field="path_id", expected=f"the same paths as {sources[0]} "
                             f"({len(ids_a)} paths)", got=f"{len(ids_b)} paths; differing: {diff[:5]}")
        with self._lock:
            flat = tokenize_texts(texts_a + texts_b + [t for rs in ref_lists for t in rs],
                                  self.tokenizer, self._workdir, self.resources_dir)
            n = len(ids_a)
            tok_a, tok_b, pos, tok_r = flat[:n], flat[n:2 * n], 2 * n, []
            for rs in ref_lists:
                tok_r.append(flat[pos:pos + len(rs)])
                pos += len(rs)
            return paired_bootstrap(tok_a, tok_b, tok_r, meteor=self._meteor, n_boot=n_boot, seed=seed,
                                    meteor_boot=meteor_boot)

    def _compute(self, ids, tok_h, tok_r, seconds) -> dict[str, tuple[float | None, str]]:
        gts = dict(zip(ids, tok_r))
        res = {pid: [h] for pid, h in zip(ids, tok_h)}
        values: dict[str, tuple[float | None, str]] = {}

        def timed(name, fn):
            t0 = time.perf_counter()
            result = fn()
            seconds[name] = time.perf_counter() - t0
            return result

        # METEOR runs in its Java process: start it first and compute the Python metrics while
        # it works (two cores busy instead of one; the thread only waits on the pipe).
        meteor: dict = {}
        worker = None
        if "METEOR" in self.metrics:
            def run_meteor():
                try:
                    meteor["value"] = timed("METEOR", lambda: self._meteor.corpus_score(tok_h, tok_r))
                except BaseException as exc:  # re-raised in the calling thread
                    meteor["error"] = exc
            worker = threading.Thread(target=run_meteor, name="meteor", daemon=True)
            worker.start()
        if any(m in self.metrics for m in BLEU):
            from pipeline.evaluation.scoring.bleu import BLEU_SCORER  # pycocoevalcap's values, references cached
            bleu, _ = timed("BLEU", lambda: BLEU_SCORER.compute_score(gts, res, verbose=0))
            for name, v in zip(BLEU, bleu):
                values[name] = (float(v), "")
        if "ROUGE-L" in self.metrics:
            if self.rouge == "fast":  # pycocoevalcap's arithmetic, compiled LCS (pipeline/evaluation/scoring/rouge.py)
                from pipeline.evaluation.scoring.rouge import rouge_l as rouge_fn
            else:
                from pycocoevalcap.rouge.rouge import Rouge
                rouge_fn = Rouge().compute_score
            values["ROUGE-L"] = (float(timed("ROUGE-L", lambda: rouge_fn(gts, res))[0]), "")
        if "CIDEr" in self.metrics:
            from pipeline.evaluation.scoring.cider import CIDER  # pycocoevalcap's values, references cached
            values["CIDEr"] = (float(timed("CIDEr", lambda: CIDER.compute_score(gts, res))[0]), "")
        if worker is not None:
            worker.join()
            if "error" in meteor:
                raise meteor["error"]
            values["METEOR"] = (meteor["value"], "")
        if "SPICE" in self.metrics:
            found, missing = locate_corenlp(self._spice_dirs)
            if missing:
                values["SPICE"] = (None, missing_note(missing, self._spice_dirs))
            else:
                values["SPICE"] = timed("SPICE", lambda: run_spice(
                    tok_h, tok_r, found, self._workdir, self.spice_cache_dir,
                    self.spice_memory, self.resources_dir))
        return values


def score_corpus(hyps, refs, metrics: Iterable[str] = METRICS, **kwargs) -> Scores:
    """One-shot ``Scorer(metrics, **kwargs).score(hyps, refs)`` (starts and stops METEOR)."""
    score_kw = {k: kwargs.pop(k) for k in ("hyps_source", "refs_source") if k in kwargs}
    with Scorer(metrics, **kwargs) as scorer:
        return scorer.score(hyps, refs, **score_kw)

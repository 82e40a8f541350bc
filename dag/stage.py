"""The DAG framework every stage is built on.

A stage is a short class::

    class ImportDataset(Stage):
        stage = "import"                       # artifacts/<dataset>/import/
        splits = luigi.ListParameter(...)      # tunables, read from the [ImportDataset] section of luigi.cfg

        def requires(self): return {"world": BuildWorld()}
        def build(self, out):                  # `out` is a Transaction: write through it
            out.write_parquet("paths.parquet", df)

What the base gives every stage:

* **Stable paths.** Outputs live in ``<root>/<dataset>/<stage>/`` (sharded stages:
  ``<root>/<dataset>/<stage>_shards/<shard>/``) under the names the stage writes.
* **Fingerprints.** ``fingerprint = sha256(task family, significant parameters, the [dataset]
  config, the stage's code, the fingerprints of its requirements)``. The code is the stage's
  class and the helpers of its module, every project module reached from them through imports
  (transitively, found from the source, see ``code_closure``), the Python version and the
  installed versions of the third-party packages that closure imports (plus distributions a
  module loads by name, declared as ``FINGERPRINT_PACKAGES``). It is computed from code and
  configuration only, so it is known before anything runs, and it changes downstream whenever
  anything upstream changes.
* **Completeness** = a ``_stage.json`` marker exists, its fingerprint equals today's, every
  output it lists exists, and the *run ids* it recorded for its inputs are the run ids those
  inputs have now (so forcing an upstream stage with ``--rerun`` makes its downstream stale).
* **Atomic writes.** ``build`` writes into a private temporary directory; the marker is written
  last and the directory is swapped into place with ``os.rename``. A killed stage leaves either
  the previous complete artifact or none (plus a ``.tmp-*`` directory that is ignored and
  cleaned by the next run), never a half-written one that looks complete.
* **One builder per stage.** ``run`` holds an exclusive lock on ``<parent>/.lock-<name>``
  (``flock``) while it builds and commits, so processes sharing an artifact root (several
  ``--local-scheduler --no-lock`` runs, workers on several hosts) never build one stage at
  once. A process that finds the lock held logs who holds it and waits; once it has the lock
  it checks completeness again and does not rebuild what the other process committed.
* **Metadata.** Every Parquet file gets schema metadata ``pipeline`` (JSON of task, parameters,
  code fingerprint, input fingerprints); every HDF5 file gets a ``<name>.manifest.parquet``
  beside it; ``<root>/<dataset>/manifest.parquet`` lists every artifact of every stage.
* **Progress.** ``self.progress(done, total, what)`` feeds Luigi's status message and progress
  bar (visible in luigid's UI) and the log.

Framework code (this module) is deliberately *not* part of fingerprints: changing how
artifacts are stored must not silently invalidate every result.
"""
from __future__ import annotations

import ast
import atexit
import fcntl
import hashlib
import inspect
import json
import logging
import os
import re
import shutil
import socket
import sys
import time
import uuid
from pathlib import Path
from types import ModuleType
from typing import Any, ClassVar, Iterable

import luigi
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.atomic import atomic_text, atomic_write

log = logging.getLogger("luigi-interface")

MARKER = "_stage.json"
_PROCESS_START = time.time()
_COMPLETE: set[tuple[str, str]] = set()


class dataset(luigi.Config):  # noqa: N801  (luigi maps the class name to the [dataset] section)
    """Which dataset the DAG runs on, and where artifacts go."""

    name = luigi.ChoiceParameter(choices=["synthetic", "r2r"], default="synthetic",
                                 description="synthetic = the embedded world; r2r = real R2R data")
    data_dir = luigi.Parameter(default="../shared/data",
                               description="real-data directory (R2R/, FGR2R/, connectivity/, rooms/ ...); "
                                           "relative paths are relative to the working directory")
    root = luigi.Parameter(default="artifacts", description="artifact root")

    def dataset_dir(self) -> Path:
        return Path(self.root) / self.name

    def as_dict(self) -> dict:
        # data_dir is part of fingerprints only for real data: the embedded world never reads it.
        d = {"name": self.name}
        if self.name != "synthetic":
            d["data_dir"] = str(self.data_dir)
        return d


# ----------------------------------------------------------------------------- fingerprints

# Top-level packages whose source is part of fingerprints. ``dag`` (this framework) is not:
# see the module docstring.
PROJECT_PACKAGES = ("pipeline", "model", "tasks")
REPO_ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- code closure
#
# A stage's code is everything that can change its output: its own class and the module-level
# code around it, and every project module reached from there through imports, transitively.
# The closure is found statically (AST), so it is known before anything runs and costs one
# parse per file per process. Library modules (pipeline/, model/) count whole, with every
# import they contain (function-local ones too: a lazy import is still a dependency). Task
# modules count only in part: their stage classes are other stages, whose changes reach a
# downstream stage through its input fingerprints, so only their module-level helpers and the
# imports those helpers use are followed. Third-party packages count by installed version.

_FILE_INFO: dict[Path, tuple[dict, str]] = {}
_DEPS: dict[tuple[str, type | None], tuple[set[str], set[str]]] = {}
_MODFILE: dict[tuple[Path, str], Path | None] = {}
_EXTRA_FILES: dict[str, Path] = {}
_CLOSURE: dict[type, tuple[tuple[str, ...], tuple[str, ...]]] = {}
_DIST_VERSIONS: dict[str, str | None] = {}
_PKG_DISTS: dict[str, list[str]] | None = None

# Parsing ~200 source files costs most of a no-op ``All``; what the closure needs from a file
# is a small summary that depends on its text alone, so summaries are kept on disk, keyed by
# the sha256 of the text and the Python version (``<root>/.cache/code-summaries.json``).
_SUMMARY_VERSION = 1
_DISK: dict[str, dict] | None = None
_DISK_DIRTY = False  # summaries added since the cache was read


def _summary_cache_file() -> Path:
    return dataset().dataset_dir().parent / ".cache" / "code-summaries.json"


def _disk_cache() -> dict[str, dict]:
    global _DISK
    if _DISK is None:
        _DISK = {}
        try:
            doc = json.loads(_summary_cache_file().read_text())
            if doc.get("version") == [_SUMMARY_VERSION, sys.version]:
                _DISK = doc["summaries"]
        except (OSError, ValueError, KeyError, TypeError):
            pass  # no cache or an unreadable one: parse, and write a new one
    return _DISK


def save_code_cache() -> None:
    """Write new file summaries to the disk cache (atomic; registered to run at exit)."""
    global _DISK_DIRTY
    if not _DISK_DIRTY or _DISK is None:
        return
    try:
        path = _summary_cache_file()
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_text(path, json.dumps({"version": [_SUMMARY_VERSION, sys.version], "summaries": _DISK}))
        _DISK_DIRTY = False
    except OSError as e:  # a read-only root only costs the next process its parse
        log.debug("code summary cache not written: %s", e)


atexit.register(save_code_cache)


def _import_info(node: ast.Import | ast.ImportFrom) -> list:
    names = [[a.name, a.asname] for a in node.names]
    if isinstance(node, ast.Import):
        return ["import", None, 0, names]
    return ["from", node.module, node.level, names]


def _summarise(src: str, path: Path) -> dict:
    """What the closure reads from one file: per top-level statement its kind, name, line
    span, the names it uses and the imports nested in it; ``FINGERPRINT_PACKAGES``."""
    tree = ast.parse(src, filename=str(path))
    nodes, fp_pkgs = [], []
    for n in tree.body:
        first = min([n.lineno] + [d.lineno for d in getattr(n, "decorator_list", [])])
        item = {"span": [first, n.end_lineno]}
        if isinstance(n, (ast.Import, ast.ImportFrom)):
            item.update(kind="import", imp=_import_info(n))
        else:
            if isinstance(n, ast.ClassDef):
                item.update(kind="class", name=n.name)
            elif isinstance(n, (ast.Assign, ast.AnnAssign)):
                tg = n.targets if isinstance(n, ast.Assign) else [n.target]
                item.update(kind="assign", names=[t.id for t in tg if isinstance(t, ast.Name)])
                if "FINGERPRINT_PACKAGES" in item["names"] and isinstance(n, ast.Assign):
                    fp_pkgs += list(ast.literal_eval(n.value))
            else:
                item.update(kind="other")
            item["used"] = sorted({sub.id for sub in ast.walk(n) if isinstance(sub, ast.Name)})
            item["nested"] = [_import_info(sub) for sub in _imports_in([n])]
        nodes.append(item)
    return {"nodes": nodes, "fingerprint_packages": fp_pkgs}


def _parsed(path: Path) -> tuple[dict, str]:
    """(summary, source text) of a file; the summary from the disk cache when the text is known."""
    global _DISK_DIRTY
    if path not in _FILE_INFO:
        src = path.read_text()
        key = hashlib.sha256(src.encode()).hexdigest()
        cache = _disk_cache()
        if key not in cache:
            cache[key] = _summarise(src, path)
            _DISK_DIRTY = True
        _FILE_INFO[path] = (cache[key], src)
    return _FILE_INFO[path]


def _module_file(name: str) -> Path | None:
    """File of a project module (``a.b`` -> a/b.py or a/b/__init__.py), None if not one.
    Modules outside the project packages count when a stage lives in one or names one in
    ``code`` (``_EXTRA_FILES``: e.g. a user's own stage module)."""
    if name.split(".")[0] not in PROJECT_PACKAGES:
        return _EXTRA_FILES.get(name)
    key = (REPO_ROOT, name)
    if key not in _MODFILE:
        base = REPO_ROOT.joinpath(*name.split("."))
        _MODFILE[key] = next((f for f in (base / "__init__.py", base.with_suffix(".py")) if f.is_file()), None)
    return _MODFILE[key]


def _resolve_from(module: str | None, level: int, modname: str, is_pkg: bool) -> str:
    """Absolute module name of ``from <level dots><module> import ...`` inside ``modname``."""
    if not level:
        return module or ""
    parts = modname.split(".")
    pkg = parts if is_pkg else parts[:-1]
    pkg = pkg[: len(pkg) - (level - 1)]
    return ".".join(pkg + ([module] if module else []))


def _import_targets(imp: list, modname: str, is_pkg: bool) -> dict[str, str]:
    """{bound name: module or module.attribute} for one import statement (``_import_info``)."""
    kind, module, level, names = imp
    out: dict[str, str] = {}
    if kind == "import":
        for name, asname in names:
            out[asname or name.split(".")[0]] = name
    else:
        base = _resolve_from(module, level, modname, is_pkg)
        for name, asname in names:
            out[asname or name] = f"{base}.{name}" if name != "*" else base
    return out


def _as_modules(target: str) -> list[str]:
    """A dotted import target -> the project modules it executes (parents included).

    ``pipeline.perception.lift`` -> [pipeline, pipeline.perception, pipeline.perception.lift];
    ``pipeline.perception.lift.lift_boxes`` -> the same (the last part is an attribute)."""
    parts = target.split(".")
    mods = []
    for i in range(1, len(parts) + 1):
        name = ".".join(parts[:i])
        if _module_file(name) is not None:
            mods.append(name)
        elif i > 1:
            break
    return mods


def _imports_in(stmts: list[ast.stmt]) -> Iterable[ast.Import | ast.ImportFrom]:
    """Import statements among ``stmts`` and every statement nested in them. Imports are
    statements, so only statement bodies are searched (10x faster than ``ast.walk``)."""
    for n in stmts:
        if isinstance(n, (ast.Import, ast.ImportFrom)):
            yield n
            continue
        for field in ("body", "orelse", "finalbody", "handlers", "cases"):
            sub = getattr(n, field, None)
            if isinstance(sub, list):
                yield from _imports_in(sub)


def _is_task_class(mod: ModuleType | None, name: str) -> bool:
    obj = getattr(mod, name, None) if mod is not None else None
    return isinstance(obj, type) and issubclass(obj, luigi.Task)


def _module_deps(name: str, keep_task: type | None = None) -> tuple[set[str], set[str]]:
    """(project modules, third-party top-level names) that module ``name``'s counted code imports.

    Library modules: every import statement anywhere in the file. Task modules: the imports
    used by the code that counts (module-level helpers, plus ``keep_task``'s own classes)."""
    key = (name, keep_task)
    if key in _DEPS:
        p, t = _DEPS[key]
        return set(p), set(t)
    _DEPS[key] = _module_deps_uncached(name, keep_task)
    return _module_deps(name, keep_task)


def _counted_nodes(summary: dict, mod: ModuleType | None, keep_task: type | None) -> list[dict]:
    """The top-level statements of a task module that count for ``keep_task`` (None: for none of
    its stages): every statement but the stage classes outside ``keep_task``'s MRO and the
    assignments it names in ``source_exclude``."""
    keep_mro = set(keep_task.__mro__) if keep_task is not None else set()
    skip = set(getattr(keep_task, "source_exclude", ())) if keep_task is not None else set()
    kept = []
    for node in summary["nodes"]:
        if node["kind"] == "class" and _is_task_class(mod, node["name"]) \
                and getattr(mod, node["name"]) not in keep_mro:
            continue
        if skip and node["kind"] == "assign" and any(t in skip for t in node["names"]):
            continue
        kept.append(node)
    return kept


def _module_deps_uncached(name: str, keep_task: type | None) -> tuple[set[str], set[str]]:
    path = _module_file(name)
    summary, _ = _parsed(path)
    is_pkg = path.name == "__init__.py"
    nodes = summary["nodes"]
    if not _defines_tasks(name):
        imps = [n["imp"] for n in nodes if n["kind"] == "import"] + [i for n in nodes for i in n.get("nested", ())]
        return _split_targets(t for i in imps for t in _import_targets(i, name, is_pkg).values())
    bindings = {}
    for node in nodes:
        if node["kind"] == "import":
            bindings.update(_import_targets(node["imp"], name, is_pkg))
    kept = [n for n in _counted_nodes(summary, sys.modules.get(name), keep_task) if n["kind"] != "import"]
    used = {u for node in kept for u in node["used"]}
    targets = [t for k, t in bindings.items() if k in used]
    # imports inside kept functions and classes are dependencies wherever they are used
    for node in kept:
        for imp in node["nested"]:
            targets += list(_import_targets(imp, name, is_pkg).values())
    # a task class imported from another task module is a requirement, not code
    targets = [t for t in targets if not _names_task_class(t)]
    return _split_targets(targets)


def _names_task_class(target: str) -> bool:
    mod, _, attr = target.rpartition(".")
    return bool(mod) and _defines_tasks(mod) and _is_task_class(sys.modules.get(mod), attr)


def _defines_tasks(name: str) -> bool:
    """A module that defines stages (``tasks.*``, a user's stage module): counted in part."""
    mod = sys.modules.get(name)
    return name.split(".")[0] == "tasks" or (mod is not None and any(
        isinstance(o, type) and issubclass(o, luigi.Task) and o.__module__ == name for o in vars(mod).values()))


def _register_file(mod: ModuleType) -> None:
    if mod.__name__.split(".")[0] not in PROJECT_PACKAGES and getattr(mod, "__file__", None):
        _EXTRA_FILES[mod.__name__] = Path(mod.__file__).resolve()


def _split_targets(targets: Iterable[str]) -> tuple[set[str], set[str]]:
    proj, third = set(), set()
    for t in targets:
        top = t.split(".")[0]
        if top in PROJECT_PACKAGES or top in _EXTRA_FILES:
            proj.update(_as_modules(t))
        elif top and top != "dag" and top not in sys.stdlib_module_names and top != "__future__":
            third.add(top)
    return proj, third


def code_closure(cls: type) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(project modules, third-party top-level import names) a stage's code reaches.

    Starts from the stage's own module (its class and the helpers around it) and its declared
    ``code`` modules (for what an import cannot show, e.g. a module named in a string)."""
    if cls in _CLOSURE:
        return _CLOSURE[cls]
    own = cls.__module__
    _register_file(sys.modules[own])
    declared = cls.__dict__.get("code", ())
    declared = list(declared) if isinstance(declared, (tuple, list)) else []
    for m in declared:
        _register_file(m)
    proj, third = _module_deps(own, keep_task=cls)
    for m in declared:
        proj.update(_as_modules(m.__name__))
    seen: set[str] = set()
    todo = sorted(proj - {own})
    while todo:
        m = todo.pop()
        if m in seen or m == own or m == "tasks":  # tasks/__init__ only registers the stages
            continue
        seen.add(m)
        p, t = _module_deps(m)
        third |= t
        todo += sorted(p - seen)
    _CLOSURE[cls] = (tuple(sorted(seen)), tuple(sorted(third)))
    return _CLOSURE[cls]


def _closure_runtime_packages(modules: Iterable[str]) -> set[str]:
    """Distributions a module loads by name at run time (``FINGERPRINT_PACKAGES = (...)``),
    e.g. the spaCy model package, which no import statement names."""
    out: set[str] = set()
    for m in modules:
        out.update(_parsed(_module_file(m))[0]["fingerprint_packages"])
    return out


def package_versions(import_names: Iterable[str], dists: Iterable[str] = ()) -> dict[str, str | None]:
    """{distribution: installed version} for top-level import names and distribution names."""
    global _PKG_DISTS
    from importlib import metadata

    names = sorted(set(import_names))
    wanted = set(dists)
    for n in names:
        # most distributions are named like their import; scanning every installed RECORD
        # (packages_distributions) costs seconds, so it is the fallback only
        guess = [d for d in (IMPORT_DISTS.get(n, n), n.replace("_", "-")) if _dist_version(d) is not None]
        if guess:
            wanted.add(guess[0])
            continue
        if _PKG_DISTS is None:
            _PKG_DISTS = metadata.packages_distributions()
        wanted.update(_PKG_DISTS.get(n, [n]))
    return {d: _dist_version(d) for d in sorted(wanted)}


# import names whose distribution is named otherwise (others are found by their own name)
IMPORT_DISTS = {"PIL": "pillow", "open3d": "open3d-cpu", "yaml": "PyYAML", "sklearn": "scikit-learn"}


def _dist_version(dist: str) -> str | None:
    from importlib import metadata

    if dist not in _DIST_VERSIONS:
        try:
            _DIST_VERSIONS[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            _DIST_VERSIONS[dist] = None
    return _DIST_VERSIONS[dist]


_FILE_HASH: dict[str, str] = {}


def _segment(lines: list[str], node: dict) -> str:
    """The whole source lines of a top-level statement, decorators included."""
    first, last = node["span"]
    return "\n".join(lines[first - 1:last])


def clear_code_caches() -> None:
    """Forget parsed sources, closures and hashes (for tools and tests that edit source files
    within one process; a new process always starts empty)."""
    for c in (_FILE_INFO, _MODFILE, _DEPS, _CLOSURE, _FILE_HASH, _STAGE_SRC):
        c.clear()


def module_file_hash(name: str) -> str:
    """sha256 of a module's counted code: a library module's file; a task module's
    module-level code without its stage classes (those are stages of their own)."""
    if name not in _FILE_HASH:
        path = _module_file(name)
        if _defines_tasks(name):
            summary, src = _parsed(path)
            mod = sys.modules.get(name)
            lines = src.splitlines()
            kept = [_segment(lines, n) for n in _counted_nodes(summary, mod, None)]
            data = "\n".join(kept).encode()
        else:
            data = path.read_bytes()
        _FILE_HASH[name] = hashlib.sha256(data).hexdigest()
    return _FILE_HASH[name]


_COMMIT: list[str] = []


def source_commit() -> str:
    """``git describe``-like id of the source tree: the commit, ``+dirty`` with uncommitted
    changes to tracked files; "" outside a git checkout. Once per process."""
    if not _COMMIT:
        import subprocess

        def git(*args):
            try:
                return subprocess.run(["git", "-C", str(Path(__file__).resolve().parents[1]), *args],
                                      capture_output=True, text=True, timeout=10).stdout.strip()
            except (OSError, subprocess.SubprocessError):
                return ""
        sha = git("rev-parse", "--short=12", "HEAD")
        _COMMIT.append(sha + ("+dirty" if sha and git("status", "--porcelain", "--untracked-files=no") else ""))
    return _COMMIT[0]


_STAGE_SRC: dict[type, str] = {}


def stage_source(cls: type) -> str:
    """Source of a task module minus the *other* task classes it defines.

    Several small stages may share a module; editing one must not rerun its siblings, but
    a change to a module-level helper, or to a base class, counts for every stage using it.
    """
    if cls in _STAGE_SRC:
        return _STAGE_SRC[cls]

    mod = sys.modules[cls.__module__]
    summary, src = _parsed(Path(inspect.getfile(mod)).resolve())
    lines = src.splitlines()
    _STAGE_SRC[cls] = "\n".join(_segment(lines, n) for n in _counted_nodes(summary, mod, cls))
    return _STAGE_SRC[cls]


def _jsonable(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict) or hasattr(v, "items"):
        return {str(k): _jsonable(x) for k, x in sorted(dict(v).items())}
    if isinstance(v, (str, int, float, bool)) or v is None:
        return v
    return str(v)


def _flatten_requires(req: Any) -> dict[str, "Stage"]:
    """requires() may return a task, a list or a dict; name every requirement."""
    if req is None:
        return {}
    if isinstance(req, luigi.Task):
        return {"input": req}
    if isinstance(req, dict):
        out = {}
        for k, v in req.items():
            sub = _flatten_requires(v)
            out.update({k if n == "input" else f"{k}.{n}": t for n, t in sub.items()})
        return out
    out = {}
    for i, v in enumerate(req):
        for n, t in _flatten_requires(v).items():
            out[f"{i}" if n == "input" else f"{i}.{n}"] = t
    return out


def external_signature(paths: Iterable[Path]) -> list:
    """(path, size, mtime_ns) of every file under the given paths; missing paths recorded as such."""
    sig = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            files = sorted(f for f in p.rglob("*") if f.is_file())
        else:
            files = [p]
        for f in files:
            try:
                st = f.stat()
                sig.append([str(f), st.st_size, st.st_mtime_ns])
            except FileNotFoundError:
                sig.append([str(f), None, None])
    return sig


def read_marker(stage_dir: Path) -> dict | None:
    try:
        return json.loads((stage_dir / MARKER).read_text())
    except (FileNotFoundError, json.JSONDecodeError, NotADirectoryError):
        return None


# ----------------------------------------------------------------------------- the stage


class Stage(luigi.Task):
    """Base class of every pipeline stage (see the module docstring)."""

    stage: ClassVar[str] = ""
    code: ClassVar[tuple[ModuleType, ...]] = ()
    shard_key: ClassVar[str | None] = None  # name of the parameter that names a shard (sharded stages)
    # Module-level tables left out of the stage's source fingerprint because a parameter picks
    # one entry of them (e.g. the speaker VARIANTS): the stage puts the entry it uses in
    # fingerprint_extra() instead, so adding a variant does not rerun the others.
    source_exclude: ClassVar[tuple[str, ...]] = ()

    rerun = luigi.BoolParameter(default=False, significant=False, positional=False,
                                description="force this stage (and so its downstream) to run again")

    # ------------------------------------------------------------ paths
    def stage_dir(self) -> Path:
        base = dataset().dataset_dir()
        if self.shard_key:
            return base / f"{self.stage}_shards" / str(getattr(self, self.shard_key))
        return base / self.stage

    def path(self, name: str) -> Path:
        """Path of one of this stage's (committed) outputs."""
        return self.stage_dir() / name

    def _reqs(self) -> dict[str, "Stage"]:
        """{name: requirement}, once per instance: instantiating a luigi task resolves every
        parameter against the configuration, and fingerprint / complete / provenance all ask."""
        r = self.__dict__.get("_reqs_cache")
        if r is None:
            r = self.__dict__["_reqs_cache"] = _flatten_requires(self.requires())
        return r

    def input_dirs(self) -> dict[str, Path]:
        return {k: t.stage_dir() for k, t in self._reqs().items()}

    # ------------------------------------------------------------ identity
    def params_dict(self) -> dict:
        return {k: _jsonable(v) for k, v in self.param_kwargs.items()
                if self.get_params_dict()[k].significant}

    def get_params_dict(self) -> dict[str, luigi.Parameter]:
        return dict(self.get_params())

    def code_closure(self) -> tuple[tuple[str, ...], tuple[str, ...]]:
        """(project modules, third-party import names) this stage's code reaches."""
        return code_closure(type(self))

    def code_fp(self) -> str:
        """The stage's own source (its class and the module-level code around it, not the
        other stages defined in the same module), every project module in its import closure,
        the Python version and the installed versions of the third-party packages it reaches."""
        fp = self.__dict__.get("_code_fp")
        if fp is None:
            mods, third = self.code_closure()
            doc = {
                "source": hashlib.sha256(stage_source(type(self)).encode()).hexdigest(),
                "modules": {m: module_file_hash(m) for m in mods},
                "python": sys.version.split()[0],
                "packages": package_versions(third, _closure_runtime_packages(mods + (type(self).__module__,))),
            }
            fp = hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()
            self.__dict__["_code_fp"] = fp
        return fp

    def fingerprint(self) -> str:
        fp = self.__dict__.get("_fp")
        if fp is None:
            doc = {
                "task": self.get_task_family(),
                "params": self.params_dict(),
                "dataset": dataset().as_dict(),
                "code": self.code_fp(),
                "inputs": {k: t.fingerprint() for k, t in sorted(self._reqs().items())},
                "external": external_signature(self.external_inputs()),
            }
            extra = self.fingerprint_extra()
            if extra:  # only when present: stages without extras keep their fingerprints
                doc["extra"] = _jsonable(extra)
            fp = hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()
            self.__dict__["_fp"] = fp
        return fp

    def fingerprint_extra(self) -> dict:
        """What the stage reads from its ``source_exclude`` tables (part of the fingerprint)."""
        return {}

    def external_inputs(self) -> list[Path]:
        """Files/directories outside the artifact tree that this stage reads (real datasets,
        checkpoints). Their sizes and modification times are part of the fingerprint, the
        way make treats sources."""
        return []

    def provenance(self) -> dict:
        reqs = self._reqs()
        return {
            "task": self.get_task_family(),
            "params": self.params_dict(),
            "dataset": dataset().as_dict(),
            "code_fingerprint": self.code_fp(),
            "input_fingerprints": {k: t.fingerprint() for k, t in sorted(reqs.items())},
            "fingerprint": self.fingerprint(),
        }

    # ------------------------------------------------------------ completeness
    def _forced(self, _seen: set | None = None) -> bool:
        """True while a --rerun asked for this stage or anything upstream has not happened yet."""
        # Memoised: the DAG shares ancestors (ImportDataset is reached along hundreds of paths),
        # so an unmemoised walk is exponential in its depth. A stage with no --rerun anywhere
        # upstream can never become forced; a walk visits each stage once.
        if self.__dict__.get("_never_forced"):
            return False
        seen = set() if _seen is None else _seen
        if self.task_id in seen:
            return False  # fully walked earlier in this call, found nothing
        seen.add(self.task_id)
        if self.rerun:
            m = read_marker(self.stage_dir())
            if m is None or m.get("created", 0) < _PROCESS_START:
                return True
        reqs = list(self._reqs().values())
        if any(t._forced(seen) for t in reqs):
            return True
        if not self.rerun and all(t.__dict__.get("_never_forced") for t in reqs):
            self.__dict__["_never_forced"] = True
        return False

    def complete(self) -> bool:
        # Recursive: a stage whose (transitive) input is stale is stale too, so asking `All`
        # finds a change anywhere upstream. Only positive answers are cached (per process):
        # a complete stage stays complete while this process runs, an incomplete one may not.
        if self._forced():
            return False
        key = (self.task_id, self.fingerprint())
        if key in _COMPLETE:
            return True
        if self._complete_here() and all(t.complete() for t in self._reqs().values()):
            _COMPLETE.add(key)
            _after_complete(self)
            return True
        return False

    def _complete_here(self) -> bool:
        sd = self.stage_dir()
        m = read_marker(sd)
        if m is None or m.get("fingerprint") != self.fingerprint():
            return False
        if not all((sd / o["path"]).exists() for o in m.get("outputs", [])):
            return False
        for name, t in self._reqs().items():
            im = read_marker(t.stage_dir())
            if im is None or m.get("input_runs", {}).get(name) != im.get("run_id"):
                return False
        return True

    def output(self):
        return luigi.LocalTarget(str(self.stage_dir() / MARKER))

    def work_dir(self) -> Path | None:
        """Scratch directory that outlives a killed build (training checkpoints to resume
        from), or None: ``<dataset>/.work/<stage dir name>-<fingerprint[:16]>``. Once the stage
        commits, it goes, and so do its siblings of other fingerprints (checkpoints of another
        code or configuration, which this stage can never resume)."""
        return None

    # ------------------------------------------------------------ running
    def build(self, out: "Transaction") -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def run(self):
        from dag.config_check import check_task

        check_task(self)  # a parameter out of range fails here, before anything is written
        with StageLock(self) as lock:
            # Another process may have committed this stage since the scheduler found it
            # incomplete (while we waited for the lock, or just before): building it again
            # would replace its run id under the downstream stages that process builds on it.
            if not self._forced() and self._complete_here():
                log.info("%s: committed by %s meanwhile (run %s): not rebuilding", self,
                         lock.holder or "another process", (read_marker(self.stage_dir()) or {}).get("run_id"))
                return
            t0 = time.time()
            self.__dict__["_build_t0"] = t0  # the marker records the build's wall time (a measurement, not an input)
            with Transaction(self) as tx:
                self.build(tx)
            log.info("%s finished in %.1f s -> %s", self, time.time() - t0, self.stage_dir())
            _remove_work_dirs(self)  # under the lock: a forced rebuild by another process may reuse it next
        update_manifest(dataset().dataset_dir())

    _last_progress = 0.0
    _last_progress_log = 0.0

    def progress_fraction(self, msg: str, frac: float) -> None:
        """Progress callback in the ``(message, fraction)`` style some library functions use."""
        self.progress(int(round(1000 * frac)), 1000, msg)

    def progress(self, done: int, total: int, what: str = "") -> None:
        """Report progress to Luigi (status message + percentage), throttled to ~2/s, and to the
        log every ~15 s (a ``--local-scheduler`` run has no other place to show it)."""
        now = time.time()
        if done < total and now - self._last_progress < 0.5:
            return
        self._last_progress = now
        pct = 100.0 * done / max(total, 1)
        msg = f"{what} {done}/{total}".strip()
        if now - self._last_progress_log >= 15.0:
            self._last_progress_log = now
            log.info("%s: %s (%.0f %%)", self.get_task_family(), msg, pct)
        try:
            self.set_status_message(msg)
            self.set_progress_percentage(round(pct, 1))
        except Exception:  # no scheduler callback outside a worker (e.g. direct calls in tests)
            pass


# ----------------------------------------------------------------------------- transactions


class Transaction:
    """A private temp directory that becomes the stage directory on success, atomically."""

    def __init__(self, task: Stage):
        self.task = task
        self.final = task.stage_dir()
        self.final.parent.mkdir(parents=True, exist_ok=True)
        self.dir = self.final.parent / f".tmp-{self.final.name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.meta = json.dumps(task.provenance(), sort_keys=True)
        self.outputs: list[dict] = []

    def __enter__(self) -> "Transaction":
        _clean_stale_tmp(self.final)
        self.dir.mkdir(parents=True)
        return self

    def path(self, name: str) -> Path:
        """Where to write output `name` (a relative path; sub-directories are created)."""
        p = self.dir / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def write_parquet(self, name: str, df: pd.DataFrame, schema: pa.Schema | None = None) -> Path:
        p = self.path(name)
        table = pa.Table.from_pandas(df, schema=schema, preserve_index=False)
        write_table_with_meta(table, p, self.meta)
        return p

    def write_json(self, name: str, obj: Any) -> Path:
        p = self.path(name)
        p.write_text(json.dumps(obj, indent=1, sort_keys=True, default=str))
        return p

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None:
            shutil.rmtree(self.dir, ignore_errors=True)
            return False
        try:
            self._finalise()
        except BaseException:
            # a commit that fails (disk full writing the marker, a refused rename) leaves what was there
            shutil.rmtree(self.dir, ignore_errors=True)
            raise
        return False

    def _finalise(self) -> None:
        files = sorted(p for p in self.dir.rglob("*") if p.is_file())
        for p in files:
            if p.suffix == ".parquet":
                stamp_parquet(p, self.meta)
        for p in files:
            if p.suffix in (".h5", ".hdf5") and not p.with_suffix(".manifest.parquet").exists():
                write_table_with_meta(pa.Table.from_pandas(h5_manifest(p), preserve_index=False),
                                      p.with_suffix(".manifest.parquet"), self.meta)
        files = sorted(p for p in self.dir.rglob("*") if p.is_file())
        outputs = [{"path": str(p.relative_to(self.dir)), "rows": artifact_rows(p),
                    "bytes": p.stat().st_size} for p in files]
        reqs = self.task._reqs()
        input_runs = {k: (read_marker(t.stage_dir()) or {}).get("run_id") for k, t in reqs.items()}
        marker = {
            **json.loads(self.meta),
            "run_id": uuid.uuid4().hex,
            "created": time.time(),
            "build_seconds": round(time.time() - self.task.__dict__.get("_build_t0", time.time()), 3),
            # what made it (facts for documents, not inputs: neither is in the fingerprint)
            "commit": source_commit(),
            "profile": os.environ.get("LUIGI_CONFIG_PATH") or "luigi.cfg",
            "stage": self.task.stage,
            "task_id": self.task.task_id,
            "input_runs": input_runs,
            "outputs": outputs,
        }
        (self.dir / MARKER).write_text(json.dumps(marker, indent=1, sort_keys=True))
        # Swap directories: between the two renames there is no stage dir, i.e. "incomplete".
        trash = None
        if self.final.exists():
            # named like a build's temp dir (pid included): a kill right after the swap leaves
            # it behind, and the next run of this stage, or the next completeness check, removes it
            trash = self.final.parent / f".tmp-old-{self.final.name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
            os.rename(self.final, trash)
        try:
            os.rename(self.dir, self.final)
        except BaseException:
            if trash is not None:  # put the previous complete artifact back
                os.rename(trash, self.final)
            raise
        if trash is not None:
            shutil.rmtree(trash, ignore_errors=True)


def _tmp_dirs(final: Path) -> list[tuple[Path, int]]:
    """(dir, pid) of this stage's build and swap temp dirs: ``.tmp-<name>-<pid>-<hex>``,
    ``.tmp-old-<name>-<pid>-<hex>``; exactly this name (a glob would also match a stage whose
    name ends in this one's)."""
    pat = re.compile(r"\.tmp-(?:old-)?" + re.escape(final.name) + r"-(\d+)-[0-9a-f]+")
    try:
        names = os.listdir(final.parent)
    except FileNotFoundError:
        return []
    return [(final.parent / n, int(m.group(1))) for n in names if (m := pat.fullmatch(n))]


def _clean_stale_tmp(final: Path) -> None:
    """Remove temp dirs of earlier killed runs of this stage (their pid no longer exists)."""
    for d, pid in _tmp_dirs(final):
        if pid != os.getpid() and pid_alive(pid):
            continue
        shutil.rmtree(d, ignore_errors=True)


class StageLock:
    """Exclusive ``flock`` on ``<parent>/.lock-<name>``, held while one stage builds and commits.

    The lock file holds its holder (pid, host, task, since) for a waiting process to report;
    the kernel drops the lock when the holder dies, however it dies, so a killed build never
    blocks the next one. The file itself stays (deleting a lock file others may hold open
    would let two processes lock two different files)."""

    def __init__(self, task: Stage):
        self.task = task
        final = task.stage_dir()
        self.path = final.parent / f".lock-{final.name}"
        self.holder = ""  # who held the lock when we found it taken ("" = it was free)
        self._f = None

    def __enter__(self) -> "StageLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "a+")
        try:
            fcntl.flock(self._f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.holder = self._read_holder()
            what = f"{self.holder} to finish {self.path.parent / self.path.name[len('.lock-'):]}"
            log.info("%s: waiting for %s", self.task, what)
            try:
                self.task.set_status_message(f"waiting for {what}")
            except Exception:  # no scheduler callback outside a worker
                pass
            t0 = time.time()
            fcntl.flock(self._f, fcntl.LOCK_EX)
            log.info("%s: lock free after %.1f s", self.task, time.time() - t0)
        self._f.seek(0)
        self._f.truncate()
        self._f.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "task": self.task.task_id,
                                  "since": time.strftime("%Y-%m-%d %H:%M:%S")}))
        self._f.flush()
        return self

    def _read_holder(self) -> str:
        try:
            self._f.seek(0)
            h = json.loads(self._f.read() or "{}")
            return f"pid {h['pid']} on {h['host']} (building {h['task']} since {h['since']})"
        except (ValueError, KeyError, OSError):
            return "another process"

    def __exit__(self, *exc) -> bool:
        try:
            self._f.truncate(0)
        finally:
            self._f.close()  # closing drops the lock
        return False


def try_stage_lock(task: Stage):
    """The stage's lock file, locked, or None when another process holds it (no waiting)."""
    final = task.stage_dir()
    path = final.parent / f".lock-{final.name}"
    try:
        f = open(path, "a+")
    except OSError:
        return None
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        return None
    return f


def _work_dirs(task: Stage) -> list[Path]:
    """The stage's scratch dir and its siblings of other fingerprints (see ``Stage.work_dir``)."""
    wd = task.work_dir()
    if wd is None:
        return []
    prefix = wd.name.rsplit("-", 1)[0]
    try:
        names = os.listdir(wd.parent)
    except FileNotFoundError:
        return []
    return [wd.parent / n for n in names if n == wd.name or n.rsplit("-", 1)[0] == prefix]


def _remove_work_dirs(task: Stage) -> None:
    for d in _work_dirs(task):
        shutil.rmtree(d, ignore_errors=True)


def _after_complete(task: Stage) -> None:
    """Once per process per complete stage: the manifest catches up with a commit it missed,
    and debris a killed run left (a temp dir after the swap, the scratch dirs of a build that
    committed) goes, unless another process holds the stage's lock."""
    _manifest_catch_up(task)
    final = task.stage_dir()
    if not _tmp_dirs(final) and not _work_dirs(task):
        return
    f = try_stage_lock(task)
    if f is None:
        return
    try:
        _clean_stale_tmp(final)
        _remove_work_dirs(task)
    finally:
        f.close()


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        return True
    except ProcessLookupError:
        return False
    except PermissionError:
        return True


# ----------------------------------------------------------------------------- artifact helpers


def write_table_with_meta(table: pa.Table, path: Path, meta_json: str) -> None:
    md = dict(table.schema.metadata or {})
    md[b"pipeline"] = meta_json.encode()
    atomic_write(path, lambda tmp: pq.write_table(table.replace_schema_metadata(md), tmp))


def stamp_parquet(path: Path, meta_json: str) -> None:
    """Give a Parquet file written by library code the `pipeline` metadata (rewrite if missing)."""
    md = pq.read_schema(path).metadata or {}
    if md.get(b"pipeline") == meta_json.encode():
        return
    write_table_with_meta(pq.read_table(path), path, meta_json)


def h5_manifest(path: Path) -> pd.DataFrame:
    """One row per HDF5 dataset: key, shape, dtype — so pandas users see inside without h5py."""
    import h5py

    rows: list[dict] = []

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset):
            rows.append({"key": name, "shape": list(obj.shape), "dtype": str(obj.dtype)})

    with h5py.File(path, "r") as f:
        f.visititems(visit)
    return pd.DataFrame(rows, columns=["key", "shape", "dtype"])


def artifact_rows(path: Path) -> int | None:
    if path.suffix == ".parquet":
        return pq.ParquetFile(path).metadata.num_rows
    if path.suffix in (".h5", ".hdf5"):
        import h5py

        n = 0

        def count(_, obj):
            nonlocal n
            n += isinstance(obj, h5py.Dataset)

        with h5py.File(path, "r") as f:
            f.visititems(count)
        return n
    if path.suffix == ".json" and path.stat().st_size < 50_000_000:
        try:
            obj = json.loads(path.read_text())
            return len(obj) if isinstance(obj, (list, dict)) else None
        except json.JSONDecodeError:
            return None
    return None


def _subdirs(p: Path) -> list[Path]:
    """Visible sub-directories of ``p``, sorted; [] when ``p`` vanished meanwhile."""
    try:
        with os.scandir(p) as it:
            return sorted(Path(e.path) for e in it if not e.name.startswith(".") and e.is_dir())
    except (FileNotFoundError, NotADirectoryError):
        return []


def _stage_markers(ds_dir: Path) -> list[Path]:
    """Markers of committed stages (``<stage>/MARKER``, then ``<stage>_shards/<shard>/MARKER``).

    Not ``Path.glob``: other workers commit transactions (rename ``.tmp-*`` directories) while
    we look, and glob raises FileNotFoundError on a directory that vanished under it (seen in a
    ``--workers 2`` run). Hidden directories (``.tmp-*``, ``.work``) are never stages."""
    top, nested = [], []
    for d in _subdirs(ds_dir):
        if (d / MARKER).is_file():
            top.append(d / MARKER)
        nested += [s / MARKER for s in _subdirs(d) if (s / MARKER).is_file()]
    return top + sorted(nested)


def update_manifest(ds_dir: Path) -> pd.DataFrame:
    """Rebuild <dataset>/manifest.parquet from every stage marker (under a file lock)."""
    ds_dir.mkdir(parents=True, exist_ok=True)
    with open(ds_dir / ".manifest.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        # only the lock holder writes the manifest: a temp file of it found now is a killed
        # writer's (pipeline.atomic names them .{name}.{random}.tmp)
        for t in [*ds_dir.glob(".manifest.parquet.*.tmp"), ds_dir / "manifest.parquet.part"]:
            t.unlink(missing_ok=True)
        rows = []
        for marker in _stage_markers(ds_dir):
            m = read_marker(marker.parent)
            if m is None:
                continue
            for o in m["outputs"]:
                rows.append({
                    "stage": m.get("stage", marker.parent.name),
                    "task": m["task"],
                    "path": str((marker.parent / o["path"]).relative_to(ds_dir)),
                    "rows": o["rows"],
                    "bytes": o.get("bytes"),
                    "fingerprint": m["fingerprint"],
                    "created": pd.Timestamp(m["created"], unit="s", tz="UTC"),
                })
        df = pd.DataFrame(rows, columns=["stage", "task", "path", "rows", "bytes", "fingerprint", "created"])
        df["rows"] = df["rows"].astype("Int64")
        meta = json.dumps({"task": "manifest", "params": {}, "dataset": dataset().as_dict()})
        write_table_with_meta(pa.Table.from_pandas(df, preserve_index=False), ds_dir / "manifest.parquet", meta)
        return df


class ShardedStage(Stage):
    """A stage computed per shard (one Luigi task per scan), then merged into one artifact.

    Shards are *static* requirements: ``shards()`` must name them from configuration and
    external inputs alone (the embedded world's scan ids are a pure function of its config;
    real scans are listed by the connectivity directory), so the whole DAG is known before
    anything runs, any number of workers (``--workers N``, or many machines against one
    luigid) can pick shards up, and a changed shard makes the merge stale through the usual
    fingerprint and run-id checks. Subclasses implement ``upstream()``, ``shards()`` and
    ``merge(out, shards)``.
    """

    def upstream(self) -> dict:
        return {}

    def shards(self) -> list[Stage]:  # pragma: no cover - abstract
        raise NotImplementedError

    def requires(self):
        return {**self.upstream(), "shards": self.shards()}

    def build(self, out: "Transaction") -> None:
        self.merge(out, self.shards())

    def merge(self, out: "Transaction", shards: list[Stage]) -> None:  # pragma: no cover - abstract
        raise NotImplementedError


def _manifest_catch_up(task) -> None:
    """A complete stage committed after the manifest was last written (its manifest update
    failed, e.g. on a full disk): rebuild the manifest now, so it never stays stale."""
    ds = dataset().dataset_dir()
    try:
        man = ds / "manifest.parquet"
        marker = task.stage_dir() / MARKER
        if not man.exists() or man.stat().st_mtime_ns < marker.stat().st_mtime_ns:
            update_manifest(ds)
    except OSError as e:
        log.warning("manifest not updated: %s", e)

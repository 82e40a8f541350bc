"""Range checks of stage parameters (``luigi.cfg`` values), reported as InputError.

Luigi parses a value by its parameter type only: ``iterations = -5`` or ``score_threshold =
1.5`` reach the stage, which then fails deep inside (or, worse, runs and writes nothing
useful). :data:`RANGES` states the valid range of every numeric tunable; a bad value is an
``InputError(file, "[Section]", option, expected, got)`` where ``file`` is the configuration
file that set the value (the last one of luigi's config paths holding it), or
``command line`` when the value came from there.

Two entry points:

* :func:`check_task` -- one task instance (what a stage checks before it builds);
* :func:`check_config` -- every section of the loaded configuration, without building any
  task (``python -m dag.config_check`` runs it: a pre-flight before a long DAG).
"""
from __future__ import annotations

import configparser
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import luigi
from luigi.configuration import get_config

from pipeline.errors import InputError


@dataclass(frozen=True)
class Range:
    """``lo <= v <= hi`` (``<`` where open); ``pair``: a ``[low, high]`` list, both in range,
    ``low <= high``. ``None`` is accepted where the parameter is optional (a profile default)."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    pair: bool = False

    def describe(self) -> str:
        if self.lo is not None and self.hi is not None:
            span = f"in {'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}"
        elif self.lo is not None:
            span = f"{'>' if self.lo_open else '>='} {self.lo:g}"
        elif self.hi is not None:
            span = f"{'<' if self.hi_open else '<='} {self.hi:g}"
        else:
            span = "finite"
        return f"[low, high] with low <= high, both {span}" if self.pair else f"a number {span}"

    def _ok(self, v) -> bool:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            return False
        if self.lo is not None and (v <= self.lo if self.lo_open else v < self.lo):
            return False
        if self.hi is not None and (v >= self.hi if self.hi_open else v > self.hi):
            return False
        return True

    def ok(self, v) -> bool:
        if v is None:
            return True
        if self.pair:
            return (isinstance(v, (list, tuple)) and len(v) == 2 and all(self._ok(x) for x in v)
                    and v[0] <= v[1])
        return self._ok(v)


GE0, GE1, POS, PROB = Range(0), Range(1), Range(0, lo_open=True), Range(0, 1)
FRACTION = Range(0, 1, hi_open=True)  # dropout-like: 1 would drop everything

# Section (task family) -> option -> valid range. Families that share a section's values
# (the per-scan shards get their parameters from the merge stage) are in SECTION_OF.
RANGES: dict[str, dict[str, Range]] = {
    "BuildWorld": {
        "seed": GE0, "n_train_houses": GE1, "n_unseen_houses": GE0, "n_test_houses": GE0,
        "rooms_per_house": Range(1, pair=True), "viewpoints_per_house": Range(2, pair=True),
        "train_paths_per_house": GE0, "val_seen_paths_per_house": GE0, "val_unseen_paths_per_house": GE0,
        "test_paths_per_house": GE0, "instructions_per_path": GE1, "path_viewpoints": Range(2, pair=True),
        "path_distance": Range(0, lo_open=True, pair=True), "max_edge_distance": POS, "wall_thickness": POS,
        "room_area": Range(0, lo_open=True, pair=True), "hallway_prob": PROB, "extra_door_prob": PROB,
        "color_jitter": GE0, "max_attempts": GE1,
    },
    "RenderViews": {"width": Range(8), "height": Range(6)},
    "ViewFeatures": {"angle_dim": GE0},
    "TrainDetector": {
        "iterations": GE0, "time_budget_s": GE0, "batch_size": GE1, "lr": POS, "min_size": Range(16),
        "max_size": Range(16), "min_pixels": GE0, "max_views": GE1, "seed": GE0, "threads": GE1,
    },
    "PrecomputeBoxes": {
        "top_k": GE1, "score_threshold": Range(0, 1, hi_open=True), "batch_size": GE1, "jitter_px": GE0,
        "miss_rate": PROB, "threads": GE1,
    },
    "LiftBoxes": {"min_points": GE1},
    "MixPaths": {
        "n_pairs": GE0, "seed": GE0, "min_length": GE0, "max_length": POS, "max_step": POS,
        "max_turn_deg": Range(0, 180, lo_open=True), "id_offset": GE0,
    },
    "DeriveR4R": {"distance_threshold": GE0, "max_paths": GE0, "seed": GE0},
    "TrainSpeaker": {
        "min_word_count": GE1, "threads": GE1, "iterations": GE0, "batch_size": GE1, "lr": POS,
        "weight_decay": GE0, "warmup": GE0, "grad_clip": GE0, "seed": GE0, "lambda_lm": GE0, "lambda_uls": GE0,
        "lambda_tal": GE0, "uls_ngram": GE1, "uls_len": GE1, "uls_prefix_max": GE1, "uls_every": GE1,
        "uls_start": GE0, "pm_share": Range(hi=1), "val_every": GE1, "val_max_paths": GE1,
        "val_max_instructions": GE1, "val_batch_size": GE1, "decode_max_len": GE1, "ckpt_every": GE1,
        "log_every": GE1, "action_emb": GE1, "word_emb": GE1, "hidden": GE1, "enc_hidden": Range(2),
        "enc_layers": GE1, "va_layers": GE1, "qkv": GE1, "dropout": FRACTION,
        "feat_dropout": FRACTION, "room_dropout": FRACTION,
    },
    "TrainARL": {
        "iterations": GE0, "alternate_every": GE1, "batch_size": GE1, "policy_lr": POS, "reward_lr": POS,
        "tf_weight": GE0, "val_every": GE1, "val_max_paths": GE1, "seed": GE0, "threads": GE1,
    },
    "Generate": {"beam_width": GE1, "length_penalty": GE0, "max_len": GE1, "batch_size": GE1, "threads": GE1},
    "ExportAugmentation": {"n_paths": GE0, "seed": GE0, "min_steps": GE1, "max_steps": GE1},
    "Floors": {"sample_size": GE1, "seed": GE0},
    "Score": {"bootstrap": GE0, "bootstrap_meteor": GE0},
    "Report": {"n_examples": GE0, "seed": GE0},
}

# (low option, high option) pairs of one section that must be ordered.
ORDERED: dict[str, list[tuple[str, str]]] = {
    "TrainDetector": [("min_size", "max_size")],
    "MixPaths": [("min_length", "max_length")],
    "ExportAugmentation": [("min_steps", "max_steps")],
}

SECTION_OF = {"RenderViewsScan": "RenderViews", "ViewFeaturesScan": "ViewFeatures",
              "PrecomputeBoxesScan": "PrecomputeBoxes", "LiftBoxesScan": "LiftBoxes"}


def config_files() -> list[Path]:
    """The configuration files luigi has read, in reading order (later ones win)."""
    cfg = get_config()
    paths = list(getattr(type(cfg), "_config_paths", []))
    return [Path(p) for p in paths if os.path.isfile(p)]


def value_origin(section: str, option: str, raw: str | None = None) -> str:
    """The file that set ``[section] option`` (to ``raw`` when given), else ``command line``."""
    for path in reversed(config_files()):
        cp = configparser.ConfigParser(interpolation=None)
        try:
            cp.read(path)
        except configparser.Error:
            continue
        if cp.has_option(section, option):
            if raw is None or cp.get(section, option).strip() == str(raw).strip():
                return str(path)
            break  # the value in effect is not this file's: set later, in memory or on the command line
    return "command line"


def _problem(section: str, values: dict[str, Any], origins: dict[str, str]) -> InputError | None:
    for name, rng in RANGES.get(section, {}).items():
        if name in values and not rng.ok(values[name]):
            return InputError(origins.get(name, "command line"), f"[{section}]", name, rng.describe(),
                              values[name])
    for lo, hi in ORDERED.get(section, []):
        a, b = values.get(lo), values.get(hi)
        if a is not None and b is not None and a > b:
            return InputError(origins.get(hi, "command line"), f"[{section}]", hi,
                              f"a value >= {lo} ({a})", b)
    return None


def _param_origin(section: str, name: str, value: Any, param: luigi.Parameter) -> str:
    cfg = get_config()
    if cfg.has_option(section, name):
        raw = cfg.get(section, name)
        try:
            same = param.normalize(param.parse(raw)) == value
        except (ValueError, TypeError):
            same = False
        if same:
            return value_origin(section, name, raw)
    return "command line"


def check_task(task: luigi.Task) -> None:
    """InputError unless every ranged parameter of ``task`` is in its range."""
    family = task.get_task_family()
    section = SECTION_OF.get(family, family)
    if section not in RANGES:
        return
    params = dict(task.get_params())
    values = {k: _plain(v) for k, v in task.param_kwargs.items()}
    names = set(RANGES[section]) | {n for pair in ORDERED.get(section, []) for n in pair}
    origins = {n: _param_origin(section, n, task.param_kwargs[n], params[n]) for n in names if n in params}
    err = _problem(section, values, origins)
    if err is not None:
        raise err


def check_config() -> int:
    """Check every ranged option present in the loaded configuration; returns how many were
    checked. Values are parsed by the registered task's own parameter type."""
    from luigi.task_register import Register

    cfg = get_config()
    checked = 0
    for section, ranges in RANGES.items():
        if not cfg.has_section(section):
            continue
        try:
            cls = Register.get_task_cls(section)
        except Exception:  # noqa: BLE001 - a section of a stage this install does not have
            continue
        params = dict(cls.get_params())
        values, origins = {}, {}
        for name in set(ranges) | {n for pair in ORDERED.get(section, []) for n in pair}:
            if name not in params or not cfg.has_option(section, name):
                continue
            raw = cfg.get(section, name)
            origins[name] = value_origin(section, name, raw)
            if not raw.strip():  # unset (an optional field: the profile's value)
                continue
            try:
                values[name] = _plain(params[name].parse(raw))
            except (ValueError, TypeError) as e:
                raise InputError(origins[name], f"[{section}]", name,
                                 ranges[name].describe() if name in ranges else "a number", raw) from e
            checked += 1
        err = _problem(section, values, origins)
        if err is not None:
            raise err
    return checked


def _plain(v):
    if isinstance(v, tuple):
        return list(v)
    return v


if __name__ == "__main__":  # pragma: no cover - a command-line pre-flight
    import sys

    import tasks  # noqa: F401  (registers the stages)

    try:
        n = check_config()
    except InputError as e:
        sys.exit(f"configuration error: {e}")
    print(f"configuration ok: {n} values in range ({', '.join(map(str, config_files())) or 'defaults'})")

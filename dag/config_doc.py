"""Write the stage sections of luigi.cfg from the tasks' own parameters (defaults + descriptions).

    python -m dag.config_doc > /tmp/sections.cfg

`tests/test_config.py` checks that luigi.cfg has a section for every stage with every
tunable, so the file and the code cannot drift apart.
"""
from __future__ import annotations

import re

import json

import luigi

import tasks  # noqa: F401  (registers every task)
from dag.stage import Stage

SKIP = {"rerun", "scan"}  # per-run flags and shard keys are not configuration


def stage_classes() -> list[type]:
    out = []
    for name, cls in sorted(luigi.task_register.Register._get_reg().items()):
        if isinstance(cls, type) and issubclass(cls, Stage) and cls is not Stage and cls.__module__.startswith("tasks.") \
                and not getattr(cls, "shard_key", None) and name not in ("ShardedStage",):
            out.append(cls)
    return out


def _fmt(v) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, (list, tuple)):
        return json.dumps(list(v))
    return "" if v is None else str(v)


def _describe(p: luigi.Parameter) -> str:
    """One-line description; luigi appends ChoiceParameter choices from a *set* (order varies
    with hash seeds), so rewrite them sorted to keep luigi.cfg stable."""
    text = " ".join(p.description.split())
    if isinstance(p, luigi.ChoiceParameter):
        text = re.sub(r"\s*Choices: \{[^}]*\}$", "", text)
        text = f"{text} Choices: {{{', '.join(sorted(map(str, p._choices)))}}}".strip()
    return text


def sections() -> str:
    lines = []
    for cls in stage_classes():
        params = [(n, p) for n, p in cls.get_params() if n not in SKIP]
        if not params:
            continue
        doc = " ".join((cls.__doc__ or "").strip().split("\n\n")[0].split())
        lines.append(f"[{cls.get_task_family()}]")
        if doc:
            lines.append(f"# {doc.split('. ')[0].rstrip('.')}.")
        for n, p in params:
            # luigi's config parser has no inline comments: descriptions go on their own line
            if p.description:
                lines.append(f"#   {n}: {_describe(p)}")
            default = p._default if p._default is not luigi.parameter._no_value else None
            if default is None:  # optional: unset means "the profile's value" (see the stage's docstring)
                lines.append(f"# {n} =    (unset: the profile's value)")
            else:
                lines.append(f"{n} = {_fmt(default)}")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    print(sections())

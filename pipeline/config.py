"""The base of the project's configuration dataclasses (speaker, training, ARL, reward,
detector, world): one ``to_dict`` / ``from_dict`` / ``replace``.

Configs are stored as JSON inside checkpoints, stage summaries and world files, and compared
when a run resumes, so they must round-trip exactly: ``to_dict`` gives JSON values (tuples as
lists, a nested config as its dict), ``from_dict`` takes them back (a list to a tuple where the
field's default is a tuple, a dict to the nested config's class) and refuses a key the class
does not have, naming it and the known fields, rather than dropping a setting silently.

A mixin, not a dataclass, so frozen and mutable dataclasses can both use it::

    @dataclass(frozen=True)
    class SpeakerConfig(Config):
        ...
"""
from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Mapping, TypeVar

C = TypeVar("C", bound="Config")


def _plain(v: Any) -> Any:
    if isinstance(v, Config):
        return v.to_dict()
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


class Config:
    """``to_dict`` / ``from_dict`` / ``replace`` for a dataclass."""

    # what from_dict raises for an unknown key or a non-mapping (a subclass may name its own)
    config_error: ClassVar[type[Exception]] = ValueError

    def to_dict(self) -> dict[str, Any]:
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls: type[C], d: Mapping[str, Any]) -> C:
        if not isinstance(d, Mapping):
            raise cls.config_error(f"{cls.__name__}: expected a mapping of fields, got {type(d).__name__}")
        fields = dataclasses.fields(cls)
        names = {f.name for f in fields}
        unknown = sorted(set(d) - names)
        if unknown:
            raise cls.config_error(f"{cls.__name__}: unknown field(s) {unknown}; known: {sorted(names)}")
        kw = {}
        for f in fields:
            if f.name not in d:
                continue
            v, default = d[f.name], _default(f)
            if isinstance(default, tuple) and isinstance(v, list):
                v = tuple(v)
            elif isinstance(default, Config) and isinstance(v, Mapping):
                v = type(default).from_dict(v)
            kw[f.name] = v
        return cls(**kw)

    def replace(self: C, **changes) -> C:
        """A copy with ``changes`` (validated again by the class's ``__post_init__``)."""
        return dataclasses.replace(self, **changes)

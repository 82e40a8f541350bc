"""The one exception type for bad input anywhere in the pipeline.

A user who hits it should be able to open the file, jump to the record and fix the
field without reading our code, so every part of the location is a field of the error.
"""
from __future__ import annotations

_UNSET = object()


class InputError(ValueError):
    """Bad input: ``<file>: record <record>: field '<field>': expected <expected>, got <got>``.

    ``record`` (a path id, instruction id, line/column, ...) and ``field`` may be None when
    the problem is with the file as a whole; ``got`` is omitted from the message when not given.
    """

    def __init__(self, file, record=None, field=None, expected="", got=_UNSET):
        self.file = str(file)
        self.record = record
        self.field = field
        self.expected = expected
        self.got = None if got is _UNSET else got
        parts = [self.file]
        if record is not None:
            parts.append(f"record {record}")
        if field is not None:
            parts.append(f"field '{field}'")
        msg = ": ".join(parts) + f": expected {expected}"
        if got is not _UNSET:
            shown = repr(got)
            msg += f", got {shown if len(shown) <= 120 else shown[:117] + '...'}"
        super().__init__(msg)
        self._got_given = got is not _UNSET

    def __reduce__(self):
        # Luigi workers and multiprocessing pickle exceptions; the default would call
        # cls(message) and lose the structured fields.
        args = (self.file, self.record, self.field, self.expected)
        return (type(self), args + ((self.got,) if self._got_given else ()))


def require_columns(df, cols, what: str) -> None:
    """InputError unless ``df`` is a DataFrame with all ``cols``; names the first missing one.
    The file named is ``df.attrs['source']`` when the frame came from an artifact, else ``what``."""
    import pandas as pd

    if not isinstance(df, pd.DataFrame):
        raise InputError(what, expected="a pandas DataFrame", got=type(df).__name__)
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise InputError(df.attrs.get("source", what), field=missing[0],
                         expected=f"columns {cols}", got=list(df.columns))

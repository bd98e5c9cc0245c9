"""Keyword arguments checked against a settings dataclass (the API's one rule for them)."""

from __future__ import annotations

import numbers
import types
import typing
from dataclasses import fields
from os import PathLike


def settings_of(cls: type, given: dict[str, typing.Any], what: str) -> dict[str, typing.Any]:
    """``given`` as keyword arguments of dataclass ``cls``: an unknown name is a
    ``TypeError`` naming it and the known ones; numbers are made the field's type.

    Why the conversion: a notebook user's values are often numpy scalars or lists,
    which the library's own checks (``isinstance(v, int)``, tuples) would refuse or
    miss, although the command line could never give them such values."""
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(given) - known)
    if unknown:
        raise TypeError(f"{what}: unknown keyword argument(s) {', '.join(unknown)}; "
                        f"known: {', '.join(sorted(known))}")
    hints = typing.get_type_hints(cls)
    return {name: _as(hints[name], value) for name, value in given.items()}


def _as(hint, value):
    args = typing.get_args(hint) if isinstance(hint, types.UnionType) else (hint,)
    if isinstance(value, bool):
        return value
    if isinstance(value, PathLike) and str in args:
        return str(value)
    if int in args and isinstance(value, numbers.Integral):
        return int(value)
    if float in args and isinstance(value, numbers.Real):
        return float(value)
    tuple_of = next((typing.get_args(a)[0] for a in args if typing.get_origin(a) is tuple), None)
    if tuple_of is not None and not isinstance(value, str | bytes):
        try:
            items = list(value)
        except TypeError:  # not a sequence: left for the library's own check
            return value
        return tuple(_as(tuple_of, v) for v in items)
    return value

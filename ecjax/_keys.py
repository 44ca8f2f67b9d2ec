"""Hashable keys of plain values, for objects made once per process and shared (gymnax envs, physics tasks).

A key is built only from values whose ``==`` is their value and whose type is part of the key (numbers, strings,
bools, None and tuples of them): ``1``, ``1.0`` and ``True`` are three keys.  Anything else (arrays, lists, other
objects) has no key, so that an object made from it is never shared: a ``repr`` would abbreviate a large array
and name an object by its address, which a later object can reuse.
"""

from __future__ import annotations

from typing import Any


def value_key(value: Any) -> tuple | None:
    """The key of a plain value or a tuple of them (with each value's type); None for anything else."""
    if isinstance(value, tuple):
        keys = tuple(value_key(v) for v in value)
        return None if any(k is None for k in keys) else ("tuple", keys)
    if type(value) is float:
        return "float", value.hex()  # exact, and -0.0 apart from 0.0 (which == would join)
    if value is None or type(value) in (bool, int, str):
        return type(value).__name__, value
    return None


def kwargs_key(kwargs: dict[str, Any]) -> tuple | None:
    """``((name, value_key), ...)`` sorted by name; None when any value has no key."""
    items = tuple((k, value_key(v)) for k, v in sorted(kwargs.items()))
    return None if any(v is None for _, v in items) else items

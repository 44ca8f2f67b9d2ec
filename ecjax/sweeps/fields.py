"""A grid against its config: field paths, each axis' values made the field's type, and every value checked.

A grid axis names a config field by its dotted path (``"mdp.gamma"``).  Before anything is compiled,
:func:`prepare` turns each axis' values into what the field holds, refusing what would be silently
changed on the way in:

* a field declared with ``metadata={"encode": f, "names": ...}`` (the criterion:
  :func:`ecjax.criterion.field`) takes whatever ``f`` accepts (``"expected"`` or ``1``), and its
  values are labelled by name (the table says ``expected``, ``criterion.value`` says 1);
* an integer leaf takes integers only (``1.5`` is refused, not truncated to 1), a bool leaf 0/1;
* a static int field takes integral numbers (``1000.0`` from a ``start:stop:count`` axis is 1000);
* scalars on an array field become constant arrays (α = 0.3 on an α(s) map), labelled by the
  scalar's exact repr (:func:`label`).

:func:`validate` then runs the config's own ``check()`` (the builder's checks) on the values: on
every grid point of small grids, otherwise on every value of every block (zipped axes jointly) and
on every combination of static values.  A config may also say which of its leaves its other
settings leave unused (``unused() -> {path: why}``, e.g. σ-DDPG's OU parameters under Gaussian
noise): an axis over a leaf unused at every grid point is refused, since its rows would differ in
name only.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Any

import jax.numpy as jnp
import numpy as np

from ecjax.sweeps.grid import Axis, Grid

#: Grids up to this many points are checked point by point; larger ones block by block.
FULL_CHECK_POINTS = 4096


def _field(config: Any, path: str) -> dataclasses.Field:
    obj = config
    parts = path.split(".")
    for i, part in enumerate(parts):
        fields = {f.name: f for f in dataclasses.fields(obj)} if dataclasses.is_dataclass(obj) else {}
        if part not in fields:
            raise ValueError(f"unknown grid axis '{path}': {type(obj).__name__} has no field '{part}' "
                             f"(fields: {sorted(fields)})")
        if i == len(parts) - 1:
            return fields[part]
        obj = getattr(obj, part)
    raise AssertionError(path)


def get(config: Any, path: str) -> Any:
    """The value at a dotted field path; ``ValueError`` naming the path and the fields there."""
    _field(config, path)
    obj = config
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def replace(config: Any, path: str, value: Any) -> Any:
    """A copy of ``config`` with the field at ``path`` replaced (``cfg.replace`` at every level)."""
    head, _, rest = path.partition(".")
    if not rest:
        return config.replace(**{head: value})
    return config.replace(**{head: replace(getattr(config, head), rest, value)})


def is_static(config: Any, path: str) -> bool:
    """True for a ``struct.field(pytree_node=False)``: a shape or choice, one compiled call per value."""
    return not _field(config, path).metadata.get("pytree_node", True)


def cast(config: Any, path: str, value: Any) -> Any:
    """One prepared axis value as the field holds it: a Python scalar for static fields, else an array
    of the field's dtype."""
    current = get(config, path)
    if isinstance(current, (bool, int, float, str)) or current is None:
        return value.item() if isinstance(value, np.ndarray) and value.ndim == 0 else value
    return jnp.asarray(value, dtype=jnp.asarray(current).dtype)


def _shown(values: np.ndarray) -> str:
    return ", ".join(repr(v) for v in values.ravel()[:3].tolist()) + (" ..." if values.size > 3 else "")


def _prepare_axis(config: Any, a: Axis) -> Axis:
    current = get(config, a.name)
    f = _field(config, a.name)
    encode = f.metadata.get("encode")
    vals, labels = a.values, a.labels
    if encode is not None:
        try:
            coded = [encode(np.asarray(v).item() if np.ndim(v) == 0 else v) for v in vals]
        except ValueError as e:
            raise ValueError(f"grid axis '{a.name}': {e}") from None
        names = f.metadata.get("names")
        if labels is None and names is not None:
            labels = tuple(names[c] for c in coded)
        elif labels is None and vals.dtype.kind == "U":
            labels = tuple(str(v) for v in vals)
        vals = np.asarray(coded)
    static = is_static(config, a.name)
    if static:
        if isinstance(current, (int, np.integer)) and not isinstance(current, bool) and vals.dtype.kind == "f":
            if not (np.isfinite(vals).all() and (vals == np.round(vals)).all()):
                raise ValueError(f"grid axis '{a.name}' is an integer field; got {_shown(vals[vals != np.round(vals)])}"
                                 " (allowed: integers)")
            vals = vals.astype(np.int64)
        return Axis(a.name, vals, labels)
    want = np.shape(current)
    if want and vals.ndim == 1 and vals.dtype.kind in "fiub":
        # Scalars on an array field (α on an α(s) map): constant arrays, labelled by the exact scalar.
        labels = labels if labels is not None else tuple(label(v) for v in vals)
        vals = np.broadcast_to(vals.reshape(-1, *([1] * len(want))), (len(vals), *want)).copy()
    if vals.shape[1:] != want:
        raise ValueError(f"grid axis '{a.name}' has values of shape {vals.shape[1:]} but config field '{a.name}' "
                         f"has shape {want}")
    if vals.dtype.kind == "U":
        raise ValueError(f"grid axis '{a.name}' holds strings, but config field '{a.name}' is a traced (numeric) "
                         "leaf" + ("" if encode is None else " whose names the field did not accept"))
    dtype = np.dtype(jnp.asarray(current).dtype)
    if dtype.kind in "iu":
        bad = ~np.isfinite(vals.astype(np.float64)) | (vals != np.round(vals.astype(np.float64)))
        if bad.any():
            raise ValueError(f"grid axis '{a.name}' is an integer field ({dtype}); got {_shown(vals[bad])} "
                             "(allowed: integers" + (", or the names the field accepts)" if encode else ")"))
        info = np.iinfo(dtype)
        if (vals < info.min).any() or (vals > info.max).any():
            raise ValueError(f"grid axis '{a.name}' is a {dtype} field; values must lie in [{info.min}, {info.max}]")
        vals = vals.astype(np.int64)
    elif dtype == bool:
        if not np.isin(vals.astype(np.float64), (0.0, 1.0)).all():
            raise ValueError(f"grid axis '{a.name}' is a bool field; got {_shown(vals)} (allowed: true/false, 0/1)")
        vals = vals.astype(bool)
    elif dtype.kind == "f" and vals.dtype.kind == "b":
        vals = vals.astype(np.float64)
    return Axis(a.name, vals, labels)


def prepare(config: Any, grid: Grid) -> Grid:
    """The grid with each axis' values made its field's type (see the module docstring)."""
    return Grid(tuple(tuple(_prepare_axis(config, a) for a in block) for block in grid.blocks))


def _with(config: Any, names: list[str], values: list[Any]) -> Any:
    for n, v in zip(names, values):
        config = replace(config, n, cast(config, n, v))
    return config


def at(config: Any, grid: Grid, point: int) -> Any:
    """The config of grid point ``point`` (product order): what a sweep gives that point's agents, each
    axis' value prepared (:func:`prepare`) and cast to its field as the sweep casts it."""
    g = prepare(config, grid)
    if isinstance(point, bool) or not isinstance(point, (int, np.integer)) or not 0 <= point < g.size:
        raise ValueError(f"argument 'point' must be an integer in [0, {g.size - 1}]; got {point!r}")
    pts = g.points()
    return _with(config, list(g.names), [pts[n][point] for n in g.names])


def validate(config: Any, grid: Grid) -> None:
    """Runs ``config.check()`` (if the config has one) on the grid's values, before any work.

    Every grid point when the grid has at most :data:`FULL_CHECK_POINTS` points; otherwise each
    block's values (zipped axes jointly, the other fields as in ``config``) and each combination of
    static values.  The error names the grid point it failed at.
    """
    check = getattr(config, "check", None)
    if check is None:
        return
    check()
    names = list(grid.names)
    if grid.size <= FULL_CHECK_POINTS:
        pts = grid.points()
        todo = [[pts[n][i] for n in names] for i in range(grid.size)]
        _check_each(config, names, todo)
        return
    for block in grid.blocks:
        bn = [a.name for a in block]
        _check_each(config, bn, [[a.values[i] for a in block] for i in range(len(block[0]))])
    static = [a for a in grid.axes if is_static(config, a.name)]
    if static:
        _check_each(config, [a.name for a in static], [list(c) for c in itertools.product(*[a.values for a in static])])


def _check_each(config: Any, names: list[str], points: list[list[Any]]) -> None:
    seen: dict[bytes, None] = {}
    never_used = {n: "" for n in names}
    for vals in points:
        key = b"|".join(np.asarray(v).tobytes() + str(np.asarray(v).dtype).encode() for v in vals)
        if key in seen:
            continue
        seen[key] = None
        try:
            cfg = _with(config, names, vals)
            cfg.check()
        except (ValueError, TypeError) as e:
            at = ", ".join(f"{n}={_point_value(v)}" for n, v in zip(names, vals))
            raise ValueError(f"grid point {at}: {e}") from None
        unused = getattr(cfg, "unused", lambda: {})()
        for n in list(never_used):
            if n in unused:
                never_used[n] = unused[n]
            else:
                del never_used[n]
    for n, why in never_used.items():
        raise ValueError(f"grid axis '{n}' would change nothing: at every grid point {why}; drop the axis or "
                         "change the setting that makes it unused")


def _point_value(v: Any) -> str:
    a = np.asarray(v)
    return repr(a.item()) if a.ndim == 0 else f"<array {list(a.shape)}>"


def label(value: Any) -> str:
    """A table label that round-trips the value: the shortest repr of a float (``0.1234561``, not
    ``%g``'s ``0.123456``), an int as written."""
    a = np.asarray(value)
    if a.dtype.kind == "f":
        return repr(float(a))
    return str(a.item())

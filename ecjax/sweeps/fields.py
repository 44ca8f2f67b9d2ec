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

Declaring a config's fields (:func:`param`, :func:`config`, :func:`builder`): each hyperparameter
is declared once, with its type (leaf dtype or static), default, check and one-line doc; the
config's ``Attributes`` docstring, its builder's keyword signature, its ``check()`` and
``ecjax list`` are all read from that one declaration.  The same coercion (:func:`coerce`) makes
``cfg.replace(alpha=0.5)``, :func:`replace` and a grid axis put a scalar on an array field (an α(s)
map) as a constant array of the field's shape and dtype.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import itertools
import re
from typing import Any, Callable, TypeVar, dataclass_transform

import jax.numpy as jnp
import numpy as np
from flax import struct

from ecjax import _checks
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
    """A copy of ``config`` with the field at ``path`` replaced (``cfg.replace`` at every level), the
    value coerced to the field as :func:`coerce` says (a scalar on an α(s) map is a constant map)."""
    head, _, rest = path.partition(".")
    if not rest:
        return config.replace(**{head: coerce(config, head, value)})
    return config.replace(**{head: replace(getattr(config, head), rest, value)})


def _is_array(x: Any) -> bool:
    return hasattr(x, "shape") and hasattr(x, "dtype")


def constant_shape(value_shape: tuple, field_shape: tuple) -> tuple | None:
    """The shape a value of ``value_shape`` takes on an array field of ``field_shape``: the field's
    shape for a scalar on a non-empty array field (α = 0.3 on an α(s) map), else ``None`` (kept as
    given).  The one broadcasting rule of ``replace``, :func:`replace` and grid axes."""
    if value_shape == () and field_shape != () and int(np.prod(field_shape)) > 0:
        return tuple(field_shape)
    return None


def coerce(config: Any, name: str, value: Any) -> Any:
    """``value`` as field ``name`` of ``config`` holds it: a criterion name encoded (``"expected"`` -> 1),
    a list on a tuple-typed static field a tuple, and on an array leaf an array of the leaf's dtype, a
    scalar broadcast to the leaf's shape (:func:`constant_shape`).  Values that already have the leaf's
    shape and dtype (a sweep's traced values) come back unchanged; pytrees and Python-scalar leaves too."""
    f = {g.name: g for g in dataclasses.fields(config)}.get(name)
    if f is None:
        return value  # dataclasses.replace names the unknown field
    current = getattr(config, name)
    if not f.metadata.get("pytree_node", True):
        return tuple(value) if isinstance(value, list) and isinstance(current, tuple) else value
    if _is_array(value) and _is_array(current) and value.dtype == current.dtype and \
            tuple(value.shape) == tuple(current.shape):
        return value
    encode = f.metadata.get("encode")
    if encode is not None and _checks.is_concrete(value) and np.ndim(value) == 0:
        value = encode(value if isinstance(value, str) else np.asarray(value).item())  # refuses 1.5, "greedy"
    if not _is_array(current) or (not _is_array(value) and not isinstance(value, (int, float, bool, str, list, tuple))):
        return value
    _checks.check_numbers(**{name: value})
    dtype = np.dtype(current.dtype)
    if dtype.kind in "iu" and _checks.is_concrete(value):
        v = np.asarray(value, np.float64)
        if not (np.isfinite(v) & (v == np.round(v))).all():
            raise ValueError(f"argument '{name}' is an integer leaf ({dtype}); got {_shown(v)} (allowed: integers)")
    out = jnp.asarray(value, dtype=current.dtype)
    shape = constant_shape(tuple(out.shape), tuple(current.shape))
    return out if shape is None else jnp.broadcast_to(out, shape)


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
    if vals.dtype.kind == "U":  # before the shape: "abc" on an α(s) map is no shape error
        raise ValueError(f"grid axis '{a.name}' holds strings, but config field '{a.name}' is a traced (numeric) "
                         "leaf" + ("" if encode is None else " whose names the field did not accept"))
    want = np.shape(current)
    shape = constant_shape(vals.shape[1:], want) if vals.dtype.kind in "fiub" else None
    if shape is not None:
        # Scalars on an array field (α on an α(s) map): constant arrays, labelled by the exact scalar.
        labels = labels if labels is not None else tuple(label(v) for v in vals)
        vals = np.broadcast_to(vals.reshape(-1, *([1] * len(want))), (len(vals), *want)).copy()
    if vals.shape[1:] != want:
        empty = " (scalars fill a non-empty array field only: build the config with the field at the length " \
                "you sweep)" if want and not int(np.prod(want)) else ""
        raise ValueError(f"grid axis '{a.name}' has values of shape {vals.shape[1:]} but config field '{a.name}' "
                         f"has shape {want}{empty}")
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
    """The grid with each axis' values made its field's type (see the module docstring); refuses a grid point
    given twice (:func:`_check_distinct`)."""
    g = Grid(tuple(tuple(_prepare_axis(config, a) for a in block) for block in grid.blocks))
    for block in g.blocks:
        _check_distinct(config, block)
    return g


def _check_distinct(config: Any, block: tuple[Axis, ...]) -> None:
    """Refuses a block (an axis, or axes zipped together) whose points repeat, as the fields hold them (0.1 and
    0.1000000001 are one float32; ``"expected"`` and 1 one criterion): the two points would be one config, whose
    agents a summary over the axis' values would count as twice the seeds."""
    held = [np.asarray(a.values) if is_static(config, a.name)
            else np.asarray(a.values, np.dtype(jnp.asarray(get(config, a.name)).dtype)) for a in block]
    seen: dict[tuple[bytes, ...], int] = {}
    for i in range(len(block[0])):
        j = seen.setdefault(tuple(h[i].tobytes() for h in held), i)
        if j != i:
            shown = lambda a, k: a.labels[k] if a.labels is not None else _shown(np.asarray(a.values[k]))
            what = ("axis " if len(block) == 1 else "axes ") + " and ".join(f"'{a.name}'" for a in block)
            given = "; ".join(f"{a.name} {shown(a, j)} and {shown(a, i)}" for a in block)
            raise ValueError(f"grid {what}: one point twice, at positions {j} and {i} ({given}: one value "
                             "as the config holds it); its agents would be counted twice: give each point once")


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


# ------------------------------------------------------------------------------ declaring fields
# A declared field's check is a callable ``check(name, value)`` that raises a ``ValueError`` naming
# ``name``, and whose ``str`` says what is allowed (for the docs); traced values pass (:mod:`ecjax._checks`).
Check = Callable[[str, Any], None]


@dataclasses.dataclass(frozen=True)
class within:
    """Every entry in the interval ``[lo, hi]`` (ends open if asked); an empty vector passes."""

    lo: float
    hi: float
    lo_open: bool = False
    hi_open: bool = False

    def __call__(self, name: str, value: Any) -> None:
        if np.size(value):
            _checks.check_range(name, value, self.lo, self.hi, lo_open=self.lo_open, hi_open=self.hi_open)

    def __str__(self) -> str:
        return "in " + _checks._interval(self.lo, self.hi, self.lo_open, self.hi_open)


@dataclasses.dataclass(frozen=True)
class one_of:
    """One of the given choices (a static string setting)."""

    options: tuple

    def __call__(self, name: str, value: Any) -> None:
        _checks.check_choice(name, value, self.options)

    def __str__(self) -> str:
        return "one of " + ", ".join(repr(o) for o in self.options)


@dataclasses.dataclass(frozen=True)
class at_least:
    """An integer ``>= minimum`` (a static count), below 2**31: the programs count steps in int32."""

    minimum: int = 1

    def __call__(self, name: str, value: Any) -> None:
        _checks.check_positive_int(name, value, self.minimum)
        _checks.check_int32(name, value)

    def __str__(self) -> str:
        return f"an integer >= {self.minimum}"


def param(default: Any = dataclasses.MISSING, doc: str = "", *, static: bool = False, dtype: str | None = None,
          check: Check | None = None, internal: bool = False, encode: Callable | None = None,
          names: tuple | None = None, shape: str = "") -> Any:
    """A config field declared once: its default, one-line ``doc``, whether it is ``static`` (a shape or
    choice, ``pytree_node=False``) or a leaf of ``dtype`` (``"float32"``, ``"int32"``: the builder casts
    it), its ``check``, and its ``shape`` for the docs (``"[A]"``; a leaf without one must be a scalar).

    ``internal`` fields are set by the builder (the env object), not passed to it.  ``encode`` (and the
    label ``names``) let a leaf take names, as the criterion does (:func:`ecjax.criterion.criterion_index`).
    A list or tuple default of a leaf becomes a fresh array of ``dtype`` per config.
    """
    meta = {"doc": doc, "dtype": dtype, "check": check, "internal": internal, "shape": shape,
            "declared": True, "shown": default}
    if encode is not None:
        meta.update(encode=encode, names=names)
    kw: dict[str, Any] = {}
    if isinstance(default, (list, tuple)) and not static:
        kw["default_factory"] = lambda: jnp.asarray(default, dtype)
    elif default is not dataclasses.MISSING:
        kw["default"] = default
    return struct.field(pytree_node=not static, metadata=meta, **kw)


def declared(cls_or_config: Any) -> list[dataclasses.Field]:
    """The fields declared with :func:`param`, in declaration order."""
    return [f for f in dataclasses.fields(cls_or_config) if f.metadata.get("declared")]


def check_declared(config: Any) -> None:
    """Each declared field's own checks, in declaration order: a scalar leaf is ``[]``, its ``encode``
    accepts it (the criterion), its ``check`` passes.  The config's cross-field checks come after."""
    for f in declared(config):
        value = getattr(config, f.name)
        if f.metadata["internal"]:
            continue
        leaf = f.metadata.get("pytree_node", True)
        if leaf and not f.metadata["shape"] and np.shape(value) != ():
            raise ValueError(f"argument '{f.name}' must be a scalar; got shape {np.shape(value)}")
        if not leaf and f.type in ("bool", bool):
            _checks.check_bool(f.name, value)
        encode = f.metadata.get("encode")
        if encode is not None and _checks.is_concrete(value):
            encode(np.asarray(value).item())
        if f.metadata["check"] is not None:
            f.metadata["check"](f.name, value)


def kind(f: dataclasses.Field) -> str:
    """A field's type for the docs: ``float32 leaf``, ``[A] float32 leaf`` or ``int (static)``."""
    if f.metadata.get("pytree_node", True):
        what = f.metadata.get("dtype") or (f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "?"))
        return " ".join(x for x in (f.metadata.get("shape", ""), str(what), "leaf") if x)
    t = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "?")
    return f"{t} (static)"


def _doc_line(f: dataclasses.Field) -> str:
    m = f.metadata
    extra = [x for x in (str(m["check"]) if m.get("check") is not None else "",
                         f"names: {', '.join(m['names'])}" if m.get("names") else "") if x]
    return m["doc"] + (f" ({'; '.join(extra)})" if extra else "")


def _attributes(cls: type, title: str = "Attributes", internal: bool = True) -> str:
    """The ``Attributes`` section of a config's docstring, from its declarations (Google style); a
    builder's lists its keywords only (``internal=False``: not the fields the builder sets)."""
    lines = ["", f"{title}:"]
    for f in declared(cls):
        if f.metadata["internal"] and not internal:
            continue
        shown = f.metadata["shown"]
        default = "required" if shown is dataclasses.MISSING else f"default {shown!r}"
        lines.append(f"    {f.name} ({kind(f)}, {default}): {_doc_line(f)}")
    return "\n".join(lines) + "\n"


T = TypeVar("T")
F = TypeVar("F", bound=Callable)


# dataclass_transform: type checkers and IDEs read a config's constructor (every field, its default) from
# the class body, as they do for flax.struct.dataclass
@dataclass_transform(field_specifiers=(param, struct.field))
def config(cls: type[T]) -> type[T]:
    """``flax.struct.dataclass`` plus: an ``Attributes`` docstring section made from the :func:`param`
    declarations, and a ``replace`` that coerces each value to its field (:func:`coerce`), so that
    ``cfg.replace(alpha=0.5)`` on an α(s) map gives the constant map, as a grid axis does."""
    cls = struct.dataclass(cls)
    if declared(cls):
        cls.__doc__ = inspect.cleandoc(cls.__doc__ or "") + "\n" + _attributes(cls)
    cls.replace = coercing_replace  # after struct.dataclass, which sets its own replace
    return cls


def coercing_replace(self: Any, **updates: Any) -> Any:
    """A copy with the given fields replaced, each value coerced to its field (:func:`coerce`): the
    ``replace`` of every :func:`config` class."""
    return dataclasses.replace(self, **{k: coerce(self, k, v) for k, v in updates.items()})


def build(cls: type, **values: Any) -> Any:
    """A checked ``cls`` from keyword values: names encoded, numbers checked, every declared leaf cast to
    its dtype (given or default, as the builders always did), lists on tuple fields made tuples, then
    ``check()``.  Values are cast, never broadcast: the config holds what was given."""
    fs = {f.name: f for f in declared(cls)}
    for name, v in list(values.items()):
        f = fs.get(name)
        if f is None:
            continue
        if f.metadata.get("encode") is not None and _checks.is_concrete(v):
            values[name] = f.metadata["encode"](np.asarray(v).item() if np.ndim(v) == 0 else v)
        elif f.metadata.get("dtype") and f.metadata.get("pytree_node", True):
            _checks.check_numbers(**{name: v})
        elif isinstance(v, list) and (f.type == "tuple" or isinstance(f.metadata["shown"], tuple)):
            values[name] = tuple(v)
    cfg = cls(**values)
    cast = {n: jnp.asarray(getattr(cfg, n), f.metadata["dtype"]) for n, f in fs.items()
            if f.metadata.get("dtype") and f.metadata.get("pytree_node", True)}
    cfg = dataclasses.replace(cfg, **cast)
    cfg.check()
    return cfg


def builder(cls: type, **arg_docs: str) -> Callable[[F], F]:
    """Decorates a config builder ``fn(*own_args, **fields)``: its signature becomes its own arguments
    (documented by ``arg_docs``) plus every non-internal declared field of ``cls`` as a keyword with
    the declared default; an unknown keyword is refused in one line that lists the valid ones, before
    any work; ``fn`` gets only the keywords actually given (so it can tell a default from a choice)."""

    def wrap(fn: F) -> F:
        own = [p for p in inspect.signature(fn).parameters.values() if p.kind != p.VAR_KEYWORD]
        taken = {p.name for p in own}
        shown = lambda f: None if f.metadata["shown"] is dataclasses.MISSING else f.metadata["shown"]
        keywords = [inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=shown(f), annotation=kind(f))
                    for f in declared(cls) if not f.metadata["internal"] and f.name not in taken]
        sig = inspect.Signature(own + keywords, return_annotation=cls.__name__)
        valid = [p.name for p in sig.parameters.values()]

        @functools.wraps(fn)
        def wrapper(*args: Any, **kw: Any):
            unknown = [k for k in kw if k not in valid]
            if unknown:
                raise ValueError(f"{fn.__name__}: unknown argument(s) {unknown}; valid: {', '.join(valid)}")
            try:
                sig.bind(*args, **kw)
            except TypeError as e:
                raise ValueError(f"{fn.__name__}: {e}; valid: {', '.join(valid)}") from None
            return fn(*args, **kw)

        wrapper.__signature__ = sig
        lines = [f"    {p.name}: {doc}" for p, doc in ((p, arg_docs.get(p.name, "")) for p in own) if doc]
        wrapper.__doc__ = inspect.cleandoc(fn.__doc__ or "") + "\n\nArgs:\n" + "\n".join(lines) + (
            f"\n    **fields: every field of :class:`{cls.__name__}` below (its Attributes: type, default, "
            "what it is), as a keyword.\n") + _attributes(cls, "Fields", internal=False)
        wrapper.arg_docs = dict(arg_docs)
        wrapper.config_class = cls
        return wrapper  # type: ignore[return-value]  # fn itself, with its fuller signature

    return wrap


# ------------------------------------------------------------------------------ describing fields
@dataclasses.dataclass(frozen=True)
class Argument:
    """One argument a config builder takes, for ``ecjax list``: its name, type, default and doc."""

    name: str
    type: str
    default: str
    doc: str


# An entry of a handwritten Attributes section, ``  name: doc`` or ``  name (type): doc`` (2-3 spaces in;
# deeper lines continue the entry above).
_ATTR_LINE = re.compile(r"^ {2,3}(\w+)(?:\s*\([^)]*\))?:\s*(.*)$")


def docstring_attributes(cls: type) -> dict[str, str]:
    """``{field: first line of its doc}`` read from a handwritten ``Attributes`` section (for configs
    whose fields are not declared with :func:`param`, e.g. ``QLearningConfig``)."""
    doc = inspect.getdoc(cls) or ""
    out: dict[str, str] = {}
    inside = False
    for line in doc.splitlines():
        if line.startswith("Attributes"):
            inside = True
        elif inside and not line.strip() and out:
            break  # the section ends at its first blank line
        elif inside and (m := _ATTR_LINE.match(line)):
            name = m.group(1)
            out[name] = m.group(2).strip()
        elif inside and out and line.startswith("    "):
            out[name] += " " + line.strip()  # a continuation line of the entry above
    return out


def arguments(fn: Callable, cls: type, drop: tuple[str, ...] = (), extra: tuple[Argument, ...] = ()) -> list[Argument]:
    """What a builder takes, one :class:`Argument` each: ``extra`` first (arguments a caller adds, such as
    the CLI's T-Cliff ``layout``), then the builder's signature, then (for a ``**kw`` builder) the config
    class's other fields; docs from the declarations, the builder's ``arg_docs``, or ``cls``'s docstring."""
    fs = {f.name: f for f in dataclasses.fields(cls)}
    parsed = docstring_attributes(cls)
    arg_docs = getattr(fn, "arg_docs", {})
    out, seen = list(extra), {a.name for a in extra} | set(drop)

    def add(name: str, default: Any, annotation: str = "", own: bool = False) -> None:
        if name in seen:
            return
        seen.add(name)
        f = None if own else fs.get(name)
        if f is not None and f.metadata.get("internal"):
            return
        doc = _doc_line(f) if f is not None and f.metadata.get("declared") else \
            arg_docs.get(name) or parsed.get(name, "")
        typ = kind(f) if f is not None else (annotation or "")
        shown = "required" if default is dataclasses.MISSING else repr(default)
        out.append(Argument(name, typ, shown, doc))

    params = inspect.signature(fn).parameters.values()
    for p in params:
        if p.kind == p.VAR_KEYWORD:
            continue
        ann = p.annotation if isinstance(p.annotation, str) else ""
        # the builder's own arguments (the env) are documented by it, even where a field shares the name
        own = p.kind != p.KEYWORD_ONLY and (p.name in arg_docs or p.name not in fs or
                                            bool(fs[p.name].metadata.get("internal")))
        add(p.name, dataclasses.MISSING if p.default is p.empty else p.default, ann, own=own)
    if any(p.kind == p.VAR_KEYWORD for p in params):
        for f in dataclasses.fields(cls):
            default = f.default if f.default is not dataclasses.MISSING else (
                _shown_factory(f) if f.default_factory is not dataclasses.MISSING else dataclasses.MISSING)
            add(f.name, default)
    return out


def _shown_factory(f: dataclasses.Field) -> Any:
    v = np.asarray(f.default_factory())
    return v.tolist()

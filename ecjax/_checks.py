"""Argument checks at the public boundary.

Every public entry point validates its concrete inputs *before* any work (and
before anything is compiled or written), and raises a ``ValueError`` whose
message names the argument and what is allowed.  Inside ``jit``/``vmap`` the
values are tracers and cannot be inspected; the checks are then skipped, so
validate where the values are still concrete (the sweep does this for every
grid point before it compiles).
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np


def is_concrete(*xs: Any) -> bool:
    """True when none of the leaves of ``xs`` is a tracer."""
    import jax  # here: the checks that read results (repeated) run without JAX

    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(xs))


def _np(x: Any, name: str = "value") -> np.ndarray:
    a = np.asarray(x)
    if a.dtype.kind not in "biuf":
        raise ValueError(f"argument '{name}' must be a number or an array of numbers; got {type(x).__name__} {x!r:.60}")
    return a.astype(np.float64)


def check_numbers(**named: Any) -> None:
    """Each named value must be a number or an array of numbers (a string like "0.1" is refused, not parsed,
    and a bool is refused: ``lr=True`` is a slip, not a step size of 1)."""
    for name, x in named.items():
        if x is not None and is_concrete(x):
            if np.asarray(x).dtype.kind == "b":
                raise ValueError(f"argument '{name}' must be a number or an array of numbers; got a bool {x!r:.60}")
            _np(x, name)


def check_type(name: str, x: Any, cls: type, what: str) -> None:
    """Require ``isinstance(x, cls)``; ``what`` says how to make one."""
    if not isinstance(x, cls):
        raise TypeError(f"argument '{name}' must be {what}; got {type(x).__name__}")


def check_finite(name: str, x: Any) -> None:
    if is_concrete(x) and not np.isfinite(_np(x, name)).all():
        raise ValueError(f"argument '{name}' must be finite; it has NaN or infinite entries")


def check_range(name: str, x: Any, lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False) -> None:
    """Require every entry of ``x`` to lie in the interval [lo, hi] (ends open if asked)."""
    if not is_concrete(x):
        return
    a = _np(x, name)
    if a.size == 0:
        raise ValueError(f"argument '{name}' is empty; it must hold values in {_interval(lo, hi, lo_open, hi_open)}")
    bad = ~np.isfinite(a)
    bad |= (a <= lo) if lo_open else (a < lo)
    bad |= (a >= hi) if hi_open else (a > hi)
    if bad.any():
        shown = a[bad].ravel()[:3].tolist()
        raise ValueError(
            f"argument '{name}' must lie in {_interval(lo, hi, lo_open, hi_open)}; got {shown}"
            + (" (and more)" if bad.sum() > 3 else "")
        )


def _interval(lo: float, hi: float, lo_open: bool, hi_open: bool) -> str:
    """The interval as allowed: an infinite end is always open (check_range refuses non-finite values)."""
    return f"{'(' if lo_open or lo == -np.inf else '['}{lo}, {hi}{')' if hi_open or hi == np.inf else ']'}"


def check_distribution(name: str, p: Any, axis: int = -1, atol: float = 1e-6) -> None:
    """Require non-negative entries that sum to one along ``axis``."""
    if not is_concrete(p):
        return
    a = _np(p, name)
    if a.size == 0:
        raise ValueError(f"argument '{name}' is empty; it must be a probability distribution")
    if not np.isfinite(a).all():
        raise ValueError(f"argument '{name}' must be a probability distribution; it has non-finite entries")
    if (a < -atol).any():
        raise ValueError(f"argument '{name}' must be a probability distribution; it has negative entries (min {a.min():.3g})")
    s = a.sum(axis=axis)
    if not np.allclose(s, 1.0, atol=atol):
        worst = float(np.abs(s - 1.0).max())
        raise ValueError(
            f"argument '{name}' must sum to 1 along axis {axis} (a probability distribution); "
            f"the worst row is off by {worst:.3g}"
        )


def check_shape(name: str, x: Any, shape: tuple[int | None, ...]) -> None:
    """Require ``x.shape`` to match ``shape`` (``None`` matches any size)."""
    got = tuple(np.shape(x))
    ok = len(got) == len(shape) and all(s is None or s == g for s, g in zip(shape, got))
    if not ok:
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"argument '{name}' must have shape {want}; got {got}")


def check_alpha(name: str, alpha: Any, num_states: int) -> None:
    """α is a scalar or a state map α(s) of shape [S], with values in [0, 1]."""
    shp = np.shape(alpha)
    if shp not in ((), (num_states,)):
        raise ValueError(f"argument '{name}' must be a scalar or a state map of shape ({num_states},); got shape {shp}")
    check_range(name, alpha, 0.0, 1.0)


def check_choice(name: str, value: Any, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"argument '{name}' must be one of {allowed}; got {value!r}")


def check_positive_int(name: str, value: Any, minimum: int = 1) -> None:
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < minimum:
        raise ValueError(f"argument '{name}' must be an integer >= {minimum}; got {value!r}")


def check_bool(name: str, value: Any) -> None:
    """A switch: ``True`` or ``False`` (a string such as "False" would be truthy)."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"argument '{name}' must be True or False; got {type(value).__name__} {value!r:.40}")


def check_seed(seed: Any, name: str = "argument 'seed'") -> None:
    """A base seed: an integer in [0, 2**32) (``jax.random.key`` takes more, but ecjax's seeds are 32-bit)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**32:
        raise ValueError(f"{name} must be an integer in [0, 2**32); got {seed!r}")


def check_int32(name: str, value: Any) -> None:
    """A count the compiled programs hold in int32 (JAX's default integer): below 2**31, where it would wrap."""
    if value >= 2**31:
        raise ValueError(f"argument '{name}' must be below 2**31 (the programs count in int32); got {value!r}")


def check_scalars(obj: Any, names: tuple[str, ...]) -> None:
    """Each named field of ``obj`` must be a scalar (``[]``): a hyperparameter, not an array."""
    for name in names:
        shape = np.shape(getattr(obj, name))
        if shape != ():
            raise ValueError(f"argument '{name}' must be a scalar; got shape {shape}")


def repeated(items: Sequence[Any]) -> list:
    """The items given more than once, sorted (empty when each is given once)."""
    items = list(items)
    return sorted({x for x in items if items.count(x) > 1})

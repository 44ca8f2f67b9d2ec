"""What a learner's outputs are: which metrics are curves, and over which steps.

A learner's ``train(config, key)`` returns a flat mapping of metrics.  Some are curves (one value per
evaluation, ``[T, ...]``), read against a step metric of the same length (``steps [T]``, env steps);
the rest are final values (scalars) or tables (``q [S, A]``, episode returns) that are not curves.
:func:`declare` records this on the function itself, so :func:`ecjax.sweeps.sweep` keeps it in the
result and in the results folder, and ``show``/``plot``/``compare`` read curves against env steps and
leave the tables alone::

    metrics.declare(train, steps="steps", curves=("v_greedy", "v_mix", ...))
"""

from __future__ import annotations

from typing import Callable, Sequence

_ATTR = "__ecjax_curves__"


def declare(run: Callable, *, steps: str, curves: Sequence[str]) -> Callable:
    """Marks ``run``'s metrics ``curves`` as curves over its metric ``steps``; returns ``run``."""
    if not isinstance(steps, str) or not steps:
        raise ValueError(f"argument 'steps' must name a metric; got {steps!r}")
    if isinstance(curves, str) or not all(isinstance(c, str) for c in curves):
        raise ValueError(f"argument 'curves' must be a sequence of metric names; got {curves!r}")
    setattr(run, _ATTR, {c: steps for c in curves})
    return run


def curves_of(run: Callable) -> dict[str, str]:
    """``{curve metric: its step metric}`` declared for ``run`` (empty if nothing was declared)."""
    return dict(getattr(run, _ATTR, {}))

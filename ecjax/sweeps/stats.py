"""Confidence intervals over seeds, for the experiment scripts' tables and figures."""

from __future__ import annotations

import functools

import numpy as np


def check_level(level: float, name: str = "'level'") -> float:
    """A confidence level strictly between 0 and 1, as a float; else one line naming the argument ``name``."""
    if (isinstance(level, bool) or not isinstance(level, (int, float, np.integer, np.floating))
            or not 0.0 < float(level) < 1.0):
        raise ValueError(f"argument {name} must lie strictly between 0 and 1 (e.g. 0.9); got {level!r}")
    return float(level)


def ci(x: np.ndarray, level: float = 0.9) -> tuple[float, float]:
    """``(mean, half-width of the level t-interval)`` of the finite values of ``x`` (NaN half-width if < 2)."""
    level = check_level(level)
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if x.size < 2:
        return float(np.mean(x)) if x.size else float("nan"), float("nan")
    return float(x.mean()), _t_quantile(level, x.size - 1) * float(x.std(ddof=1)) / float(np.sqrt(x.size))


def ci90(x: np.ndarray) -> tuple[float, float]:
    """:func:`ci` at 90%."""
    return ci(x, 0.9)


def band(curves: np.ndarray, level: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
    """Per step of ``curves [seeds, T]``: the mean and the ``level`` t half-width over the finite values."""
    level = check_level(level)
    m = np.nanmean(curves, 0)
    n = np.sum(np.isfinite(curves), 0)
    dof, where = np.unique(np.maximum(n - 1, 1), return_inverse=True)
    q = np.array([_t_quantile(level, int(d)) for d in dof])[where.reshape(n.shape)]
    h = q * np.nanstd(curves, 0, ddof=1) / np.sqrt(np.maximum(n, 1))
    return m, h


@functools.lru_cache(maxsize=1024)
def _t_quantile(level: float, dof: int) -> float:
    """The two-sided ``level`` quantile of Student's t: ``scipy.stats.t.ppf``'s own function, without importing
    ``scipy.stats`` (1-2 s of ``ecjax plot``'s start); cached, as a figure of a hundred lines asks for the same
    few quantiles thousands of times (a millisecond a call)."""
    from scipy import special  # here: the commands that import this module without drawing an interval skip it

    return float(special.stdtrit(dof, 0.5 + level / 2))

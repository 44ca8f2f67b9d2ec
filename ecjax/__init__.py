"""ecjax: a JAX engine for exploration-conscious reinforcement learning experiments.

Shani, Efroni & Mannor, "Exploration Conscious Reinforcement Learning Revisited", ICML 2019.

* :mod:`ecjax.dp`: the exact engine (finite MDPs, M_α, M_σ, the tradeoff bounds).
* :mod:`ecjax.envs`: T-Cliff-Walking and the paper's small MDPs.
* :mod:`ecjax.sweeps`: the one-call sweep over seeds × grids, and results on disk.
"""

import importlib

from ecjax import sweeps
from ecjax.sweeps import SweepResult, grid, zipped

# Loaded at their first use: they import JAX, which reading results (ecjax show, plot, report) does not need.
_LAZY = ("dp", "envs", "sweep")


def __getattr__(name: str):
    if name == "sweep":
        return sweeps.sweep
    if name in _LAZY:
        return importlib.import_module(f"ecjax.{name}")
    raise AttributeError(f"module 'ecjax' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__version__ = "0.1.0"
__all__ = ["dp", "envs", "sweeps", "sweep", "grid", "zipped", "SweepResult"]

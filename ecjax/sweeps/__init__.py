"""Sweeps: a grid of named axes × seeds, run as one jit(vmap) call, and its results on disk.

Modules: ``runner`` (the call, ``sweep``), ``grid`` (axes), ``memory`` (the chunk plan), ``resume`` (finished chunks
on disk), ``distributed`` (several processes), ``progress`` (the bar, fed from inside the jitted loop),
``store`` (results folders), ``stats`` (confidence intervals), ``agents`` (the agents' final states a
sweep keeps, and their files).
"""

from ecjax.sweeps.grid import Axis, Grid, Zip, axis, grid, point_hash, zipped
from ecjax.sweeps.result import SweepResult
from ecjax.sweeps.resume import DamagedChunkWarning
from ecjax.sweeps.store import check_writable, from_table, load, load_table, provenance, save, verify, write_manifest

__all__ = [
    "Axis", "Grid", "Zip", "axis", "grid", "zipped", "point_hash",
    "SweepResult", "sweep", "agent_keys", "save", "load", "load_table", "from_table", "provenance", "verify",
    "write_manifest",
    "check_writable", "DamagedChunkWarning",
]

_LAZY = ("sweep", "agent_keys")  # ecjax.sweeps.runner's: it imports JAX, which reading results does not need


def __getattr__(name: str):
    if name in _LAZY:
        from ecjax.sweeps import runner

        return getattr(runner, name)
    raise AttributeError(f"module 'ecjax.sweeps' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))

"""How much memory one agent needs, estimated before compiling, and how many agents fit a budget.

The estimate walks the agent's jaxpr (tracing only, nothing is compiled or run). A training run is a
loop, and what stays alive through it is the loop's carry: the network state, the replay buffer, the
curves being filled. So the estimate is the program's inputs and outputs, plus the largest loop's
operands (or results, if larger), plus the largest single temporary (one out-of-place copy of the biggest array).
It is not a measurement: XLA can fuse temporaries away or keep more alive; ``tests/test_chunks.py``
compares it with XLA's own figures for compiled programs.
"""

from __future__ import annotations

import math
import os
from typing import Any, Callable

import jax
import numpy as np

_LOOPS = {"scan", "while"}


def _bytes(avals) -> int:
    total = 0
    for a in avals:
        shape = getattr(a, "shape", None)
        dtype = getattr(a, "dtype", None)
        if shape is None or dtype is None:
            continue
        try:
            itemsize = np.dtype(dtype).itemsize
        except TypeError:  # typed PRNG keys and other extended dtypes
            itemsize = 8
        total += int(math.prod(shape)) * itemsize
    return total


def _inner_jaxprs(eqn):
    for v in eqn.params.values():
        for j in (v if isinstance(v, (tuple, list)) else (v,)):
            if hasattr(j, "jaxpr") and hasattr(j.jaxpr, "eqns"):  # ClosedJaxpr
                yield j.jaxpr
            elif hasattr(j, "eqns"):
                yield j


def _walk(jaxpr, acc) -> None:
    """Largest loop operand set and largest plain temporary, anywhere in the program."""
    for eqn in jaxpr.eqns:
        inner = list(_inner_jaxprs(eqn))
        if eqn.primitive.name in _LOOPS:
            # operands and results alias (the carry is updated in place): the larger of the two
            acc["carry"] = max(acc["carry"], _bytes(v.aval for v in eqn.invars), _bytes(v.aval for v in eqn.outvars))
        elif not inner:
            acc["temp"] = max(acc["temp"], _bytes(v.aval for v in eqn.outvars))
        for j in inner:
            _walk(j, acc)


def _peak(jaxpr) -> int:
    """Inputs + outputs + the largest loop's operands (or results) + the largest single temporary.

    Nested loops are not summed: XLA updates a loop's carry in place, and an inner loop's carry is
    (mostly) the outer one's, so counting each level would count the same replay buffer many times.
    The largest temporary covers one out-of-place copy of the biggest array (e.g. a buffer leaf).
    """
    acc = {"carry": 0, "temp": 0}
    _walk(jaxpr, acc)
    return _bytes(v.aval for v in jaxpr.invars) + _bytes(v.aval for v in jaxpr.outvars) + acc["carry"] + acc["temp"]


def agent_bytes(fn: Callable, *args: Any) -> int:
    """The estimated peak memory, in bytes, of one call ``fn(*args)`` (one agent, unbatched)."""
    return trace(fn, *args)[0]


def trace(fn: Callable, *args: Any) -> tuple[int, Any]:
    """``(estimated peak bytes, output shapes)`` of one call ``fn(*args)``, from one trace (nothing runs)."""
    closed, shapes = jax.make_jaxpr(fn, return_shape=True)(*args)
    return _peak(closed.jaxpr), shapes


def nbytes(x: Any) -> int:
    """Bytes of an array or a ``jax.ShapeDtypeStruct``."""
    return _bytes([x])


def check_host(what: str, need: int, budget: int, agents: int) -> None:
    """Refuses, before it is allocated, host memory a sweep would keep beyond its budget."""
    if need > budget:
        raise ValueError(f"argument 'memory_budget': {what} for {agents:,} agents need about {human(need)} on the "
                         f"host ({human(need / max(agents, 1))} per agent), over the budget of {human(budget)}; "
                         "raise the budget, or sweep fewer seeds or grid points per call")


def available_bytes() -> int:
    """Memory free for new work now: ``MemAvailable`` on Linux, else total physical memory."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def default_budget() -> int:
    """Half the memory available now: room for XLA's own buffers, the host copies of the results
    and whatever else the machine runs."""
    return available_bytes() // 2


def parse_budget(budget: int | float | str | None) -> int:
    """``None`` (the default budget), a byte count, or a string such as ``"8GiB"``, ``"500MB"``."""
    if budget is None:
        return default_budget()
    if isinstance(budget, str):
        units = {"kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40, "kb": 10**3, "mb": 10**6, "gb": 10**9,
                 "tb": 10**12, "b": 1}
        s = budget.strip().lower().replace(" ", "")
        unit = next((u for u in sorted(units, key=len, reverse=True) if s.endswith(u)), "")  # none: bytes
        try:
            value = float(s[: len(s) - len(unit)]) * units.get(unit, 1)
        except ValueError:
            value = 0.0
        if math.isfinite(value) and value >= 1:  # under one byte would be a budget of 0
            return int(value)
        raise ValueError(f"argument 'memory_budget' must be a positive byte count or a size such as '8GiB' or "
                         f"'500MB'; got {budget!r}")
    if (isinstance(budget, bool) or not isinstance(budget, (int, float, np.integer, np.floating))
            or not math.isfinite(budget) or budget < 1):
        raise ValueError(f"argument 'memory_budget' must be a positive byte count or a size such as '8GiB'; "
                         f"got {budget!r}")
    return int(budget)


def human(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} TiB"

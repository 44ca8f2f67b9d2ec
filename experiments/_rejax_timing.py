"""Shared by the rejax baselines (``bench_*_rejax.py``), which run in their own virtual environment
without ecjax: time ``jit(vmap(algo.train))`` at each agent count, compiled ahead of time."""

from __future__ import annotations

import time

import jax
import numpy as np


def time_agents(algo, agents, steps: int, out: dict) -> dict:
    """Fills ``out["compile_s"]`` and ``out["agent_steps_per_s"]`` per agent count; adds versions."""
    out.setdefault("agent_steps_per_s", {})
    out.setdefault("compile_s", {})
    for n in agents:
        f = jax.jit(jax.vmap(algo.train))
        keys = jax.random.split(jax.random.key(0), n)
        t = time.perf_counter()
        compiled = f.lower(keys).compile()
        out["compile_s"][str(n)] = time.perf_counter() - t
        t = time.perf_counter()  # compiled ahead of time: the call cannot recompile
        jax.block_until_ready(compiled(keys))
        out["agent_steps_per_s"][str(n)] = n * steps / (time.perf_counter() - t)
    out["versions"] = {"jax": jax.__version__, "numpy": np.__version__}
    return out

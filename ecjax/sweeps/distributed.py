"""One sweep over several processes (hosts), carried by JAX's own distributed runtime.

Start the same script in every process and call ``jax.distributed.initialize(...)`` first (on a
cluster it finds its peers itself; on one machine give ``coordinator_address="127.0.0.1:PORT"``,
``num_processes`` and ``process_id``).  Then ``sweep`` needs nothing more: its agent axis is sharded
over every process's devices (one global mesh, one compiled SPMD program; each process feeds and
runs its own devices' blocks), each chunk's rows are gathered to every process, and every process
returns the whole :class:`~ecjax.sweeps.result.SweepResult`.  Chunks therefore run one after the
other, each spread over all processes; nothing here schedules work.

Only process 0 writes (resume chunks, the progress bar, and ``ecjax sweep``'s results folder); a
``resume`` folder must be one that every process sees (a shared filesystem).  The plan (memory
budget, chunk widths) is process 0's, so that all processes compile the same program.  On CPUs the
cross-process gather uses JAX's bundled Gloo collectives.

In a single process every function here is the identity, or does nothing.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np


def multi() -> bool:
    return jax.process_count() > 1


def is_writer() -> bool:
    """Whether this process writes files and draws progress (process 0)."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    if multi():
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def _split(x: int) -> np.ndarray:  # int32 pieces: without x64 JAX carries no int64
    return np.array([x >> 30, x & (2**30 - 1)], np.int32)


def _join(a) -> int:
    a = np.asarray(a).astype(np.int64)
    return int((a[..., 0] << 30) + a[..., 1]) if a.ndim == 1 else [int((r[0] << 30) + r[1]) for r in a]


def same_everywhere(x: int) -> int:
    """Process 0's value of the non-negative int ``x``, in every process."""
    if not multi():
        return x
    from jax.experimental import multihost_utils

    return _join(multihost_utils.broadcast_one_to_all(_split(int(x))))


def check_same(x: int, what: str) -> None:
    """Raises if the processes disagree on ``x`` (they would compile different programs)."""
    if not multi():
        return
    from jax.experimental import multihost_utils

    seen = _join(multihost_utils.process_allgather(_split(int(x))))
    if len(set(seen)) != 1:
        raise RuntimeError(f"the processes of this multi-process sweep planned different {what}s: {seen}")


def place(args: Any, mesh) -> Any:
    """``(config, values, key data)`` as global arrays on ``mesh``: the config replicated, the agents sharded.

    Every process holds the whole (identical) inputs; each puts only its own devices' blocks.
    """
    if mesh is None or not multi():
        return args
    P = jax.sharding.PartitionSpec

    def put(x, spec):
        if not isinstance(x, (jax.Array, np.ndarray)):
            return x  # Python scalars: weakly typed arguments, as in one process
        if getattr(x, "weak_type", False):
            if np.ndim(x) == 0:
                return x.item()  # keeps the weak type (a strong one would change dtype promotion)
            raise ValueError(f"argument 'config': a weakly typed array leaf of shape {np.shape(x)} cannot be sent "
                             "to other processes' devices as it is; build it with an explicit dtype")
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, jax.sharding.NamedSharding(mesh, spec), lambda i: host[i])

    cfg, vals, keys = args
    return (jax.tree.map(lambda x: put(x, P()), cfg), jax.tree.map(lambda x: put(x, P("agents")), vals),
            put(keys, P("agents")))


def gather(out: Any) -> Any:
    """A chunk's outputs (sharded over every process's devices) as whole host arrays, in every process."""
    if not multi():
        return out
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(out, tiled=True)

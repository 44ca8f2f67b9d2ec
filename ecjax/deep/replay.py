"""A replay buffer as a pytree: a ring of transitions, written and sampled in O(batch).

The transition is any pytree (``{"obs", "action", "reward", ...}``); the buffer
holds each leaf with a leading ``[capacity]`` axis, and ``ptr``/``size`` as
arrays, so it is carried through ``lax.scan`` and vmapped over agents like any
state.  ``add`` writes ``n`` transitions at ``ptr, ptr+1, ...`` (mod capacity),
``sample`` draws ``batch_size`` indices uniformly among the filled slots: both
touch only the rows they need, never the whole buffer.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from ecjax import _checks


@struct.dataclass
class Replay:
    data: Any                 # pytree, leaves [capacity, ...]
    ptr: jax.Array            # [] int32, the next slot written
    size: jax.Array           # [] int32, slots filled so far (<= capacity)

    @property
    def capacity(self) -> int:
        return jax.tree.leaves(self.data)[0].shape[0]


def init(example: Any, capacity: int) -> Replay:
    """An empty buffer for transitions shaped like ``example`` (one transition, no batch axis)."""
    _checks.check_positive_int("capacity", capacity)
    data = jax.tree.map(lambda x: jnp.zeros((capacity, *jnp.shape(x)), jnp.asarray(x).dtype), example)
    return Replay(data=data, ptr=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def add(buf: Replay, batch: Any) -> Replay:
    """Writes ``n`` transitions (leaves ``[n, ...]``, cast to the buffer's dtypes); the oldest are overwritten."""
    n = jax.tree.leaves(batch)[0].shape[0]
    idx = (buf.ptr + jnp.arange(n, dtype=jnp.int32)) % buf.capacity
    data = jax.tree.map(lambda d, x: d.at[idx].set(x.astype(d.dtype)), buf.data, batch)
    return Replay(data=data, ptr=(buf.ptr + n) % buf.capacity, size=jnp.minimum(buf.size + n, buf.capacity))


def sample(buf: Replay, key: jax.Array, batch_size: int) -> Any:
    """``batch_size`` transitions drawn uniformly, with replacement, from the filled slots (leaves ``[batch, ...]``)."""
    _checks.check_positive_int("batch_size", batch_size)
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buf.size, 1))
    return jax.tree.map(lambda d: d[idx], buf.data)


def check_schedule(cfg) -> None:
    """The off-policy loop's static counts, shared by α-DDQN and σ-DDPG configs: positive, and consistent.

    ``cfg`` has ``num_steps, num_envs, train_every, eval_every, learning_starts, buffer_size, batch_size``.
    Raises a ``ValueError`` naming the argument (before anything is compiled).
    """
    for name in ("num_steps", "num_envs", "buffer_size", "batch_size", "train_every", "eval_every"):
        _checks.check_positive_int(name, getattr(cfg, name))
    _checks.check_positive_int("learning_starts", cfg.learning_starts, minimum=0)
    unit = cfg.train_every * cfg.num_envs
    if cfg.eval_every % unit:
        raise ValueError(f"argument 'eval_every' ({cfg.eval_every}) must be a multiple of train_every × num_envs "
                         f"({cfg.train_every} × {cfg.num_envs} = {unit} env steps per update)")
    if cfg.num_steps % cfg.eval_every:
        raise ValueError(f"argument 'eval_every' ({cfg.eval_every}) must divide 'num_steps' ({cfg.num_steps})")
    held = min(max(cfg.learning_starts, unit), cfg.buffer_size)
    if cfg.batch_size > held:
        raise ValueError(f"argument 'batch_size' ({cfg.batch_size}) is larger than what the buffer holds at the "
                         f"first update ({held} transitions: learning_starts={cfg.learning_starts}, "
                         f"buffer_size={cfg.buffer_size}); raise learning_starts or lower batch_size")

"""Divergence flags for the deep learners: the env step at which losses or parameters first went non-finite.

Each learner's gradient steps report whether their losses were finite, and each evaluation block
whether the parameters still are; ``train`` turns that into two columns of the sweep's table,
``diverged`` and ``diverged_step`` (-1 if never).  A diverged agent changes nothing for the others:
vmapped agents share no numbers.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def all_finite(*trees) -> jax.Array:
    """True if every leaf of every tree is finite (a scalar bool).

    The leaves are tested as one flat vector: one reduction for XLA to compile instead of one per leaf
    (σ-DDPG's actor and critic: 31 of its program's 381 fusions)."""
    leaves = [jnp.ravel(x) for t in trees for x in jax.tree.leaves(t)]
    return jnp.all(jnp.isfinite(jnp.concatenate(leaves))) if leaves else jnp.ones((), bool)


def first_bad_step(ok: jax.Array, steps: jax.Array) -> jax.Array:
    """The first of ``steps [U]`` where ``ok [U]`` is False, or -1 (int32)."""
    big = jnp.iinfo(jnp.int32).max
    first = jnp.min(jnp.where(ok, big, steps.astype(jnp.int32)))
    return jnp.where(first == big, -1, first).astype(jnp.int32)


def flags(block_bad_steps: jax.Array) -> dict[str, jax.Array]:
    """``{"diverged", "diverged_step"}`` from the per-block first bad steps ``[n_blocks]`` (-1 = none)."""
    bad = block_bad_steps >= 0
    step = jnp.min(jnp.where(bad, block_bad_steps, jnp.iinfo(jnp.int32).max))
    return {"diverged": jnp.any(bad), "diverged_step": jnp.where(jnp.any(bad), step, -1).astype(jnp.int32)}

"""Reductions whose bits do not depend on the batch they are vmapped in.

XLA on CPU lowers a vmapped ``sum``, ``dot`` or ``einsum`` to kernels whose
summation order depends on the batch size (vector width, tiling, BLAS blocking),
so the same agent's numbers differ by an ulp alone and inside a sweep.  Learners
amplify an ulp (a flipped argmax tie changes a whole trajectory), and exact
evaluations should be exactly reproducible too.  These reductions add in one fixed
order with elementwise ops, which XLA never reorders (no fast-math).  One more helper,
:func:`computed_once`, keeps XLA from recomputing a value inside each of its consumers.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_UNROLL = 16  # up to this many terms the adds are unrolled; beyond, a scan keeps the graph small


def ordered_sum(x: jax.Array, axis: int = -1) -> jax.Array:
    """``sum(x, axis)``, added left to right: ``[..., n, ...] -> [...]`` (0 for n = 0)."""
    x = jnp.moveaxis(x, axis, 0)
    n = x.shape[0]
    if n == 0:
        return jnp.zeros(x.shape[1:], x.dtype)
    if n <= _UNROLL:
        total = x[0]
        for i in range(1, n):
            total = total + x[i]
        return total
    return jax.lax.scan(lambda c, xi: (c + xi, None), x[0], x[1:])[0]


def ordered_cumsum(x: jax.Array) -> jax.Array:
    """``cumsum(x, -1)``, added left to right with elementwise ops: ``[..., n] -> [..., n]``."""
    n = x.shape[-1]
    if n <= 1:
        return x
    xs = jnp.moveaxis(x, -1, 0)
    if n <= _UNROLL:
        out = [xs[0]]
        for i in range(1, n):
            out.append(out[-1] + xs[i])
        return jnp.moveaxis(jnp.stack(out), 0, -1)
    _, rest = jax.lax.scan(lambda c, xi: (c + xi, c + xi), xs[0], xs[1:])
    return jnp.moveaxis(jnp.concatenate([xs[:1], rest]), 0, -1)


def ordered_dot(w: jax.Array, x: jax.Array, axis: int = -1) -> jax.Array:
    """``Σ_i w_i x_i`` over ``axis`` (broadcasting), in a fixed order: see :func:`ordered_sum`."""
    return ordered_sum(w * x, axis)


def pairwise_mean(x: jax.Array) -> jax.Array:
    """``mean(x)`` over a 1-d ``[n]`` array, added as a fixed binary tree of elementwise adds.

    No loop (cheap inside an update step) and no reduction kernel (whose order XLA may choose
    differently in another compilation, e.g. one partitioned over devices).
    """
    n = x.shape[0]
    while x.shape[0] > 1:
        if x.shape[0] % 2:
            x = jnp.concatenate([x, jnp.zeros((1,), x.dtype)])
        half = x.shape[0] // 2
        x = x[:half] + x[half:]
    return x[0] / n


def computed_once(x: jax.Array) -> jax.Array:
    """``x``, bit for bit (a ``-0.0`` becomes ``+0.0``), stored once instead of recomputed by its consumers.

    XLA:CPU fuses a chain of cheap elementwise ops (the unrolled Threefry, the normal's inverse error
    function) into every consumer, so a broadcast that reads each element H times computes it H times; and it
    drops ``lax.optimization_barrier`` before fusing.  A reduction is not fused into its consumers: ``x`` is
    summed with a stacked zero, which is exact, as one flat vector (the producers fused into the sum are
    vectorised along its minor axis, which ``x``'s own may be too narrow for: see :func:`ecjax.prng.normal`).
    Apply it to the costly value itself: on a cheap function of a value already made once (σ-DDPG's perturbed
    actions of its noise draws), XLA merged the two sums and fused the costly producer into the second."""
    flat = jnp.ravel(x)
    return jnp.sum(jnp.stack([flat, jnp.zeros_like(flat)]), 0).reshape(x.shape)

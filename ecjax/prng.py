"""JAX's default random numbers, bit for bit, at the cost of an unrolled Threefry.

jaxlib 0.10.2 lowers Threefry-2x32 on the CPU as a rolled loop (five iterations of four rounds, to keep
compile times short).  Inside a learner's step loop each draw, split or fold-in is then a loop of a dozen
small kernels: about 10 ns per tabular agent-step, a fifth of its step, and for one deep agent a few
hundred kernel launches per step.  :data:`UNROLLED` is a PRNG implementation (``jax.extend.random``)
that computes JAX's own ``threefry2x32`` functions, in the ``jax_threefry_partitionable`` layout that is
JAX's default, with the 20 rounds written out, which XLA fuses into one vectorised kernel.

:func:`fast` re-wraps a default key's data as an :data:`UNROLLED` key: every ``jax.random`` function then
returns exactly what it returns for the original key (``tests/test_random.py`` checks uniform, normal,
randint, bernoulli, categorical, choice, split and fold_in).  Where its premise does not hold (another key
implementation, or the non-partitionable layout) :func:`fast` returns the key unchanged.  A learner calls it
on its own key and never returns the re-wrapped key; research code (and the benchmarks, which time a
learner's parts with the learner's own random numbers) calls it the same way.

:func:`normal` is ``jax.random.normal``, bit for bit, drawn as one flat vector: XLA:CPU vectorises the
normal's inverse error function along the minor axis, which for σ-DDPG's noise draws ``[D, B, d]`` is an
action's few dimensions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import random as jex_random

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))


def _rotl(x: jax.Array, r: int) -> jax.Array:
    return (x << np.uint32(r)) | (x >> np.uint32(32 - r))


def threefry2x32(k1: jax.Array, k2: jax.Array, x1: jax.Array, x2: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Threefry-2x32 with 20 rounds (Salmon et al., 2011), unrolled; ``uint32`` arrays of one shape."""
    ks = (k1, k2, k1 ^ k2 ^ np.uint32(0x1BD11BDA))
    x1, x2 = x1 + ks[0], x2 + ks[1]
    for i in range(5):
        for r in _ROTATIONS[i % 2]:
            x1 = x1 + x2
            x2 = _rotl(x2, r) ^ x1
        x1 = x1 + ks[(i + 1) % 3]
        x2 = x2 + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x1, x2


def _counts(shape: tuple[int, ...]) -> tuple[jax.Array, jax.Array]:
    """The element indices as (high, low) 32-bit words, as JAX's partitionable layout numbers them."""
    size = int(np.prod(shape))
    if size >= 2**32:
        raise NotImplementedError(f"ecjax's unrolled Threefry draws fewer than 2**32 numbers at once; asked {shape}")
    lo = jax.lax.iota(jnp.uint32, size).reshape(shape)
    return jnp.zeros_like(lo), lo


def _split(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    b1, b2 = threefry2x32(key[0], key[1], *_counts(tuple(shape)))
    return jnp.stack([b1, b2], axis=b1.ndim)


def _fold_in(key: jax.Array, data: jax.Array) -> jax.Array:
    data = jnp.asarray(data, jnp.uint32)  # as JAX's: a uint32 scalar, whose high word is 0
    b1, b2 = threefry2x32(key[0], key[1], jnp.zeros((1,), jnp.uint32), data.reshape(1))
    return jnp.concatenate([b1, b2])


def _random_bits(key: jax.Array, bit_width: int, shape: tuple[int, ...]) -> jax.Array:
    b1, b2 = threefry2x32(key[0], key[1], *_counts(tuple(shape)))
    if bit_width == 64:
        return (b1.astype(jnp.uint64) << np.uint64(32)) | b2.astype(jnp.uint64)
    bits = b1 ^ b2
    return bits if bit_width == 32 else bits.astype({8: jnp.uint8, 16: jnp.uint16}[bit_width])


UNROLLED = jex_random.define_prng_impl(
    key_shape=(2,), seed=jex_random.threefry_prng_impl.seed, split=_split, random_bits=_random_bits,
    fold_in=_fold_in, name="threefry2x32_unrolled", tag="fry_u")


def fast(key: jax.Array) -> jax.Array:
    """``key`` (a default ``threefry2x32`` typed key) as an :data:`UNROLLED` key: the same numbers, faster."""
    if (not jax.config.jax_threefry_partitionable or not jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
            or str(jax.random.key_impl(key)) != "threefry2x32"):
        return key  # a raw uint32 key, another implementation, or the other layout: as it is
    return jax.random.wrap_key_data(jax.random.key_data(key), impl=UNROLLED)


def normal(key: jax.Array, shape: tuple[int, ...], dtype=float) -> jax.Array:
    """``jax.random.normal(key, shape, dtype)``, bit for bit (any key), drawn flat and reshaped.

    JAX draws a shape's bits as its flattened size and transforms them elementwise, so the numbers are the
    same; only the loop XLA:CPU compiles changes.  With a narrow minor axis (HalfCheetah's 6 action
    dimensions in ``[agents, D, B, 6]``) its inverse error function ran at 22 ns per number against 5 ns
    flat, and Expected σ-DDPG's two sets of noise draws cost as much as a whole plain DDPG update.
    """
    return jax.random.normal(key, (int(np.prod(shape)),), dtype).reshape(shape)

"""``jax.random.uniform``'s numbers, bit for bit, at the cost of an unrolled Threefry.

JAX lowers Threefry-2x32 on the CPU as a rolled loop (five iterations of four rounds, to keep compile
times short).  Inside a learner's step loop that loop is a dozen small kernels per draw and costs
about 10 ns per agent-step, a fifth of a tabular agent's step.  :func:`uniform` computes the same
function (JAX's default ``threefry2x32`` key, ``jax_threefry_partitionable``: one hash of the element's
index per 32-bit word, the two output words xor-ed, or joined for 64 bits) with the 20 rounds written
out, which XLA fuses into one vectorised kernel.  ``tests/test_random.py`` checks it against
``jax.random.uniform`` for many keys, shapes and both float widths; where its premises do not hold
(another key implementation, or the non-partitionable layout) it is ``jax.random.uniform`` itself.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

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


def uniform(key: jax.Array, shape: tuple[int, ...], dtype) -> jax.Array:
    """``jax.random.uniform(key, shape, dtype)`` in [0, 1), the same bits; ``key`` a default (threefry) typed key."""
    dtype = jnp.dtype(dtype)
    wide = dtype == jnp.dtype(jnp.float64)
    if (not jax.config.jax_threefry_partitionable or str(jax.random.key_impl(key)) != "threefry2x32"
            or dtype not in (jnp.dtype(jnp.float32), jnp.dtype(jnp.float64)) or (wide and not jax.config.jax_enable_x64)
            or int(np.prod(shape)) >= 2**32):
        return jax.random.uniform(key, shape, dtype)
    kd = jax.random.key_data(key)
    count = jax.lax.iota(jnp.uint32, int(np.prod(shape))).reshape(shape)
    b1, b2 = threefry2x32(kd[0], kd[1], jnp.zeros_like(count), count)
    if dtype == jnp.float32:
        bits = (b1 ^ b2) >> np.uint32(32 - 23) | np.array(1.0, np.float32).view(np.uint32)
        return jax.lax.max(jnp.float32(0.0), jax.lax.bitcast_convert_type(bits, jnp.float32) - jnp.float32(1.0))
    bits = (b1.astype(jnp.uint64) << np.uint64(32)) | b2.astype(jnp.uint64)
    bits = bits >> np.uint64(64 - 52) | np.array(1.0, np.float64).view(np.uint64)
    return jax.lax.max(jnp.float64(0.0), jax.lax.bitcast_convert_type(bits, jnp.float64) - jnp.float64(1.0))

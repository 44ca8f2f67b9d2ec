"""ecjax._random.uniform: jax.random.uniform's numbers, bit for bit (the tabular learner draws with it)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecjax import _random


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
@pytest.mark.parametrize("shape", [(), (1,), (64, 2), (7, 3, 5), (1001,)])
def test_uniform_is_jax_random_uniform_bit_for_bit(dtype, shape):
    keys = jax.random.split(jax.random.fold_in(jax.random.key(11), 3), 6)
    ours = jax.jit(jax.vmap(lambda k: _random.uniform(k, shape, dtype)))(keys)
    theirs = jax.vmap(lambda k: jax.random.uniform(k, shape, dtype))(keys)
    assert ours.dtype == theirs.dtype and ours.shape == theirs.shape == (6, *shape)
    np.testing.assert_array_equal(np.asarray(ours), np.asarray(theirs))
    assert np.all((np.asarray(ours) >= 0) & (np.asarray(ours) < 1))


def test_threefry_matches_the_published_test_vector():
    # Random123's known-answer test for Threefry-2x32, 20 rounds: key (0x13198a2e, 0x03707344),
    # counter (0x243f6a88, 0x85a308d3) -> (0xc4923a9c, 0x483df7a0).
    u = lambda x: jnp.asarray(x, jnp.uint32)
    out = _random.threefry2x32(u(0x13198A2E), u(0x03707344), u(0x243F6A88), u(0x85A308D3))
    assert [int(v) for v in out] == [0xC4923A9C, 0x483DF7A0]


def test_other_key_implementations_fall_back_to_jax_random():
    k = jax.random.key(5, impl="rbg")
    ours, theirs = _random.uniform(k, (4, 2), jnp.float32), jax.random.uniform(k, (4, 2), jnp.float32)
    np.testing.assert_array_equal(np.asarray(ours), np.asarray(theirs))

"""ecjax.prng: JAX's default random numbers, bit for bit, from an unrolled Threefry (the learners use it)."""

import jax
import jax.numpy as jnp
import numpy as np

from ecjax import prng

DRAWS = {
    "uniform32": lambda k, s: jax.random.uniform(k, s, jnp.float32),
    "uniform64": lambda k, s: jax.random.uniform(k, s, jnp.float64, -2.0, 3.0),
    "normal32": lambda k, s: jax.random.normal(k, s, jnp.float32),
    "normal64": lambda k, s: jax.random.normal(k, s, jnp.float64),
    "randint": lambda k, s: jax.random.randint(k, s, 0, 10_007),
    "bits8": lambda k, s: jax.random.bits(k, s, jnp.uint8),
    "bits64": lambda k, s: jax.random.bits(k, s, jnp.uint64),
    "bernoulli": lambda k, s: jax.random.bernoulli(k, 0.3, s),
    "categorical": lambda k, s: jax.random.categorical(k, jnp.log(jnp.asarray([0.2, 0.5, 0.3])), shape=s),
    "choice": lambda k, s: jax.random.choice(k, 100, s, replace=True),
    "split": lambda k, s: jax.random.key_data(jax.random.split(k, s)),
    "fold_in": lambda k, s: jax.random.key_data(jax.random.fold_in(jax.random.fold_in(k, 7), 2**31 + 5)),
}


def test_every_draw_is_jax_randoms_bit_for_bit():
    shapes = {d: [(1,), (64, 2), (7, 3, 5)] + ([] if d == "split" else [()]) for d in DRAWS}
    keys = jax.random.split(jax.random.fold_in(jax.random.key(11), 3), 6)
    both = lambda k: {d: [(f(prng.fast(k), s), f(k, s)) for s in shapes[d]] for d, f in DRAWS.items()}
    out = jax.jit(jax.vmap(both))(keys)  # one program for every draw
    for d, pairs in out.items():
        for s, (ours, theirs) in zip(shapes[d], pairs):
            assert ours.dtype == theirs.dtype and ours.shape == theirs.shape and ours.shape[0] == 6, (d, s)
            np.testing.assert_array_equal(np.asarray(ours), np.asarray(theirs), err_msg=f"{d} {s}")


def test_threefry_matches_the_published_test_vector():
    # Random123's known-answer test for Threefry-2x32, 20 rounds: key (0x13198a2e, 0x03707344),
    # counter (0x243f6a88, 0x85a308d3) -> (0xc4923a9c, 0x483df7a0).
    u = lambda x: jnp.asarray(x, jnp.uint32)
    out = prng.threefry2x32(u(0x13198A2E), u(0x03707344), u(0x243F6A88), u(0x85A308D3))
    assert [int(v) for v in out] == [0xC4923A9C, 0x483DF7A0]


def test_the_unrolled_key_is_one_and_other_keys_are_left_alone():
    k = jax.random.key(5)
    assert "threefry2x32_unrolled" in repr(jax.random.key_impl(prng.fast(k)))
    rbg = jax.random.key(5, impl="rbg")
    assert prng.fast(rbg) is rbg


def test_prng_normal_is_jax_random_normal_bit_for_bit_for_any_key_and_shape():
    # drawn flat and reshaped (a narrow minor axis ran XLA:CPU's erf_inv 4-5x slower): the same numbers
    shapes, dtypes = [(), (1,), (10, 64, 6), (3, 1, 17)], (jnp.float32, jnp.float64)
    keys = jax.random.split(jax.random.key(4), 3)
    pairs = lambda k: [(prng.normal(kk, s, dt), jax.random.normal(kk, s, dt))
                       for kk in (k, prng.fast(k)) for s in shapes for dt in dtypes]
    rbg = jax.random.key(4, impl="rbg")
    rbg_pairs = [(prng.normal(rbg, s), jax.random.normal(rbg, s)) for s in shapes]
    for ours, theirs in jax.jit(jax.vmap(pairs))(keys) + rbg_pairs:
        assert ours.dtype == theirs.dtype and ours.shape == theirs.shape
        np.testing.assert_array_equal(np.asarray(ours), np.asarray(theirs))

"""ecjax.host_call: a numpy function called from jitted code through XLA's FFI, as jax.pure_callback would."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecjax.envs import mujoco as native
from ecjax.host_call import HostFunction

F32 = jax.ShapeDtypeStruct((3,), jnp.float32)


def _pieces(x, n, flag):
    return {"twice": (2 * x).astype(np.float32), "count": (n + 1).astype(np.uint32),
            "flag": ~flag, "positive": (x.sum(-1) > 0).astype(np.int32)}


def test_matches_numpy_under_jit_and_nested_vmap():
    """Results (a pytree of four dtypes) equal the function applied to the batch in numpy; under vmap the
    batch axes lead every argument and result (``broadcast_all``), a scalar argument broadcast with them."""
    host = HostFunction(_pieces, "pieces")
    shapes = {"twice": F32, "count": jax.ShapeDtypeStruct((), jnp.uint32),
              "flag": jax.ShapeDtypeStruct((), jnp.bool_), "positive": jax.ShapeDtypeStruct((), jnp.int32)}
    x = jax.random.normal(jax.random.key(0), (2, 4, 3))
    n = jnp.arange(8, dtype=jnp.uint32).reshape(2, 4)
    run = jax.jit(jax.vmap(jax.vmap(lambda x, n: host(shapes, x, n, jnp.asarray(True)))))
    out = run(x, n)
    want = _pieces(np.asarray(x), np.asarray(n), np.ones((2, 4), bool))
    for k in want:
        assert out[k].dtype == want[k].dtype and out[k].shape == want[k].shape, k
        np.testing.assert_array_equal(np.asarray(out[k]), want[k])


def test_the_function_gets_read_only_numpy_views():
    """The function sees numpy arrays (jax.pure_callback hands it jax.Arrays it first copied onto device 0),
    read-only: they are XLA's own buffers."""
    seen = []

    def probe(x):
        seen.append((type(x), x.flags.writeable))
        with pytest.raises(ValueError, match="read-only"):
            x[0] = 1.0
        return x + 1.0

    out = jax.jit(lambda x: HostFunction(probe, "probe")(F32, x))(jnp.arange(3.0, dtype=jnp.float32))
    np.testing.assert_array_equal(np.asarray(out), [1.0, 2.0, 3.0])
    assert seen == [(np.ndarray, False)]


def test_an_exception_is_the_calls_error():
    """A Python exception inside the function fails the jitted call with its type and message (and the
    function's name), instead of crashing XLA's thread or returning garbage."""
    def boom(x):
        raise KeyError("no such body")

    with pytest.raises(Exception, match=r"boom raised KeyError: 'no such body'"):
        jax.block_until_ready(jax.jit(lambda x: HostFunction(boom, "boom")(F32, x))(jnp.zeros(3, jnp.float32)))


@pytest.mark.parametrize("fn, match", [
    (lambda x: x.astype(np.float64), r"wide's result 0 is float64\[3\]; result_shape_dtypes says float32\[3\]"),
    (lambda x: x[:2], r"wide's result 0 is float32\[2\]; result_shape_dtypes says float32\[3\]"),
    (lambda x: (x, x), r"wide returned a PyTreeDef\(\(\*, \*\)\); result_shape_dtypes is a PyTreeDef\(\*\)"),
    (lambda x: {"b": x}, r"wide returned a PyTreeDef\(\{'b': \*\}\); result_shape_dtypes is a PyTreeDef\(\*\)"),
])
def test_a_result_that_is_not_what_was_declared_is_refused(fn, match):
    """A result of another dtype, shape or tree structure is an error naming both, not a silent cast, a short
    copy or leaves matched by position."""
    with pytest.raises(Exception, match=match):
        jax.block_until_ready(jax.jit(lambda x: HostFunction(fn, "wide")(F32, x))(jnp.zeros(3, jnp.float32)))


def test_scalars_and_empty_arrays_cross_and_an_unmapped_dtype_is_refused():
    """Rank-0 and zero-size buffers cross both ways; a dtype the bridge has no numpy mirror for (bfloat16) is
    the call's error, naming the argument."""
    host = HostFunction(lambda s, e: (s * 3, e + 1), "small")
    out = jax.jit(lambda s, e: host((jax.ShapeDtypeStruct((), jnp.int32), jax.ShapeDtypeStruct((0, 2), jnp.float32)),
                                    s, e))(jnp.int32(7), jnp.zeros((0, 2), jnp.float32))
    assert int(out[0]) == 21 and out[1].shape == (0, 2)
    with pytest.raises(Exception, match=r"argument 0 has an XLA dtype this bridge does not map"):
        jax.block_until_ready(jax.jit(lambda x: HostFunction(np.asarray, "bf16")(F32, x))(jnp.zeros(3, jnp.bfloat16)))


def test_bad_arguments_are_refused():
    with pytest.raises(TypeError, match="argument 'fn' must be callable"):
        HostFunction(3, "three")
    host = HostFunction(lambda x: x, "same")
    jax.jit(lambda x: host(F32, x)).lower(jnp.zeros(3, jnp.float32))
    with pytest.raises(ValueError, match="argument 'result_shape_dtypes' of same must have the structure of its first"):
        jax.jit(lambda x: host({"x": F32}, x)).lower(jnp.zeros(3, jnp.float32))
    with pytest.raises(ValueError, match=r"argument 'host_calls' must be one of \['compiled', 'ffi', "
                                         r"'pure_callback'\]; got 'pybind'"):
        native.MujocoTask("hopper", host_calls="pybind")


def test_mujoco_steps_the_same_bits_through_either_bridge():
    """The native MuJoCo task's Python engine through the FFI bridge and through jax.pure_callback: the same
    states, rewards and observations, bit for bit, over a vmapped 30-step rollout (tests/test_mujoco_kernels.py
    compares the compiled kernels with both)."""
    keys = jax.random.split(jax.random.key(5), 3)
    runs = []
    for task in (native.MujocoTask("hopper", host_calls=h) for h in ("ffi", "pure_callback")):
        def rollout(key, task=task):
            def body(s, k):
                s = task.step(s, jax.random.uniform(k, (task.action_size,), jnp.float32, -1.0, 1.0))
                return s, (s.physics.raw, s.obs, s.reward)
            return jax.lax.scan(body, task.reset(key), jax.random.split(key, 30))[1]
        runs.append(jax.jit(jax.vmap(rollout))(keys))
    for a, b in zip(*runs):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert len(np.unique(np.asarray(runs[0][2]))) > 10  # the envs moved

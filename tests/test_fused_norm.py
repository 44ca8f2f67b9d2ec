"""The fused relu(LayerNorm(x)) of σ-DDPG's paper setting (ecjax.deep.fused_norm): flax's function, its gradients,
one kernel each way on the CPU, and each row's result independent of the batch it is computed in; and Expected's
noise draws through the critic's normalised last layer as one kernel."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecjax.deep import ddpg
from ecjax.deep.fused_norm import TARGETS, draws_cpu, layer_norm_relu


def _flax(x, scale, bias):
    return nn.relu(nn.LayerNorm().apply({"params": {"scale": scale, "bias": bias}}, x))


def _inputs(shape, seed=0, dtype=jnp.float32):
    k = jax.random.split(jax.random.key(seed), 4)
    H = shape[-1]
    x = (2.0 * jax.random.normal(k[0], shape) + 0.5).astype(dtype)
    scale = (1.0 + 0.3 * jax.random.normal(k[1], (H,))).astype(dtype)
    bias = (0.2 * jax.random.normal(k[2], (H,))).astype(dtype)
    return x, scale, bias, jax.random.normal(k[3], shape).astype(dtype)


def _value_and_grads(f, x, scale, bias, t):
    """f's output and the gradients of <f, t> in x, scale and bias, compiled."""
    return jax.jit(lambda *a: (f(*a[:3]), jax.grad(lambda x, s, b: jnp.sum(f(x, s, b) * a[3]), (0, 1, 2))(*a[:3])))(
        x, scale, bias, t)


@pytest.mark.parametrize("shape", [(64,), (64, 64), (10, 64, 64), (7, 16)])
def test_it_is_flax_layer_norm_then_relu_with_the_same_gradients(shape):
    x, scale, bias, t = _inputs(shape)
    y, g = _value_and_grads(layer_norm_relu, x, scale, bias, t)
    y_ref, g_ref = _value_and_grads(_flax, x, scale, bias, t)
    assert y.shape == shape and y.dtype == jnp.float32
    np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-5)
    for name, a, b in zip(("x", "scale", "bias"), g, g_ref):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * float(jnp.abs(b).max()), err_msg=name)


def test_on_the_cpu_each_pass_is_one_kernel_and_other_dtypes_run_as_jax_numpy():
    x, scale, bias, t = _inputs((64, 64))
    grad = jax.grad(lambda x, s, b: jnp.sum(layer_norm_relu(x, s, b) * t), (0, 1, 2))
    hlo = jax.jit(grad).lower(x, scale, bias).compile().as_text()
    assert TARGETS["forward"] in hlo and TARGETS["backward"] in hlo
    assert hlo.count("reduce(") == 0  # no reduction of XLA's own: the kernels compute every sum
    x64 = [a.astype(jnp.float64) for a in (x, scale, bias, t)]
    hlo64 = jax.jit(grad).lower(*x64[:3]).compile().as_text()
    assert TARGETS["forward"] not in hlo64 and TARGETS["backward"] not in hlo64
    y, g = _value_and_grads(layer_norm_relu, *x64)
    y_ref, g_ref = _value_and_grads(_flax, *x64)
    np.testing.assert_allclose(y, y_ref, rtol=1e-12, atol=1e-12)
    for a, b in zip(g, g_ref):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)


def test_an_agent_alone_and_in_any_batch_of_agents_gets_the_same_bits():
    # Under vmap the agents' rows are one kernel call; each row's numbers must not depend on its neighbours.
    x, scale, bias, t = _inputs((2, 3, 32, 64), seed=1)
    scale = scale + 0.1 * jax.random.normal(jax.random.key(2), (2, 3, 64), jnp.float32)  # each agent's own
    bias = jnp.broadcast_to(bias, (2, 3, 64))
    f = lambda x, s, b, t: _value_and_grads(layer_norm_relu, x, s, b, t)
    nested = jax.vmap(jax.vmap(f))(x, scale, bias, t)
    flat = jax.vmap(f)(*(a.reshape((6,) + a.shape[2:]) for a in (x, scale, bias, t)))
    for i, j in ((0, 0), (1, 2)):
        alone = f(x[i, j], scale[i, j], bias[i, j], t[i, j])
        for got in (jax.tree.map(lambda a: a[i, j], nested), jax.tree.map(lambda a: a[3 * i + j], flat)):
            for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(alone)):
                np.testing.assert_array_equal(a, b)
    # shared parameters, batched rows: the parameters' gradient is the sum over the batch
    g_shared = jax.grad(lambda s: jnp.sum(jax.vmap(layer_norm_relu, (0, None, None))(x[0], s, bias[0, 0]) * t[0]))(
        scale[0, 0])
    g_ref = jax.grad(lambda s: jnp.sum(_flax(x[0], s, bias[0, 0]) * t[0]))(scale[0, 0])
    np.testing.assert_allclose(g_shared, g_ref, rtol=1e-4, atol=1e-5 * float(jnp.abs(g_ref).max()))


def test_nan_inputs_come_out_as_nan_as_from_flax():
    # a diverged agent's NaNs must reach ecjax.deep.health, not be normalised away
    x, scale, bias, t = _inputs((4, 64))
    x = x.at[1, 3].set(jnp.nan)
    y, g = _value_and_grads(layer_norm_relu, x, scale, bias, t)
    y_ref, g_ref = _value_and_grads(_flax, x, scale, bias, t)
    np.testing.assert_array_equal(np.isnan(y), np.isnan(y_ref))
    y = np.asarray(y)
    assert np.isnan(y[1]).all() and not np.isnan(y[[0, 2, 3]]).any()
    for a, b in zip(g, g_ref):
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b))


def test_parameters_of_another_width_are_refused_and_no_rows_give_no_rows():
    x, scale, bias, _ = _inputs((8, 64))
    with pytest.raises(ValueError, match=r"scale and bias must be \[64\]"):
        layer_norm_relu(x, scale[:32], bias)
    empty = jnp.zeros((0, 64), jnp.float32)  # the kernels read at least one row
    y, g = _value_and_grads(layer_norm_relu, empty, scale, bias, empty)
    assert y.shape == (0, 64) and not np.asarray(g[1]).any()


@pytest.mark.parametrize("layer_norm", [True, False])
def test_ddpg_networks_normalise_with_it_and_keep_flax_layer_norms_parameters(layer_norm):
    # The actor and the critic (one action per state) call the kernels exactly where a layer norm stands, with
    # nn.LayerNorm's parameter tree, and compute the same function as the flax layers did.
    class FlaxActor(nn.Module):
        @nn.compact
        def __call__(self, obs):
            x = obs
            for h in (64, 64):
                x = nn.Dense(h)(x)
                x = nn.relu(nn.LayerNorm()(x) if layer_norm else x)
            return jnp.tanh(nn.Dense(2, name="out")(x))

    obs = jax.random.normal(jax.random.key(0), (64, 5), jnp.float32)
    actor = ddpg.Actor(2, (64, 64), layer_norm)
    p = actor.init(jax.random.key(1), obs)
    assert jax.tree.structure(p) == jax.tree.structure(FlaxActor().init(jax.random.key(1), obs))
    p = jax.tree.map(lambda a: a + 0.3 * jax.random.normal(jax.random.key(a.size), a.shape, a.dtype), p)
    loss = lambda net: jax.jit(jax.value_and_grad(lambda p: jnp.sum(net.apply(p, obs) ** 2)))
    (v, g), (v_ref, g_ref) = loss(actor)(p), loss(FlaxActor())(p)
    np.testing.assert_allclose(v, v_ref, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_ref)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * float(jnp.abs(b).max()))
    critic = ddpg.Critic((64, 64), layer_norm)
    cp = critic.init(jax.random.key(2), obs, jnp.zeros((64, 2), jnp.float32))
    for net, params, args in ((actor, p, (obs,)), (critic, cp, (obs, jnp.zeros((64, 2), jnp.float32)))):
        hlo = jax.jit(net.apply).lower(params, *args).compile().as_text()
        assert hlo.count(TARGETS["forward"]) == (2 if layer_norm else 0), type(net).__name__


def _draws_inputs(B, H, D, d, seed=0):
    k = jax.random.split(jax.random.key(seed), 7)
    f32 = lambda x: x.astype(jnp.float32)
    return (f32(2.0 * jax.random.normal(k[0], (B, H)) + 0.3), f32(jax.random.normal(k[1], (d, H))),
            f32(jax.random.uniform(k[2], (D, B, d), minval=-1.0, maxval=1.0)),
            f32(1.0 + 0.5 * jax.random.normal(k[3], (H,))), f32(0.5 * jax.random.normal(k[4], (H,))),
            f32(jax.random.normal(k[5], (H,))), jnp.float32(0.25))


def _draws_flax(u, k_a, a, scale, beta, w, b0):
    """Q of each draw, relu(LayerNorm(u + a @ k_a)) @ w + b0, through flax's norm, and ∂Q/∂a by autodiff."""
    q = lambda a: _flax(u + a @ k_a, scale, beta) @ w + b0
    return q(a), jax.grad(lambda a: jnp.sum(q(a)))(a)


@pytest.mark.parametrize("B,H,D,d", [(64, 64, 10, 1), (64, 64, 10, 6), (5, 16, 1, 3)])
def test_the_draws_kernel_is_the_critics_last_layer_through_flax_layer_norm(B, H, D, d):
    # Expected σ-DDPG's D noise draws per state through the critic's join layer, its norm and the output layer:
    # Q and the action gradient in one kernel (ddpg.draws_q's one-pass sums), against flax's layers and autodiff.
    args = _draws_inputs(B, H, D, d)
    program = jax.jit(draws_cpu)
    (q, dq), (q_ref, dq_ref) = program(*args), jax.jit(_draws_flax)(*args)
    assert q.shape == (D, B) and dq.shape == (D, B, d) and q.dtype == dq.dtype == jnp.float32
    np.testing.assert_allclose(q, q_ref, rtol=1e-5, atol=1e-5 * float(jnp.abs(q_ref).max()))
    np.testing.assert_allclose(dq, dq_ref, rtol=1e-4, atol=1e-5 * float(jnp.abs(dq_ref).max()))
    hlo = program.lower(*args).compile().as_text()
    assert TARGETS["draws"] in hlo and hlo.count("fusion(") == 0, "the draws in more than the kernel"


def test_the_draws_kernel_gives_an_agent_the_same_bits_alone_and_in_a_batch():
    args = _draws_inputs(16, 64, 4, 2, seed=3)
    batch = [jnp.stack([x + 0.1 * i * jnp.ones_like(x) for i in range(3)]) for x in args]  # each agent its own
    q, dq = jax.jit(jax.vmap(draws_cpu))(*batch)
    nested = jax.jit(jax.vmap(jax.vmap(draws_cpu)))(*(x[None] for x in batch))
    for i in range(3):
        alone = jax.jit(draws_cpu)(*(x[i] for x in batch))
        for got in ((q[i], dq[i]), (nested[0][0, i], nested[1][0, i])):
            for a, b in zip(got, alone):
                np.testing.assert_array_equal(a, b)


def test_nan_in_a_state_comes_out_of_the_draws_kernel_as_nan_in_that_state_only():
    u, *rest = _draws_inputs(8, 64, 5, 2)
    u = u.at[3, 7].set(jnp.nan)
    (q, dq), (q_ref, dq_ref) = jax.jit(draws_cpu)(u, *rest), jax.jit(_draws_flax)(u, *rest)
    np.testing.assert_array_equal(np.isnan(q), np.isnan(q_ref))
    np.testing.assert_array_equal(np.isnan(dq), np.isnan(dq_ref))
    q = np.asarray(q)
    assert np.isnan(q[:, 3]).all() and not np.isnan(np.delete(q, 3, axis=1)).any()


def test_the_draws_kernel_refuses_buffers_of_other_shapes_before_reading_them():
    u, k_a, a, scale, beta, w, b0 = _draws_inputs(8, 64, 5, 2)
    with pytest.raises(ValueError, match=r"k_a \(3, 64\) \(want \(2, 64\)\)"):
        draws_cpu(u, jnp.zeros((3, 64), jnp.float32), a, scale, beta, w, b0)
    with pytest.raises(ValueError, match=r"a \(5, 7, 2\) \(want \(5, 8, 2\)\), w \(32,\)"):
        draws_cpu(u, k_a, a[:, :7], scale, beta, w[:32], b0)
    with pytest.raises(ValueError, match=r"u must be \[B, H\] and a \[D, B, d\]"):
        draws_cpu(u, k_a, a[0], scale, beta, w, b0)
    with pytest.raises(ValueError, match=r"none of them 0; got \(0, 64\) and \(5, 0, 2\)"):  # it divides by B
        draws_cpu(u[:0], k_a, a[:, :0], scale, beta, w, b0)
    with pytest.raises(ValueError, match=r"w of dtype float64 \(want float32\)"):
        draws_cpu(u, k_a, a, scale, beta, w.astype(jnp.float64), b0)

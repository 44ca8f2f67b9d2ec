"""``relu(LayerNorm(x))`` as one kernel each way on the CPU: the paper setting's normalised hidden layers (and
Expected's noise draws through the last of them).

XLA:CPU (jaxlib 0.10.2) compiles flax's ``nn.LayerNorm`` followed by a ReLU into separate kernels between the
layer's matmuls: the two row reductions, the normalisation, and in the backward pass four more reductions and
their elementwise work.  At the learners' sizes (64 units, 64 rows, 1-100 agents) each kernel costs about as much
as a matmul, and a 64-wide layer with the norm ran at 0.33-0.57 of its speed without (forward, backward and an
SGD step; ``experiments/bench_layer_norm.py``; 0.84-0.85 with these kernels).  Here the forward pass (the
statistics, the normalisation, scale, bias and ReLU) is one loop per row, and the backward pass (the ReLU mask,
``∂x``, ``∂scale``, ``∂bias``) another, both Numba ``cfunc`` handlers (:mod:`ecjax.deep.norm_kernels`, imported
at the first CPU trace) called through XLA's typed FFI (``jax.ffi.ffi_call``).

:func:`layer_norm_relu` computes flax's layer norm (variance E[x²] − E[x]², clipped at 0, ε inside the square
root) to float32 rounding: the kernels sum in their own order, so the bits differ from ``nn.LayerNorm``'s in the
last places; each row's result depends on that row and its parameters alone, never on the batch it came in.  Off
the CPU, or for other dtypes than float32, the same function runs as ``jax.numpy`` code.

:func:`draws_cpu` is a third kernel: Expected σ-DDPG's D noise draws per state through the critic's normalised
last hidden layer and its output (:func:`ecjax.deep.ddpg.draws_q`: Q and ∂Q/∂a from the norm's closed-form
statistics and the ReLU mask), one loop per draw where ``jax.numpy`` took a dozen kernels over the draws'
``[D, B, H]`` activations and two batched products one or d + 1 columns wide.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

# the FFI targets' names (ecjax.deep.norm_kernels registers its handlers under them)
TARGETS = {"forward": "ecjax_layer_norm_relu_fwd", "backward": "ecjax_layer_norm_relu_bwd",
           "draws": "ecjax_layer_norm_draws_q"}


# ------------------------------------------------------------------------------------------ the function
def _forward_jnp(x, scale, bias, eps):
    """flax's statistics (``nn.LayerNorm``, ``use_fast_variance``), then scale, bias and ReLU: ``(y, x̂, 1/σ)``."""
    mean = jnp.mean(x, -1, keepdims=True)
    var = jnp.maximum(jnp.mean(x * x, -1, keepdims=True) - mean * mean, 0.0)
    r = jax.lax.rsqrt(var + eps)
    xhat = (x - mean) * r
    return jax.nn.relu(xhat * scale + bias), xhat, r[..., 0]


def _backward_jnp(dy, xhat, r, scale, bias):
    dz = jnp.where(xhat * scale + bias > 0, dy, 0.0)
    du = dz * scale
    dx = r[..., None] * (du - jnp.mean(du, -1, keepdims=True) - xhat * jnp.mean(du * xhat, -1, keepdims=True))
    rows = tuple(range(dy.ndim - 1))
    return dx, jnp.sum(dz * xhat, rows), jnp.sum(dz, rows)


def _register() -> None:
    from ecjax.deep import norm_kernels  # Numba, imported and the handlers compiled at the first CPU trace

    norm_kernels.register()


def _forward_cpu(x, scale, bias):
    _register()
    S = jax.ShapeDtypeStruct
    return jax.ffi.ffi_call(TARGETS["forward"], (S(x.shape, x.dtype), S(x.shape, x.dtype), S(x.shape[:-1], x.dtype)),
                            vmap_method="broadcast_all")(x, scale, bias)


def _backward_cpu(dy, xhat, r, scale, bias):
    _register()
    S = jax.ShapeDtypeStruct
    shapes = (S(dy.shape, dy.dtype), S(scale.shape, scale.dtype), S(bias.shape, bias.dtype))
    return jax.ffi.ffi_call(TARGETS["backward"], shapes, vmap_method="broadcast_all")(dy, xhat, r, scale, bias)


def kernels_apply(*arrays: jax.Array, eps: float) -> bool:
    """Whether the kernels compute this call: float32 ``arrays``, flax's ε = 1e-6, none of them empty."""
    return all(x.dtype == jnp.float32 and x.size > 0 for x in arrays) and eps == 1e-6


def draws_cpu(u, k_a, a, scale, beta, w, b0):
    """The CPU kernel of :func:`ecjax.deep.ddpg.draws_q`'s one-pass sums with a layer norm (ε = 1e-6):
    ``u [B, H]``, ``k_a [d, H]``, ``a [D, B, d]``, ``scale, beta, w [H]``, ``b0 []`` (float32) to Q of each draw
    ``[D, B]`` and its action gradient ``[D, B, d]``, in one loop over the draws' ``[D, B, H]`` activations."""
    if u.ndim != 2 or a.ndim != 3 or 0 in u.shape + a.shape:
        raise ValueError(f"draws_cpu: u must be [B, H] and a [D, B, d], none of them 0; got {u.shape} and {a.shape}")
    (B, H), (D, _, d) = u.shape, a.shape
    args = {"u": u, "k_a": k_a, "a": a, "scale": scale, "beta": beta, "w": w, "b0": b0}
    want = {"k_a": (d, H), "a": (D, B, d), "scale": (H,), "beta": (H,), "w": (H,), "b0": ()}
    wrong = [f"{k} {args[k].shape} (want {want[k]})" for k in want if args[k].shape != want[k]]
    wrong += [f"{k} of dtype {x.dtype} (want float32)" for k, x in args.items() if x.dtype != jnp.float32]
    if wrong:  # the kernel reads every buffer by these shapes, as float32
        raise ValueError(f"draws_cpu: for u {u.shape} and a {a.shape}: " + ", ".join(wrong))
    _register()
    S = jax.ShapeDtypeStruct
    return jax.ffi.ffi_call(TARGETS["draws"], (S(a.shape[:-1], a.dtype), S(a.shape, a.dtype)),
                            vmap_method="broadcast_all")(u, k_a, a, scale, beta, w, b0.reshape(1))


def _fwd(x, scale, bias, eps):
    if kernels_apply(x, scale, bias, eps=eps):
        y, xhat, r = jax.lax.platform_dependent(x, scale, bias, cpu=_forward_cpu,
                                                default=functools.partial(_forward_jnp, eps=eps))
    else:
        y, xhat, r = _forward_jnp(x, scale, bias, eps)
    return y, (xhat, r, scale, bias)


def _bwd(eps, res, dy):
    xhat, r, scale, bias = res
    if kernels_apply(xhat, scale, bias, eps=eps):
        return tuple(jax.lax.platform_dependent(dy, xhat, r, scale, bias, cpu=_backward_cpu, default=_backward_jnp))
    return _backward_jnp(dy, xhat, r, scale, bias)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _layer_norm_relu(x, scale, bias, eps):
    return _fwd(x, scale, bias, eps)[0]


_layer_norm_relu.defvjp(_fwd, _bwd)


def layer_norm_relu(x: jax.Array, scale: jax.Array, bias: jax.Array, eps: float = 1e-6) -> jax.Array:
    """``relu(LayerNorm(x))`` over the last axis, flax's ``nn.relu(nn.LayerNorm(epsilon=eps)(x))`` with that
    module's ``scale`` and ``bias``, to float32 rounding; differentiable (its own backward pass).

    Args:
      x: ``[..., H]``, any leading axes (rows).
      scale, bias: ``[H]``.

    Returns ``[..., H]``.  On the CPU, in float32 with ε = 1e-6 (flax's default), each pass is one kernel
    (see the module); under ``vmap`` the batch axes lead each kernel's buffers.
    """
    H = x.shape[-1]
    if scale.shape != (H,) or bias.shape != (H,):
        raise ValueError(f"layer_norm_relu: scale and bias must be [{H}] (x's last axis); got {scale.shape} and "
                         f"{bias.shape}")
    return _layer_norm_relu(x.reshape(-1, H), scale, bias, float(eps)).reshape(x.shape)

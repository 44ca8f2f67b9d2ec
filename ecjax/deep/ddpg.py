"""DDPG, Expected σ-DDPG and Surrogate σ-DDPG (the appendix boxes), in one jittable ``train``.

Read top to bottom: the config, the networks, the noise, one acting step (the
boxes' first lines), one update (the critic target, the critic loss, the actor
gradient, the soft target update), the evaluation, and ``train``: one ``lax.scan``
over evaluation blocks, each a scan over units of ``train_every`` acting steps
followed by a burst of ``updates_per_train`` gradient steps (1 and 1 by default, the boxes'
schedule; the reference code's is 100 and 50).

The three learners differ only where :mod:`ecjax.criterion` says, with α = 1
(every action is perturbed):

* the action stored: ``a_env = clip(μ(s) + n)`` (DDPG, Expected) or ``a_chosen = μ(s)``
  (Surrogate);
* the critic's next-state value: ``Q'(s', μ'(s'))``, or for Expected the mean of
  ``Q'(s', clip(μ'(s') + n_j))`` over D1 noise draws;
* the actor's objective, the same way: ``Q(s, μ(s))``, or for Expected the mean of
  ``Q(s, clip(μ(s) + n_j))`` over D2 draws (a reparameterised gradient through the clip).

Where ecjax's defaults and the authors' reference code (their OpenAI Baselines fork) differ, a static
setting selects the reference's: ``train_every=100, updates_per_train=50`` (its 50 updates after each
100 rollout steps), ``l2_convention="tf"`` (TensorFlow's ``l2_regularizer``: λΣw²/2, not λΣw²) and
``update_order="simultaneous"`` (both gradients from the pre-update critic).  Under OU noise the
buffer also stores the previous noise ``N_{t-1}``, so that the actor's D2 draws at ``s_t`` follow
``N_t | N_{t-1}``, the law the executed noise was drawn from (the target's D1 draws at ``s_{t+1}``
follow ``N_{t+1} | N_t``, from the stored ``N_t``).
"""

from __future__ import annotations

from functools import partial
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from ecjax import _checks, _keys, prng
from ecjax import criterion as crit
from ecjax._numerics import computed_once
from ecjax.deep import fused_norm, health, replay
from ecjax.deep.fused_norm import layer_norm_relu
from ecjax.deep.networks import check_widths
from ecjax.sweeps import agents, fields, metrics, progress
from ecjax.envs import control


# --------------------------------------------------------------------------------------------- config
# The critic's weight decay is critic_l2 · scale · Σw²: "sum" (ecjax), "tf" (TensorFlow's l2_regularizer, the reference).
L2_SCALE = {"sum": 1.0, "tf": 0.5}
# Which critic the actor's gradient goes through: the one just updated, or the one before the update (the reference).
UPDATE_ORDERS = ("critic_first", "simultaneous")


_F32 = "float32"
P = fields.param
_POSITIVE = fields.within(0.0, np.inf, lo_open=True)


@fields.config
class DDPGConfig:
    """One σ-DDPG agent.

    Leaves are vmappable sweep axes (``cfg.replace(sigma=...)``, ``grid(sigma=[...])``); static fields
    fix shapes and choices (one compiled program per value).  Where ecjax's defaults and the authors'
    reference code differ, a static setting selects the reference's (module docstring).  Build it with
    :func:`ddpg_config`, which makes the task and casts every leaf to its dtype.
    """

    sigma: jax.Array = P(0.2, "the exploration noise std per action dimension, on the [-1, 1] action scale",
                         dtype=_F32, check=fields.within(0.0, np.inf))
    criterion: jax.Array = P(crit.STANDARD, "the learner: 0 DDPG, 1 Expected σ-DDPG, 2 Surrogate σ-DDPG",
                             dtype="int32", encode=crit.criterion_index, names=crit.NAMES)
    actor_lr: jax.Array = P(1e-4, "the actor's Adam learning rate", dtype=_F32, check=_POSITIVE)
    critic_lr: jax.Array = P(1e-3, "the critic's Adam learning rate", dtype=_F32, check=_POSITIVE)
    critic_l2: jax.Array = P(1e-2, "the critic's weight decay λ (see l2_convention)", dtype=_F32,
                             check=fields.within(0.0, np.inf))
    tau: jax.Array = P(0.01, "the soft target update rate", dtype=_F32, check=fields.within(0.0, 1.0, lo_open=True))
    gamma: jax.Array = P(0.99, "the discount γ", dtype=_F32, check=fields.within(0.0, 1.0, hi_open=True))
    ou_theta: jax.Array = P(0.15, "the OU noise's mean reversion θ (noise='ou' only)", dtype=_F32,
                            check=fields.within(0.0, np.inf))
    ou_dt: jax.Array = P(0.01, "the OU noise's time step dt (noise='ou' only)", dtype=_F32, check=_POSITIVE)
    test_sigmas: jax.Array = P((), "smaller noise levels the learned μ is also tested with", dtype=_F32,
                               shape="[B]", check=fields.within(0.0, np.inf))
    env: Any = P(None, "the task (Brax's API: reset, step, observation_size, action_size)", static=True,
                 internal=True)
    env_name: str = P("", "the task's name", static=True, internal=True)
    noise: str = P("gaussian", "the exploration noise, 'gaussian' (i.i.d.) or 'ou' (Ornstein-Uhlenbeck)",
                   static=True, check=fields.one_of(("gaussian", "ou")))
    hidden: tuple = P((64, 64), "hidden widths of the actor and the critic", static=True)
    layer_norm: bool = P(True, "layer norm before each hidden ReLU", static=True)
    num_steps: int = P(100_000, "env steps per agent, all its envs together", static=True, check=fields.at_least(1))
    num_envs: int = P(1, "envs stepped together", static=True, check=fields.at_least(1))
    buffer_size: int = P(100_000, "replay capacity (transitions)", static=True, check=fields.at_least(1))
    batch_size: int = P(64, "transitions per gradient step", static=True, check=fields.at_least(1))
    learning_starts: int = P(1_000, "env steps before the first update", static=True, check=fields.at_least(0))
    train_every: int = P(1, "acting steps per unit, all envs stepping together", static=True,
                         check=fields.at_least(1))
    updates_per_train: int = P(1, "gradient steps in the burst after each unit's acting steps (the reference: "
                               "train_every=100, updates_per_train=50)", static=True, check=fields.at_least(1))
    l2_convention: str = P("sum", "the critic's weight decay: 'sum', critic_l2·Σw² (ecjax), or 'tf', "
                           "critic_l2·Σw²/2 (the reference's TensorFlow l2_regularizer)", static=True,
                           check=fields.one_of(tuple(L2_SCALE)))
    update_order: str = P("critic_first", "'critic_first' (the actor's gradient through the critic just updated) "
                          "or 'simultaneous' (both gradients from the critic before the update, the reference's)",
                          static=True, check=fields.one_of(UPDATE_ORDERS))
    d1: int = P(10, "Expected's noise draws for the critic target", static=True, check=fields.at_least(1))
    d2: int = P(10, "Expected's noise draws for the actor objective", static=True, check=fields.at_least(1))
    max_episode_steps: int = P(1_000, "the time limit: a truncation, bootstrapped through", static=True,
                               check=fields.at_least(1))
    eval_every: int = P(10_000, "env steps between evaluations (divides num_steps)", static=True,
                        check=fields.at_least(1))
    eval_envs: int = P(4, "test episodes per noise level at each evaluation", static=True, check=fields.at_least(1))
    eval_steps: int = P(1_000, "steps each test env runs", static=True, check=fields.at_least(1))
    reset_every: int = P(32, "acting steps between refreshes of the pool of reset states", static=True,
                         check=fields.at_least(1))
    random_warmup: bool = P(False, "uniform chosen actions before learning starts (see act())", static=True)

    @property
    def obs_size(self) -> int:
        return int(self.env.observation_size)

    @property
    def action_size(self) -> int:
        return int(self.env.action_size)

    def unused(self) -> dict[str, str]:
        """Leaves that the static settings leave unused (a sweep refuses axes over them)."""
        if self.noise == "ou":
            return {}
        return {n: f"noise is {self.noise!r} (the OU parameters act only with noise='ou')" for n in ("ou_theta", "ou_dt")}

    def check(self) -> None:
        """Refuses bad values before anything is compiled: each field's declared check, then the ones
        across fields (see :mod:`ecjax._checks`)."""
        if self.env is None:
            raise ValueError("argument 'env' is missing; build the config with ddpg_config(env_name, ...)")
        fields.check_declared(self)
        check_widths(self.hidden, "some")
        replay.check_schedule(self)


class NamedTask:
    """A physics task of :data:`ecjax.envs.control.BRAX` by name (on any backend: Brax's or the native
    MuJoCo one), made (:func:`ecjax.envs.control.make`) on first use and shared by every handle with the
    same name, backend and kwargs.

    A config holds the handle, so that building one imports and loads nothing (Brax's import, its system
    loading and the abstract traces took 2-3 s of a build here); tracing ``train`` makes the task, and every
    attribute (``reset``, ``step``, ``observation_size``, ``sys``) is the made task's, so the numbers
    are the task's own.  Handles of plain kwargs (numbers, strings, tuples of them: :mod:`ecjax._keys`)
    compare and hash by (name, backend, kwargs), so two configs of the same task share one compiled program;
    a handle with any other kwarg (an array, say) makes its own task and equals only itself.
    """

    _made: dict[tuple, Any] = {}
    _own: Any = None  # the task of a handle whose kwargs have no key (not shared)

    def __init__(self, name: str, backend: str | None = None, kwargs: dict[str, Any] | None = None):
        # the default backend named, so that a default and an explicit choice of it are the same task
        self.name, self.kwargs = name, dict(kwargs or {})
        self.backend = control.default_backend(name) if backend is None else backend

    def _key(self) -> tuple | None:
        kwargs_key = _keys.kwargs_key(self.kwargs)
        return None if kwargs_key is None else (self.name, self.backend, kwargs_key)

    def make(self) -> Any:
        """The task itself (made once per process and key, or once per handle whose kwargs have none)."""
        key = self._key()
        made = self._own if key is None else NamedTask._made.get(key)
        if made is None:
            # Usually first asked for inside the trace of `train`: evaluated eagerly, so that the task's arrays
            # (Brax's system) are concrete, as when made outside, not tracers of that trace leaking into the cache.
            with jax.ensure_compile_time_eval():
                made = control.make(self.name, backend=self.backend, **self.kwargs)
            if key is None:
                self._own = made
            else:
                NamedTask._made[key] = made
        return made

    def __getattr__(self, attr: str) -> Any:
        if attr.startswith("__") or attr in ("name", "backend", "kwargs"):
            raise AttributeError(attr)  # protocols (numpy's, copy's) and an unset handle are not the task's
        return getattr(self.make(), attr)

    def __eq__(self, other: Any) -> bool:
        if self is other:
            return True
        key = self._key()
        return isinstance(other, NamedTask) and key is not None and key == other._key()

    def __hash__(self) -> int:
        key = self._key()
        return id(self) if key is None else hash(key)

    def __repr__(self) -> str:
        return f"NamedTask({self.name!r}, backend={self.backend!r}, kwargs={self.kwargs!r})"


def _task(env, backend, env_kwargs) -> tuple[Any, str]:
    """``(task, name)`` of the builder's ``env``: a toy task made at once, a physics task as a :class:`NamedTask`
    (made at once only when ``env_kwargs`` are given, so that its constructor checks them before any work;
    its sizes are the task's own by construction), or the given task object, checked (:func:`_check_task`)."""
    if isinstance(env, str) and env in control.BRAX:
        if backend is not None and backend not in control.BACKENDS:
            raise ValueError(f"argument 'backend' must be one of {list(control.BACKENDS)}; got {backend!r}")
        task = NamedTask(env, backend, env_kwargs)
        if env_kwargs:
            task.make()
        return task, env
    if isinstance(env, str):
        task = control.make(env, backend=backend, **(env_kwargs or {}))  # refuses an unknown name
        _check_task(task)
        return task, env
    if all(hasattr(env, a) for a in ("reset", "step", "observation_size", "action_size")):
        _check_task(env)
        return env, type(env).__name__
    raise ValueError(f"argument 'env' must be one of {list(control.NAMES)} or a task with Brax's API; got {env!r}")


@fields.builder(DDPGConfig, env=f"a task of ecjax.envs.control.NAMES ({', '.join(control.NAMES)}) or a task "
                "object with Brax's API (reset, step, observation_size, action_size)",
                backend=f"the Brax backend, one of {', '.join(control.BACKENDS)}; None: "
                        "ecjax.envs.control.default_backend(env) (Brax tasks only)",
                env_kwargs="keyword arguments of the task's constructor")
def ddpg_config(env: str | object, *, backend: str | None = None, env_kwargs: dict | None = None,
                **kw) -> DDPGConfig:
    """A checked :class:`DDPGConfig`: every leaf cast to its dtype.  A Brax task is made when ``train``
    is first traced (see :class:`NamedTask`), so building a config takes milliseconds."""
    task, name = _task(env, backend, env_kwargs)
    return fields.build(DDPGConfig, env=task, env_name=name, **kw)


def _check_task(task) -> None:
    """The task's states must fit the networks built from its sizes: ``obs [observation_size]`` from
    ``reset`` and ``step``, scalar ``reward`` and ``done``.  Traced abstractly (nothing runs)."""
    O, d = task.observation_size, task.action_size
    for name, v in (("observation_size", O), ("action_size", d)):
        if not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"argument 'env': {name} must be a positive int; got {v!r}")
    s0 = task.abstract_reset() if hasattr(task, "abstract_reset") else jax.eval_shape(task.reset, jax.random.key(0))
    s1 = jax.eval_shape(task.step, s0, jax.ShapeDtypeStruct((int(d),), jnp.float32))
    for where, st in (("reset", s0), ("step", s1)):
        if tuple(st.obs.shape) != (int(O),):
            raise ValueError(f"argument 'env': {where} returns obs of shape {tuple(st.obs.shape)}, but "
                             f"observation_size is {O}: the networks take obs [{O}]")
        for f in ("reward", "done"):
            if tuple(getattr(st, f).shape) != ():
                raise ValueError(f"argument 'env': {where} returns {f} of shape {tuple(getattr(st, f).shape)}; "
                                 "a scalar is needed")


# ------------------------------------------------------------------------------------------- networks
def _shift(init):
    # Output layers start near zero, U(±3e-3) (uniform on [0, 6e-3) shifted), as in DDPG.
    return lambda key, shape, dtype=jnp.float32: init(key, shape, dtype) - 3e-3


class Actor(nn.Module):
    """``obs [..., O] -> μ [..., d]`` in [-1, 1]: hidden ReLU layers (layer norm before the ReLU), tanh output."""

    action_size: int
    hidden: Sequence[int] = (64, 64)
    layer_norm: bool = True

    @nn.compact
    def __call__(self, obs):
        x = obs
        for i, h in enumerate(self.hidden):
            x = nn.Dense(h)(x)
            x = layer_norm_relu(x, *_Affine(name=f"LayerNorm_{i}")(h)) if self.layer_norm else nn.relu(x)
        out = nn.Dense(self.action_size, kernel_init=_shift(nn.initializers.uniform(6e-3)),
                       bias_init=_shift(nn.initializers.uniform(6e-3)), name="out")(x)
        return jnp.tanh(out)


class JoinDense(nn.Module):
    """``Dense(features)`` of ``concat([x, a], -1)`` (its kernel ``[X + d, features]``: the same parameters),
    returned in two parts, ``u = x @ K[:X] + b`` and ``K[X:]`` (``[d, features]``), whose sum
    ``u + a @ K[X:]`` is the layer's output.  For ``x [B, X]`` and D action draws ``a [D, B, d]``, the
    ``X``-wide product runs once for all the draws; only the ``d``-wide one is per draw."""

    features: int
    kernel_init: Any = nn.initializers.lecun_normal()
    bias_init: Any = nn.initializers.zeros_init()

    @nn.compact
    def __call__(self, x, d: int):
        X = x.shape[-1]
        kernel = self.param("kernel", self.kernel_init, (X + d, self.features), jnp.float32)
        bias = self.param("bias", self.bias_init, (self.features,), jnp.float32)
        return x @ kernel[:X] + bias, kernel[X:]


class _Affine(nn.Module):
    """The parameters of ``nn.LayerNorm`` (``scale`` ones, ``bias`` zeros), for :func:`join_layer_norm` and
    :func:`ecjax.deep.fused_norm.layer_norm_relu`."""

    @nn.compact
    def __call__(self, features: int):
        return (self.param("scale", nn.initializers.ones_init(), (features,), jnp.float32),
                self.param("bias", nn.initializers.zeros_init(), (features,), jnp.float32))


class _DenseParams(nn.Module):
    """The parameters of ``nn.Dense(features)`` on ``inputs``-wide inputs (``kernel [inputs, features]``, then
    ``bias [features]``: the same tree and initial values), for :func:`draws_q`."""

    features: int
    kernel_init: Any = nn.initializers.lecun_normal()
    bias_init: Any = nn.initializers.zeros_init()

    @nn.compact
    def __call__(self, inputs: int):
        return (self.param("kernel", self.kernel_init, (inputs, self.features), jnp.float32),
                self.param("bias", self.bias_init, (self.features,), jnp.float32))


def join_layer_norm(u, k_a, a, scale, bias, eps: float = 1e-6):
    """``LayerNorm(u + a @ k_a)`` over the last axis (``u [..., B, H]``, ``k_a [d, H]``, ``a [..., B, d]``
    with leading draw axes; flax's ``nn.LayerNorm``: variance E[z²] − E[z]², ε = 1e-6).

    Each row's mean and second moment come from u's (one pass over ``[B, H]``) and the d-dimensional
    action: E[z] = E[u] + a·E[k], E[z²] = E[u²] + 2 a·(u kᵀ)/H + aᵀ(k kᵀ/H)a.  D draws then cost one
    elementwise pass over ``[D, B, H]`` instead of two reductions and the normalisation."""
    H = u.shape[-1]
    mean_u, sq_u = jnp.mean(u, -1), jnp.mean(u * u, -1)                       # [B]
    cross = (u @ k_a.T) / H                                                   # [B, d]
    gram = (k_a @ k_a.T) / H                                                  # [d, d]
    mean = mean_u + a @ jnp.mean(k_a, -1)                                      # [..., B]
    sq = sq_u + 2.0 * jnp.sum(a * cross, -1) + jnp.sum((a @ gram) * a, -1)
    r = jax.lax.rsqrt(jnp.maximum(sq - mean * mean, 0.0) + eps)
    return (u + a @ k_a - mean[..., None]) * r[..., None] * scale + bias


def _draws_reference(eps, u, k_a, a, norm, w, b0):
    """``relu(LN(u + a @ k_a)) @ w + b0`` (no norm when ``norm`` is None) as :class:`Critic` writes it."""
    x = u + a @ k_a if norm is None else join_layer_norm(u, k_a, a, *norm, eps=eps)
    return nn.relu(x) @ w + b0


def _draws_parts(eps, u, k_a, a, norm, w, b0):
    """Q of the D draws ``[D, B]`` and its action gradient ``[D, B, d]``: with a norm, in float32 on the CPU,
    one kernel (:func:`ecjax.deep.fused_norm.draws_cpu`); else :func:`_draws_parts_jnp`."""
    if norm is not None and fused_norm.kernels_apply(u, k_a, a, *norm, w, b0, eps=eps):
        def sums(u, k_a, a, scale, beta, w, b0):
            return _draws_parts_jnp(eps, u, k_a, a, (scale, beta), w, b0)

        return jax.lax.platform_dependent(u, k_a, a, *norm, w, b0, cpu=fused_norm.draws_cpu, default=sums)
    return _draws_parts_jnp(eps, u, k_a, a, norm, w, b0)


def _draws_parts_jnp(eps, u, k_a, a, norm, w, b0):
    """Q of the D draws and its action gradient, each from one pass over the draws' ``[B, D, H]`` activations.

    Only each unit's ReLU mask M enters: with ``t = u_c + a @ k_c`` (u and the kernel rows centred: the norm's
    mean) and ``z = r t s + β``, ``q = r Σ_h M w s t + Σ_h M w β + b0`` and ``∂q/∂a = r K - P r³ (X + G a)``,
    where ``K_i = Σ_h M w s k_c,i``, ``P = Σ_h M w s t``, ``r = (var + ε)^-½``, ``var = v_u + 2 a·X + aᵀG a``
    (``X = u_c k_cᵀ/H``, ``G = k_c k_cᵀ/H``).  So the sums over the H units are products of M with the
    per-state vector ``w s u_c`` and the d + 1 shared ones: two products, no backward pass over ``[B, D, H]``.
    Without a norm: r = 1, s = 1, β = 0 and nothing is centred."""
    H, d = u.shape[-1], k_a.shape[0]
    a_t = jnp.swapaxes(a, 0, 1)                                             # [B, D, d]: a state's draws together
    if norm is None:
        k, ws, cols = k_a, w, (w[None, :] * k_a).T                           # [H, d]
    else:
        scale, beta = norm
        u = u - jnp.mean(u, -1, keepdims=True)
        k = k_a - jnp.mean(k_a, -1, keepdims=True)
        ws = w * scale
        cols = jnp.concatenate([(ws[None, :] * k).T, (w * beta)[:, None]], -1)   # [H, d + 1]
    t = u[:, None, :] + a_t @ k                                              # [B, D, H]
    if norm is None:
        z = t
    else:
        X, G = (u @ k.T) / H, (k @ k.T) / H                                   # [B, d], [d, d]
        aG = a_t @ G
        var = jnp.mean(u * u, -1)[:, None] + 2.0 * jnp.sum(a_t * X[:, None], -1) + jnp.sum(aG * a_t, -1)
        r = jax.lax.rsqrt(jnp.maximum(var, 0.0) + eps)                       # [B, D]
        z = t * r[..., None] * scale + beta
    m = (z > 0).astype(t.dtype)
    mc = m @ cols                                                            # [B, D, d (+1)]
    K = mc[..., :d]
    P = jnp.einsum("bdh,bh->bd", m, ws * u) + jnp.sum(a_t * K, -1)
    if norm is None:
        q, dq = P + b0, K
    else:
        q = r * P + mc[..., d] + b0
        dq = r[..., None] * K - (P * r ** 3 * (var > 0))[..., None] * (X[:, None] + aG)
    return jnp.swapaxes(q, 0, 1), jnp.swapaxes(dq, 0, 1)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _draws_q(eps, u, k_a, a, norm, w, b0):
    return _draws_parts(eps, u, k_a, a, norm, w, b0)[0]


def _draws_q_fwd(eps, u, k_a, a, norm, w, b0):
    q, dq = _draws_parts(eps, u, k_a, a, norm, w, b0)
    return q, (u, k_a, a, norm, w, b0, dq)


def _draws_q_bwd(eps, res, ct):
    u, k_a, a, norm, w, b0, dq = res
    # The action's cotangent from the one pass; the parameters' (the critic's own gradient through the draws,
    # which no learner takes) by autodiff of the reference, which XLA drops where they are not used.
    _, pull = jax.vjp(lambda u, k_a, norm, w, b0: _draws_reference(eps, u, k_a, a, norm, w, b0), u, k_a, norm, w, b0)
    ct_u, ct_k, ct_norm, ct_w, ct_b0 = pull(ct)
    return ct_u, ct_k, ct[..., None] * dq, ct_norm, ct_w, ct_b0


_draws_q.defvjp(_draws_q_fwd, _draws_q_bwd)


def draws_q(u, k_a, a, norm, w, b0, eps: float = 1e-6):
    """The critic's Q for D action draws per state, ``relu(LN(u + a @ k_a)) @ w + b0``, for the join layer
    last: ``u [B, H]`` (the join layer's obs part), ``k_a [d, H]``, ``a [..., B, d]`` (leading draw axes),
    ``norm`` the LayerNorm's ``(scale [H], bias [H])`` or None, the output layer's ``w [H]`` and ``b0 []``.
    Returns ``q [..., B]``.  Q and its action gradient (the actor's, under Expected) each take one pass over
    the draws' activations (:func:`_draws_parts`); the same function as the layers, to float32 rounding."""
    lead = a.shape[:-2]
    q = _draws_q(eps, u, k_a, a.reshape((-1,) + a.shape[-2:]), norm, w, b0)
    return q.reshape(lead + q.shape[-1:])


class Critic(nn.Module):
    """``(obs [..., O], a [..., d]) -> Q [...]``: obs through the first layer, the action joins at the second."""

    hidden: Sequence[int] = (64, 64)
    layer_norm: bool = True

    @nn.compact
    def __call__(self, obs, action):
        # Leading axes broadcast: obs [B, O] with actions [D, B, d] (D noise draws) gives Q [D, B]; the obs
        # layer, and the obs part of the join layer and of its layer norm, run once for all the draws.
        near_zero = _shift(nn.initializers.uniform(6e-3))
        out_init = dict(kernel_init=near_zero, bias_init=near_zero)
        d = action.shape[-1]
        x = obs
        for i, h in enumerate(self.hidden):
            if i != 1:
                x = nn.Dense(h, name=f"Dense_{i}")(x)
                x = layer_norm_relu(x, *_Affine(name=f"LayerNorm_{i}")(h)) if self.layer_norm else nn.relu(x)
                continue
            u, k_a = JoinDense(h, name="Dense_1")(x, d)
            if action.ndim > u.ndim == 2 and i == len(self.hidden) - 1:  # D draws into the last layer
                norm = _Affine(name="LayerNorm_1")(h) if self.layer_norm else None
                kernel, bias = _DenseParams(1, name="out", **out_init)(h)
                return draws_q(u, k_a, action, norm, kernel[:, 0], bias[0])
            if not self.layer_norm:
                x = nn.relu(u + action @ k_a)
            elif action.ndim > u.ndim:  # draws sharing each u: the norm's statistics from u's
                x = nn.relu(join_layer_norm(u, k_a, action, *_Affine(name="LayerNorm_1")(h)))
            else:
                x = layer_norm_relu(u + action @ k_a, *_Affine(name="LayerNorm_1")(h))
        if len(self.hidden) == 1:
            u, k_a = JoinDense(1, name="out", **out_init)(x, d)
            return (u + action @ k_a)[..., 0]
        return nn.Dense(1, name="out", **out_init)(x)[..., 0]


def networks(cfg: DDPGConfig) -> tuple[Actor, Critic]:
    return Actor(cfg.action_size, tuple(cfg.hidden), cfg.layer_norm), Critic(tuple(cfg.hidden), cfg.layer_norm)


def l2_penalty(critic_params) -> jax.Array:
    """Σ‖W‖² over the critic's kernels, the output layer's excepted (DDPG's critic weight decay; the loss
    weighs it by :func:`l2_term`)."""
    flat = jax.tree_util.tree_flatten_with_path(critic_params)[0]
    return sum(jnp.sum(w**2) for path, w in flat
               if "kernel" in jax.tree_util.keystr(path) and "out" not in jax.tree_util.keystr(path))


def l2_term(cfg: DDPGConfig, critic_params) -> jax.Array:
    """The critic loss' weight decay: ``critic_l2 · Σw²`` (``l2_convention="sum"``) or ``critic_l2 · Σw²/2``
    (``"tf"``, TensorFlow's ``l2_regularizer(critic_l2)`` as the reference code uses it)."""
    return cfg.critic_l2 * L2_SCALE[cfg.l2_convention] * l2_penalty(critic_params)


# --------------------------------------------------------------------------------- observation scaling
@struct.dataclass
class RunningStats:
    """Running mean and variance of the observations (Chan et al.'s parallel update)."""

    count: jax.Array
    mean: jax.Array
    m2: jax.Array


def stats_init(size: int) -> RunningStats:
    return RunningStats(count=jnp.full((), 1e-4, jnp.float32), mean=jnp.zeros(size, jnp.float32),
                        m2=jnp.zeros(size, jnp.float32))


def stats_update(st: RunningStats, x: jax.Array) -> RunningStats:
    n = x.shape[0]
    mean_b, var_b = jnp.mean(x, 0), jnp.var(x, 0)
    tot = st.count + n
    delta = mean_b - st.mean
    return RunningStats(count=tot, mean=st.mean + delta * n / tot,
                        m2=st.m2 + var_b * n + delta**2 * st.count * n / tot)


def normalize(st: RunningStats, obs: jax.Array) -> jax.Array:
    """``clip((obs - mean) / std, -5, 5)``, the running statistics of everything observed so far."""
    std = jnp.sqrt(st.m2 / st.count + 1e-8)
    return jnp.clip((obs - st.mean) / std, -5.0, 5.0)


# ---------------------------------------------------------------------------------------------- noise
def noise_step(cfg: DDPGConfig, key, n_prev):
    """The next exploration noise ``n_t`` given ``n_{t-1}``: N(0, σ²) i.i.d., or Ornstein-Uhlenbeck
    ``n_t = n_{t-1} - θ n_{t-1} dt + σ √dt ε``.  Shapes follow ``n_prev``; any leading draw axes broadcast."""
    return noise_given(cfg, prng.normal(key, n_prev.shape, n_prev.dtype), n_prev)


def noise_given(cfg: DDPGConfig, eps, n_prev):
    """:func:`noise_step` given its standard normal draw ``eps`` (the shape of ``n_prev``)."""
    if cfg.noise == "gaussian":
        return cfg.sigma * eps
    return n_prev - cfg.ou_theta * n_prev * cfg.ou_dt + cfg.sigma * jnp.sqrt(cfg.ou_dt) * eps


def perturb(a: jax.Array, n: jax.Array) -> jax.Array:
    """``clip(a + n, -1, 1)``: the executed action (the gradient flows through the clip)."""
    return jnp.clip(a + n, -1.0, 1.0)


# ---------------------------------------------------------------------------------------------- state
@struct.dataclass
class TrainState:
    actor: Any
    critic: Any
    actor_target: Any
    critic_target: Any
    actor_opt: Any
    critic_opt: Any
    obs_stats: RunningStats
    buffer: replay.Replay
    env_state: Any         # [E] task states
    t_episode: jax.Array   # [E] steps into the episode
    ep_return: jax.Array   # [E] undiscounted return of the episode in progress
    noise: jax.Array       # [E, d] the last exploration noise (the OU process' state; 0 at an episode's start)
    reset_pool: Any        # [E] fresh reset states, refreshed every reset_every acting steps


def optimizers(cfg: DDPGConfig):
    # Built inside train, so the learning rates may be traced (swept) leaves.
    return optax.adam(cfg.actor_lr), optax.adam(cfg.critic_lr)


def reset_envs(cfg: DDPGConfig, key, n: int | None = None):
    """``n`` (default ``cfg.num_envs``) fresh env states, leaves ``[n, ...]``, in the dtypes ``step_envs`` returns."""
    n = cfg.num_envs if n is None else n
    st = control.strong(jax.vmap(cfg.env.reset)(jax.random.split(key, n)))
    st = st.replace(obs=jnp.asarray(st.obs, jnp.float32), reward=jnp.asarray(st.reward, jnp.float32))
    # Give reset states the dtypes step returns (Brax's reset metrics follow jax_enable_x64, its step's
    # do not), so that loops carrying either type-check.
    after = jax.eval_shape(lambda s: step_envs(cfg, s, jnp.zeros(n, jnp.int32),
                                                jnp.zeros((n, cfg.action_size), jnp.float32))[0], st)
    return jax.tree.map(lambda x, a: jnp.asarray(x, a.dtype), st, after)


def init(cfg: DDPGConfig, key, *, pool: bool = True) -> TrainState:
    """An agent's initial state.  ``pool=False`` leaves out the reset pool's draw (the pool is then a copy of the
    initial env states), for a caller that refreshes it before its first use, as :func:`train_state` does: on a
    Brax task, a reset fewer for XLA to compile (each is Brax's physics, inlined)."""
    k_actor, k_critic, k_env, k_pool = jax.random.split(key, 4)
    actor_net, critic_net = networks(cfg)
    O, d = cfg.obs_size, cfg.action_size
    actor = actor_net.init(k_actor, jnp.zeros((1, O)))
    critic = critic_net.init(k_critic, jnp.zeros((1, O)), jnp.zeros((1, d)))
    opt_a, opt_c = optimizers(cfg)
    example = {"obs": jnp.zeros(O, jnp.float32), "action": jnp.zeros(d, jnp.float32),
               "reward": jnp.zeros((), jnp.float32), "next_obs": jnp.zeros(O, jnp.float32),
               "terminated": jnp.zeros((), bool), "noise": jnp.zeros(d, jnp.float32)}
    if cfg.noise == "ou":  # N_{t-1}, which N_t was drawn given: the actor's D2 draws need it (see actor_noise)
        example["prev_noise"] = jnp.zeros(d, jnp.float32)
    E = cfg.num_envs
    env_state = reset_envs(cfg, k_env)
    reset_pool = reset_envs(cfg, k_pool) if pool else env_state
    return TrainState(actor=actor, critic=critic, actor_target=actor, critic_target=critic,
                      actor_opt=opt_a.init(actor), critic_opt=opt_c.init(critic), obs_stats=stats_init(O),
                      buffer=replay.init(example, cfg.buffer_size), env_state=env_state,
                      t_episode=jnp.zeros(E, jnp.int32), ep_return=jnp.zeros(E, jnp.float32),
                      noise=jnp.zeros((E, d), jnp.float32), reset_pool=reset_pool)


def _where_env(done, new, old):
    """Per env (leading axis): ``new`` where ``done``, else ``old``; for any pytree of [E, ...] leaves."""
    return jax.tree.map(lambda a, b: jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), a, b), new, old)


def step_envs(cfg: DDPGConfig, env_state, t_episode, action):
    """Steps every env: the learner's env step, true terminations and time-limit truncations apart.

    Args:
      env_state: the envs' states, leaves ``[E, ...]``.
      t_episode: ``[E]`` int32, steps taken in each env's episode.
      action: ``[E, action_size]`` float32, the executed action ``a_env``.

    Returns:
      ``(next_state, t_episode + 1, terminated [E] bool, truncated [E] bool)``; a truncated episode has
      reached ``cfg.max_episode_steps`` without terminating.  Nothing is reset here (``train`` does that).
    """
    nxt = jax.vmap(cfg.env.step)(env_state, action)
    nxt = nxt.replace(obs=jnp.asarray(nxt.obs, jnp.float32), reward=jnp.asarray(nxt.reward, jnp.float32))
    terminated = nxt.done > 0.5
    t = t_episode + 1
    truncated = (t >= cfg.max_episode_steps) & ~terminated
    return control.strong(nxt), t, terminated, truncated


# --------------------------------------------------------------------------------------------- acting
def act(cfg: DDPGConfig, ts: TrainState, key, warmup=False):
    """One acting step of all envs: a_chosen = μ(s), a_env = clip(a_chosen + n), store, step.

    With ``warmup`` (before learning starts, if ``cfg.random_warmup``) a_chosen is drawn uniformly
    from the action box instead of μ(s): the critic then sees chosen actions away from μ, which
    Surrogate's critic, trained on a_chosen only, needs to tell ∇_a Q_σ at all.
    """
    actor_net, _ = networks(cfg)
    k_noise, k_warm = jax.random.split(key)
    obs = ts.env_state.obs.astype(jnp.float32)
    obs_stats = stats_update(ts.obs_stats, obs)
    # a_chosen <- μ(s_t | φ)
    a_chosen = actor_net.apply(ts.actor, normalize(obs_stats, obs))
    if cfg.random_warmup:
        a_rand = jax.random.uniform(k_warm, a_chosen.shape, a_chosen.dtype, -1.0, 1.0)
        a_chosen = jnp.where(warmup, a_rand, a_chosen)
    # a_env <- a_chosen + N_t (clipped to the action box)
    n = noise_step(cfg, k_noise, ts.noise)
    a_env = perturb(a_chosen, n)
    # r_t, s_{t+1} <- ACT(a_env)
    nxt, t, terminated, truncated = step_envs(cfg, ts.env_state, ts.t_episode, a_env)
    # Store (s_t, a, r_t, s_{t+1}, N_t): a = a_env (DDPG, Expected) or a_chosen (Surrogate); under OU also N_{t-1}
    transition = {"obs": obs, "action": crit.stored_action(cfg.criterion, a_chosen, a_env), "reward": nxt.reward,
                  "next_obs": nxt.obs, "terminated": terminated, "noise": n}
    if cfg.noise == "ou":
        transition["prev_noise"] = ts.noise
    buffer = replay.add(ts.buffer, transition)
    done = terminated | truncated
    score = ts.ep_return + nxt.reward
    stats = {"return_sum": jnp.sum(jnp.where(done, score, 0.0)), "episodes": jnp.sum(done),
             "terminated": jnp.sum(terminated), "truncated": jnp.sum(truncated)}
    # Finished episodes restart from the pool of fresh reset states (and a fresh noise process).
    ts = ts.replace(obs_stats=obs_stats, buffer=buffer, env_state=_where_env(done, ts.reset_pool, nxt),
                    t_episode=jnp.where(done, 0, t), ep_return=jnp.where(done, 0.0, score),
                    noise=jnp.where(done[:, None], 0.0, n))
    return ts, stats


# --------------------------------------------------------------------------------------------- update
def _noise_average(cfg: DDPGConfig, q_draws, q_at_mean):
    """The mean over the draw axis of ``q_draws [D, B]``.  Without noise (σ = 0) every draw is the mean
    action itself, and the average is taken to be ``q_at_mean`` exactly: summing D equal numbers and
    dividing by D can be an ulp off, and the three learners then coincide bit for bit."""
    return jnp.where(cfg.sigma > 0, jnp.mean(q_draws, axis=0), q_at_mean)


def draws_noise(cfg: DDPGConfig, key, n_prev) -> jax.Array:
    """:func:`noise_step` for Expected's noise draws (``n_prev [D, batch, d]``), its normal numbers stored once.

    The critic broadcasts each draw across its units, and XLA:CPU would fuse the generator (the unrolled
    Threefry, the normal's inverse error function) into those kernels, computing every number once per unit.
    Made once as the perturbed actions instead, the generator ran in one loop with the actor's output broadcast
    over the draws, at 31 ns a number against 5 ns alone.  So only the generator's numbers are made once, from
    the key alone; σ, the OU terms and the perturbation are cheap enough for the critic's kernels to repeat."""
    return noise_given(cfg, computed_once(prng.normal(key, n_prev.shape, n_prev.dtype)), n_prev)


def target_noise(cfg: DDPGConfig, batch, key) -> jax.Array:
    """Expected's D1 noise terms for the target at ``s'_i = s_{t+1}``: the next noise ``N_{t+1}`` given the
    stored ``N_t`` (under OU; i.i.d. N(0, σ²) under Gaussian noise).  ``[D1, batch, d]``."""
    return draws_noise(cfg, key, jnp.broadcast_to(batch["noise"], (cfg.d1, *batch["noise"].shape)))


def actor_noise(cfg: DDPGConfig, batch, key) -> jax.Array:
    """Expected's D2 noise terms for the actor at ``s_i = s_t``: the law the executed ``N_t`` was drawn from,
    ``N_t`` given the stored previous noise ``N_{t-1}`` (``batch["prev_noise"]``, under OU; i.i.d. N(0, σ²) under
    Gaussian noise, which stores no previous noise).  ``[D2, batch, d]``."""
    prev = batch["prev_noise"] if cfg.noise == "ou" else batch["noise"]  # Gaussian: only the shape is used
    return draws_noise(cfg, key, jnp.broadcast_to(prev, (cfg.d2, *prev.shape)))


def critic_targets(cfg: DDPGConfig, ts: TrainState, batch, key) -> jax.Array:
    """``y_i = r_i + γ(1 - terminated_i) v_i`` with the criterion's next-state value ``v_i``. ``[batch]``."""
    actor_net, critic_net = networks(cfg)
    s2 = normalize(ts.obs_stats, batch["next_obs"])
    mu2 = actor_net.apply(ts.actor_target, s2)                              # μ'(s'_i)
    v_greedy = critic_net.apply(ts.critic_target, s2, mu2)                  # Q'(s'_i, μ'(s'_i))
    # Expected: D1 noise terms n_j given N_i, and the mean of Q'(s'_i, clip(μ'(s'_i) + n_j))
    def v_draws():
        n = target_noise(cfg, batch, key)
        return _noise_average(cfg, critic_net.apply(ts.critic_target, s2, perturb(mu2, n)), v_greedy)

    v_explore = crit.explore_value_if_expected(cfg.criterion, v_draws, v_greedy)
    v = crit.bootstrap(cfg.criterion, v_greedy, v_explore, 1.0)
    return jax.lax.stop_gradient(crit.td_target(batch["reward"], cfg.gamma, batch["terminated"].astype(v.dtype), v))


def critic_loss(cfg: DDPGConfig, critic, obs_stats, batch, y):
    """``L = mean_i (y_i - Q(s_i, a_i | θ))² + critic_l2 · Σ‖W‖²`` (``· ½`` under ``l2_convention="tf"``, see
    :func:`l2_term`); returns ``(L, mean Q)``."""
    _, critic_net = networks(cfg)
    q = critic_net.apply(critic, normalize(obs_stats, batch["obs"]), batch["action"])
    return jnp.mean((y - q) ** 2) + l2_term(cfg, critic), jnp.mean(q)


def actor_objective(cfg: DDPGConfig, actor, critic, obs_stats, batch, key):
    """The actor ascends ``mean_i Q(s_i, μ(s_i))`` (DDPG, Surrogate) or ``mean_i mean_j Q(s_i, clip(μ(s_i)+n_j))``
    (Expected, D2 draws of :func:`actor_noise`: under OU, N_t given the stored N_{t-1}): the reparameterised
    gradient ∇_a Q at the perturbed actions times ∇_φ μ."""
    actor_net, critic_net = networks(cfg)
    s = normalize(obs_stats, batch["obs"])
    mu = actor_net.apply(actor, s)
    q_greedy = critic_net.apply(critic, s, mu)
    def q_draws():
        n = actor_noise(cfg, batch, key)
        return _noise_average(cfg, critic_net.apply(critic, s, perturb(mu, n)), q_greedy)

    q_explore = crit.explore_value_if_expected(cfg.criterion, q_draws, q_greedy)
    return jnp.mean(crit.bootstrap(cfg.criterion, q_greedy, q_explore, 1.0))


def update(cfg: DDPGConfig, ts: TrainState, key):
    """One gradient step on a batch sampled from the buffer (see :func:`learn`)."""
    k_sample, k_target, k_actor = jax.random.split(key, 3)
    return learn(cfg, ts, replay.sample(ts.buffer, k_sample, cfg.batch_size), k_target, k_actor)


def learn(cfg: DDPGConfig, ts: TrainState, batch, k_target, k_actor):
    """The boxes' update on ``batch`` (``[batch_size, ...]`` leaves): critic, then actor, then targets.
    ``k_target`` draws Expected's D1 target noises, ``k_actor`` its D2 actor noises.

    The actor's gradient goes through the critic *after* this step's critic update under
    ``update_order="critic_first"`` (the default), or through the critic *before* it under ``"simultaneous"``
    (the reference code: one ``sess.run`` computes both gradients from the same critic, then applies both).
    The critic target ``y`` is computed from the target networks before either step, in both orders; the
    targets then move towards the new online networks."""
    opt_a, opt_c = optimizers(cfg)
    y = critic_targets(cfg, ts, batch, k_target)
    (c_loss, q_mean), g_c = jax.value_and_grad(lambda c: critic_loss(cfg, c, ts.obs_stats, batch, y),
                                               has_aux=True)(ts.critic)
    upd, critic_opt = opt_c.update(g_c, ts.critic_opt, ts.critic)
    critic = optax.apply_updates(ts.critic, upd)
    # The actor's critic: the one just updated ("critic_first"), or the one before ("simultaneous", the reference's).
    critic_for_actor = critic if cfg.update_order == "critic_first" else ts.critic
    obj, g_a = jax.value_and_grad(lambda a: -actor_objective(cfg, a, critic_for_actor, ts.obs_stats, batch,
                                                             k_actor))(ts.actor)
    upd, actor_opt = opt_a.update(g_a, ts.actor_opt, ts.actor)
    actor = optax.apply_updates(ts.actor, upd)
    # Target networks: θ⁻ <- τ θ + (1 - τ) θ⁻ at every update
    soft = lambda new, old: jax.tree.map(lambda p, q: cfg.tau * p + (1.0 - cfg.tau) * q, new, old)
    ts = ts.replace(actor=actor, critic=critic, actor_opt=actor_opt, critic_opt=critic_opt,
                    actor_target=soft(actor, ts.actor_target), critic_target=soft(critic, ts.critic_target))
    return ts, {"critic_loss": c_loss, "actor_loss": obj, "q_mean": q_mean}


# ------------------------------------------------------------------------------------------ evaluation
def evaluate(cfg: DDPGConfig, ts: TrainState, key) -> dict[str, jax.Array]:
    """Test returns of μ on fresh episodes: noise-free (the paper's "Test") and with N(0, σ'²) for each σ'
    in ``test_sigmas``.  Each level plays one episode in each of ``eval_envs`` envs, for at most
    ``eval_steps`` steps; an episode counts once it terminates or reaches the time limit.

    The loop stops as soon as every episode has ended (a ``while_loop``: no resets inside, and short
    episodes early in training cost little).  Returns ``mean [1+B]`` (NaN where no episode ended)
    and ``episodes [1+B]``.
    """
    levels = jnp.concatenate([jnp.zeros(1, jnp.float32), jnp.reshape(cfg.test_sigmas, (-1,))])
    L, E = levels.shape[0], cfg.eval_envs
    score, ended = _episodes(cfg, ts.actor, ts.obs_stats, key, jnp.repeat(levels, E)[:, None], cfg.eval_steps)
    total = jnp.where(ended, score, 0.0).reshape(L, E).sum(-1)
    count = ended.reshape(L, E).sum(-1)
    return {"mean": jnp.where(count > 0, total / jnp.maximum(count, 1), jnp.nan), "episodes": count}


def _episodes(cfg: DDPGConfig, actor, obs_stats, key, sig, steps: int):
    """One fresh episode per row of ``sig [n, 1]`` (its noise std σ'), μ + N(0, σ'²) clipped, for at most
    ``steps`` steps; the loop stops once every episode has ended.  Returns ``(score [n], ended [n])``."""
    actor_net, _ = networks(cfg)
    n = sig.shape[0]
    k_reset, k_run = jax.random.split(key)

    def running(carry):
        i, _, _, _, ended = carry
        return (i < steps) & ~jnp.all(ended)

    def step(carry):
        i, state, t, score, ended = carry
        mu = actor_net.apply(actor, normalize(obs_stats, state.obs))
        a = perturb(mu, sig * prng.normal(jax.random.fold_in(k_run, i), mu.shape, mu.dtype))
        nxt, t, terminated, truncated = step_envs(cfg, state, t, a)
        # An ended episode's env keeps stepping (its state is never used again); its score is frozen.
        score = jnp.where(ended, score, score + nxt.reward)
        return i + 1, nxt, t, score, ended | terminated | truncated

    carry = (jnp.zeros((), jnp.int32), reset_envs(cfg, k_reset, n), jnp.zeros(n, jnp.int32), jnp.zeros(n, jnp.float32),
             jnp.zeros(n, bool))
    _, _, _, score, ended = jax.lax.while_loop(running, step, carry)
    return score, ended


# ----------------------------------------------------------------------------------------------- train
def train_state(cfg: DDPGConfig, key: jax.Array) -> tuple[TrainState, dict[str, jax.Array]]:
    """Trains one agent for ``num_steps`` env steps; returns ``(final TrainState, curves)``.

    Curves, one entry per evaluation block ``[T/N]``: ``train_return`` (mean return of the noisy training
    episodes finished in the block; NaN if none), ``test_return`` (μ without noise), ``test_return_sigma
    [T/N, B]`` (μ with each σ' of ``test_sigmas``), ``critic_loss``, ``actor_loss`` (−objective) and
    ``q_mean`` (means over the block's updates; NaN before learning starts), ``episodes_terminated`` and
    ``episodes_truncated``, ``test_episodes [T/N, 1+B]``, ``steps``, ``first_bad_step`` (-1, or the
    first env step whose losses, or the block's final parameters, were non-finite); and two scalars,
    ``diverged`` and ``diverged_step`` (:mod:`ecjax.deep.health`).  :func:`train` returns the curves only.
    """
    k_init, k_run, k_eval = jax.random.split(prng.fast(key), 3)  # the same numbers, unrolled Threefry
    ts = init(cfg, k_init, pool=False)  # the first acting step refreshes the pool (u = 0 or i = 0 below)
    unit = cfg.train_every * cfg.num_envs
    units_per_block = cfg.eval_every // unit
    n_blocks = cfg.num_steps // cfg.eval_every
    # Fresh reset states every reset_every acting steps, not every step: a Brax reset costs a step.  When a
    # unit is longer than that (the reference's train_every=100), the refresh happens inside the unit.
    pool_in_unit = cfg.train_every > cfg.reset_every
    pool_every = max(1, cfg.reset_every // cfg.train_every)
    refresh = lambda ts, k: ts.replace(reset_pool=reset_envs(cfg, k))

    def burst(ts, key):
        # updates_per_train gradient steps, each on its own batch; the losses reported are their means.
        if cfg.updates_per_train == 1:
            return update(cfg, ts, key)
        ts, losses = jax.lax.scan(lambda ts, k: update(cfg, ts, k), ts, jax.random.split(key, cfg.updates_per_train))
        return ts, jax.tree.map(jnp.mean, losses)

    def unit_step(ts, u):
        # u (and i below) are unbatched scan inputs: the branches below stay real branches under vmap.
        k_act, k_update, k_pool = jax.random.split(jax.random.fold_in(k_run, u), 3)
        if not pool_in_unit:
            ts = jax.lax.cond(u % pool_every == 0, lambda ts: refresh(ts, k_pool), lambda ts: ts, ts)
        warmup = u * unit < cfg.learning_starts

        def act_step(ts, i):
            if pool_in_unit:
                ts = jax.lax.cond(i % cfg.reset_every == 0, lambda ts: refresh(ts, jax.random.fold_in(k_pool, i)),
                                  lambda ts: ts, ts)
            return act(cfg, ts, jax.random.fold_in(k_act, i), warmup)

        ts, stats = jax.lax.scan(act_step, ts, jnp.arange(cfg.train_every))
        stats = jax.tree.map(jnp.sum, stats)
        nan = jnp.full((), jnp.nan, jnp.float32)
        # Then the burst of updates, once the buffer holds learning_starts transitions.
        updated = (u + 1) * unit >= cfg.learning_starts
        ts, losses = jax.lax.cond(updated, lambda ts: burst(ts, k_update),
                                  lambda ts: (ts, {"critic_loss": nan, "actor_loss": nan, "q_mean": nan}), ts)
        ok = ~updated | (jnp.isfinite(losses["critic_loss"]) & jnp.isfinite(losses["actor_loss"]))
        progress.tick((u + 1) * unit, cfg.num_steps, unit)  # traces nothing unless a sweep shows progress
        return ts, {**stats, **losses, "ok": ok, "step": (u + 1) * unit}

    def block(ts, b):
        ts, s = jax.lax.scan(unit_step, ts, b * units_per_block + jnp.arange(units_per_block))
        ev = evaluate(cfg, ts, jax.random.fold_in(k_eval, b))
        n_up = jnp.sum(~jnp.isnan(s["critic_loss"]))
        mean_up = lambda x: jnp.where(n_up > 0, jnp.nansum(x) / jnp.maximum(n_up, 1), jnp.nan)
        n_ep = jnp.sum(s["episodes"])
        return ts, {
            "train_return": jnp.where(n_ep > 0, jnp.sum(s["return_sum"]) / jnp.maximum(n_ep, 1), jnp.nan),
            "test_return": ev["mean"][0], "test_return_sigma": ev["mean"][1:], "test_episodes": ev["episodes"],
            "critic_loss": mean_up(s["critic_loss"]), "actor_loss": mean_up(s["actor_loss"]),
            "q_mean": mean_up(s["q_mean"]),
            "episodes_terminated": jnp.sum(s["terminated"]), "episodes_truncated": jnp.sum(s["truncated"]),
            "steps": (b + 1) * cfg.eval_every,
            "first_bad_step": health.first_bad_step(
                jnp.append(s["ok"], health.all_finite(ts.actor, ts.critic)),
                jnp.append(s["step"], (b + 1) * cfg.eval_every)),
        }

    ts, curves = jax.lax.scan(block, ts, jnp.arange(n_blocks))
    return ts, {**curves, **health.flags(curves["first_bad_step"])}


def train(cfg: DDPGConfig, key: jax.Array) -> dict[str, jax.Array]:
    """The curves of :func:`train_state`: the jittable ``train(config, key)`` the sweep runs."""
    return train_state(cfg, key)[1]


# sweep(..., keep=("actor", "obs_stats")) keeps parts of the final TrainState (ecjax.sweeps.agents)
agents.declare(train, state=train_state)

metrics.declare(train, steps="steps",
                curves=("train_return", "test_return", "test_return_sigma", "test_episodes", "critic_loss",
                 "actor_loss", "q_mean", "episodes_terminated", "episodes_truncated", "first_bad_step"))


def policy(cfg: DDPGConfig, ts: TrainState, obs: jax.Array) -> jax.Array:
    """The learned mean action μ(obs) (observations normalised as in training), ``[..., d]``."""
    return networks(cfg)[0].apply(ts.actor, normalize(ts.obs_stats, obs))


# ----------------------------------------------------------------------------------- a trained agent
def play(cfg: DDPGConfig, actor, obs_stats, key, episodes: int, sigma, max_steps: int | None = None
         ) -> dict[str, jax.Array]:
    """``episodes`` fresh episodes of μ + N(0, σ'²) (``sigma`` = σ'; 0 is the paper's noise-free test), one
    per env, each to its end or the time limit (``max_steps``, default ``max_episode_steps``).

    ``actor`` and ``obs_stats`` are the final state's parts (a kept ``obs_stats`` state dict is turned
    back into :class:`RunningStats`).  Returns ``score [episodes]`` and ``ended [episodes]``.
    """
    stats = obs_stats if isinstance(obs_stats, RunningStats) else RunningStats(**obs_stats)
    sig = jnp.full((episodes, 1), sigma, jnp.float32)
    return dict(zip(("score", "ended"), _episodes(cfg, actor, stats, key, sig, max_steps or cfg.max_episode_steps)))


def rollout(cfg: DDPGConfig, actor, obs_stats, key, sigma, steps: int) -> dict[str, Any]:
    """One episode of μ + N(0, σ'²), recorded: ``state`` (the task's states after each step, a pytree of
    ``[steps, ...]``; a Brax state's ``pipeline_state`` is what ``brax.io.html`` draws), ``first`` (the
    reset state), ``reward [steps]`` and ``done [steps]``; what follows the first ``done`` is not the episode."""
    stats = obs_stats if isinstance(obs_stats, RunningStats) else RunningStats(**obs_stats)
    actor_net, _ = networks(cfg)
    k_reset, k_run = jax.random.split(key)
    first = reset_envs(cfg, k_reset, 1)

    def step(carry, i):
        state, t = carry
        mu = actor_net.apply(actor, normalize(stats, state.obs))
        a = perturb(mu, sigma * prng.normal(jax.random.fold_in(k_run, i), mu.shape, mu.dtype))
        nxt, t, terminated, truncated = step_envs(cfg, state, t, a)
        unbatched = jax.tree.map(lambda x: x[0], nxt)
        return (nxt, t), {"state": unbatched, "reward": nxt.reward[0], "done": (terminated | truncated)[0]}

    _, out = jax.lax.scan(step, (first, jnp.zeros(1, jnp.int32)), jnp.arange(steps))
    return {**out, "first": jax.tree.map(lambda x: x[0], first)}

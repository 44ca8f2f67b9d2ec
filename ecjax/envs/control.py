"""Continuous-control tasks for σ-DDPG: Brax physics, and small tasks with known optima.

Every task has Brax's explicit-state API: ``reset(key) -> State`` and
``step(state, action) -> State``, ``State`` holding ``obs``, ``reward`` and
``done`` (a true termination), actions in ``[-1, 1]^action_size``.  Time limits
are not the task's business: the learner truncates episodes after
``max_episode_steps`` and keeps bootstrapping through the cut (the paper's code
treated the limit as a terminal state).

Backends: ``"mujoco"`` is native MuJoCo on gymnasium's v5 models and task definitions, through a
host callback (:mod:`ecjax.envs.mujoco`, ``docs/mujoco.md``); the others are Brax's.  ``spring`` is
the default here, the fastest Brax pipeline on a CPU (HalfCheetah with 64 envs: about 14,000 steps/s
on ``spring``, 4,600 on ``positional``, 1,500 on ``mjx``), except where its physics fails the task or
native MuJoCo is faster (:data:`ENV_BACKENDS`: InvertedPendulum runs on ``generalized``, HalfCheetah,
Hopper and Walker2d on ``mujoco``); ``backend="mjx"`` gives MuJoCo's own dynamics on JAX, ``"mujoco"`` the
same model natively.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ecjax import _checks

BRAX = ("inverted_pendulum", "halfcheetah", "hopper", "walker2d", "ant", "humanoid")
BACKENDS = ("spring", "positional", "generalized", "mjx", "mujoco")
TOY = ("quadratic_bandit", "linear_quadratic")
NAMES = BRAX + TOY
DEFAULT_BACKEND = "spring"
# Per-env defaults where spring's physics fails the task: on spring, DDPG's InvertedPendulum never
# balanced (test return about 100 of 1,000 after 60,000 steps, every σ and criterion), on generalized it
# reaches 1,000 within 20,000 steps (results/mujoco_ddpg/).  generalized runs it at 25-40% of spring's speed.
# And where native MuJoCo is the fastest physics and σ-DDPG learns on it: HalfCheetah, 36,810 env-steps/s at
# 100 agents against spring's 14,113 (results/benchmarks/physics.*), σ-DDPG end to end 2.9× spring's speed,
# three agents' test return -222 -> 764 over 20,000 steps (physics.learn.*).  Walker2d: on spring DDPG did
# not learn in 60,000 steps (test return 268 ± 120 against the untrained actor's 310 ± 264, 3 seeds), on native
# MuJoCo it did (367 ± 199 against 26 ± 59; results/mujoco_check/).  Hopper: on spring 269 ± 21 at 60,000
# steps, within the untrained actor's spread (134 ± 146); on native MuJoCo DDPG reached 403 at 60,000 and 627 over
# 120,000-150,000 against an untrained 34 ± 19 (8 seeds, results/mujoco_tradeoff/hopper).  Ant and Humanoid learned on
# neither backend in 60,000 steps and stay on spring, the faster here (docs/studies/mujoco_ddpg.md).
ENV_BACKENDS = {"inverted_pendulum": "generalized", "halfcheetah": "mujoco", "hopper": "mujoco", "walker2d": "mujoco"}


def default_backend(name: str) -> str:
    """The backend ``make`` uses for ``name`` when none is given."""
    return ENV_BACKENDS.get(name, DEFAULT_BACKEND)


@struct.dataclass
class State:
    """The toy tasks' state: the fields of Brax's ``State`` that the learners read (Brax itself is
    imported only when a Brax task is made, so the rest of ecjax runs without it)."""

    obs: jax.Array
    reward: jax.Array
    done: jax.Array


def strong(tree: Any) -> Any:
    """The same pytree with every leaf strongly typed.

    Brax's ``reset`` returns some weakly typed leaves that ``step`` returns strongly typed;
    a ``scan`` carry (or a jitted function) fed both would not type-check (or would compile twice).
    """
    return jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.asarray(x).dtype) if hasattr(x, "dtype") else x, tree)


class _EqualByValue:
    """Tasks that are equal, and hash alike, when their type and parameters are.  A config holds its task in a
    static field, which ``jax.jit`` compares with ``==``: two configs of one task then share one traced and
    compiled program instead of tracing it again."""

    def _params(self) -> tuple:
        raise NotImplementedError

    def __eq__(self, other: Any) -> bool:
        return type(other) is type(self) and other._params() == self._params()

    def __hash__(self) -> int:
        return hash((type(self).__name__, self._params()))


class QuadraticBandit(_EqualByValue):
    """One state, episodes of one step: ``r(a) = -Σ_i (a_i - target_i)²``; the optimum is ``a = target``.

    Under Gaussian noise σ the expected reward is ``-Σ (μ_i - target_i)² - dσ²`` (clipping aside),
    so every criterion's optimal mean is the target too: a convergence check for all three learners.
    """

    def __init__(self, target=(0.3, -0.5)):
        _checks.check_numbers(target=target)
        if np.ndim(target) != 1 or np.size(target) == 0:
            raise ValueError(f"argument 'target' must be a non-empty vector [d] (one entry per action); got shape "
                             f"{np.shape(target)}")
        _checks.check_finite("target", target)
        self.target = jnp.asarray(target, jnp.float32)
        self.observation_size = 1
        self.action_size = int(self.target.shape[0])

    def _params(self) -> tuple:
        return tuple(np.asarray(self.target).tolist())

    def reset(self, key) -> State:
        return State(obs=jnp.ones(1, jnp.float32), reward=jnp.zeros((), jnp.float32),
                     done=jnp.zeros((), jnp.float32))

    def step(self, state: State, action) -> State:
        r = -jnp.sum((action - self.target) ** 2)
        return state.replace(reward=r.astype(jnp.float32), done=jnp.ones((), jnp.float32))


class LinearQuadratic(_EqualByValue):
    """A 1-D linear-quadratic regulator: ``x' = x + a``, reward ``-(x² + c a²)``, no termination.

    Episodes start at ``x ~ U(-0.5, 0.5)`` and are only ever truncated, so with discount γ the task
    is the infinite-horizon discounted LQR.  Additive Gaussian action noise adds a constant cost
    and leaves the optimal linear feedback unchanged (certainty equivalence), so the σ-optimal mean
    is known in closed form: ``μ*(x) = -K x`` (:meth:`optimal_gain`).
    """

    def __init__(self, c: float = 1.0):
        _checks.check_numbers(c=c)
        if np.ndim(c) != 0:
            raise ValueError(f"argument 'c' must be a scalar; got shape {np.shape(c)}")
        _checks.check_range("c", c, 0.0, np.inf, lo_open=True, hi_open=True)  # c <= 0: no regulator to find
        self.c = float(c)
        self.observation_size = 1
        self.action_size = 1

    def _params(self) -> tuple:
        return (self.c,)

    def reset(self, key) -> State:
        x = jax.random.uniform(key, (1,), jnp.float32, minval=-0.5, maxval=0.5)
        return State(obs=x, reward=jnp.zeros((), jnp.float32), done=jnp.zeros((), jnp.float32))

    def step(self, state: State, action) -> State:
        x = state.obs
        r = -(jnp.sum(x**2) + self.c * jnp.sum(action**2))
        return state.replace(obs=(x + action).astype(jnp.float32), reward=r.astype(jnp.float32),
                             done=jnp.zeros((), jnp.float32))

    def optimal_gain(self, gamma: float, iterations: int = 10_000) -> float:
        """K of the discounted Riccati equation ``P = 1 + c K² + γ P (1 - K)²``, ``K = γP / (c + γP)``."""
        P = 1.0
        for _ in range(iterations):
            K = gamma * P / (self.c + gamma * P)
            P = 1.0 + self.c * K**2 + gamma * P * (1.0 - K) ** 2
        return gamma * P / (self.c + gamma * P)


def make(name: str, backend: str | None = None, **kwargs):
    """A task of :data:`NAMES`; the physics tasks take ``backend`` (default :func:`default_backend`): Brax's
    pipelines take Brax's kwargs, ``"mujoco"`` (gymnasium v5's task definitions, fixed) takes none."""
    if not isinstance(name, str) or name not in NAMES:
        raise ValueError(f"argument 'env' must be one of {list(NAMES)}; got {name!r}")
    if name in TOY:
        if backend is not None:
            raise ValueError(f"argument 'backend' applies to Brax tasks only; {name!r} has none")
        return QuadraticBandit(**kwargs) if name == "quadratic_bandit" else LinearQuadratic(**kwargs)
    backend = default_backend(name) if backend is None else backend
    if backend not in BACKENDS:
        raise ValueError(f"argument 'backend' must be one of {list(BACKENDS)}; got {backend!r}")
    if backend == "mujoco":
        if kwargs:
            raise ValueError(f"argument 'env_kwargs' is not taken by backend 'mujoco' (its tasks are gymnasium v5's "
                             f"defaults); got {sorted(kwargs)}")
        from ecjax.envs import mujoco  # imported here: MuJoCo's bindings and gymnasium's assets only when asked

        return mujoco.make(name)
    from brax import envs  # imported here: the rest of ecjax does not need Brax

    return _brax_task(envs.get_environment(name, backend=backend, **kwargs))


def _brax_task(env):
    """The Brax env with its ``reset`` and ``step`` each under one ``jax.jit``, and its
    ``observation_size`` read from an abstract trace of ``reset``, taken at the first question.

    A learner calls ``step`` and ``reset`` at several places of one program (acting, evaluation, the
    reset pool, the shape checks): jitted, Brax's Python physics is traced once per signature instead of
    at each place (InvertedPendulum on ``generalized``: 5 of a σ-DDPG program's 16 s of tracing).  XLA
    inlines the calls, so the numbers are those of the env's own functions.  Brax's own
    ``observation_size`` runs ``reset`` eagerly, op by op, compiling a few hundred small programs;
    ``jax.eval_shape`` runs nothing, and taken lazily it runs outside the ``ensure_compile_time_eval``
    under which a config's task is made (there, it too ran op by op: 3.5 s).
    """
    from brax.envs.base import Wrapper

    class BraxTask(Wrapper):
        def __init__(self, env):
            super().__init__(env)
            self._reset, self._step, self._reset_shape = jax.jit(env.reset), jax.jit(env.step), None

        def reset(self, rng):
            return self._reset(rng)

        def step(self, state, action):
            return self._step(state, action)

        def abstract_reset(self):
            """``jax.eval_shape(reset)``, traced once (the config checks read it too)."""
            if self._reset_shape is None:
                self._reset_shape = jax.eval_shape(self._reset, jax.random.key(0))
            return self._reset_shape

        @property
        def observation_size(self) -> int:
            return int(self.abstract_reset().obs.shape[-1])

    return BraxTask(env)

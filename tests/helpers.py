"""Small helpers shared by the tests."""

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ecjax import _checks
from ecjax.dp.mdp import random_mdp


def random_mdps(n, S=6, A=3, gamma=0.9, seed=0, branching=None):
    """``n`` random float64 MDPs as a list."""
    keys = jax.random.split(jax.random.key(seed), n)
    return [random_mdp(k, S, A, gamma, branching=branching, dtype=jnp.float64) for k in keys]


def random_policy(rng, S, A):
    p = rng.random((S, A)) + 0.05
    return jnp.asarray(p / p.sum(-1, keepdims=True))


# A toy learner for the sweep machinery: cheap to compile, its numbers known from its config.
@struct.dataclass
class ToyConfig:
    alpha: jax.Array = 0.1
    lr: jax.Array = 1.0
    alpha_map: jax.Array = struct.field(default_factory=lambda: jnp.zeros(3))
    horizon: int = struct.field(pytree_node=False, default=4)
    mode: str = struct.field(pytree_node=False, default="a")

    def check(self):
        _checks.check_range("alpha", self.alpha, 0.0, 1.0)
        _checks.check_range("lr", self.lr, 0.0, np.inf, lo_open=True)


TRACED = []


def toy_run(cfg, key):
    TRACED.append(cfg.horizon)
    noise = jax.random.normal(key, (cfg.horizon,))
    curve = cfg.alpha * jnp.arange(cfg.horizon) + cfg.lr * noise + jnp.sum(cfg.alpha_map)
    bonus = 100.0 if cfg.mode == "b" else 0.0
    return {"final": curve[-1] + bonus, "curve": curve, "nested": {"u": jax.random.uniform(key)}}


def small_ddqn(env="CartPole-v1", **kw):
    """A DDQN config small enough to train in seconds."""
    from ecjax.deep import ddqn

    base = dict(num_steps=2_000, eval_every=1_000, learning_starts=200, buffer_size=1_000, eval_envs=2,
                eval_steps=50, target_period=100, lr=1e-3)
    return ddqn.ddqn_config(env, **{**base, **kw})


@struct.dataclass
class ToyState:
    """A toy learner's final state: parameters, an optimiser-like tuple with an empty entry, a count."""

    params: dict
    opt: tuple
    steps: jax.Array


def toy_state(cfg, key):
    """``(final state, metrics)`` of :func:`toy_run`: the parameters are known from its curve."""
    m = toy_run(cfg, key)
    params = {"dense": {"w": 2.0 * m["curve"], "b": cfg.alpha + jnp.zeros(2)}}
    return ToyState(params=params, opt=((), {"mu": m["curve"][:2]}), steps=jnp.asarray(cfg.horizon)), m


def toy_agent_run(cfg, key):
    """:func:`toy_run` with a declared final state (:func:`toy_state`)."""
    return toy_state(cfg, key)[1]


def _declare_toy():
    from ecjax.sweeps import agents

    agents.declare(toy_agent_run, state=toy_state)


_declare_toy()

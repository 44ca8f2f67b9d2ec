"""Small helpers shared by the tests."""

import jax
import jax.numpy as jnp
import numpy as np

from ecjax.dp.mdp import random_mdp


def random_mdps(n, S=6, A=3, gamma=0.9, seed=0, branching=None):
    """``n`` random float64 MDPs as a list."""
    keys = jax.random.split(jax.random.key(seed), n)
    return [random_mdp(k, S, A, gamma, branching=branching, dtype=jnp.float64) for k in keys]


def random_policy(rng, S, A):
    p = rng.random((S, A)) + 0.05
    return jnp.asarray(p / p.sum(-1, keepdims=True))

"""A trained tabular agent played on its MDP: sampled test episodes, the exact value, one recorded episode.

The agent is its final ``q`` (and ``q_alpha``: Surrogate α-Q-learning acts greedily on it), as the
learner returns them (``ecjax.tabular.qlearning.train``'s metrics, or kept by ``sweep(keep=...)``).
It is tested with the β-mixture ``π^β(π̂, π0) = (1-β) π̂ + β π0`` of its greedy policy π̂, the paper's
test exploration: β = 0 is π̂ itself, β = α the policy it trained with.
"""

from __future__ import annotations

from typing import Any, Mapping

import jax
import jax.numpy as jnp

from ecjax import criterion as crit
from ecjax._numerics import ordered_dot
from ecjax.dp import alpha as al
from ecjax.dp import operators as bm


def policy(cfg: Any, agent: Mapping[str, Any], beta) -> jax.Array:
    """``[S, A]`` the test policy π^β(π̂, π0): π̂ greedy on ``q``, or on ``q_alpha`` for Surrogate agents."""
    q = jnp.asarray(agent["q"])
    if "q_alpha" in agent:
        q = jnp.where(cfg.criterion == crit.SURROGATE, jnp.asarray(agent["q_alpha"]), q)
    pi_hat = bm.greedy_policy(q).astype(cfg.mdp.r.dtype)
    return al.mixture(pi_hat, cfg.pi0, jnp.asarray(beta, cfg.mdp.r.dtype))


def exact_value(cfg: Any, pi: jax.Array) -> jax.Array:
    """The exact discounted value of ``pi`` at the start distribution ``mdp.p0``."""
    return ordered_dot(cfg.mdp.p0, bm.policy_evaluation(cfg.mdp, pi))


def test_policy(cfg: Any, agent: Mapping[str, Any], beta) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``(π^β [S, A], its exact value, v*)`` at the start distribution: one jittable call."""
    pi = policy(cfg, agent, beta)
    return pi, exact_value(cfg, pi), ordered_dot(cfg.mdp.p0, bm.solve(cfg.mdp).v)


def _step(cfg: Any, pi, s, key):
    k_a, k_s = jax.random.split(key)
    a = jax.random.categorical(k_a, jnp.log(pi[s]))
    s_next = jax.random.categorical(k_s, jnp.log(cfg.mdp.P[s, a]))
    return a, s_next, cfg.mdp.r[s, a]


def play(cfg: Any, pi: jax.Array, key, episodes: int, max_steps: int) -> dict[str, jax.Array]:
    """``episodes`` episodes of ``pi`` from ``mdp.p0``, each until a terminal state or ``max_steps`` steps.

    Returns ``score [episodes]`` (the discounted return, the learner's ``train_return`` scale), ``length``
    and ``ended`` (False where ``max_steps`` cut the episode: its score is then a partial sum).
    """
    mdp = cfg.mdp
    k0, k_run = jax.random.split(key)
    s = jax.random.categorical(k0, jnp.log(mdp.p0), shape=(episodes,))
    keys = jax.random.split(k_run, episodes)

    def one(s, key):
        def running(c):
            return (c[0] < max_steps) & ~c[-1]

        def step(c):
            i, s, score, disc, ended = c
            _, s_next, r = _step(cfg, pi, s, jax.random.fold_in(key, i))
            return i + 1, s_next, score + disc * r, disc * mdp.gamma, mdp.terminal[s_next]

        zero = jnp.zeros((), mdp.r.dtype)
        i, _, score, _, ended = jax.lax.while_loop(running, step, (jnp.zeros((), jnp.int32), s, zero, zero + 1,
                                                                    mdp.terminal[s]))
        return score, i, ended

    score, length, ended = jax.vmap(one)(s, keys)
    return {"score": score, "length": length, "ended": ended}


def rollout(cfg: Any, pi: jax.Array, key, steps: int) -> dict[str, jax.Array]:
    """One episode of ``pi``, recorded: ``state [steps + 1]``, ``action``, ``reward`` and ``done [steps]``;
    after the first ``done`` the agent stays where it ended."""
    k0, k_run = jax.random.split(key)
    s0 = jax.random.categorical(k0, jnp.log(cfg.mdp.p0))

    def step(carry, i):
        s, done = carry
        a, s_next, r = _step(cfg, pi, s, jax.random.fold_in(k_run, i))
        s_next = jnp.where(done, s, s_next)
        ended = done | cfg.mdp.terminal[s_next]
        return (s_next, ended), {"state": s_next, "action": a, "reward": jnp.where(done, 0.0, r), "done": ended}

    _, out = jax.lax.scan(step, (s0, cfg.mdp.terminal[s0]), jnp.arange(steps))
    return {**out, "state": jnp.concatenate([s0[None], out["state"]])}

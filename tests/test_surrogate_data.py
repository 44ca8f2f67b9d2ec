"""Surrogate α-DDQN's data come from M_α at every ε_t: the two-coin exploration (issue 14).

The executed action stays plain ε-greedy (bitwise); the agent's own behaviour is ε'-greedy with
ε' = (ε - α)/(1 - α); the fixed exploration replaces it by a π0 draw with probability α.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecjax.deep import ddqn
from ecjax.envs.cliff import t_cliff_walking
from ecjax.envs.finite_env import FiniteMDPEnv

from helpers import small_ddqn


def plain_epsilon_greedy(cfg, key, q, eps):
    """The executed action as one ε-greedy coin draws it (the learner's law before the two coins)."""
    k_x, k_pi0 = jax.random.split(key)
    a = jnp.argmax(q, axis=-1)
    X = jax.random.uniform(k_x, a.shape) < 1.0 - eps
    return jnp.where(X, a, jax.random.categorical(k_pi0, jnp.log(cfg.pi0), shape=a.shape))


def test_the_executed_action_is_plain_epsilon_greedy_bitwise():
    cfg = small_ddqn(alpha=0.1)
    q = jax.random.normal(jax.random.key(0), (64, 2))
    keys = jax.random.split(jax.random.key(1), 50)
    for eps in (0.0, 0.05, 0.1, 0.5, 1.0):
        got = jax.vmap(lambda k: ddqn.explore(cfg, k, q, eps)[2])(keys)
        want = jax.vmap(lambda k: plain_epsilon_greedy(cfg, k, q, eps))(keys)
        np.testing.assert_array_equal(got, want)


ACROBOT = small_ddqn("Acrobot-v1")


# compiled once for every case; q an argument, not a constant inside the program (XLA spent 12 s folding it)
_explore_many = jax.jit(ddqn.explore)


@pytest.mark.parametrize("eps, alpha", [(0.7, 0.2), (0.3, 0.3), (1.0, 0.1), (0.6, 0.0), (0.05, 0.2)])
def test_behaviour_and_executed_action_have_the_two_coin_joint_law(eps, alpha):
    # P(b = j, a_env = k) = P_b(j) [(1 - α) 1{k = j} + α π0(k)],  P_b(j) = (1 - ε') 1{j = g} + ε' π0(j),
    # with ε' = (ε - α)/(1 - α), or 0 where ε ≤ α (then every exploring draw is the fixed exploration's).
    pi0 = np.array([0.5, 0.3, 0.2])
    cfg = ACROBOT.replace(alpha=jnp.float32(alpha), pi0=jnp.asarray(pi0, jnp.float32))
    g, n = 1, 400_000
    q = jnp.zeros((n, 3)).at[:, g].set(1.0)  # 400,000 states whose greedy action is g
    _, b, a_env = _explore_many(cfg, jax.random.key(2), q, jnp.float32(eps))
    joint = np.zeros((3, 3))
    np.add.at(joint, (np.asarray(b), np.asarray(a_env)), 1.0 / n)
    a_eff = min(alpha, eps)
    eps_b = (eps - a_eff) / (1 - a_eff) if a_eff < 1 else 0.0
    p_b = (1 - eps_b) * np.eye(3)[g] + eps_b * pi0
    want = p_b[:, None] * ((1 - a_eff) * np.eye(3) + a_eff * pi0[None, :])
    se = np.sqrt(want * (1 - want) / n)
    assert np.all(np.abs(joint - want) <= 4.5 * se + 1e-9), (joint, want)
    # the executed action's marginal is ε-greedy whatever α is
    np.testing.assert_allclose(joint.sum(0), (1 - eps) * np.eye(3)[g] + eps * pi0, atol=4.5 * np.sqrt(0.25 / n))


def test_ddqn_and_expected_do_not_depend_on_what_surrogate_stores_and_surrogate_does():
    f = jax.jit(ddqn.train_state)
    for c in ("standard", "expected", "surrogate"):
        runs = [f(small_ddqn(alpha=0.1, criterion=c, eps_anneal_steps=1_000, surrogate_stores=s), jax.random.key(4))
                for s in ("behaviour", "greedy")]
        # (equal_nan: the fixed rule's alpha_price is NaN throughout)
        same = all(np.array_equal(x, y, equal_nan=x.dtype.kind == "f")
                   for x, y in zip(jax.tree.leaves(runs[0]), jax.tree.leaves(runs[1])))
        assert same == (c != "surrogate"), c


@pytest.mark.parametrize("stores", ["behaviour", "greedy"])
def test_the_fraction_of_transitions_stored_against_their_executed_action_is_alpha_times_1_minus_pi0(stores):
    # One-hot T-Cliff with exploring starts, uniform π0 over 4 actions, ε from 1 to α = 0.2 over the first
    # half. Each stored transition's executed action differs from the stored one with probability
    # α(1 - 1/4) under M_α (the default) whatever ε_t; the paper's way stores argmax q, so ε_t(1 - 1/4).
    mdp, _ = t_cliff_walking(dtype=np.float32)
    p0 = jnp.where(mdp.terminal, 0.0, 1.0)
    env = FiniteMDPEnv(mdp.replace(p0=p0 / p0.sum()), max_steps_in_episode=50)
    E, block, alpha = 8, 2_048, 0.2
    cfg = ddqn.ddqn_config(env, alpha=alpha, criterion="surrogate", num_envs=E, num_steps=4 * block,
                           eval_every=block, eps_anneal_steps=2 * block, learning_starts=512, buffer_size=2_048,
                           eval_envs=1, eval_steps=1, surrogate_stores=stores)
    got = np.asarray(jax.jit(ddqn.train)(cfg, jax.random.key(5))["stored_differs"])
    t = np.arange(0, 4 * block, E)  # the env step at which each acting step (all E envs) starts
    eps = np.asarray(jax.vmap(lambda t: ddqn.epsilon(cfg, t))(t)).reshape(4, -1)
    rate = (alpha if stores == "behaviour" else eps) * (1 - 1 / 4)
    p = np.broadcast_to(rate, eps.shape).mean(-1)
    se = np.sqrt(np.broadcast_to(rate * (1 - rate), eps.shape).sum(-1) * E) / block
    assert np.all(np.abs(got - p) <= 4.5 * se), (got, p, se)
    if stores == "greedy":
        assert got[0] > 2 * alpha * 0.75   # while ε_t ≫ α the paper's way stores far noisier data

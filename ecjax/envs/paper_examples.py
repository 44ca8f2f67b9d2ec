"""The small MDPs of the paper's appendix, exactly as drawn.

Each returns a :class:`FiniteMDP` (or a continuous-action MDP) whose exact
solution reproduces the paper's worked numbers; ``tests/test_paper_examples.py``
checks them.
"""

from __future__ import annotations

import numpy as np
import jax.numpy as jnp

from ecjax import _checks
from ecjax.dp.mdp import FiniteMDP, finite_mdp
from ecjax.dp.sigma import ContinuousActionMDP, continuous_action_mdp


def no_monotone_improvement(gamma: float = 0.9, absorbing_rewards: bool = False, dtype=None) -> FiniteMDP:
    """Appendix Fig. "No Monotonous Improvement": states s0, s1, s2 (+ an end state).

    s0: a1 -> s1, a2 -> s2, reward 0.  s1: reward 0.8 for either action.
    s2: a1 pays 1, a2 pays 0.  π0 always plays a2 (action index 1).

    The paper's numbers (v*_α(s1) = 0.8, v*_α(s2) = 0.75, v*_α(s0) = 0.7875γ at
    α = 0.25) count the rewards at s1, s2 once; by default they are paid once and
    the episode ends (an absorbing end state, index 3).  With
    ``absorbing_rewards=True`` s1 and s2 loop forever instead and every value
    there is the paper's divided by (1-γ).
    """
    S, A = 4, 2
    P = np.zeros((S, A, S))
    r = np.zeros((S, A))
    P[0, 0, 1] = P[0, 1, 2] = 1.0
    nxt1, nxt2 = (1, 2) if absorbing_rewards else (3, 3)
    P[1, :, nxt1] = 1.0
    r[1, :] = 0.8
    P[2, :, nxt2] = 1.0
    r[2, 0], r[2, 1] = 1.0, 0.0
    P[3, :, 3] = 1.0
    terminal = np.array([False, False, False, True])
    return finite_mdp(P, r, gamma, terminal=terminal, p0=np.eye(S)[0], dtype=dtype)


def no_monotone_pi0(dtype=None):
    """π0 of :func:`no_monotone_improvement`: always a2."""
    return jnp.asarray(np.tile([0.0, 1.0], (4, 1)), dtype)


def tight_bias(gamma: float = 0.9, dtype=None) -> FiniteMDP:
    """Appendix Fig. "One State MDP that attains the bound": a0 pays 0, a1 pays 1, both loop.

    With uniform π0: v* - v*_α = (α/2)/(1-γ) = α L / (1-γ) (L = 1/2): the bias bound is tight.
    """
    P = np.ones((1, 2, 1))
    r = np.array([[0.0, 1.0]])
    return finite_mdp(P, r, gamma, p0=np.ones(1), dtype=dtype)


def tight_sensitivity(gamma: float = 0.9, delta: float = 0.1, dtype=None) -> FiniteMDP:
    """Appendix Fig. "Two State MDP that attains the bound in Proposition epsOptBound".

    s0: a0 loops paying -γδ, a1 goes to s1 paying γδ; s1: a1 loops paying γδ,
    a0 goes to s0 paying -γδ.  With uniform π0, π*_α always plays a1 and
    v*_α = γδ(1-α)/(1-γ).  The estimate v̂ = v*_α + δ(+1, -1) is at distance δ and
    every action is greedy for it; the member "always a0" of G(v̂) has
    ‖v*_α - v^{π^α(π̂, π0)}‖ = 2(1-α)γδ/(1-γ), the sensitivity bound.
    """
    _checks.check_range("delta", delta, 0.0, np.inf)
    gd = gamma * delta
    P = np.zeros((2, 2, 2))
    r = np.zeros((2, 2))
    P[0, 0, 0], r[0, 0] = 1.0, -gd
    P[0, 1, 1], r[0, 1] = 1.0, gd
    P[1, 1, 1], r[1, 1] = 1.0, gd
    P[1, 0, 0], r[1, 0] = 1.0, -gd
    return finite_mdp(P, r, gamma, p0=np.array([1.0, 0.0]), dtype=dtype)


def bimodal_reward(u):
    """r(u) = ½ (e^{-(u-1)²} + e^{-(u+1)²}) / √π, the reward of the continuous no-improvement example."""
    return 0.5 * (jnp.exp(-((u - 1.0) ** 2)) + jnp.exp(-((u + 1.0) ** 2))) / jnp.sqrt(jnp.pi)


def no_improvement_continuous(gamma: float = 0.9, bound: float = 8.0, dtype=None) -> ContinuousActionMDP:
    """Appendix "No Improvement in Continuous Control": one state, reward :func:`bimodal_reward`.

    With σ = 1 the mean σ-optimal action is μ = 0 with (1-γ) v*_σ > 0.23, while acting
    with u = 0 (σ' = 0) earns (1-γ) v < 0.21: lowering the noise hurts.  The action box is
    ``[-bound, bound]``, wide enough that the projection onto it changes nothing visible.
    """
    return continuous_action_mdp(
        reward=lambda s, a: bimodal_reward(a[0]),
        transition=lambda s, a: jnp.ones((1,), a.dtype),
        num_states=1,
        low=[-bound],
        high=[bound],
        gamma=gamma,
        dtype=dtype,
    )

"""The paper's own worked numbers, reproduced exactly by the engine."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecjax.dp import alpha as al
from ecjax.dp import operators as bm
from ecjax.dp import bounds
from ecjax.dp import sigma as sg
from ecjax.dp.mdp import uniform_policy
from ecjax.envs import paper_examples as ex


@pytest.mark.parametrize("gamma", [0.5, 0.9, 0.99])
def test_no_monotone_improvement_counterexample(gamma):
    """α = 0.25: v*_α(s0) = 0.7875γ, v^{π*_α}(s0) = 0.8γ, β = 0.1 gives 0.81γ."""
    mdp, pi0 = ex.no_monotone_improvement(gamma), ex.no_monotone_pi0()
    sol = al.alpha_optimal(mdp, 0.25, pi0)
    np.testing.assert_allclose(sol.v[:3], [0.7875 * gamma, 0.8, 0.75], rtol=0, atol=1e-12)
    np.testing.assert_allclose(sol.q_alpha[0], [0.7875 * gamma, 0.75 * gamma], atol=1e-12)
    assert int(jnp.argmax(sol.pi[0])) == 0  # π*_α(s0) = a1
    v_greedy = al.mixture_value(mdp, sol.pi, 0.0, pi0)
    v_beta = al.mixture_value(mdp, sol.pi, 0.1, pi0)
    np.testing.assert_allclose(v_greedy[0], 0.8 * gamma, atol=1e-12)
    np.testing.assert_allclose(v_beta[0], 0.81 * gamma, atol=1e-12)
    # Both improve on v*_α, but not monotonically in β.
    assert sol.v[0] < v_greedy[0] < v_beta[0]


def test_no_monotone_improvement_with_looping_rewards():
    gamma = 0.9
    mdp = ex.no_monotone_improvement(gamma, absorbing_rewards=True)
    sol = al.alpha_optimal(mdp, 0.25, ex.no_monotone_pi0())
    np.testing.assert_allclose((1 - gamma) * sol.v[0], 0.7875 * gamma, atol=1e-12)
    v_beta = al.mixture_value(mdp, sol.pi, 0.1, ex.no_monotone_pi0())
    np.testing.assert_allclose((1 - gamma) * v_beta[0], 0.81 * gamma, atol=1e-12)


@pytest.mark.parametrize("alpha", [0.1, 0.3, 0.77, 1.0])
def test_bias_bound_is_tight_on_one_state_mdp(alpha):
    gamma = 0.9
    mdp = ex.tight_bias(gamma)
    pi0 = uniform_policy(1, 2)
    v_star = bm.solve(mdp).v
    sol = al.alpha_optimal(mdp, alpha, pi0)
    gap = float(v_star[0] - sol.v[0])
    np.testing.assert_allclose(gap, alpha / 2 / (1 - gamma), atol=1e-12)
    L = bounds.lipschitz(mdp, pi0)
    np.testing.assert_allclose(L, [0.5], atol=1e-12)
    np.testing.assert_allclose(bounds.alpha_bias_bound(L, alpha, gamma), gap, atol=1e-12)


@pytest.mark.parametrize("alpha", [0.0, 0.2, 0.6])
def test_sensitivity_bound_is_attained_on_two_state_mdp(alpha):
    gamma, delta = 0.9, 0.1
    mdp = ex.tight_sensitivity(gamma, delta)
    pi0 = uniform_policy(2, 2)
    sol = al.alpha_optimal(mdp, alpha, pi0)
    np.testing.assert_allclose(sol.v, gamma * delta * (1 - alpha) / (1 - gamma), atol=1e-12)
    np.testing.assert_array_equal(jnp.argmax(sol.pi, -1), [1, 1])
    v_hat = sol.v + delta * jnp.array([1.0, -1.0])
    # Every action is greedy for v̂; the member "always a0" attains the bound.
    mask = bm.greedy_set(bm.q_backup(mdp, v_hat), tol=1e-12)
    assert bool(mask.all())
    pi_hat = bm.greedy_policy(bm.q_backup(mdp, v_hat), tol=1e-12, tie="first")
    np.testing.assert_array_equal(jnp.argmax(pi_hat, -1), [0, 0])
    gap = jnp.max(jnp.abs(sol.v - al.mixture_value(mdp, pi_hat, alpha, pi0)))
    np.testing.assert_allclose(gap, bounds.alpha_sensitivity_bound(alpha, gamma, delta), atol=1e-12)
    np.testing.assert_allclose(gap, 2 * (1 - alpha) * gamma * delta / (1 - gamma), atol=1e-12)


def test_continuous_no_improvement_example():
    """σ = 1: μ* = 0 with value > 0.23; acting with u = 0 gives < 0.21 (per step, i.e. (1-γ)v)."""
    gamma = 0.9
    cmdp = ex.no_improvement_continuous(gamma)
    grid = sg.action_grid(-3.0, 3.0, 121)
    sol = jax.jit(lambda: sg.sigma_optimal(cmdp, grid, 1.0))()  # compiled: eager, its loops dispatch op by op
    np.testing.assert_allclose(sol.mu, [[0.0]], atol=1e-12)
    per_step = (1 - gamma) * float(sol.v[0])
    closed_form = 1 / np.sqrt(3 * np.pi) * np.exp(-1 / 3)  # ½(e^{-1/3}+e^{-1/3})/√(3π)
    np.testing.assert_allclose(per_step, closed_form, atol=1e-10)
    assert per_step > 0.23
    greedy = (1 - gamma) * float(sg.gaussian_policy_evaluation(cmdp, sol.mu, 0.0)[0])
    np.testing.assert_allclose(greedy, np.exp(-1) / np.sqrt(np.pi), atol=1e-12)
    assert greedy < 0.21 < 0.23 < per_step

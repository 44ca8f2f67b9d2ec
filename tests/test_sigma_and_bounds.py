"""The σ-surrogate (Section 4, bounded action box) and both tradeoff theorems' bounds."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecjax.dp import alpha as al
from ecjax.dp import operators as bm
from ecjax.dp import bounds
from ecjax.dp import sigma as sg
from ecjax.dp.mdp import uniform_policy
from helpers import random_mdps, random_policy


def smooth_cmdp(seed=0, S=4, gamma=0.8):
    """A random continuous-action MDP, 1-D actions in [-1, 1], with known Lipschitz constants.

    r(s,a) = ½ + ½ sin(w_s a + φ_s) ∈ [0, 1]          (L_r = ½ max|w_s|)
    P(·|s,a) = softmax(W_s a + b_s)                    (L_p <= 2 max|W_s|, L1 norm)
    """
    rng = np.random.default_rng(seed)
    w, phi = jnp.asarray(rng.uniform(-3, 3, S)), jnp.asarray(rng.uniform(0, 6, S))
    W, b = jnp.asarray(rng.normal(size=(S, S))), jnp.asarray(rng.normal(size=(S, S)))
    cmdp = sg.continuous_action_mdp(
        reward=lambda s, a: 0.5 + 0.5 * jnp.sin(w[s] * a[0] + phi[s]),
        transition=lambda s, a: jax.nn.softmax(W[s] * a[0] + b[s]),
        num_states=S, low=[-1.0], high=[1.0], gamma=gamma, dtype=jnp.float64,
    )
    return cmdp, float(0.5 * jnp.max(jnp.abs(w))), float(2 * jnp.max(jnp.abs(W)))


def test_quadrature_matches_exact_clipped_gaussian_expectation():
    """E[f(clip(a+n))] for f(x) = x² has a closed form via the truncated-normal moments."""
    from scipy.stats import norm
    for a, s in [(0.3, 0.2), (0.9, 0.5), (-1.0, 1.0), (0.0, 3.0)]:
        nodes, w = sg.gaussian_box_quadrature_1d(jnp.asarray(a), jnp.asarray(s), jnp.asarray(-1.0), jnp.asarray(1.0))
        got = float(w @ nodes ** 2)
        al_, be = (-1 - a) / s, (1 - a) / s
        Z = norm.cdf(be) - norm.cdf(al_)
        # E[x² 1{in box}] for x ~ N(a, s²), plus the boundary atoms (value 1 each).
        m1 = a * Z + s * (norm.pdf(al_) - norm.pdf(be))
        m2 = (a ** 2 + s ** 2) * Z + s * ((-1 + a) * norm.pdf(al_) - (1 + a) * norm.pdf(be))
        want = m2 + norm.cdf(al_) + norm.sf(be)
        np.testing.assert_allclose(got, want, atol=1e-10)
        np.testing.assert_allclose(float(jnp.sum(w)), 1.0, atol=1e-14)
        assert m1 == m1  # the first moment is defined (no NaN from the formula)


def test_sigma_zero_is_the_plain_mdp_on_the_grid():
    cmdp, _, _ = smooth_cmdp()
    grid = sg.action_grid(-1, 1, 9)
    m0 = sg.sigma_surrogate(cmdp, grid, 0.0)
    r_direct = jax.vmap(lambda s: jax.vmap(lambda a: cmdp.reward(s, a))(jnp.asarray(grid)))(jnp.arange(4))
    np.testing.assert_allclose(m0.r, r_direct, atol=1e-14)
    np.testing.assert_allclose(m0.P.sum(-1), 1.0, atol=1e-12)


def test_gaussian_equivalence_lemma():
    """v^μ_σ on M_σ = value of the Gaussian policy π_{μ,σ} on M, for grid means."""
    cmdp, _, _ = smooth_cmdp(1)
    grid = sg.action_grid(-1, 1, 11)
    rng = np.random.default_rng(0)

    @jax.jit  # one compiled program for both σ (eager, the solvers' loops dispatch op by op)
    def quantities(sigma, idx):
        msig = sg.sigma_surrogate(cmdp, grid, sigma)
        v_sur = bm.policy_evaluation(msig, jax.nn.one_hot(idx, 11, dtype=jnp.float64))
        v_gauss = sg.gaussian_policy_evaluation(cmdp, jnp.asarray(grid)[idx], sigma)
        sol = sg.sigma_optimal(cmdp, grid, sigma)
        return v_sur, v_gauss, sol.v, sg.bellman_sigma(msig, sol.v)

    for sigma in [0.1, 0.4]:
        v_sur, v_gauss, v_opt, backup = quantities(jnp.float64(sigma), jnp.asarray(rng.integers(0, 11, 4)))
        np.testing.assert_allclose(v_sur, v_gauss, atol=1e-10)
        # σ-optimal beats every other mean on the grid.
        assert np.all(np.asarray(v_sur) <= np.asarray(v_opt) + 1e-10)
        np.testing.assert_allclose(backup, v_opt, atol=1e-10)


@pytest.mark.parametrize("seed", range(3))
def test_gaussian_bias_bound_holds(seed):
    cmdp, L_r, L_p = smooth_cmdp(seed)
    grid = sg.action_grid(-1, 1, 41)
    emp_r, emp_p = bounds.empirical_action_lipschitz(cmdp, grid)
    assert emp_r <= L_r + 1e-9 and emp_p <= L_p + 1e-9
    # one compiled solve for σ = 0 and the grid (eager, the solver's loops dispatch op by op)
    sigmas = jnp.array([0.05, 0.1, 0.3, 0.6])
    v_all = jax.jit(jax.vmap(lambda s: sg.sigma_optimal(cmdp, grid, s).v))(jnp.concatenate([jnp.zeros(1), sigmas]))
    v_star, v_sig = v_all[0], v_all[1:]
    gaps = jnp.max(jnp.abs(v_star - v_sig), -1)
    bound = jax.vmap(lambda s: bounds.sigma_bias_bound(L_r, L_p, 1.0, cmdp.gamma, s))(sigmas)
    assert np.all(np.asarray(gaps) <= np.asarray(bound))
    assert np.all(np.diff(np.asarray(gaps)) >= -1e-12)  # more noise, more bias


@pytest.mark.parametrize("seed", range(3))
def test_gaussian_sensitivity_bound_holds(seed):
    cmdp, _, _ = smooth_cmdp(seed)
    grid = jnp.asarray(sg.action_grid(-1, 1, 41))
    rng = np.random.default_rng(seed)
    deltas = np.repeat([0.01, 0.1, 0.5], 5)

    @jax.jit
    def quantities(sigma, v_noise):
        msig = sg.sigma_surrogate(cmdp, grid, sigma)
        sol = sg.sigma_optimal(cmdp, grid, sigma)

        def perturbed(v_hat):
            pi_hat = bm.greedy_policy(bm.q_backup(msig, v_hat))
            return jnp.max(jnp.abs(sol.v - bm.policy_evaluation(msig, pi_hat))), grid[jnp.argmax(pi_hat, -1)]

        gaps, mu_hats = jax.vmap(perturbed)(sol.v + v_noise)
        return sol.mu, gaps, mu_hats

    for sigma in [0.1, 0.3]:
        noise = deltas[:, None] * rng.choice([-1.0, 1.0], (deltas.size, 4))
        mu, gaps, mu_hats = quantities(sigma, noise)
        for d, gap, mu_hat in zip(deltas, gaps, mu_hats):
            assert float(gap) <= float(bounds.sigma_sensitivity_bound(cmdp.gamma, d, mu, mu_hat, sigma)) + 1e-12


def test_alpha_bias_and_sensitivity_bounds_hold_on_random_mdps():
    @jax.jit
    def quantities(mdp, pi0, alpha, v_noise):
        """Everything the bounds compare, in one compiled call: v_noise [15, S] scaled per δ outside."""
        v_star = bm.solve(mdp).v
        L = bounds.lipschitz(mdp, pi0, v_star)
        sol = al.alpha_optimal(mdp, alpha, pi0)
        v_greedy = bm.policy_evaluation(mdp, sol.pi)

        def perturbed(v_hat):
            pi_hat = bm.greedy_policy(bm.q_backup(mdp, v_hat))
            v_mix = al.mixture_value(mdp, pi_hat, alpha, pi0)
            return jnp.max(jnp.abs(sol.v - v_mix)), jnp.max(jnp.abs(v_star - v_mix))

        gaps, totals = jax.vmap(perturbed)(sol.v + v_noise)
        return L, jnp.max(jnp.abs(v_star - sol.v)), jnp.max(jnp.abs(v_star - v_greedy)), gaps, totals

    rng = np.random.default_rng(3)
    deltas = np.repeat([0.01, 0.1, 1.0], 5)
    for i, mdp in enumerate(random_mdps(8, S=6, A=3, gamma=0.9, seed=21)):
        pi0 = random_policy(rng, 6, 3)
        alpha = jnp.asarray(0.3) if i % 2 else jnp.asarray(rng.uniform(0, 0.6, 6))
        noise = deltas[:, None] * rng.uniform(-1, 1, (deltas.size, 6))
        L, bias, greedy_gap, gaps, totals = map(np.asarray, quantities(mdp, pi0, alpha, noise))
        assert np.all(L >= -1e-12)
        assert bias <= float(bounds.alpha_bias_bound(L, alpha, mdp.gamma)) + 1e-12
        # The greedy π*_α is between the mixture and the optimum (first inequality of the bias proposition).
        assert greedy_gap <= bias + 1e-12
        for d, gap, total in zip(deltas, gaps, totals):
            assert gap <= float(bounds.alpha_sensitivity_bound(alpha, mdp.gamma, d)) + 1e-12
            assert total <= float(bounds.alpha_tradeoff_bound(L, alpha, mdp.gamma, d)) + 1e-12


class TestBadInput:
    def test_negative_sigma(self):
        with pytest.raises(ValueError, match=r"'sigma' must lie in \[0.0, inf\)"):
            sg.check_sigma("sigma", -0.1, 1)
        with pytest.raises(ValueError, match=r"'sigma' must be a scalar or of shape \(2,\)"):
            sg.check_sigma("sigma", jnp.ones(3), 2)

    def test_entry_points_refuse_bad_sigma_and_grid(self):
        cmdp, _, _ = smooth_cmdp()
        grid = sg.action_grid(-1, 1, 5)
        with pytest.raises(ValueError, match="'sigma'"):
            sg.sigma_optimal(cmdp, grid, -0.5)
        with pytest.raises(ValueError, match="'actions' must lie inside"):
            sg.sigma_optimal(cmdp, grid * 2, 0.1)
        with pytest.raises(ValueError, match="'actions' must be a grid of shape"):
            sg.sigma_surrogate(cmdp, grid[:, 0], 0.1)
        with pytest.raises(ValueError, match="'mu' must have shape"):
            sg.gaussian_policy_evaluation(cmdp, jnp.zeros((3, 1)), 0.1)

    def test_box(self):
        with pytest.raises(ValueError, match="'high' must exceed 'low'"):
            sg.continuous_action_mdp(lambda s, a: 0.0, lambda s, a: jnp.ones(1), 1, [1.0], [0.0], 0.9)
        with pytest.raises(ValueError, match="'gamma'"):
            sg.continuous_action_mdp(lambda s, a: 0.0, lambda s, a: jnp.ones(1), 1, [0.0], [1.0], 1.0)

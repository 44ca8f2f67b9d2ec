"""The appendix's σ results, checked exactly: the printed constants' counterexamples, the gradient
identity behind Expected σ-DDPG, the variance condition for improvement, and the σ tradeoff job."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm

from ecjax.dp import bounds
from ecjax.dp import operators as bm
from ecjax.dp import sigma as sg
from ecjax.dp import sigma_tradeoff as st
from ecjax.envs import paper_examples as ex
from ecjax.sweeps import grid, sweep

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import sigma_tradeoff as job  # noqa: E402

GH_Z, GH_W = np.polynomial.hermite_e.hermegauss(60)  # ∫ f(z) φ(z) dz = Σ w f(z) / √(2π)
GH_W = GH_W / np.sqrt(2 * np.pi)


# --- The bias: √(2/π), not ½ -------------------------------------------------------------

@pytest.mark.parametrize("sigma", [0.05, 0.1, 0.3])
def test_bias_example_violates_the_printed_constant_and_attains_the_proved_one(sigma):
    """One state, r(a) = 1 - |a| on [-1, 1]: v* - v*_σ = E|clip(n)| / (1-γ) = √(2/π) σ / (1-γ) - tails."""
    gamma = 0.9
    cmdp, c = st.abs_reward_one_state(gamma)
    means = sg.action_grid(-1.0, 1.0, 41)
    v_star = float(sg.sigma_optimal(cmdp, means, 0.0).v[0])
    sol = sg.sigma_optimal(cmdp, means, sigma)
    np.testing.assert_allclose(sol.mu, [[0.0]], atol=1e-15)
    bias = v_star - float(sol.v[0])
    # E|clip(n, -1, 1)| = E|n| - 2 E[(n - 1)+], in closed form.
    exact = (sigma * np.sqrt(2 / np.pi) - 2 * (sigma * norm.pdf(1 / sigma) - norm.sf(1 / sigma))) / (1 - gamma)
    np.testing.assert_allclose(bias, exact, rtol=1e-12)
    proved = float(bounds.sigma_bias_bound(c["L_r"], c["L_p"], c["r_max"], gamma, sigma))
    printed = float(bounds.sigma_bias_bound(c["L_r"], c["L_p"], c["r_max"], gamma, sigma, as_printed=True))
    np.testing.assert_allclose(printed / proved, 0.5 / np.sqrt(2 / np.pi), rtol=1e-14)
    assert printed < bias <= proved + 1e-12
    if sigma <= 0.1:  # the box's tails are below round-off: the proved bound is attained
        np.testing.assert_allclose(bias, proved, rtol=1e-12)
    if sigma == 0.1:
        np.testing.assert_allclose([bias, printed], [0.7978845608, 0.5], atol=1e-9)  # the numbers


# --- The sensitivity: the printed ½ is not Pinsker's -------------------------------------



@pytest.mark.parametrize("m_over_sigma, printed_fails", [(0.1, True), (0.5, True), (2.0, False)])
def test_sensitivity_example_violates_the_printed_bound_and_attains_the_exact_distance_one(m_over_sigma, printed_fails):
    gamma, delta, sigma, eps = 0.9, 0.1, 1.0, 1e-6
    m = m_over_sigma * sigma
    sol, mu_star, mu_hat, gap = st.threshold_gap(gamma, delta, m, sigma, eps)
    np.testing.assert_array_equal(mu_star[:, 0], [m, m])
    np.testing.assert_array_equal(mu_hat[:, 0], [-m, -m])
    np.testing.assert_allclose(sol.v, gamma * delta * (2 * norm.cdf(m / sigma) - 1) / (1 - gamma), rtol=1e-12)
    # The greedy mean of v̂ flips every state: the gap is twice v*_σ, whatever ε > 0.
    np.testing.assert_allclose(gap, 2 * gamma * delta * (2 * norm.cdf(m / sigma) - 1) / (1 - gamma), rtol=1e-12)
    d = delta * (1 + eps)
    tv = float(bounds.sigma_sensitivity_bound_tv(gamma, d, mu_star, mu_hat, sigma))
    proved = float(bounds.sigma_sensitivity_bound(gamma, d, mu_star, mu_hat, sigma))
    printed = float(bounds.sigma_sensitivity_bound(gamma, d, mu_star, mu_hat, sigma, as_printed=True))
    np.testing.assert_allclose(gap, tv / (1 + eps), rtol=1e-12)  # the generalised Bertsekas bound is tight
    assert gap <= tv <= proved
    np.testing.assert_allclose(proved, gamma * d * min(2 * m_over_sigma, 2.0) / (1 - gamma), rtol=1e-14)
    assert (gap > printed) == printed_fails
    if m_over_sigma == 0.5:
        np.testing.assert_allclose([gap, printed, proved], [0.6893, 0.45, 0.90], atol=5e-5)  # the numbers


def test_threshold_surrogate_matches_the_quadrature_split_at_the_jump():
    """The closed-form M_σ of the threshold example equals the engine's quadrature with a breakpoint at 0."""
    gamma, delta, m, sigma = 0.9, 0.1, 0.5, 0.4
    gd = gamma * delta
    cmdp = sg.continuous_action_mdp(
        reward=lambda s, a: jnp.where(a[0] > 0, gd, -gd),
        transition=lambda s, a: jnp.where(a[0] > 0, jnp.array([0.0, 1.0]), jnp.array([1.0, 0.0])),
        num_states=2, low=[-m], high=[m], gamma=gamma, p0=[1.0, 0.0], dtype=jnp.float64, breakpoints=[0.0])
    closed, means = st.threshold_two_state_surrogate(gamma, delta, m, sigma, num_means=11)
    quad = sg.sigma_surrogate(cmdp, means, sigma, num_nodes=24)
    np.testing.assert_allclose(quad.r, closed.r, atol=1e-13)
    np.testing.assert_allclose(quad.P, closed.P, atol=1e-13)
    # Without the split, Gauss-Legendre across the jump is visibly off: the breakpoint matters.
    unsplit = sg.sigma_surrogate(cmdp.replace(breakpoints=()), means, sigma, num_nodes=24)
    assert float(jnp.max(jnp.abs(unsplit.P - closed.P))) > 1e-4


# --- The gradient identity behind Expected σ-DDPG ----------------------------------------

def _smooth_cmdp_2d(seed=0, S=3, gamma=0.8):
    rng = np.random.default_rng(seed)
    w, phi = jnp.asarray(rng.uniform(-3, 3, (S, 2))), jnp.asarray(rng.uniform(0, 6, S))
    W, b = jnp.asarray(rng.normal(size=(S, 2, S))), jnp.asarray(rng.normal(size=(S, S)))
    return sg.continuous_action_mdp(
        reward=lambda s, a: 0.5 + 0.5 * jnp.sin(w[s] @ a + phi[s]) * jnp.cos(a[0] * a[1]),
        transition=lambda s, a: jax.nn.softmax(a @ W[s] + b[s]),
        num_states=S, low=[-1.0, -1.0], high=[1.0, 1.0], gamma=gamma, dtype=jnp.float64)


def test_gradient_identity_of_expected_sigma_ddpg():
    """∇_u q_σ(s, u) = E_n[∇_b q(s, b)] at b = u + n, with q = q^{π_{μ,σ}}, for means away from the faces.

    Left: autodiff through the engine's box quadrature (and a central difference of it).
    Right: autodiff of q at Gauss-Hermite nodes (an independent rule, no box).
    """
    cmdp = _smooth_cmdp_2d()
    sigma = jnp.array([0.08, 0.1])
    rng = np.random.default_rng(1)
    mu = jnp.asarray(rng.uniform(-0.2, 0.2, (3, 2)))
    v = sg.gaussian_policy_evaluation(cmdp, mu, sigma)
    q = lambda s, b: cmdp.reward(s, b) + cmdp.gamma * cmdp.transition(s, b) @ v

    def q_sigma(s, u):
        nodes, w = sg.gaussian_box_quadrature(u, sigma, cmdp.low, cmdp.high, 48)
        return w @ jax.vmap(lambda b: q(s, b))(nodes)

    # q_σ at the policy's own means is v: the quadrature is the one the engine solves with.
    np.testing.assert_allclose(jax.vmap(q_sigma)(jnp.arange(3), mu), v, atol=1e-12)
    z = jnp.asarray(np.stack(np.meshgrid(GH_Z, GH_Z, indexing="ij"), -1).reshape(-1, 2))
    wz = jnp.asarray(np.outer(GH_W, GH_W).ravel())

    @jax.jit
    def sides(s, u):
        lhs = jax.grad(lambda u_: q_sigma(s, u_))(u)
        rhs = wz @ jax.vmap(jax.grad(lambda b: q(s, b)))(u + sigma * z)
        h = 1e-5
        fd = jax.vmap(lambda e: (q_sigma(s, u + h * e) - q_sigma(s, u - h * e)) / (2 * h))(jnp.eye(2))
        return lhs, rhs, fd, jax.grad(lambda b: q(s, b))(u)

    for s in range(3):
        for u in [mu[s], jnp.asarray(rng.uniform(-0.2, 0.2, 2))]:
            lhs, rhs, fd, at_mean = sides(s, u)
            np.testing.assert_allclose(lhs, rhs, atol=1e-10)
            np.testing.assert_allclose(fd, rhs, atol=1e-8)
            # The noise matters: the gradient of q at the mean alone is not the same.
            assert float(jnp.max(jnp.abs(at_mean - rhs))) > 1e-3


# --- The variance condition for improvement ----------------------------------------------

def _variance_ratios(q_of_a, mu, sigma_t):
    """``[K]`` E[(a-μ)² q(a)] / E[q(a)] under a ~ N(μ, σ̃²) for each σ̃ of ``sigma_t[K]``, by Gauss-Hermite (1-D, no box)."""
    a = mu + np.asarray(sigma_t)[:, None] * GH_Z[None, :]
    qa = np.asarray(jax.jit(jax.vmap(lambda x: q_of_a(x[None])))(jnp.asarray(a.ravel()))).reshape(a.shape)
    return ((a - mu) ** 2 * qa) @ GH_W / (qa @ GH_W)


def _concave_cmdp(gamma=0.9):
    """Two states, concave rewards and transitions linear in a, in a box far wider than the noise."""
    c, k, t = jnp.array([2.0, 1.5]), jnp.array([1.0, 0.5]), jnp.array([0.3, -0.4])
    p1 = lambda s, a: 0.5 + 0.1 * a[0] * (1.0 - 2.0 * s)
    return sg.continuous_action_mdp(
        reward=lambda s, a: c[s] - k[s] * (a[0] - t[s]) ** 2,
        transition=lambda s, a: jnp.stack([1.0 - p1(s, a), p1(s, a)]),
        num_states=2, low=[-4.0], high=[4.0], gamma=gamma, dtype=jnp.float64)


def test_variance_condition_holds_and_improvement_follows():
    gamma, sigma = 0.9, 0.3
    cmdp = _concave_cmdp(gamma)
    means = sg.action_grid(-1.0, 1.0, 101)
    sol = jax.jit(lambda: sg.sigma_optimal(cmdp, means, sigma))()
    q = lambda s: (lambda a: cmdp.reward(s, a) + gamma * cmdp.transition(s, a) @ sol.v)
    sts = np.linspace(0.02, sigma, 8)
    for s in range(2):
        assert np.all(_variance_ratios(q(s), float(sol.mu[s, 0]), sts) <= sts ** 2)
    slopes = jax.jit(lambda: st.variance_condition(cmdp, sol.mu, sol.v, jnp.asarray(sts)))()
    assert float(jnp.max(slopes)) < 0
    v_prime = jax.jit(jax.vmap(lambda sp: sg.gaussian_policy_evaluation(cmdp, sol.mu, sp)))(jnp.array([0.0, 0.1, 0.2, 0.29]))
    assert np.all(np.asarray(v_prime) > np.asarray(sol.v)[None, :])


def test_variance_condition_fails_on_the_no_improvement_example():
    """σ = 1, μ* = 0: the condition fails for σ̃ < 1/√2 (and holds above), and lowering σ hurts."""
    gamma = 0.9
    cmdp = ex.no_improvement_continuous(gamma)
    sol = jax.jit(lambda: sg.sigma_optimal(cmdp, sg.action_grid(-3.0, 3.0, 121), 1.0))()
    np.testing.assert_allclose(sol.mu, [[0.0]], atol=1e-12)
    q = lambda a: ex.bimodal_reward(a[0]) + gamma * sol.v[0]
    below, above = np.array([0.1, 0.3, 0.5, 0.65]), np.array([0.75, 0.9, 1.0])
    assert np.all(_variance_ratios(q, 0.0, below) > below ** 2)
    assert np.all(_variance_ratios(q, 0.0, above) <= above ** 2)
    # The engine's slope ∂_σ̃ E[q] against the closed form: E[r] = e^{-1/(1+2σ̃²)} / √(π(1+2σ̃²)).
    sts = jnp.array([0.3, 0.5, 0.9])
    f = lambda x: jnp.exp(-1.0 / (1.0 + 2.0 * x ** 2)) / jnp.sqrt(jnp.pi * (1.0 + 2.0 * x ** 2))
    slopes = jax.jit(lambda x: st.variance_condition(cmdp, sol.mu, sol.v, x))(sts)[:, 0]
    np.testing.assert_allclose(slopes, jax.vmap(jax.grad(f))(sts), atol=1e-10)
    assert float(slopes[0]) > 0 and float(slopes[2]) < 0
    v_prime = jax.jit(jax.vmap(lambda sp: sg.gaussian_policy_evaluation(cmdp, sol.mu, sp)[0]))(jnp.array([0.0, 0.2, 0.3, 0.6]))
    assert np.all(np.asarray(v_prime[:3]) < float(sol.v[0]))
    # The condition is sufficient only: σ' = 0.6 improves although it fails below 1/√2.
    assert float(v_prime[3]) > float(sol.v[0])


# --- The tradeoff job on the 1-D cliff ---------------------------------------------------

@pytest.fixture(scope="module")
def cliff_sweep():
    cmdp, consts = st.cliff_walk_1d(dtype=jnp.float64)
    cfg = st.SigmaTradeoffConfig(cmdp=cmdp, actions=jnp.asarray(sg.action_grid(-1.5, 1.5, 31)), num_random=8,
                                 flip_passes=1, num_nodes=16, num_sigma_prime=5, **consts)
    return sweep(st.measure_sigma_tradeoff, cfg, grid(sigma=[0.0, 0.2, 0.5, 0.8], delta=[0.0, 0.01, 0.1]), seeds=1,
                 step_axes={"v_sigma_prime_start": np.linspace(0, 1, 5), "improvement_min": np.linspace(0, 1, 5),
                            "mu_star": np.arange(cmdp.num_states)})


@pytest.mark.slow
def test_cliff_bounds_hold_and_orderings(cliff_sweep):
    m = cliff_sweep.metrics
    assert np.all(m["bias"] <= m["bias_bound"] + 1e-10)
    assert np.all(m["sens_excess_tv"] <= 1e-10) and np.all(m["sens_excess"] <= 1e-10)
    assert np.all(m["sens_bound_tv"] <= m["sens_bound"] + 1e-12)
    assert np.all(m["total_worst"] <= m["tradeoff_bound"] + 1e-10)
    assert np.all(m["sens_worst"] >= m["sens_random_max"] - 1e-12)
    s = cliff_sweep.axes["sigma"]
    bias = [m["bias"][np.isclose(s, x)][0] for x in [0.0, 0.2, 0.5, 0.8]]
    assert bias[0] == pytest.approx(0.0, abs=1e-12) and np.all(np.diff(bias) > 0)
    np.testing.assert_allclose(cliff_sweep.select(delta=0.0).metrics["sens_worst"], 0.0, atol=1e-10)
    # A Gaussian policy near the edge undershoots the goal: its mean step there shrinks with σ.
    next_to_goal = [m["mu_star"][np.isclose(s, x)][0][6] for x in [0.0, 0.2, 0.5]]
    assert next_to_goal[0] == pytest.approx(1.0) and next_to_goal[0] > next_to_goal[1] > next_to_goal[2]


def test_cliff_has_states_where_less_noise_hurts(cliff_sweep):
    """Large σ: next to the goal μ*_σ steps away and lets the noise reach the goal; σ' < σ loses."""
    r = cliff_sweep.select(sigma=0.8, delta=0.0)
    assert float(r.metrics["mu_star"][0][6]) < 0
    assert float(np.min(r.metrics["improvement_min"])) < -1e-3
    assert float(r.metrics["variance_condition_holds"][0]) == 0.0


def test_job_refuses_bad_input(tmp_path):
    for bad in (["--sigmas", "1"], ["--deltas", "-0.1"], ["--gamma", "1.0"], ["--max-step", "0"], ["--name", "../x"]):
        with pytest.raises(SystemExit) as e:
            job.parse_args(bad + ["--out", str(tmp_path)])
        assert e.value.code == 2
    assert not any(tmp_path.iterdir())


def test_printed_bound_examples_of_the_job():
    e = job.printed_bound_examples()
    assert e["bias"]["bias"] > e["bias"]["bound_printed"] and e["bias"]["bias"] <= e["bias"]["bound_proved"] + 1e-12
    s = e["sensitivity"]
    assert s["bound_printed"] < s["gap"] <= s["bound_exact_distance"] <= s["bound_proved"]

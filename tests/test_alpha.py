"""The α-optimal criterion: the lemmas and propositions of Section 3 and 5.1 on many random MDPs.

π0 is a random (non-uniform) policy and α is both a scalar and a state map α(s).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecjax.dp import alpha as al
from ecjax.dp import operators as bm
from ecjax.dp.mdp import uniform_policy
from helpers import random_mdps, random_policy

N_MDPS = 12


@pytest.fixture(scope="module")
def cases():
    rng = np.random.default_rng(1)
    out = []
    for i, mdp in enumerate(random_mdps(N_MDPS, S=7, A=3, gamma=0.9, seed=11)):
        pi0 = random_policy(rng, 7, 3)
        alpha = rng.uniform(0.05, 0.9) if i % 2 == 0 else jnp.asarray(rng.uniform(0.0, 0.9, 7))
        out.append((mdp, pi0, alpha))
    return out


# Compiled once per shape: these tests call the engine in Python loops, and eager dispatch is slow.
_mixture_value = jax.jit(al.mixture_value)
_alpha_optimal = jax.jit(al.alpha_optimal)
_policy_evaluation = jax.jit(bm.policy_evaluation)


def test_equivalence_lemma(cases, rng):
    """v^π_α (value on M_α) = v^{π^α(π, π0)} (value of the mixture on M), any π."""
    for mdp, pi0, alpha in cases:
        m_alpha = al.alpha_surrogate(mdp, alpha, pi0)
        for _ in range(3):
            pi = random_policy(rng, 7, 3)
            np.testing.assert_allclose(
                _policy_evaluation(m_alpha, pi), _mixture_value(mdp, pi, alpha, pi0), atol=1e-10
            )


def test_surrogate_bellman_operators(cases, rng):
    """T^π_α = (1-α)T^π + αT^{π0} and T_α = (1-α)T + αT^{π0} are M_α's operators."""
    for mdp, pi0, alpha in cases:
        m_alpha = al.alpha_surrogate(mdp, alpha, pi0)
        v = jnp.asarray(rng.normal(size=7))
        pi = random_policy(rng, 7, 3)
        np.testing.assert_allclose(al.bellman_alpha_pi(mdp, alpha, pi0, pi, v), bm.bellman_pi(m_alpha, pi, v), atol=1e-12)
        np.testing.assert_allclose(al.bellman_alpha(mdp, alpha, pi0, v), bm.bellman(m_alpha, v), atol=1e-12)


def test_alpha_optimal_is_fixed_point_and_greedy_in_M(cases):
    """v*_α = T_α v*_α, v*_α = v^{π^α(π*_α, π0)}, and π*_α ∈ G(v*_α) on the original M (claim 3)."""
    for mdp, pi0, alpha in cases:
        sol = _alpha_optimal(mdp, alpha, pi0)
        assert float(sol.residual) < 1e-10
        np.testing.assert_allclose(_mixture_value(mdp, sol.pi, alpha, pi0), sol.v, atol=1e-10)
        np.testing.assert_allclose(bm.bellman_pi(mdp, sol.pi, sol.v), bm.bellman(mdp, sol.v), atol=1e-10)
        # Value iteration with T_α from zero reaches the same fixed point.
        v_vi, _ = bm.value_iteration(mdp, tol=1e-12, operator=lambda m, v: al.bellman_alpha(m, alpha, pi0, v))
        np.testing.assert_allclose(v_vi, sol.v, atol=1e-9)


def test_alpha_optimal_beats_every_mixture(cases, rng):
    for mdp, pi0, alpha in cases:
        sol = _alpha_optimal(mdp, alpha, pi0)
        for _ in range(10):
            v = _mixture_value(mdp, random_policy(rng, 7, 3), alpha, pi0)
            assert np.all(np.asarray(v) <= np.asarray(sol.v) + 1e-10)


def test_improvement_proposition(cases):
    """v^{π0} <= v*_α <= v^{π^β(π*_α, π0)} for every β in [0, α], strictly when π0 is not optimal."""
    for mdp, pi0, alpha in cases:
        sol = _alpha_optimal(mdp, alpha, pi0)
        v_pi0 = _policy_evaluation(mdp, pi0)
        assert np.all(np.asarray(v_pi0) <= np.asarray(sol.v) + 1e-12)
        assert np.any(np.asarray(v_pi0) < np.asarray(sol.v) - 1e-6)  # random π0 is never optimal
        for frac in np.linspace(0.0, 1.0, 6):
            beta = frac * jnp.asarray(alpha)
            v_beta = _mixture_value(mdp, sol.pi, beta, pi0)
            assert np.all(np.asarray(sol.v) <= np.asarray(v_beta) + 1e-10)


def test_q_functions_lemma(cases):
    """q*_α - (1-α) q^{mix} = α Σ_a π0(a|s) q^{mix}(s, a): a function of s only."""
    for mdp, pi0, alpha in cases:
        sol = al.alpha_optimal(mdp, alpha, pi0)
        a = jnp.broadcast_to(alpha, (7,))
        f = sol.q_alpha - (1.0 - a)[:, None] * sol.q_mix
        np.testing.assert_allclose(f, jnp.broadcast_to(f[:, :1], f.shape), atol=1e-10)
        np.testing.assert_allclose(f[:, 0], a * jnp.sum(pi0 * sol.q_mix, -1), atol=1e-10)
        # Both q's have the same greedy actions (random MDPs: no ties).
        np.testing.assert_array_equal(jnp.argmax(sol.q_alpha, -1), jnp.argmax(sol.q_mix, -1))


def test_expected_operator_fixed_point(cases):
    """q^{π^α(π*_α, π0)} = T^Eq_α q^{π^α(π*_α, π0)}; iterating T^Eq_α from zero reaches it."""
    for mdp, pi0, alpha in cases:
        sol = _alpha_optimal(mdp, alpha, pi0)
        np.testing.assert_allclose(al.bellman_expected_q(mdp, alpha, pi0, sol.q_mix), sol.q_mix, atol=1e-10)
        q = jax.jit(lambda q: jax.lax.fori_loop(0, 400, lambda i, q: al.bellman_expected_q(mdp, alpha, pi0, q), q))(
            jnp.zeros((7, 3)))
        np.testing.assert_allclose(q, sol.q_mix, atol=1e-9)


def test_alpha_limits():
    """α = 0 is the ordinary optimum; α = 1 is the value of π0."""
    mdp = random_mdps(1, seed=5)[0]
    pi0 = uniform_policy(6, 3)
    np.testing.assert_allclose(al.alpha_optimal(mdp, 0.0, pi0).v, bm.solve(mdp).v, atol=1e-10)
    np.testing.assert_allclose(al.alpha_optimal(mdp, 1.0, pi0).v, bm.policy_evaluation(mdp, pi0), atol=1e-10)


def test_vmap_over_alpha_grid_equals_loop():
    mdp = random_mdps(1, seed=6)[0]
    pi0 = uniform_policy(6, 3)
    alphas = jnp.linspace(0.0, 1.0, 11)
    vs = jax.jit(jax.vmap(lambda a: al.alpha_optimal(mdp, a, pi0).v))(alphas)
    for a, v in zip(alphas, vs):
        np.testing.assert_allclose(v, al.alpha_optimal(mdp, float(a), pi0).v, atol=1e-10)
    # v*_α decreases in α (a larger α restricts the policy class more).
    assert np.all(np.diff(np.asarray(vs[:, 0])) <= 1e-10)


class TestBadInput:
    mdp = random_mdps(1, S=4, A=2)[0]
    pi0 = uniform_policy(4, 2)

    @pytest.mark.parametrize("alpha", [-0.1, 1.01, float("nan")])
    def test_alpha_outside_unit_interval(self, alpha):
        with pytest.raises(ValueError, match=r"'alpha' must lie in \[0.0, 1.0\]"):
            al.alpha_optimal(self.mdp, alpha, self.pi0)

    def test_alpha_map_wrong_shape_or_range(self):
        with pytest.raises(ValueError, match=r"'alpha' must be a scalar or a state map of shape \(4,\)"):
            al.alpha_optimal(self.mdp, jnp.full(5, 0.1), self.pi0)
        with pytest.raises(ValueError, match="'alpha' must lie in"):
            al.alpha_optimal(self.mdp, jnp.array([0.1, 0.2, 1.2, 0.0]), self.pi0)

    def test_pi0_not_a_distribution(self):
        with pytest.raises(ValueError, match="'pi0' must sum to 1"):
            al.alpha_optimal(self.mdp, 0.1, jnp.full((4, 2), 0.4))
        with pytest.raises(ValueError, match="'pi0' must be a policy of shape"):
            al.alpha_surrogate(self.mdp, 0.1, jnp.full((4, 3), 1 / 3))

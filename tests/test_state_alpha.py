"""α(s) chosen from L(s) at a fixed budget (ecjax.dp.state_alpha): the pieces against direct computations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecjax.dp import alpha as al
from ecjax.dp import bounds
from ecjax.dp import operators as bm
from ecjax.dp import state_alpha as sa
from ecjax.dp import tradeoff as tr
from ecjax.dp.mdp import random_mdp


@pytest.fixture(scope="module")
def mdp():
    m = random_mdp(jax.random.key(3), 9, 3, gamma=0.9, branching=3, dtype=jnp.float64)
    p0 = jnp.zeros(9).at[0].set(1.0)
    return m.replace(p0=p0, terminal=m.terminal.at[8].set(True))


def test_occupancy_is_the_normalised_discounted_visit_count_of_live_states(mdp):
    S, A = mdp.num_states, mdp.num_actions
    pi = jnp.full((S, A), 1.0 / A)
    P = np.array(bm.P_pi(mdp, pi))
    live = ~np.asarray(mdp.terminal)
    P[~live] = 0.0
    want = np.asarray(mdp.p0) @ np.linalg.inv(np.eye(S) - 0.9 * P)
    want = np.where(live, want, 0.0) / np.where(live, want, 0.0).sum()
    np.testing.assert_allclose(np.asarray(sa.occupancy(mdp, pi)), want, rtol=1e-10, atol=1e-12)


def test_level_map_spends_the_budget_and_levels_alpha_times_L():
    L = jnp.array([0.0, 0.01, 0.05, 0.2, 0.5, 1.0, 2.0])
    d = jnp.array([0.05, 0.1, 0.2, 0.2, 0.2, 0.15, 0.1])
    a = np.asarray(sa.level_map(L, d, 0.3, 0.02, 0.9))
    assert float(np.sum(np.asarray(d) * a)) == pytest.approx(0.3, abs=1e-9)
    assert a.min() >= 0.02 - 1e-12 and a.max() <= 0.9 + 1e-12
    inner = (a > 0.02 + 1e-9) & (a < 0.9 - 1e-9)
    assert inner.sum() >= 2 and np.ptp((a * np.asarray(L))[inner]) < 1e-9    # α(s) L(s) = c where not clipped
    assert np.all(np.diff(a[1:]) <= 1e-12) and a[0] == pytest.approx(0.9)   # costlier states explore less
    # free states (L = 0) that alone would overspend share what the floor leaves
    a = np.asarray(sa.level_map(jnp.array([0.0, 1.0]), jnp.array([0.5, 0.5]), 0.3, 0.1, 1.0))
    np.testing.assert_allclose(a, [0.5, 0.1], atol=1e-9)


@pytest.mark.slow
def test_the_oracle_spends_its_budget_under_its_own_agent_and_bounds_no_worse_than_the_constant_map(mdp):
    S, A = mdp.num_states, mdp.num_actions
    pi0 = jnp.full((S, A), 1.0 / A)
    o = jax.jit(lambda b, d: sa.oracle_map(mdp, pi0, b, d, floors=3))(0.3, 0.01)
    spent = float(jnp.sum(sa.agent_occupancy(mdp, pi0, o.alpha) * o.alpha))
    assert spent == pytest.approx(float(o.spent)) and spent <= 0.3 + 1e-9 and spent > 0.25
    L = bounds.lipschitz(mdp, pi0)
    assert float(o.bound) <= float(sa.bound_of_map(L, jnp.full(S, 0.3), 0.9, 0.01)) + 1e-12
    assert float(o.bound) == pytest.approx(float(sa.bound_of_map(L, o.alpha, 0.9, 0.01)))


@pytest.mark.slow
def test_the_tradeoff_measure_of_a_constant_map_is_that_of_its_scalar(mdp):
    S, A = mdp.num_states, mdp.num_actions
    pi0 = jnp.full((S, A), 1.0 / A)
    f = jax.jit(tr.measure_tradeoff)
    key = jax.random.key(0)
    one = f(tr.TradeoffConfig(mdp=mdp, pi0=pi0, alpha=jnp.asarray(0.3), delta=jnp.asarray(0.02), num_random=2, num_beta=2, flip_passes=0), key)
    many = f(tr.TradeoffConfig(mdp=mdp, pi0=pi0, alpha=jnp.full(S, 0.3), delta=jnp.asarray(0.02), num_random=2, num_beta=2, flip_passes=0), key)
    for k in one:
        np.testing.assert_allclose(np.asarray(many[k]), np.asarray(one[k]), rtol=1e-12, atol=1e-14, err_msg=k)
    # and a map that differs from the constant gives its own (exact) bias
    alpha = jnp.linspace(0.05, 0.5, S)
    m = f(tr.TradeoffConfig(mdp=mdp, pi0=pi0, alpha=alpha, delta=jnp.asarray(0.0), num_random=2, num_beta=2, flip_passes=0), key)
    want = float(jnp.max(jnp.abs(bm.solve(mdp).v - al.alpha_optimal(mdp, alpha, pi0).v)))
    assert float(m["bias"]) == pytest.approx(want)


@pytest.mark.parametrize("budget, lo, hi", [(0.3, 0.4, 1.0), (0.3, 0.0, 0.2), (1.5, 0.0, 1.0)])
def test_a_budget_outside_its_bounds_is_refused(mdp, budget, lo, hi):
    pi0 = jnp.full((mdp.num_states, mdp.num_actions), 1.0 / mdp.num_actions)
    with pytest.raises(ValueError, match="budget"):
        sa.oracle_map(mdp, pi0, budget, 0.01, alpha_min=lo, alpha_max=hi)

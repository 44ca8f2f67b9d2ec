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


# ------------------------------------------------------------------ the levelled rule inside α-Q-learning
@pytest.fixture(scope="module")
def cliff():
    from ecjax.envs.cliff import t_cliff_walking

    return t_cliff_walking(dtype=np.float32)


def _levelled(mdp, **kw):
    from ecjax.tabular.qlearning import qlearning_config

    base = dict(alpha=0.3, alpha_rule="levelled", alpha_budget=0.3, alpha_floor=0.05, alpha_smoothing=0.5,
                lr=0.1, q_init=1.0, num_steps=2_000, eval_every=500, max_episodes=2)
    return qlearning_config(mdp, **{**base, **kw})


@pytest.mark.parametrize("n0", [0.0, 5.0])
def test_update_alpha_is_the_oracle_rule_on_the_learners_own_estimates(cliff, n0):
    from ecjax.tabular.qlearning import init_state, update_alpha

    mdp, _ = cliff
    cfg = _levelled(mdp, alpha_prior_visits=n0)
    rng = np.random.default_rng(0)
    S, A = mdp.num_states, mdp.num_actions
    q = rng.normal(size=(S, A)).astype(np.float32)
    old_visits = np.where(rng.random(S) < 0.3, 0.0, rng.random(S) * 20).astype(np.float32)
    old_alpha = rng.uniform(0.05, 1.0, S).astype(np.float32)
    states = rng.integers(0, S // 2, 500)  # half the states unvisited in this block
    st = init_state(cfg, jnp.asarray(0)).replace(q=jnp.asarray(q), visits=jnp.asarray(old_visits),
                                                 alpha=jnp.asarray(old_alpha))
    new = jax.jit(update_alpha)(cfg, st, jnp.asarray(states))
    # Reference, in NumPy: forgetful counts, L̂ = max q − π0·q pulled towards max L̂ by n0 visits, the level map.
    visits = 0.5 * old_visits + np.bincount(states, minlength=S)
    L = q.max(-1) - q.mean(-1)
    L = (visits * L + n0 * L.max()) / np.maximum(visits + n0, 1e-30)
    d = visits / visits.sum()
    level = np.asarray(sa.level_map(jnp.asarray(L), jnp.asarray(d), 0.3, 0.05, 1.0))
    np.testing.assert_allclose(np.asarray(new.visits), visits, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(new.alpha), 0.5 * old_alpha + 0.5 * level, rtol=1e-5, atol=1e-6)
    assert float(np.sum(d * level)) == pytest.approx(0.3, abs=1e-4)  # the new map spends the budget under d̂
    assert np.asarray(new.alpha).min() >= 0.05 - 1e-6                 # and nothing falls under the floor


def test_levelled_agents_keep_their_floor_spend_their_budget_and_ignore_their_batch(cliff):
    from ecjax.sweeps import grid, sweep
    from ecjax.tabular.qlearning import train

    mdp, _ = cliff
    cfg = _levelled(mdp, num_steps=1_500)
    g = grid(criterion=[1, 2], alpha_budget=[0.2, 0.3])
    a = sweep(train, cfg, g, seeds=2, batch_size=8)
    b = sweep(train, cfg, g, seeds=2, batch_size=3)
    for k in ("v_mix", "alpha_final", "q", "explore_rate"):
        np.testing.assert_array_equal(a.metrics[k], b.metrics[k])
    alpha = a.metrics["alpha_final"]
    assert alpha.min() >= 0.05 - 1e-6 and alpha.max() <= 1.0 + 1e-6
    assert np.ptp(alpha, axis=1).min() > 0.1  # the maps did move away from the constant start
    # The spend of the last block: near the budget (the map spends it exactly under d̂, the block's own
    # visits differ from d̂ by the forgetting, and α is smoothed).
    rate = a.metrics["explore_rate"][:, -1]
    budget = a.axes["alpha_budget"]
    assert np.all(np.abs(rate - budget) < 0.12), (rate, budget)
    assert np.all(np.isnan(a.metrics["q_err"][:, 1:]))  # no fixed point to measure against


def test_the_levelled_rule_refuses_bad_settings_and_unused_axes(cliff):
    from ecjax.sweeps import grid, sweep
    from ecjax.tabular.qlearning import qlearning_config, train

    mdp, _ = cliff
    with pytest.raises(ValueError, match="'alpha_rule' must be one of"):
        qlearning_config(mdp, alpha_rule="learned")
    with pytest.raises(ValueError, match="'alpha_floor' <= 'alpha_budget' <= 'alpha_max' must hold"):
        _levelled(mdp, alpha_floor=0.4)
    with pytest.raises(ValueError, match="'alpha_smoothing' must lie in"):
        _levelled(mdp, alpha_smoothing=0.0)
    with pytest.raises(ValueError, match="grid axis 'alpha_budget' would change nothing"):
        sweep(train, qlearning_config(mdp, num_steps=100, eval_every=100), grid(alpha_budget=[0.1, 0.2]))

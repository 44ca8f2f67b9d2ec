"""α-DDQN's state-wise exploration (``alpha_rule="levelled"``): the price, the map, Expected's target
under it, the degenerate map equal to the fixed rule, the spend in a sweep, bad settings."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecjax.deep import ddqn
from ecjax.sweeps import grid, sweep, zipped

from helpers import small_ddqn

PI0 = np.array([0.6, 0.4])  # CartPole's two actions, non-uniform: a plain mean over actions would be wrong


def levelled(**kw):
    base = dict(alpha_rule="levelled", alpha=0.2, alpha_budget=0.2, alpha_floor=0.02, alpha_max=0.9, pi0=PI0)
    return small_ddqn(**{**base, **kw})


def test_first_price_spends_the_budget_on_the_batch_and_levels_alpha_times_gap():
    cfg = levelled()
    q = jax.random.normal(jax.random.key(0), (32, 2)) * jnp.linspace(0.01, 3.0, 32)[:, None]
    gap = np.asarray(q).max(-1) - np.asarray(q) @ PI0
    np.testing.assert_allclose(np.asarray(ddqn.gap(cfg, q)), gap, rtol=1e-5, atol=1e-7)
    c = ddqn.first_price(cfg, q)
    a = np.asarray(ddqn.state_alpha(cfg, q, c))
    assert a.mean() == pytest.approx(0.2, abs=1e-4)         # the budget, spent on the batch
    assert a.min() >= 0.02 - 1e-7 and a.max() <= 0.9 + 1e-7
    inner = (a > 0.02 + 1e-6) & (a < 0.9 - 1e-6)
    assert inner.sum() >= 5 and (a <= 0.02 + 1e-6).sum() >= 1  # some states levelled, some at the floor
    np.testing.assert_allclose(a[inner] * gap[inner], float(c), rtol=1e-4)  # α(s) L̂(s) = c where unclipped
    assert np.all(np.diff(a[np.argsort(gap)]) <= 1e-7)      # the costlier a mistake, the less exploration
    # all gaps 0: the floor-free states overspend, yet the price stays positive (reprice can move it)
    assert float(ddqn.first_price(cfg, jnp.zeros((8, 2)))) > 0


def test_reprice_is_a_multiplicative_step_towards_the_budget():
    cfg = levelled(alpha_rate=0.05)
    for spent, sign in ((0.1, 1), (0.2, 0), (0.5, -1)):
        c = float(ddqn.reprice(cfg, jnp.float32(2.0), jnp.array([spent, spent])))
        assert c == pytest.approx(2.0 * np.exp(0.05 * (0.2 - spent) / 0.2), rel=1e-6)
        assert np.sign(round(c - 2.0, 7)) == sign            # underspent: the price (and every α(s)) rises
    assert np.isnan(float(ddqn.reprice(cfg, jnp.float32(jnp.nan), jnp.array([0.1]))))


def test_the_map_is_alpha_before_the_first_price_and_under_the_fixed_rule():
    q = jax.random.normal(jax.random.key(1), (5, 2))
    unset = ddqn.state_alpha(levelled(alpha=0.3), q, jnp.float32(jnp.nan))
    np.testing.assert_allclose(np.asarray(unset), 0.3, rtol=1e-7)
    assert float(ddqn.state_alpha(small_ddqn(alpha=0.3), q, jnp.float32(5.0))) == pytest.approx(0.3)


@pytest.mark.parametrize("starts, batch", [(0, 4), (250, 32)])
def test_the_first_update_sets_the_price_whatever_learning_starts(starts, batch):
    # the first price is set in the first update's unit only: learning_starts = 0 (an update after the first unit)
    # and one that is not a multiple of train_every both reach it
    cfg = levelled(learning_starts=starts, batch_size=batch, num_steps=1_000, eval_every=500)
    out = jax.jit(ddqn.train)(cfg, jax.random.key(0))
    assert np.all(np.isfinite(out["alpha_price"])) and np.all(out["alpha_price"] > 0)


def test_expected_target_explores_with_alpha_at_each_next_state():
    cfg = levelled(criterion="expected", gamma=0.9)
    net = ddqn.network(cfg)
    params, target = net.init(jax.random.key(0), jnp.zeros((1, 4))), net.init(jax.random.key(1), jnp.zeros((1, 4)))
    k = jax.random.split(jax.random.key(2), 3)
    batch = {"next_obs": jax.random.normal(k[0], (16, 4)), "reward": jax.random.normal(k[1], (16,)),
             "terminated": jnp.arange(16) % 5 == 0, "eps": jnp.zeros(16)}
    qo = np.asarray(net.apply(params, batch["next_obs"]), np.float64)
    qt = np.asarray(net.apply(target, batch["next_obs"]), np.float64)
    c = float(jnp.median(ddqn.gap(cfg, net.apply(params, batch["next_obs"])))) * 0.2
    gap = qo.max(-1) - qo @ PI0
    a = np.clip(c / gap, 0.02, 0.9)                          # α(s'_i) of the online network's map
    assert a.std() > 0.05                                    # the states really explore differently
    double_q, v_pi0 = qt[np.arange(16), qo.argmax(-1)], qt @ PI0
    want = np.asarray(batch["reward"]) + 0.9 * (1 - np.asarray(batch["terminated"])) * (
        (1 - a) * double_q + a * v_pi0)
    got = ddqn.td_targets(cfg, net, params, target, batch, jnp.float32(c))
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-5)


@pytest.fixture(scope="module")
def runs():
    """One sweep, two compiled programs: the fixed rule at α = 0.2; the levelled rule pinned to one value
    (floor = budget = ceiling = 0.2: every ε(s) is α, through the levelled code path); and the levelled
    rule spending 0.2 between 0.02 and 0.9; × Expected and Surrogate, 2 seeds, all on the same random numbers."""
    block = zipped(alpha_rule=["fixed", "levelled", "levelled"], alpha_floor=[0.02, 0.2, 0.02],
                   alpha_max=[0.9, 0.2, 0.9])
    return sweep(ddqn.train, levelled(num_steps=3_000), grid(block, criterion=["expected", "surrogate"]), seeds=2,
                 common_random_numbers=("alpha_rule", "alpha_floor", "alpha_max", "criterion"))


def test_a_map_pinned_to_one_value_is_the_fixed_rule(runs):
    fixed, pinned = runs.select(alpha_rule="fixed"), runs.select(alpha_rule="levelled", alpha_max=0.2)
    assert len(fixed) == len(pinned) == 4
    for k in fixed.metrics:
        if k != "alpha_price":
            np.testing.assert_allclose(np.asarray(pinned.metrics[k]), np.asarray(fixed.metrics[k]), rtol=1e-6,
                                       err_msg=k)
    assert np.all(np.isnan(fixed.metrics["alpha_price"])) and np.all(np.isfinite(pinned.metrics["alpha_price"]))


def test_levelled_agents_in_a_sweep_spend_about_the_budget_and_keep_the_floor(runs):
    res = runs.select(alpha_rule="levelled", alpha_max=0.9)
    rate, c = np.asarray(res.metrics["explore_rate"]), np.asarray(res.metrics["alpha_price"])
    assert rate.shape == (4, 3) and np.all(np.isfinite(c))
    assert np.all(rate >= 0.02) and np.all(rate <= 0.9)
    # stochastic approximation on the visits: near the budget, not on it
    assert np.all(np.abs(rate[:, 1:] - 0.2) < 0.05), rate
    assert not np.allclose(rate[:, -1], 0.2, atol=1e-4)      # the map really varies with the state
    assert not np.allclose(res.metrics["train_return"], runs.select(alpha_rule="fixed").metrics["train_return"])
    stored = np.asarray(res.select(criterion="surrogate").metrics["stored_differs"])
    assert np.all(stored > 0)


@pytest.mark.parametrize("kw, match", [
    (dict(alpha_floor=0.3), "'alpha_floor' <= 'alpha_budget' <= 'alpha_max'"),
    (dict(alpha_max=0.1), "'alpha_floor' <= 'alpha_budget' <= 'alpha_max'"),
    (dict(alpha_rate=0.0), "argument 'alpha_rate'"),
    (dict(alpha_budget=0.0, alpha_floor=0.0), "argument 'alpha_budget'"),
    (dict(alpha_rule="learned"), "argument 'alpha_rule'"),
    (dict(target_alpha="current"), "argument 'target_alpha' must be 'final' under alpha_rule='levelled'"),
])
def test_bad_levelled_settings_are_refused_in_one_line(kw, match):
    with pytest.raises(ValueError, match=match):
        levelled(**kw)


def test_an_axis_over_the_rules_leaves_under_the_fixed_rule_is_refused():
    with pytest.raises(ValueError, match="alpha_floor.*alpha_rule is 'fixed'"):
        sweep(ddqn.train, small_ddqn(), grid(alpha_floor=[0.01, 0.05]), seeds=1)

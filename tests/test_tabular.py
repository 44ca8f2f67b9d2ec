"""Tabular learners: each update line by line against a hand computation; convergence to the exact fixed points;
reproducibility inside sweeps; bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecjax import criterion as crit
from ecjax.dp import alpha as al
from ecjax.dp import operators as bm
from ecjax.dp.mdp import finite_mdp, random_mdp
from ecjax.envs.cliff import t_cliff_walking
from ecjax.sweeps import axis, grid, sweep
from ecjax.tabular.qlearning import init_state, qlearning_config, step, train


def two_state_mdp():
    """s0 --a0--> s1 (r 1.0), s0 --a1--> s0 (r 0.5); s1 --a0--> s0 (r 0), s1 --a1--> terminal s2 (r 2)."""
    P = np.zeros((3, 2, 3))
    P[0, 0, 1] = P[0, 1, 0] = P[1, 0, 0] = P[1, 1, 2] = 1.0
    r = np.array([[1.0, 0.5], [0.0, 2.0], [0.0, 0.0]])
    return finite_mdp(P, r, 0.9, terminal=[False, False, True], p0=[1.0, 0.0, 0.0])


def one_step(criterion, u, q, q_alpha, alpha=0.2, pi0=((0.25, 0.75),) * 3, lr=0.5):
    mdp = two_state_mdp()
    cfg = qlearning_config(mdp, alpha=alpha, pi0=jnp.asarray(pi0), criterion=criterion, lr=lr, num_steps=1, eval_every=1)
    st = init_state(cfg, jnp.asarray(0)).replace(q=jnp.asarray(q), q_alpha=jnp.asarray(q_alpha))
    new, _ = step(cfg, st, jnp.asarray(u))
    return new


Q = [[1.0, 2.0], [3.0, 0.5], [0.0, 0.0]]      # a_chosen at s0 is a1 (value 2)
QA = [[0.4, 0.9], [1.5, 2.5], [0.0, 0.0]]
GAMMA, LR, ALPHA = 0.9, 0.5, 0.2
V_PI0_S0 = 0.25 * 1.0 + 0.75 * 2.0            # Σ π0 q(s0, ·)


@pytest.mark.parametrize("name", ["standard", "expected", "surrogate"])
def test_greedy_step_updates_by_hand(name):
    """X = 1 (u0 < 1-α): a_env = a_chosen = a1, s' = s0, r = 0.5."""
    new = one_step(name, [0.1, 0.5], Q, QA)
    if name == "standard":
        y = 0.5 + GAMMA * 2.0                                  # r + γ max q(s0)
    else:
        y = 0.5 + GAMMA * ((1 - ALPHA) * 2.0 + ALPHA * V_PI0_S0)  # r + γ[(1-α) v + α v^{π0}]
    want = np.array(Q)
    want[0, 1] = (1 - LR) * 2.0 + LR * y
    np.testing.assert_allclose(new.q, want, atol=1e-12)
    if name == "surrogate":
        ya = 0.5 + GAMMA * 0.9                                   # r + γ v_α(s0) for ā = a_chosen = a1
        want_a = np.array(QA)
        want_a[0, 1] = (1 - LR) * 0.9 + LR * ya
        want_a[0, 0] = (1 - LR) * 0.4 + LR * Q[0][0]             # X = 1: the other entry bootstraps on q
        np.testing.assert_allclose(new.q_alpha, want_a, atol=1e-12)
    else:
        np.testing.assert_allclose(new.q_alpha, QA, atol=0)     # q_α is not learned
    assert int(new.s) == 0 and float(new.n_sa[0, 1]) == 0.0  # a constant η keeps no visit counts


@pytest.mark.parametrize("name", ["standard", "expected", "surrogate"])
def test_exploring_step_updates_by_hand(name):
    """X = 0 (u0 = 0.81 > 1-α), π0 draws a0 ((u0 - 0.8)/0.2 = 0.05 < 0.25): a_env = a0 ≠ a_chosen = a1, s' = s1."""
    new = one_step(name, [0.81, 0.5], Q, QA)
    v1, v1_pi0 = 3.0, 0.25 * 3.0 + 0.75 * 0.5
    y = 1.0 + GAMMA * (v1 if name == "standard" else (1 - ALPHA) * v1 + ALPHA * v1_pi0)
    want = np.array(Q)
    want[0, 0] = (1 - LR) * 1.0 + LR * y                         # q learns the executed action a0
    np.testing.assert_allclose(new.q, want, atol=1e-12)
    if name == "surrogate":
        ya = 1.0 + GAMMA * 2.5                                   # r + γ max q_α(s1)
        want_a = np.array(QA)
        want_a[0, :] = (1 - LR) * np.array(QA[0]) + LR * ya      # X = 0: every entry takes the sample
        np.testing.assert_allclose(new.q_alpha, want_a, atol=1e-12)
    assert int(new.s) == 1


def test_decaying_step_size_averages_the_targets():
    """η = 1/(1+n): the first visit takes its target, the second averages both (Σ η = ∞, Σ η² < ∞)."""
    mdp = two_state_mdp()
    cfg = qlearning_config(mdp, alpha=0.0, criterion="standard", lr=1.0, lr_power=1.0, num_steps=1, eval_every=1)
    assert cfg.decaying_lr
    st = init_state(cfg, jnp.asarray(0)).replace(q=jnp.asarray([[0.0, 3.0], [0.0, 0.0], [0.0, 0.0]]))
    st, _ = step(cfg, st, jnp.asarray([0.5, 0.5]))     # greedy a1: s0 -> s0, r 0.5, y = 0.5 + 0.9 * 3
    y1 = 0.5 + 0.9 * 3.0
    np.testing.assert_allclose(st.q[0, 1], y1)
    st, _ = step(cfg, st, jnp.asarray([0.5, 0.5]))     # again, η = 1/2
    np.testing.assert_allclose(st.q[0, 1], 0.5 * y1 + 0.5 * (0.5 + 0.9 * y1))
    assert float(st.n_sa[0, 1]) == 2.0 and float(st.n_s[0]) == 2.0
    with pytest.raises(ValueError, match="'decaying_lr'"):
        qlearning_config(mdp, lr_power=0.7, decaying_lr=False)


def test_termination_stops_the_bootstrap_and_restarts():
    """From s1, a1 reaches the terminal s2: y = r, and the episode restarts at p0 = s0."""
    mdp = two_state_mdp()
    cfg = qlearning_config(mdp, alpha=0.0, criterion="expected", lr=1.0, num_steps=1, eval_every=1)
    st = init_state(cfg, jnp.asarray(1)).replace(q=jnp.asarray([[0.0, 0.0], [0.0, 1.0], [0.0, 0.0]]))
    new, (finished, ret, *_) = step(cfg, st, jnp.asarray([0.5, 0.5]))
    np.testing.assert_allclose(new.q[1, 1], 2.0)        # lr 1: y = r + 0
    assert bool(finished) and float(ret) == 2.0 and int(new.s) == 0 and int(new.episodes) == 1


def test_one_uniform_serves_two_draws_exactly():
    """The rescaled remainder of an inverse-CDF draw is uniform and independent of the draw."""
    from ecjax.tabular.qlearning import _sample_and_rest
    cdf = jnp.asarray([0.2, 0.5, 1.0])
    u = jax.random.uniform(jax.random.key(0), (200_000,))
    k, rest = jax.vmap(lambda x: _sample_and_rest(cdf, x))(u)
    np.testing.assert_allclose(np.bincount(np.asarray(k)) / u.size, [0.2, 0.3, 0.5], atol=0.005)
    for j in range(3):
        r = np.asarray(rest)[np.asarray(k) == j]
        np.testing.assert_allclose([r.mean(), (r < 0.25).mean()], [0.5, 0.25], atol=0.01)


def test_criterion_table():
    a_chosen, a_env = jnp.array([1, 1, 1]), jnp.array([0, 0, 0])
    np.testing.assert_array_equal(crit.stored_action(jnp.array([0, 1, 2]), a_chosen, a_env), [0, 0, 1])
    b = crit.bootstrap(jnp.array([0, 1, 2]), jnp.array(2.0), jnp.array(1.0), 0.25)
    np.testing.assert_allclose(b, [2.0, 1.75, 2.0])
    with pytest.raises(ValueError, match="'criterion'"):
        crit.criterion_index("greedy")


@pytest.fixture(scope="module")
def converged():
    mdp = random_mdp(jax.random.key(3), 5, 3, 0.7, dtype=jnp.float64)
    alpha = jnp.asarray([0.3, 0.1, 0.5, 0.3, 0.2])  # a state map
    cfg = qlearning_config(mdp, alpha=alpha, lr=1.0, lr_power=0.7, num_steps=200_000, eval_every=50_000)
    return mdp, alpha, sweep(train, cfg, grid(criterion=[0, 1, 2]), seeds=2)


def test_decaying_step_sizes_converge_to_the_exact_fixed_points(converged):
    """Q-learning → q*, Expected α-QL → q^{π^α(π*_α,π0)}, Surrogate α-QL: q → same, q_α → q*_α (tol 0.03)."""
    mdp, alpha, res = converged
    pi0 = jnp.full((5, 3), 1 / 3)
    exact = al.alpha_optimal(mdp, alpha, pi0)
    q_star = bm.solve(mdp).q
    for c, target in [(0, q_star), (1, exact.q_mix), (2, exact.q_mix)]:
        for q in res.select(criterion=c).metrics["q"]:
            assert np.max(np.abs(q - np.asarray(target))) < 0.03
    for qa in res.select(criterion=2).metrics["q_alpha"]:
        assert np.max(np.abs(qa - np.asarray(exact.q_alpha))) < 0.03
    # The curves measure the same thing, and they go down.
    qe = res.metrics["q_err"]
    assert np.all(qe[:, -1] < 0.03) and np.all(qe[:, -1] < qe[:, 0])


def test_learned_policies_are_alpha_optimal(converged):
    mdp, alpha, res = converged
    v_alpha = float(jnp.dot(mdp.p0, al.alpha_optimal(mdp, alpha, jnp.full((5, 3), 1 / 3)).v))
    for c in (1, 2):
        np.testing.assert_allclose(res.select(criterion=c).metrics["v_mix"][:, -1], v_alpha, atol=1e-9)


def test_seeds_differ_same_seed_identical_and_alone_equals_in_a_1000_agent_sweep():
    mdp = random_mdp(jax.random.key(1), 4, 2, 0.8, dtype=jnp.float64)
    cfg = qlearning_config(mdp, alpha=0.2, lr=0.3, num_steps=400, eval_every=100, max_episodes=5)
    alphas = np.linspace(0.0, 0.5, 10)
    big = sweep(train, cfg, grid(criterion=[0, 1, 2], alpha=np.repeat(alphas[:, None], 4, 1)), seeds=34)
    assert len(big) == 1020
    pick = dict(criterion=2, seed=17)
    rows = big.select(**pick)
    row = rows.metrics["q_alpha"][3]
    alone = sweep(train, cfg, grid(criterion=[2], alpha=np.full((1, 4), alphas[3])), seeds=[17])
    np.testing.assert_array_equal(alone.metrics["q_alpha"][0], row)
    np.testing.assert_array_equal(alone.metrics["v_mix"][0], rows.metrics["v_mix"][3])
    again = sweep(train, cfg, grid(criterion=[2], alpha=np.full((1, 4), alphas[3])), seeds=[17])
    np.testing.assert_array_equal(again.metrics["q_alpha"], alone.metrics["q_alpha"])
    qs = big.select(criterion=1).metrics["q"]
    assert len({q.tobytes() for q in qs}) == len(qs)  # every seed and α its own trajectory


@pytest.mark.slow  # batch independence stays covered by the 1,000-agent test and tests/test_reproducibility.py
def test_float32_cliff_agent_is_bitwise_the_same_alone_in_a_big_sweep_and_in_slices():
    # float32 T-Cliff with optimistic q_init: many argmax ties, so one ulp of difference in a
    # bootstrap (a batch-size dependent reduction, or scalar code for a batch of one) would show.
    mdp, layout = t_cliff_walking(dtype=np.float32)
    maps = np.stack([np.full(mdp.num_states, 0.3), layout.prior_alpha()])
    cfg = qlearning_config(mdp, lr=0.1, q_init=1.0, num_steps=2_000, eval_every=1_000, max_episodes=3)
    g = grid(axis("alpha", maps, labels=["0.3", "prior"]), criterion=[0, 1, 2])
    big = sweep(train, cfg, g, seeds=400)                       # 2,400 agents in one vmap
    sliced = sweep(train, cfg, g, seeds=400, batch_size=7)      # lax.map slices of 7, the last one padded
    for k in ("q", "q_alpha", "v_mix", "v_greedy", "episode_returns"):
        np.testing.assert_array_equal(sliced.metrics[k], big.metrics[k], err_msg=k)
    for c in (0, 1, 2):
        one = sweep(train, cfg, grid(axis("alpha", maps[1:], labels=["prior"]), criterion=[c]), seeds=[123])
        row = big.select(alpha="prior", criterion=c, seed=123)
        np.testing.assert_array_equal(one.metrics["q"], row.metrics["q"])
        np.testing.assert_array_equal(one.metrics["q_alpha"], row.metrics["q_alpha"])
        np.testing.assert_array_equal(one.metrics["v_mix"], row.metrics["v_mix"])


def test_episode_returns_are_recorded_in_order_up_to_max_episodes():
    mdp = two_state_mdp()
    cfg = qlearning_config(mdp, alpha=0.5, lr=0.5, num_steps=600, eval_every=200, max_episodes=5)
    res = sweep(train, cfg, grid(criterion=[0, 1, 2]), seeds=4)
    n_kept = np.sum(~np.isnan(res.metrics["episode_returns"]), axis=1)
    assert np.all(res.metrics["episodes"] > 5)
    np.testing.assert_array_equal(n_kept, np.minimum(res.metrics["episodes"], 5))
    # A finished episode from s0 pays at most 2 (reaching the terminal) plus 1 and 0.5 on the way.
    assert np.all(res.metrics["episode_returns"][:, :5] > 0.0)


class TestBadInput:
    mdp = two_state_mdp()

    def test_alpha_map(self):
        with pytest.raises(ValueError, match=r"'alpha' must be a scalar or a state map of shape \(3,\)"):
            qlearning_config(self.mdp, alpha=np.full(4, 0.1))
        with pytest.raises(ValueError, match="'alpha' must lie in"):
            qlearning_config(self.mdp, alpha=[0.1, 1.2, 0.0])

    def test_step_sizes_must_be_positive(self):
        with pytest.raises(ValueError, match=r"'lr' must lie in \(0.0, inf\)"):
            qlearning_config(self.mdp, lr=0.0)
        with pytest.raises(ValueError, match="'lr_power'"):
            qlearning_config(self.mdp, lr_power=-0.5)

    def test_eval_every_larger_than_the_run(self):
        with pytest.raises(ValueError, match="'eval_every'.*must not exceed 'num_steps'"):
            qlearning_config(self.mdp, num_steps=100, eval_every=1000)
        with pytest.raises(ValueError, match="must divide"):
            qlearning_config(self.mdp, num_steps=100, eval_every=30)

    def test_criterion_and_pi0(self):
        with pytest.raises(ValueError, match="'criterion'"):
            qlearning_config(self.mdp, criterion="double")
        with pytest.raises(ValueError, match="'pi0'"):
            qlearning_config(self.mdp, pi0=np.full((3, 2), 0.7))

    def test_sweep_refuses_a_bad_map_before_compiling(self):
        cfg = qlearning_config(self.mdp, num_steps=10, eval_every=10)
        with pytest.raises(ValueError, match="'alpha' must lie in"):
            sweep(train, cfg, grid(alpha=np.array([[0.1, 0.1, 0.1], [0.1, -0.2, 0.1]])))
        with pytest.raises(ValueError, match="'criterion'"):
            sweep(train, cfg, grid(criterion=[0, 3]))


@pytest.mark.parametrize("argv, word", [(["--seeds", "1"], "--seeds"), (["--steps", "100", "--eval-every", "30"], "--eval-every"),
                                        (["--lr", "0"], "--lr"), (["--name", "a/b"], "--name"),
                                        (["--layout", "nope"], "--layout")])
def test_learning_study_refuses_bad_input_and_writes_nothing(tmp_path, capsys, argv, word):
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import cliff_learning
    with pytest.raises(SystemExit) as e:
        cliff_learning.main(argv + ["--out", str(tmp_path)])
    assert e.value.code == 2 and word in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_learners_reach_the_exact_alpha_optimum_on_t_cliff_walking():
    """Decaying step sizes η = 1/(1+n)^0.51, 3M steps: Expected and Surrogate α-QL play the 0.3-optimal mixture
    (|v^{π^α(π̂,π0)}(s0) - v*_α(s0)| < 0.01), Q-learning's greedy policy is optimal."""
    from ecjax.envs.cliff import t_cliff_walking
    mdp, layout = t_cliff_walking()
    cfg = qlearning_config(mdp, alpha=0.3, lr=1.0, lr_power=0.51, q_init=1.0, num_steps=3_000_000, eval_every=1_000_000)
    res = sweep(train, cfg, grid(criterion=[0, 1, 2]), seeds=3)
    v_alpha = float(al.alpha_optimal(mdp, 0.3, cfg.pi0).v[layout.start])
    v_star = float(bm.solve(mdp).v[layout.start])
    for c in (1, 2):
        np.testing.assert_allclose(res.select(criterion=c).metrics["v_mix"][:, -1], v_alpha, atol=0.01)
    np.testing.assert_allclose(res.select(criterion=0).metrics["v_greedy"][:, -1], v_star, atol=1e-6)


def test_a_float32_learner_on_a_float64_mdp_is_evaluated_in_float64():
    """learner_dtype='float32': the float32 learner's trajectory, bit for bit, its policies evaluated in float64."""
    mdp32, _ = t_cliff_walking(dtype=np.float32)
    mdp64, lay = t_cliff_walking(dtype=np.float64)
    base = dict(lr=0.1, num_steps=1_000, eval_every=500, max_episodes=1)
    f32 = sweep(train, qlearning_config(mdp32, **base), grid(criterion=[0, 2]), seeds=2)
    f64 = sweep(train, qlearning_config(mdp64, learner_dtype="float32", **base), grid(criterion=[0, 2]), seeds=2)
    np.testing.assert_array_equal(f64.metrics["q"], f32.metrics["q"])
    np.testing.assert_array_equal(f64.metrics["q_alpha"], f32.metrics["q_alpha"])
    assert f64.metrics["q"].dtype == np.float32 and f64.metrics["v_greedy"].dtype == np.float64
    pi0 = jnp.full((mdp64.num_states, 4), 0.25)
    for i, c in enumerate(f64.axes["criterion"]):
        q = f64.metrics["q_alpha" if crit.criterion_index(c) == crit.SURROGATE else "q"][i]
        pi = bm.greedy_policy(jnp.asarray(q, jnp.float64))
        want = al.mixture_value(mdp64, pi, jnp.full(mdp64.num_states, 0.3), pi0)[lay.start]
        assert f64.metrics["v_mix"][i, -1] == pytest.approx(float(want), abs=1e-13)
    assert 0 < np.max(np.abs(f64.metrics["v_mix"] - f32.metrics["v_mix"])) < 1e-4   # float32's own evaluation


def test_learner_dtype_refused_without_64_bit_floats():
    mdp, _ = t_cliff_walking(dtype=np.float32)
    with pytest.raises(ValueError, match="'learner_dtype' must be one of"):
        qlearning_config(mdp, learner_dtype="float16")
    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(ValueError, match="argument 'learner_dtype' is 'float64', but JAX runs without 64-bit"):
            qlearning_config(mdp, learner_dtype="float64")
    finally:
        jax.config.update("jax_enable_x64", True)

"""α-DDQN: targets by hand, what the buffer stores, α = 0, the exact α-optimum on a deep T-Cliff, bad input."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from ecjax import criterion as crit
from ecjax.deep import ddqn, replay
from ecjax.deep.networks import MinAtarQNetwork, patches3x3
from ecjax.dp import alpha as al
from ecjax.dp import operators as bm
from ecjax.envs.cliff import t_cliff_walking
from ecjax.envs.finite_env import FiniteMDPEnv
from ecjax.sweeps import grid, sweep

from helpers import small_ddqn


small = small_ddqn


def fixed_batch(cfg, key, n=16):
    k = jax.random.split(key, 4)
    obs_dim = cfg.env.observation_space(cfg.env_params).shape
    return {
        "obs": jax.random.normal(k[0], (n, *obs_dim)),
        "next_obs": jax.random.normal(k[1], (n, *obs_dim)),
        "action": jax.random.randint(k[2], (n,), 0, cfg.num_actions),
        "reward": jax.random.normal(k[3], (n,)),
        "terminated": jnp.arange(n) % 5 == 0,
        "eps": jnp.linspace(0.0, 1.0, n),
    }


# Jitted (the network is static): one program each instead of some dozens of small ones compiled op by op.
td_targets = jax.jit(ddqn.td_targets, static_argnums=1)
init = jax.jit(ddqn.init, static_argnums=1)
act = jax.jit(ddqn.act, static_argnums=1)


def test_each_target_equals_a_hand_computation_on_a_fixed_batch():
    pi0 = np.array([0.8, 0.2])  # a non-uniform π0, so "mean over actions" would be wrong
    cfg = small(alpha=0.3, pi0=pi0, gamma=0.9)
    net = ddqn.network(cfg)
    params = net.init(jax.random.key(0), jnp.zeros((1, 4)))
    target = net.init(jax.random.key(1), jnp.zeros((1, 4)))
    batch = fixed_batch(cfg, jax.random.key(2))
    qo = np.asarray(net.apply(params, batch["next_obs"]), np.float64)
    qt = np.asarray(net.apply(target, batch["next_obs"]), np.float64)
    r, term = np.asarray(batch["reward"]), np.asarray(batch["terminated"], np.float64)
    double_q = qt[np.arange(16), qo.argmax(-1)]           # q(s', argmax_a q(s', a; θ); θ⁻)
    v_pi0 = qt @ pi0                                       # Σ_a π0(a) q(s', a; θ⁻)
    assert not np.allclose(double_q, qt.max(-1))           # double Q is not max over the target net here
    hand = {
        crit.STANDARD: r + 0.9 * (1 - term) * double_q,
        crit.EXPECTED: r + 0.9 * (1 - term) * (0.7 * double_q + 0.3 * v_pi0),
        crit.SURROGATE: r + 0.9 * (1 - term) * double_q,
    }
    for c, want in hand.items():
        got = td_targets(cfg.replace(criterion=jnp.asarray(c)), net, params, target, batch)
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-6)
    # target_alpha="current": the ε stored with each transition replaces α
    eps = np.asarray(batch["eps"])
    got = td_targets(cfg.replace(criterion=jnp.asarray(1), target_alpha="current"), net, params, target, batch)
    np.testing.assert_allclose(np.asarray(got), r + 0.9 * (1 - term) * ((1 - eps) * double_q + eps * v_pi0),
                               rtol=1e-5, atol=1e-6)
    # the loss: mean Huber of q(s, a; θ) - y, no gradient through y
    y = hand[crit.STANDARD]
    q_sa = np.asarray(net.apply(params, batch["obs"]))[np.arange(16), np.asarray(batch["action"])]
    loss, q_mean = ddqn.loss_fn(cfg, net, params, target, batch)
    np.testing.assert_allclose(float(loss), np.mean(optax.huber_loss(q_sa - y, delta=1.0)), rtol=1e-5)
    np.testing.assert_allclose(float(q_mean), q_sa.mean(), rtol=1e-5)
    g_target = jax.grad(lambda t: ddqn.loss_fn(cfg, net, params, t, batch)[0])(target)
    assert all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree.leaves(g_target))


def test_surrogate_buffer_holds_a_chosen_while_the_env_executed_a_env():
    mdp, _ = t_cliff_walking(dtype=np.float32)
    P = np.asarray(mdp.P)
    for c in (crit.STANDARD, crit.SURROGATE):
        cfg = ddqn.ddqn_config("T-Cliff-Walking", alpha=1.0, criterion=c, num_envs=64, learning_starts=64 * 4,
                               eval_every=64 * 4, num_steps=64 * 4, buffer_size=1_000)
        net = ddqn.network(cfg)
        ts = init(cfg, net, jax.random.key(0))
        for i in range(4):
            ts, _ = act(cfg, net, ts, jax.random.key(10 + i), 0)
        d = jax.tree.map(np.asarray, ts.buffer.data)
        n = int(ts.buffer.size)
        s, s2, a = d["obs"][:n].argmax(-1), d["next_obs"][:n].argmax(-1), d["action"][:n]
        greedy = np.asarray(net.apply(ts.params, jnp.eye(mdp.num_states))).argmax(-1)[s]
        consistent = P[s, a, s2] > 0  # deterministic MDP: does the stored action explain s'?
        if c == crit.SURROGATE:
            np.testing.assert_array_equal(a, greedy)       # a_chosen = argmax q, although π0 played every step
            assert (~consistent).mean() > 0.3              # ... so the env's a_env often differed from it
        else:
            assert consistent.all()                        # a_env, the action that produced s'
            assert (a != greedy).mean() > 0.3


def test_with_alpha_zero_the_three_learners_are_the_same_algorithm():
    f = jax.jit(ddqn.train_state)
    outs = []
    for c in ("standard", "expected", "surrogate"):
        cfg = small(alpha=0.0, criterion=c, eps_anneal_steps=0)
        ts, curves = f(cfg, jax.random.key(3))
        outs.append((jax.tree.leaves(ts.params), curves))
    for params, curves in outs[1:]:
        for a, b in zip(params, outs[0][0]):
            np.testing.assert_array_equal(a, b)
        for k in curves:
            np.testing.assert_array_equal(curves[k], outs[0][1][k])
    # and with exploration they are not
    ts_e, _ = f(small(alpha=0.5, criterion="expected"), jax.random.key(3))
    ts_d, _ = f(small(alpha=0.5, criterion="standard"), jax.random.key(3))
    assert not np.array_equal(jax.tree.leaves(ts_e.params)[0], jax.tree.leaves(ts_d.params)[0])


def test_deep_cliff_expected_learns_the_exact_alpha_optimal_policy_and_ddqn_the_optimal_one():
    # T-Cliff-Walking with one-hot states, γ = 0.9, α = 0.3, and exploring starts (p0 uniform over
    # the live states; the optimal policies do not depend on p0): Expected α-DDQN's greedy action must
    # be π*_α's (from the DP engine) wherever π*_α's action is clear (gap > 0.05), and DDQN's must be π*'s.
    gamma, alpha = 0.9, 0.3
    mdp, _ = t_cliff_walking(gamma=gamma, dtype=np.float32)
    S, A = mdp.num_states, mdp.num_actions
    live = ~np.asarray(mdp.terminal)
    q_mix = np.asarray(al.alpha_optimal(mdp, jnp.full(S, alpha), jnp.full((S, A), 1 / A)).q_mix)
    q_star = np.asarray(bm.solve(mdp).q)

    def clear(q):
        s = np.sort(q, -1)
        return live & (s[:, -1] - s[:, -2] > 0.05)

    differ = clear(q_mix) & clear(q_star) & (q_mix.argmax(-1) != q_star.argmax(-1))
    assert clear(q_mix).sum() >= 10 and differ.sum() >= 2   # the two criteria really disagree somewhere
    p0 = jnp.where(mdp.terminal, 0.0, 1.0)
    env = FiniteMDPEnv(mdp.replace(p0=p0 / p0.sum()), max_steps_in_episode=50)
    cfg = ddqn.ddqn_config(env, alpha=alpha, gamma=gamma, num_steps=20_000, eval_every=20_000, learning_starts=500,
                           lr=1e-3, target_period=250, train_every=1, eval_steps=10, eval_envs=1,
                           buffer_size=10_000, loss="mse")
    run = lambda c, k: ddqn.q_values(c, ddqn.train_state(c, k)[0].params, jnp.eye(S))
    res = sweep(run, cfg, grid(criterion=[1, 0]), seeds=2)
    for c, ref in ((1, q_mix), (0, q_star)):
        for q in res.select(criterion=c).metrics["value"]:
            np.testing.assert_array_equal(q.argmax(-1)[clear(ref)], ref.argmax(-1)[clear(ref)])
            np.testing.assert_array_equal(q.argmax(-1)[differ], ref.argmax(-1)[differ])


def test_truncation_and_termination_are_counted_apart():
    mdp, _ = t_cliff_walking(dtype=np.float32)
    env = FiniteMDPEnv(mdp, max_steps_in_episode=5)  # the goal is 12+ steps away: no episode reaches it
    cfg = ddqn.ddqn_config(env, alpha=0.5, num_steps=400, eval_every=200, learning_starts=100, buffer_size=500,
                           eval_steps=20, eval_envs=2)
    out = jax.jit(ddqn.train)(cfg, jax.random.key(0))
    term, trunc = np.asarray(out["episodes_terminated"]), np.asarray(out["episodes_truncated"])
    assert term.sum() > 0 and trunc.sum() > 0
    # every episode lasts at most 5 steps: 200 steps per block end at least 40 episodes
    assert ((term + trunc) >= 40).all()


def test_replay_ring_buffer_overwrites_the_oldest_and_samples_only_filled_slots():
    buf = replay.init({"x": jnp.zeros(()), "a": jnp.zeros((), jnp.int32)}, capacity=5)
    buf = replay.add(buf, {"x": jnp.arange(3.0), "a": jnp.arange(3)})
    assert int(buf.size) == 3 and int(buf.ptr) == 3
    s = replay.sample(buf, jax.random.key(0), 200)
    assert set(np.asarray(s["x"]).tolist()) == {0.0, 1.0, 2.0}
    buf = replay.add(buf, {"x": jnp.arange(3.0, 7.0), "a": jnp.arange(3, 7)})
    assert int(buf.size) == 5 and int(buf.ptr) == 2
    np.testing.assert_array_equal(buf.data["x"], [5.0, 6.0, 2.0, 3.0, 4.0])
    s = replay.sample(buf, jax.random.key(1), 500)
    np.testing.assert_array_equal(s["x"], s["a"].astype(np.float32))  # rows stay together
    assert set(np.asarray(s["x"]).tolist()) == {2.0, 3.0, 4.0, 5.0, 6.0}


def test_epsilon_anneals_linearly_to_alpha():
    cfg = small(alpha=0.1, eps_start=1.0, eps_anneal_steps=1_000)
    eps = [float(ddqn.epsilon(cfg, t)) for t in (0, 500, 1_000, 5_000)]
    np.testing.assert_allclose(eps, [1.0, 0.55, 0.1, 0.1], rtol=1e-6)
    assert float(ddqn.epsilon(small(alpha=0.1), 0)) == pytest.approx(0.1)


def test_patch_network_is_minatars_convolution():
    obs = jax.random.bernoulli(jax.random.key(0), 0.3, (2, 10, 10, 4)).astype(jnp.float32)
    net = MinAtarQNetwork(3)
    params = net.init(jax.random.key(1), obs)
    k = params["params"]["conv3x3"]
    conv = nn.Conv(16, (3, 3), padding="VALID")
    ref = conv.apply({"params": {"kernel": k["kernel"].reshape(3, 3, 4, 16), "bias": k["bias"]}}, obs)
    got = patches3x3(obs) @ k["kernel"] + k["bias"]
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-5, atol=1e-5)
    assert net.apply(params, obs).shape == (2, 3)
    # an MLP on the same frames flattens the whole frame, whatever the batch axes
    cfg = small("Breakout-MinAtar", network="mlp", hidden=(8,))
    mlp = ddqn.network(cfg)
    p = mlp.init(jax.random.key(2), obs)
    assert mlp.apply(p, obs).shape == (2, 3)
    assert mlp.apply(p, obs[None]).shape == (1, 2, 3)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(env="Pong-MinAtar"), "argument 'env'"),
        (dict(alpha=1.5), "argument 'alpha'"),
        (dict(alpha=-0.1), "argument 'alpha'"),
        (dict(pi0=[0.5, 0.5, 0.0]), "argument 'pi0'.*2 actions"),
        (dict(pi0=[0.7, 0.7]), "argument 'pi0'"),
        (dict(pi0=[1.2, -0.2]), "argument 'pi0'"),
        (dict(target_period=0), "argument 'target_period'"),
        (dict(batch_size=64, learning_starts=32), "argument 'batch_size'"),
        (dict(batch_size=64, learning_starts=1_000, buffer_size=50), "argument 'batch_size'"),
        (dict(criterion="greedy"), "argument 'criterion'"),
        (dict(eval_every=999), "argument 'eval_every'"),
        (dict(target_alpha="annealed"), "argument 'target_alpha'"),
        (dict(surrogate_stores="chosen"), "argument 'surrogate_stores'"),
        (dict(lr=0.0), "argument 'lr'"),
        (dict(gamma=1.0), "argument 'gamma'"),
    ],
)
def test_bad_input_is_refused_before_compiling(kw, match):
    kw = {"env": "CartPole-v1", **kw}
    with pytest.raises(ValueError, match=match):
        ddqn.ddqn_config(**{"num_steps": 2_000, "eval_every": 1_000, **kw})


def test_a_bad_grid_value_is_refused_by_the_sweep_before_compiling():
    cfg = small()
    with pytest.raises(ValueError, match="argument 'alpha'"):
        sweep(ddqn.train, cfg, grid(alpha=[0.1, 1.5]), seeds=1)
    with pytest.raises(ValueError, match="argument 'target_period'"):
        sweep(ddqn.train, cfg, grid(target_period=[100, 0]), seeds=1)

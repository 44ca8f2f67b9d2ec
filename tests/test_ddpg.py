"""σ-DDPG: targets by hand, what the buffer stores, σ = 0, convergence on tiny tasks, time limits, bad input;
the update schedule, the L2 convention, the update order and the OU draws' conditionals (the reference's settings)."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import flax.linen as nn
import pytest

from ecjax import criterion as crit, prng
from ecjax.deep import ddpg, fused_norm, replay
from ecjax.envs import control
from ecjax.sweeps import grid, sweep


def bandit_cfg(**kw):
    base = dict(num_steps=1_000, eval_every=500, learning_starts=100, buffer_size=1_000, eval_steps=2, eval_envs=2,
                max_episode_steps=1, critic_l2=0.0, actor_lr=1e-3)
    return ddpg.ddpg_config("quadratic_bandit", **{**base, **kw})


# Jitted: one program each instead of some hundred small ones compiled op by op (a tenth of the file's time).
init = jax.jit(ddpg.init)
act = jax.jit(ddpg.act, static_argnames="warmup")


@jax.jit
def filled_state(cfg, key):
    ts = ddpg.init(cfg, key)
    k = jax.random.split(key, 5)
    n, O, d = 32, cfg.obs_size, cfg.action_size
    data = {"obs": jax.random.normal(k[0], (n, O)), "action": jax.random.uniform(k[1], (n, d), minval=-1, maxval=1),
            "reward": jax.random.normal(k[2], (n,)), "next_obs": jax.random.normal(k[3], (n, O)),
            "terminated": jnp.arange(n) % 4 == 0, "noise": 0.3 * jax.random.normal(k[4], (n, d))}
    if cfg.noise == "ou":  # the previous noise N_{t-1}, stored under OU only
        data["prev_noise"] = 0.3 * jax.random.normal(jax.random.fold_in(k[4], 1), (n, d))
    obs_stats = ddpg.stats_update(ts.obs_stats, data["obs"])
    # targets different from the online nets, so a wrong network choice would show
    actor_net, critic_net = ddpg.networks(cfg)
    return ts.replace(obs_stats=obs_stats, buffer=replay.add(ts.buffer, data),
                      actor_target=actor_net.init(jax.random.key(7), jnp.zeros((1, O))),
                      critic_target=critic_net.init(jax.random.key(8), jnp.zeros((1, O)), jnp.zeros((1, d)))), data


@pytest.mark.parametrize("noise", ["gaussian", "ou"])
def test_critic_targets_equal_a_hand_computed_average_for_fixed_noise_draws(noise):
    cfg = bandit_cfg(sigma=0.3, gamma=0.9, noise=noise, ou_theta=0.5, ou_dt=0.1)
    ts, data = filled_state(cfg, jax.random.key(0))
    actor_net, critic_net = ddpg.networks(cfg)
    q_apply = jax.jit(critic_net.apply)
    key = jax.random.key(3)
    s2 = ddpg.normalize(ts.obs_stats, data["next_obs"])
    mu2 = actor_net.apply(ts.actor_target, s2)
    # the same D1 draws the learner makes from this key, built by hand
    eps = jax.random.normal(key, (cfg.d1, 32, cfg.action_size))
    if noise == "gaussian":
        n = 0.3 * eps
    else:  # OU, given the stored N_i: n_j = N_i - θ N_i dt + σ √dt ε_j
        n = data["noise"] - 0.5 * data["noise"] * 0.1 + 0.3 * np.sqrt(0.1) * eps
    q_draws = np.stack([np.asarray(q_apply(ts.critic_target, s2, jnp.clip(mu2 + n[j], -1, 1)))
                        for j in range(cfg.d1)])
    r, term = np.asarray(data["reward"]), np.asarray(data["terminated"], np.float64)
    expected = r + 0.9 * (1 - term) * q_draws.mean(0)
    plain = r + 0.9 * (1 - term) * np.asarray(q_apply(ts.critic_target, s2, mu2))
    batch = {k: v for k, v in data.items()}
    for c, want in ((crit.EXPECTED, expected), (crit.STANDARD, plain), (crit.SURROGATE, plain)):
        got = jax.jit(ddpg.critic_targets)(cfg.replace(criterion=jnp.asarray(c)), ts, batch, key)
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-6)
    assert np.abs(expected - plain).max() > 1e-4


def test_expected_actor_gradient_is_the_average_over_perturbed_actions():
    cfg = bandit_cfg(sigma=0.4, criterion="expected")
    ts, data = filled_state(cfg, jax.random.key(1))
    actor_net, critic_net = ddpg.networks(cfg)
    key = jax.random.key(5)
    s = ddpg.normalize(ts.obs_stats, data["obs"])
    n = 0.4 * jax.random.normal(key, (cfg.d2, 32, cfg.action_size))

    def by_hand(actor):
        mu = actor_net.apply(actor, s)
        return jnp.mean(jnp.stack([critic_net.apply(ts.critic, s, jnp.clip(mu + n[j], -1, 1)) for j in range(cfg.d2)]))

    got = jax.grad(lambda a: ddpg.actor_objective(cfg, a, ts.critic, ts.obs_stats, data, key))(ts.actor)
    want = jax.grad(by_hand)(ts.actor)
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-4, atol=1e-7)
    # DDPG's objective: Q at μ(s) itself
    plain = jax.grad(lambda a: ddpg.actor_objective(cfg.replace(criterion=jnp.asarray(0)), a, ts.critic, ts.obs_stats,
                                                    data, key))(ts.actor)
    want = jax.grad(lambda a: jnp.mean(critic_net.apply(ts.critic, s, actor_net.apply(a, s))))(ts.actor)
    for g, w in zip(jax.tree.leaves(plain), jax.tree.leaves(want)):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-4, atol=1e-7)


def test_surrogate_buffer_holds_mu_while_the_env_received_mu_plus_noise():
    # The quadratic bandit's reward reveals the executed action: r = -Σ(a_env - target)².
    for c in ("standard", "surrogate"):
        cfg = bandit_cfg(sigma=0.3, criterion=c, num_envs=16, num_steps=1_600, eval_every=800, learning_starts=160)
        ts = init(cfg, jax.random.key(0))
        for i in range(3):
            ts, _ = act(cfg, ts, jax.random.key(10 + i))
        d = jax.tree.map(np.asarray, ts.buffer.data)
        n = int(ts.buffer.size)
        a, noise, r = d["action"][:n], d["noise"][:n], d["reward"][:n]
        target = np.asarray(cfg.env.target)
        r_if = lambda act: -((act - target) ** 2).sum(-1)
        if c == "surrogate":
            mu = np.asarray(ddpg.policy(cfg, ts, jnp.ones((1, 1))))[0]  # the actor did not change: no update yet
            np.testing.assert_allclose(a, np.broadcast_to(mu, a.shape), atol=1e-6)
            np.testing.assert_allclose(r, r_if(np.clip(a + noise, -1, 1)), rtol=1e-5, atol=1e-6)
            assert np.abs(r - r_if(a)).max() > 1e-3
        else:
            np.testing.assert_allclose(r, r_if(a), rtol=1e-5, atol=1e-6)  # a_env, the action that paid r
    # random_warmup: before learning starts the chosen actions are uniform on the box, not μ(s)
    cfg = bandit_cfg(sigma=0.3, criterion="surrogate", num_envs=16, num_steps=1_600, eval_every=800,
                     learning_starts=160, random_warmup=True)
    ts = init(cfg, jax.random.key(0))
    ts, _ = act(cfg, ts, jax.random.key(1), warmup=True)
    a = np.asarray(ts.buffer.data["action"][: int(ts.buffer.size)])
    assert a.std(0).min() > 0.3 and np.abs(a).max() <= 1.0


class _ConcatCritic(nn.Module):
    """The critic as DDPG writes it: the action concatenated to the first hidden layer's output, flax's
    Dense and LayerNorm (the reference that ddpg.Critic's split join layer must equal)."""

    hidden: tuple
    layer_norm: bool

    @nn.compact
    def __call__(self, obs, action):
        join = lambda x: jnp.concatenate([jnp.broadcast_to(x, action.shape[:-1] + x.shape[-1:]), action], -1)
        x = obs
        for i, h in enumerate(self.hidden):
            x = nn.Dense(h, name=f"Dense_{i}")(join(x) if i == 1 else x)
            x = nn.relu(nn.LayerNorm(name=f"LayerNorm_{i}")(x) if self.layer_norm else x)
        out = ddpg._shift(nn.initializers.uniform(6e-3))
        return nn.Dense(1, kernel_init=out, bias_init=out, name="out")(join(x) if len(self.hidden) == 1 else x)[..., 0]


@pytest.mark.parametrize("hidden,d", [((64, 64), 3), ((64, 64), 1), ((16,), 3), ((16, 8, 4), 3)])
@pytest.mark.parametrize("layer_norm", [True, False])
def test_the_critic_is_dense_and_layer_norm_of_the_concatenated_action(hidden, d, layer_norm):
    # The same parameters (tree and initial values), and the same Q and gradients to float32 rounding, for
    # one action per state [B, d] and for D draws per state [D, B, d] (the closed-form norm statistics; with
    # two hidden layers the one-pass draws_q, its action gradient and its parameters' by autodiff).
    net, ref = ddpg.Critic(hidden, layer_norm), _ConcatCritic(hidden, layer_norm)
    k = jax.random.split(jax.random.key(0), 4)
    p = net.init(k[0], jnp.zeros((1, 5)), jnp.zeros((1, d)))
    p_ref = ref.init(k[0], jnp.zeros((1, 5)), jnp.zeros((1, d)))
    assert jax.tree.structure(p) == jax.tree.structure(p_ref)
    for a, b in zip(jax.tree.leaves(p), jax.tree.leaves(p_ref)):
        np.testing.assert_array_equal(a, b)
    leaves, tdef = jax.tree.flatten(p)  # away from the initial scale ones and near-zero output layer
    # float32 throughout, as the learners run (the suite enables x64): the norm's CPU kernels take float32 only
    p = jax.tree.unflatten(tdef, [x + 0.5 * jax.random.normal(kk, x.shape, x.dtype) for x, kk in
                                  zip(leaves, jax.random.split(k[1], len(leaves)))])
    obs = 3.0 * jax.random.normal(k[2], (64, 5), jnp.float32)
    two_axes = ((2, 5, 64, d),) if hidden == (64, 64) else ()  # draws_q flattens leading draw axes
    # Q, d/dparams (the critic loss) and d/daction (the actor's gradient), compiled as the learners run them, in
    # one program per network and shape
    q_and_grads = lambda m: jax.jit(lambda p, a: (m.apply(p, obs, a),
                                                  jax.grad(lambda p, a: m.apply(p, obs, a).sum(), (0, 1))(p, a)))
    for shape in ((64, d), (10, 64, d)) + two_axes:
        act = jax.random.uniform(k[3], shape, jnp.float32, minval=-1.0, maxval=1.0)
        (q, g), (q_ref, g_ref) = q_and_grads(net)(p, act), q_and_grads(ref)(p, act)
        assert q.shape == shape[:-1]
        np.testing.assert_allclose(q, q_ref, rtol=2e-5, atol=2e-5 * float(jnp.abs(q_ref).max()))
        for x, y in zip(jax.tree.leaves(g), jax.tree.leaves(g_ref)):
            np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-4 * float(jnp.abs(y).max()))


@pytest.mark.parametrize("layer_norm", [True, False])
def test_noise_draws_repeat_only_the_action_wide_part_of_the_critic(layer_norm):
    # Expected's D draws per state share the obs layers and the obs part of the join layer: ten draws must
    # cost far less than ten critics (they cost 9-10x when the concatenated action went through the 64-wide
    # layer once per draw).
    net = ddpg.Critic((64, 64), layer_norm)
    p = net.init(jax.random.key(0), jnp.zeros((1, 17)), jnp.zeros((1, 1)))
    flops = lambda D: jax.jit(net.apply).lower(p, jnp.zeros((64, 17)), jnp.zeros((D, 64, 1))).compile(
    ).cost_analysis()["flops"]
    assert flops(10) < 4 * flops(1), (flops(10), flops(1))


def test_the_actor_gradient_through_noise_draws_takes_no_backward_pass_over_them():
    # Expected's D2 draws under layer norm: ∂Q/∂a from the same pass as Q (ddpg.draws_q).  Through autodiff of
    # the layers 10 draws' action gradient cost 7.8x one action's (flops), in one pass 4.5x.  (Without the norm
    # both cost 10x.)
    net = ddpg.Critic((64, 64), True)
    p = net.init(jax.random.key(0), jnp.zeros((1, 17)), jnp.zeros((1, 1)))
    grad = jax.jit(jax.grad(lambda a: net.apply(p, jnp.zeros((64, 17)), a).sum()))
    flops = lambda shape: grad.lower(jnp.zeros(shape)).compile().cost_analysis()["flops"]
    assert flops((10, 64, 1)) < 6 * flops((64, 1)), (flops((10, 64, 1)), flops((64, 1)))


@pytest.mark.parametrize("layer_norm,noise", [(True, "gaussian"), (False, "gaussian"), (True, "ou")])
def test_the_draws_noise_is_generated_once_not_once_per_critic_unit(layer_norm, noise):
    # XLA:CPU fused the noise's generator (the unrolled Threefry) into the draws' [B, D, 64] activations of a
    # one-wide action, computing every number 64 times (Expected's update 2.8x plain DDPG's at 10 agents on
    # InvertedPendulum, 2.25x with the actions made once).
    cfg = ddpg.ddpg_config("quadratic_bandit", env_kwargs={"target": (0.3,)}, criterion="expected",
                           layer_norm=layer_norm, noise=noise)
    ts, _ = filled_state(cfg, jax.random.key(0))
    ts = jax.tree.map(lambda x: x.astype(jnp.float32) if x.dtype == jnp.float64 else x, ts)  # the buffer's dtype
    # the learner's key: prng.fast, whose Threefry is elementwise ops that XLA may fuse anywhere; σ swept, as a
    # sweep over σ traces it
    step = jax.vmap(lambda ts, k, s: ddpg.update(cfg.replace(sigma=s), ts, prng.fast(k)), in_axes=(None, None, 0))
    hlo = jax.jit(step).lower(ts, jax.random.key(1), jnp.array([0.1, 0.3], jnp.float32)).compile().as_text()
    bodies = {m.group(1): m.group(0) for m in re.finditer(r"^(%[\w.-]+) [^\n]*\{$.*?^\}$", hlo, re.S | re.M)}
    wide = [m.group(2) for m in re.finditer(r"= f(?:32|64)\[([\d,]+)\][^\n]* fusion\([^\n]*calls=(%[\w.-]+)", hlo)
            if np.prod([int(x) for x in m.group(1).split(",")]) >= cfg.d2 * cfg.batch_size * cfg.hidden[-1]]
    if layer_norm:  # in float32 on the CPU the norm's draws are one FFI kernel, into which nothing is fused
        assert fused_norm.TARGETS["draws"] in hlo
    else:
        assert wide  # the draws' activations are fused kernels
    assert not [c for c in wide if "shift-left(" in bodies[c]], "a Threefry inside a kernel over the draws' units"
    # ... from the key alone: made once as the perturbed actions, the generator ran in one loop with the actor's
    # output broadcast over the draws, 6x slower per number than alone (Expected's update alone 2.07x plain
    # DDPG's at 100 agents on InvertedPendulum, 1.86x with the noise made once).
    fused = [bodies[name] for name in re.findall(r" fusion\([^\n]*calls=(%[\w.-]+)", hlo)]
    generators = [c for c in fused if "shift-left(" in c]
    assert generators
    fed = [c for c in generators if re.search(r"= f(?:32|64)\[\d[\d,]*\][^\n]* parameter\(", c)]
    assert not fed, "a float array (an action, σ, the OU noise) read by the noise's generator"


def test_with_sigma_zero_the_three_learners_are_the_same_algorithm():
    f = jax.jit(ddpg.train_state)
    outs = [f(bandit_cfg(sigma=0.0, criterion=c), jax.random.key(2)) for c in ("standard", "expected", "surrogate")]
    for ts, curves in outs[1:]:
        for a, b in zip(jax.tree.leaves(ts.actor), jax.tree.leaves(outs[0][0].actor)):
            np.testing.assert_array_equal(a, b)
        for k in curves:
            np.testing.assert_array_equal(curves[k], outs[0][1][k])
    ts_e, _ = f(bandit_cfg(sigma=0.3, criterion="expected"), jax.random.key(2))
    ts_s, _ = f(bandit_cfg(sigma=0.3, criterion="surrogate"), jax.random.key(2))
    assert not np.array_equal(jax.tree.leaves(ts_e.actor)[0], jax.tree.leaves(ts_s.actor)[0])


def test_all_three_reach_the_optimum_of_the_quadratic_bandit():
    # r(a) = -Σ (a - target)²: under any noise σ the best mean is the target, for every criterion.
    # The actor starts at μ ≈ 0, 0.58 away.  Surrogate's critic sees chosen actions only, so it starts from
    # uniform ones (random_warmup, as act() says it needs): without them it ended 0.07-0.24 away over 8 seeds.
    # Even so its action gradient is pinned down only by μ's own drift, and plain DDPG's by the noise around μ:
    # over 8 seeds, 4,000 steps, they ended 0.002-0.14 and 0.004-0.11 away, Expected 0.007-0.021 (a 0.1
    # bound on every seed failed one run in eight).
    cfg = bandit_cfg(sigma=0.2, num_steps=4_000, eval_every=1_000, learning_starts=200, buffer_size=4_000,
                     random_warmup=True)
    run = lambda c, k: ddpg.policy(c, ddpg.train_state(c, k)[0], jnp.ones((1, 1)))[0]
    res = sweep(run, cfg, grid(criterion=[0, 1, 2]), seeds=2)
    target = np.asarray(cfg.env.target)
    dist = np.linalg.norm(np.asarray(res.metrics["value"]) - target, axis=-1)
    crits = np.asarray(res.axes["criterion"])
    assert dist.shape == (6,) and sorted(crits.tolist()) == [0, 0, 1, 1, 2, 2]
    assert np.all(dist < 0.2), dict(zip(crits.tolist(), dist))
    assert np.all(dist[crits == 1] < 0.05), dict(zip(crits.tolist(), dist))


def test_time_limits_truncate_and_terminations_are_counted_apart():
    # The linear-quadratic task never terminates: every episode ends at the time limit.
    cfg = ddpg.ddpg_config("linear_quadratic", num_steps=200, eval_every=100, learning_starts=50, buffer_size=200, batch_size=32,
                           max_episode_steps=10, eval_steps=20, eval_envs=2)
    out = jax.jit(ddpg.train)(cfg, jax.random.key(0))
    np.testing.assert_array_equal(out["episodes_terminated"], [0, 0])
    np.testing.assert_array_equal(out["episodes_truncated"], [10, 10])
    np.testing.assert_array_equal(out["test_episodes"][:, 0], [2, 2])  # one episode in each eval env
    # the bandit terminates after every step
    out = jax.jit(ddpg.train)(bandit_cfg(), jax.random.key(0))
    np.testing.assert_array_equal(out["episodes_terminated"], [500, 500])
    np.testing.assert_array_equal(out["episodes_truncated"], [0, 0])


@pytest.mark.parametrize("train_every", [1, 40])  # the pool refreshed between units, and inside one (> reset_every)
def test_train_refreshes_the_reset_pool_before_an_episode_restarts_from_it(train_every, monkeypatch):
    # train_state leaves the initial pool undrawn (init(pool=False): a Brax reset fewer to compile), its first acting
    # step refreshing it: a pool of NaNs must change no bit, with many episodes restarted from the pool.  One
    # program, the poison its argument.
    cfg = ddpg.ddpg_config("linear_quadratic", num_steps=160, eval_every=80, learning_starts=40, buffer_size=160,
                           batch_size=32, max_episode_steps=5, eval_steps=10, eval_envs=1, train_every=train_every)
    real, asked, poison = ddpg.init, [], []

    def poisoned(cfg, key, *, pool=True):
        asked.append(pool)
        ts = real(cfg, key, pool=pool)
        nan = lambda x: jnp.where(poison[0], jnp.nan, x) if jnp.issubdtype(x.dtype, jnp.floating) else x
        return ts if pool else ts.replace(reset_pool=jax.tree.map(nan, ts.reset_pool))

    monkeypatch.setattr(ddpg, "init", poisoned)

    @jax.jit
    def run(cfg, key, nan_pool):
        poison[:] = [nan_pool]  # read by the poisoned init, in this trace
        return ddpg.train(cfg, key)

    clean, got = run(cfg, jax.random.key(3), False), run(cfg, jax.random.key(3), True)
    assert asked == [False] and np.sum(got["episodes_truncated"]) == 160 // 5
    for k in clean:
        np.testing.assert_array_equal(got[k], clean[k], err_msg=k)


def test_test_return_is_the_return_of_mu_rolled_out_by_hand():
    # evaluate plays one episode per eval env from fresh resets; redo the noise-free level in NumPy.
    cfg = ddpg.ddpg_config("linear_quadratic", num_steps=200, eval_every=100, learning_starts=50, buffer_size=200,
                           batch_size=32, max_episode_steps=12, eval_steps=30, eval_envs=3, test_sigmas=[0.2])
    ts, _ = jax.jit(ddpg.train_state)(cfg, jax.random.key(0))
    key = jax.random.key(5)
    ev = ddpg.evaluate(cfg, ts, key)
    k_reset, k_run = jax.random.split(key)
    E = cfg.eval_envs
    x = np.asarray(ddpg.reset_envs(cfg, k_reset, 2 * E).obs)
    sig = np.repeat([0.0, 0.2], E)[:, None]
    total = np.zeros(2 * E)
    for i in range(cfg.max_episode_steps):
        eps = np.asarray(jax.random.normal(jax.random.fold_in(k_run, i), (2 * E, 1), jnp.float32))
        a = np.clip(np.asarray(ddpg.policy(cfg, ts, jnp.asarray(x))) + sig * eps, -1, 1)
        total += -(x[:, 0] ** 2 + a[:, 0] ** 2)
        x = (x + a).astype(np.float32)
    np.testing.assert_allclose(ev["mean"], total.reshape(2, E).mean(1), rtol=1e-4)
    np.testing.assert_array_equal(ev["episodes"], [3, 3])


class _BadShapes:
    observation_size, action_size = 3, 1

    def reset(self, key):
        return control.State(obs=jnp.zeros(2), reward=jnp.zeros(()), done=jnp.zeros(()))

    def step(self, state, action):
        return state


def test_a_task_whose_observations_do_not_fit_the_networks_is_refused():
    with pytest.raises(ValueError, match="argument 'env'.*obs of shape \\(2,\\)"):
        ddpg.ddpg_config(_BadShapes())


def test_running_observation_statistics_match_numpy():
    x = np.random.default_rng(0).normal(2.0, 3.0, (300, 4)).astype(np.float32)
    st = ddpg.stats_init(4)
    for chunk in np.split(x, 6):
        st = ddpg.stats_update(st, jnp.asarray(chunk))
    np.testing.assert_allclose(st.mean, x.mean(0), rtol=1e-4)
    np.testing.assert_allclose(st.m2 / st.count, x.var(0), rtol=1e-3)
    z = np.asarray(ddpg.normalize(st, jnp.asarray(x)))
    assert np.abs(z).max() <= 5.0 and np.abs(z.mean(0)).max() < 1e-3


@pytest.mark.slow  # Brax's compile; a physics task inside the learner stays in the default suite (tests/test_mujoco_native.py)
def test_brax_task_steps_inside_the_learner():
    cfg = ddpg.ddpg_config("inverted_pendulum", backend="spring", num_steps=64, eval_every=64, learning_starts=32,
                           buffer_size=64, batch_size=16, eval_steps=8, eval_envs=1, max_episode_steps=20)
    ts, out = jax.jit(ddpg.train_state)(cfg, jax.random.key(0))
    assert cfg.obs_size == 4 and cfg.action_size == 1
    assert int(ts.buffer.size) == 64 and np.isfinite(np.asarray(out["critic_loss"])).all()
    assert int(out["episodes_terminated"][0] + out["episodes_truncated"][0]) >= 1


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(env="pong"), "argument 'env'"),
        (dict(env="halfcheetah", backend="bullet"), "argument 'backend'"),
        (dict(env="quadratic_bandit", backend="mjx"), "argument 'backend'"),
        (dict(sigma=-0.1), "argument 'sigma'"),
        (dict(tau=0.0), "argument 'tau'"),
        (dict(tau=1.5), "argument 'tau'"),
        (dict(gamma=1.0), "argument 'gamma'"),
        (dict(criterion="greedy"), "argument 'criterion'"),
        (dict(noise="uniform"), "argument 'noise'"),
        (dict(batch_size=512), "argument 'batch_size'"),
        (dict(eval_every=333), "argument 'eval_every'"),
        (dict(d1=0), "argument 'd1'"),
        (dict(test_sigmas=[0.1, -0.2]), "argument 'test_sigmas'"),
        (dict(updates_per_train=0), "argument 'updates_per_train'"),
        (dict(updates_per_train=2.5), "argument 'updates_per_train'"),
        (dict(l2_convention="l1"), "argument 'l2_convention'"),
        (dict(update_order="actor_first"), "argument 'update_order'"),
    ],
)
def test_bad_input_is_refused_before_compiling(kw, match):
    kw = {"env": "quadratic_bandit", "num_steps": 1_000, "eval_every": 500, "learning_starts": 100, **kw}
    with pytest.raises(ValueError, match=match):
        ddpg.ddpg_config(**kw)


def test_a_bad_grid_value_is_refused_by_the_sweep_before_compiling():
    with pytest.raises(ValueError, match="argument 'sigma'"):
        sweep(ddpg.train, bandit_cfg(), grid(sigma=[0.1, -1.0]), seeds=1)


def n_updates(opt_state) -> int:
    return int(opt_state[0].count)  # Adam's step count: one per gradient step


@pytest.mark.slow
def test_the_schedule_does_exactly_updates_per_train_updates_after_each_train_every_acting_steps():
    f = jax.jit(ddpg.train_state)
    # The reference's schedule: 50 updates after each 100 env steps. 1,000 steps, updates from the 3rd unit on:
    # 8 bursts of 50 = 400 updates, 0.5 per env step once learning has started.
    cfg = ddpg.ddpg_config("linear_quadratic", num_steps=1_000, eval_every=500, learning_starts=300,
                           buffer_size=1_000, max_episode_steps=5, eval_steps=5, eval_envs=1, train_every=100,
                           updates_per_train=50, reset_every=20)
    ts, out = f(cfg, jax.random.key(0))
    assert n_updates(ts.critic_opt) == n_updates(ts.actor_opt) == 400
    assert int(ts.buffer.size) == 1_000 and np.isfinite(np.asarray(out["critic_loss"])).all()
    # Reset states are still refreshed every reset_every = 20 acting steps inside a unit of 100: the 200 episodes
    # of 5 steps start from about 50 distinct states (refreshed once per unit, as before: at most 11).
    starts = np.asarray(ts.buffer.data["obs"])[::5, 0]
    assert len(np.unique(starts)) >= 45, starts
    # 2 envs × 50 acting steps = 100 env steps per unit, 50 updates each, from the first unit on: 10 × 50
    ts, _ = f(bandit_cfg(train_every=50, num_envs=2, updates_per_train=50, learning_starts=100), jax.random.key(0))
    assert n_updates(ts.critic_opt) == 500
    # the default: one update per env step once the buffer holds learning_starts = 100 transitions
    ts, _ = f(bandit_cfg(), jax.random.key(0))
    assert n_updates(ts.critic_opt) == 1_000 - 100 + 1


@pytest.mark.parametrize("convention, scale", [("sum", 1.0), ("tf", 0.5)])
def test_the_critic_l2_term_under_each_convention(convention, scale):
    # Every kernel 0.5 (the output layer's 7: excluded), every other parameter 3 (biases, layer norms: excluded).
    cfg = bandit_cfg(critic_l2=0.01, l2_convention=convention)
    ts, data = filled_state(cfg, jax.random.key(0))
    params = jax.tree_util.tree_map_with_path(
        lambda path, w: jnp.full_like(w, (7.0 if "out" in jax.tree_util.keystr(path) else 0.5)
                                      if "kernel" in jax.tree_util.keystr(path) else 3.0), ts.critic)
    O, d, (h1, h2) = cfg.obs_size, cfg.action_size, cfg.hidden
    sum_w2 = 0.25 * (O * h1 + (h1 + d) * h2)             # the two hidden kernels: [O, h1] and [h1 + d, h2]
    assert float(ddpg.l2_penalty(params)) == pytest.approx(sum_w2)
    assert float(ddpg.l2_term(cfg, params)) == pytest.approx(0.01 * scale * sum_w2, rel=1e-6)
    y = jnp.asarray(data["reward"])
    loss = ddpg.critic_loss(cfg, params, ts.obs_stats, data, y)[0]
    mse = ddpg.critic_loss(cfg.replace(critic_l2=jnp.asarray(0.0, jnp.float32)), params, ts.obs_stats, data, y)[0]
    assert float(loss - mse) == pytest.approx(0.01 * scale * sum_w2, rel=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("order", ["critic_first", "simultaneous"])
def test_the_actor_gradient_goes_through_the_critic_the_update_order_names(order):
    # A large critic step, so that the critic before and after it give clearly different actor gradients.
    cfg = bandit_cfg(critic_lr=0.1, update_order=order)
    ts, data = filled_state(cfg, jax.random.key(4))
    learn = jax.jit(ddpg.learn)
    new, _ = learn(cfg, ts, data, jax.random.key(1), jax.random.key(2))
    # The critic's step is the same in both orders
    other = cfg.replace(update_order="simultaneous" if order == "critic_first" else "critic_first")
    for a, b in zip(jax.tree.leaves(new.critic),
                    jax.tree.leaves(learn(other, ts, data, jax.random.key(1), jax.random.key(2))[0].critic)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    grad_through = jax.jit(lambda critic: jax.grad(
        lambda a: -ddpg.actor_objective(cfg, a, critic, ts.obs_stats, data, jax.random.key(2)))(ts.actor))
    pre, post = grad_through(ts.critic), grad_through(new.critic)
    want, not_want = (post, pre) if order == "critic_first" else (pre, post)
    # Adam's first moment after its first step is (1 - β1) g: the gradient the actor's step used
    used = jax.tree.map(lambda m: m / 0.1, new.actor_opt[0].mu)
    gap = max(float(jnp.max(jnp.abs(w - n))) for w, n in zip(jax.tree.leaves(want), jax.tree.leaves(not_want)))
    scale = max(float(jnp.max(jnp.abs(w))) for w in jax.tree.leaves(want))
    assert gap > 0.05 * scale  # the two orders differ here
    for u, w in zip(jax.tree.leaves(used), jax.tree.leaves(want)):
        np.testing.assert_allclose(np.asarray(u), np.asarray(w), rtol=1e-4, atol=1e-6 * scale)


def test_ou_draws_are_conditioned_on_the_noise_each_state_was_acted_with():
    # Under OU the executed N_t was drawn given N_{t-1}: the actor's D2 draws at s_t follow N_t | N_{t-1}
    # = N((1 - θ dt) N_{t-1}, σ² dt), from the stored previous noise; the target's D1 draws at s_{t+1}
    # follow N_{t+1} | N_t = N((1 - θ dt) N_t, σ² dt), from the stored noise.
    D, B = 4_000, 8
    cfg = bandit_cfg(sigma=0.3, noise="ou", ou_theta=0.5, ou_dt=0.1, criterion="expected", d1=D, d2=D)
    prev = jnp.stack([jnp.linspace(-0.8, 0.8, B), jnp.linspace(0.5, -0.5, B)], -1)
    batch = {"obs": jnp.ones((B, 1)), "noise": -prev + 0.2, "prev_noise": prev}
    sd = 0.3 * np.sqrt(0.1)
    for draws, given in ((ddpg.actor_noise(cfg, batch, jax.random.key(0)), batch["prev_noise"]),
                         (ddpg.target_noise(cfg, batch, jax.random.key(1)), batch["noise"])):
        draws = np.asarray(draws)
        assert draws.shape == (D, B, 2)
        np.testing.assert_allclose(draws.mean(0), 0.95 * np.asarray(given), atol=5 * sd / np.sqrt(D))
        np.testing.assert_allclose(draws.std(0), sd, rtol=0.1)
    # The actor's objective averages Q over exactly those draws
    ts = init(cfg, jax.random.key(3))
    actor_net, critic_net = ddpg.networks(cfg)
    key = jax.random.key(5)
    n = ddpg.actor_noise(cfg, batch, key)
    mu = actor_net.apply(ts.actor, ddpg.normalize(ts.obs_stats, batch["obs"]))
    s = ddpg.normalize(ts.obs_stats, batch["obs"])
    want = jnp.mean(critic_net.apply(ts.critic, s, jnp.clip(mu + n, -1, 1)))
    got = ddpg.actor_objective(cfg, ts.actor, ts.critic, ts.obs_stats, batch, key)
    np.testing.assert_allclose(float(got), float(want), rtol=1e-6)
    # and by hand, from the closed form with the same standard normals
    eps = jax.random.normal(key, (D, B, 2))
    np.testing.assert_allclose(np.asarray(n), np.asarray(prev - 0.5 * prev * 0.1 + 0.3 * np.sqrt(0.1) * eps),
                               rtol=1e-5, atol=1e-6)


def test_ou_transitions_store_the_previous_noise_zero_at_an_episode_start():
    cfg = ddpg.ddpg_config("linear_quadratic", num_steps=200, eval_every=100, learning_starts=50, buffer_size=200,
                           batch_size=32, max_episode_steps=5, eval_steps=5, eval_envs=1, noise="ou", sigma=0.3,
                           ou_dt=0.5)
    run = jax.jit(lambda ts, keys: jax.lax.scan(lambda ts, k: (ddpg.act(cfg, ts, k)[0], None), ts, keys)[0])
    ts = run(init(cfg, jax.random.key(0)), jax.random.split(jax.random.key(1), 12))
    d = jax.tree.map(np.asarray, ts.buffer.data)
    n, prev = d["noise"][:12, 0], d["prev_noise"][:12, 0]
    first = np.arange(12) % 5 == 0
    np.testing.assert_array_equal(prev[first], 0.0)
    np.testing.assert_array_equal(prev[~first], n[np.flatnonzero(~first) - 1])
    assert np.abs(n).min() > 0
    # Gaussian noise stores no previous noise
    assert "prev_noise" not in jax.eval_shape(ddpg.init, bandit_cfg(), jax.random.key(0)).buffer.data


@pytest.mark.slow
def test_surrogate_reaches_the_closed_form_sigma_optimal_gain_of_the_lqr():
    # x' = x + a, r = -(x² + a²), γ = 0.9: additive noise leaves the optimal feedback μ*(x) = -K x unchanged
    # (certainty equivalence), K from the Riccati equation. Surrogate's critic sees only chosen actions,
    # so it starts from uniformly random ones (random_warmup); then it must find the gain to within 0.15.
    task = control.LinearQuadratic(c=1.0)
    K = task.optimal_gain(0.9)
    cfg = ddpg.ddpg_config(task, sigma=0.2, criterion="surrogate", gamma=0.9, num_steps=30_000, eval_every=30_000,
                           learning_starts=2_000, buffer_size=30_000, eval_steps=20, eval_envs=2, actor_lr=1e-4,
                           critic_l2=0.0, max_episode_steps=20, random_warmup=True)
    xs = jnp.linspace(-0.5, 0.5, 11)[:, None]
    run = lambda c, k: ddpg.policy(c, ddpg.train_state(c, k)[0], xs)[:, 0]
    res = sweep(run, cfg, grid(), seeds=3)
    slopes = [np.polyfit(np.asarray(xs[:, 0]), mu, 1)[0] for mu in res.metrics["value"]]
    assert abs(np.mean(slopes) + K) < 0.15, (slopes, K)
    for mu in res.metrics["value"]:
        assert np.abs(mu + K * np.asarray(xs[:, 0])).max() < 0.25

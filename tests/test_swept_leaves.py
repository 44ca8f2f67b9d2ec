"""Every sweepable leaf of every learner's config is used: sweeping it changes what the agent does.

One sweep per family: point 0 is the base config, point j changes leaf j alone (a zipped grid over
every leaf, all axes in ``common_random_numbers`` so every agent draws the same randomness), and each
changed agent must differ from the base agent in some metric.  The leaf list is read from the config
itself, so a leaf added to a config without a case here fails the test: the audit stays complete.

What feeds precomputed state, and how it is kept true (the audit):
* tabular: the sampler's tables (supports and CDFs of ``mdp.P``, ``mdp.p0``, ``pi0``) are derived
  inside ``train`` from the leaves, so ``mdp.*`` and ``pi0`` axes are sampled as they are evaluated.
* α-DDQN: gymnax's CartPole reads ``total_mass`` and ``polemass_length``, derived once from
  ``masscart``, ``masspole`` and ``length``; configs whose fields disagree are refused (sweep them
  zipped together, as here).
* σ-DDPG: no derived state; ``ou_theta`` and ``ou_dt`` act only under OU noise (refused otherwise).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecjax.dp import finite_mdp
from ecjax.sweeps import agent_keys, axis, grid, point_hash, sweep, zipped
from ecjax.sweeps import fields


def leaf_paths(cfg) -> list[str]:
    paths = []
    for path, _ in jax.tree_util.tree_flatten_with_path(cfg)[0]:
        paths.append(".".join(str(getattr(k, "name", getattr(k, "key", k))) for k in path))
    return paths


def one_at_a_time(cfg, cases: dict[str, dict[str, object]]):
    """A zipped grid: point 0 the base values, point j+1 the j-th case (one or more leaves changed)."""
    names = sorted({n for changes in cases.values() for n in changes})
    points = [{}] + list(cases.values())
    axes = []
    for n in names:
        base = np.asarray(fields.get(cfg, n))
        axes.append(axis(n, np.stack([np.asarray(p.get(n, base), base.dtype) for p in points])))
    return zipped(*axes), names


def differs(res, j: int) -> list[str]:
    out = []
    for k, v in res.metrics.items():
        a, b = np.asarray(v[0], float), np.asarray(v[j], float)
        if a.shape != b.shape or not np.array_equal(a, b, equal_nan=True):
            out.append(k)
    return out


def check_every_leaf(train, cfg, cases):
    covered = {n for changes in cases.values() for n in changes}
    unused = getattr(cfg, "unused", lambda: {})()  # leaves the static settings leave unused (a sweep refuses them)
    missing = set(leaf_paths(cfg)) - covered - set(unused)
    assert not missing, f"leaves with no case (add one, or refuse them in the config): {sorted(missing)}"
    z, names = one_at_a_time(cfg, cases)
    res = sweep(train, cfg, grid(z), seeds=[0], common_random_numbers=names)
    unchanged = [label for j, label in enumerate(cases, start=1) if not differs(res, j)]
    assert not unchanged, f"sweeping these changed nothing: {unchanged}"
    return res


def set_leaves(cfg, changes):
    for n, v in changes.items():
        cfg = fields.replace(cfg, n, jnp.asarray(v, jnp.asarray(fields.get(cfg, n)).dtype))
    return cfg


@pytest.mark.parametrize("rule", ["fixed", "levelled"])
def test_every_tabular_leaf_changes_the_agent(rule):
    from ecjax.tabular.qlearning import qlearning_config, train

    rng = np.random.default_rng(0)
    S, A = 4, 2
    P = rng.dirichlet(np.ones(S), (S, A))
    P[3] = np.eye(S)[3]                     # state 3 absorbing with zero reward, not terminal (yet)
    r = rng.random((S, A))
    r[3] = 0.0
    mdp = finite_mdp(P, r, 0.9, p0=np.full(S, 0.25))
    cfg = qlearning_config(mdp, alpha=0.3, lr=0.5, lr_power=0.6, q_init=0.5, num_steps=400, eval_every=100,
                           max_episodes=5, betas=[0.1], max_episode_steps=20, alpha_rule=rule)
    P2 = P.copy()
    P2[0] = rng.dirichlet(np.ones(S), A)
    pi0 = np.full((S, A), 0.5)
    pi0[:, 0] = 0.9
    pi0[:, 1] = 0.1
    term = np.zeros(S, bool)
    term[3] = True
    cases = {
        "mdp.P": {"mdp.P": P2},
        "mdp.r": {"mdp.r": np.where(np.arange(S)[:, None] == 3, 0.0, r[::-1])},
        "mdp.gamma": {"mdp.gamma": 0.5},
        "mdp.terminal": {"mdp.terminal": term},
        "mdp.p0": {"mdp.p0": np.array([0.7, 0.1, 0.1, 0.1])},
        "pi0": {"pi0": pi0},
        "alpha": {"alpha": np.array([0.9, 0.1, 0.9, 0.1])},
        "criterion": {"criterion": 1},
        "lr": {"lr": 0.1},
        "lr_power": {"lr_power": 1.0},
        "q_init": {"q_init": 3.0},
        "betas": {"betas": [0.7]},
    }
    if rule == "levelled":  # the rule's own leaves, used only under it
        cases.update({"alpha_budget": {"alpha_budget": 0.15}, "alpha_floor": {"alpha_floor": 0.2},
                      "alpha_max": {"alpha_max": 0.5}, "alpha_smoothing": {"alpha_smoothing": 1.0},
                      "alpha_prior_visits": {"alpha_prior_visits": 5.0}})
    res = check_every_leaf(train, cfg, cases)
    # Each swept row is the agent of the config with that value set, sampled as it is evaluated (before
    # the sampler's tables were derived inside train, mdp.* and pi0 rows sampled the base MDP and π0).
    key = agent_keys(np.zeros(2, np.int64), np.full(2, point_hash([], [])))
    run_two = jax.jit(jax.vmap(train, in_axes=(None, 0)))
    for j, (label, changes) in enumerate(cases.items(), start=1):
        alone = run_two(set_leaves(cfg, changes), key)
        # A leaf batched in the sweep, unbatched here: the same agent to rounding (fused multiply-adds).
        for k in ("q", "q_alpha", "episode_returns", "episodes", "v_mix", "q_err"):
            np.testing.assert_allclose(np.asarray(alone[k][0]), res.metrics[k][j], rtol=1e-9, err_msg=f"{label}: {k}")


def test_every_ddqn_leaf_changes_the_agent():
    from ecjax.deep import ddqn

    cfg = ddqn.ddqn_config("CartPole-v1", num_steps=400, eval_every=200, learning_starts=100, buffer_size=400,
                           eval_envs=1, eval_steps=40, target_period=100, lr=1e-3, alpha=0.2, eps_anneal_steps=200,
                           betas=[0.1])
    p = cfg.env_params
    cases = {
        "pi0": {"pi0": [0.9, 0.1]},
        "alpha": {"alpha": 0.6},
        "criterion": {"criterion": 1},
        "lr": {"lr": 1e-2},
        "gamma": {"gamma": 0.5},
        "target_period": {"target_period": 7},
        "max_grad_norm": {"max_grad_norm": 1e-4},
        "eps_start": {"eps_start": 0.3},
        "eps_anneal_steps": {"eps_anneal_steps": 0},
        "eval_eps": {"eval_eps": 0.6},
        "betas": {"betas": [0.8]},
        "env_params.max_steps_in_episode": {"env_params.max_steps_in_episode": 7},
        "env_params.gravity": {"env_params.gravity": 30.0},
        "env_params.masscart (with total_mass)": {"env_params.masscart": 3.0,
                                                  "env_params.total_mass": 3.0 + p.masspole},
        "env_params.masspole (with total_mass, polemass_length)": {
            "env_params.masspole": 1.0, "env_params.total_mass": p.masscart + 1.0,
            "env_params.polemass_length": 1.0 * p.length},
        "env_params.length (with polemass_length)": {"env_params.length": 2.0,
                                                     "env_params.polemass_length": p.masspole * 2.0},
        "env_params.force_mag": {"env_params.force_mag": 40.0},
        "env_params.tau": {"env_params.tau": 0.08},
        "env_params.theta_threshold_radians": {"env_params.theta_threshold_radians": 0.02},
        "env_params.x_threshold": {"env_params.x_threshold": 0.05},
    }
    check_every_leaf(ddqn.train, cfg, cases)


def test_every_ddpg_leaf_changes_the_agent():
    from ecjax.deep import ddpg

    # The LQR: episodes of 10 steps, so the discount, the target network and the OU noise's memory act.
    cfg = ddpg.ddpg_config("linear_quadratic", num_steps=300, eval_every=150, learning_starts=64, buffer_size=300,
                           eval_steps=10, eval_envs=1, max_episode_steps=10, sigma=0.3, noise="ou",
                           test_sigmas=[0.1], d1=2, d2=2)
    cases = {
        "sigma": {"sigma": 0.05},
        "criterion": {"criterion": 1},
        "actor_lr": {"actor_lr": 1e-2},
        "critic_lr": {"critic_lr": 1e-2},
        "critic_l2": {"critic_l2": 0.5},
        "tau": {"tau": 0.5},
        "gamma": {"gamma": 0.5},
        "ou_theta": {"ou_theta": 0.9},
        "ou_dt": {"ou_dt": 0.5},
        "test_sigmas": {"test_sigmas": [0.9]},
    }
    check_every_leaf(ddpg.train, cfg, cases)


def test_a_sweep_over_an_unused_leaf_is_refused():
    from ecjax.deep import ddpg

    cfg = ddpg.ddpg_config("quadratic_bandit", num_steps=300, eval_every=150, learning_starts=64, buffer_size=300,
                           eval_steps=1, eval_envs=1, max_episode_steps=1)
    with pytest.raises(ValueError, match="grid axis 'ou_theta' would change nothing: at every grid point noise is 'gaussian'"):
        sweep(ddpg.train, cfg, grid(ou_theta=[0.1, 0.2]))

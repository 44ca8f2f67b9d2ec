"""The bad-input battery: every public entry point, wrong types, ranges and shapes.

Each case must raise a ``ValueError`` or ``TypeError`` whose message names the argument, before any work,
and leave the working directory (where results would go) empty.  The experiment scripts refuse bad
flags the same way (argparse's exit status 2).
"""

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecjax import dp
from ecjax.deep import ddpg, ddqn, replay
from ecjax.dp import sigma as sg
from ecjax.dp import state_alpha as sa
from ecjax.envs import cliff, control, gym
from ecjax.envs import paper_examples as pe
from ecjax.envs.finite_env import FiniteMDPEnv
from ecjax.sweeps import axis, grid, load, save, sweep, zipped
from ecjax.tabular import qlearning as ql

P = np.full((3, 2, 3), 1 / 3); R = np.zeros((3, 2))
P_NEG = P.copy(); P_NEG[0, 0] = [1.5, -0.5, 0.0]  # sums to 1, with a negative entry
M = dp.finite_mdp(P, R, 0.9)
PI = dp.uniform_policy(3, 2)
V = jnp.zeros(3)
CLIFF, LAYOUT = cliff.t_cliff_walking()
QCFG = ql.qlearning_config(CLIFF, num_steps=1000, eval_every=500, max_episodes=2)
PI_CLIFF = np.asarray(QCFG.pi0)
QCFG32 = ql.qlearning_config(cliff.t_cliff_walking(dtype=np.float32)[0], num_steps=1000, eval_every=500)
DCFG = ddqn.ddqn_config("CartPole-v1", num_steps=400, eval_every=200, learning_starts=100, buffer_size=400)
toy = lambda c, k: jax.random.uniform(k)

CASES = [
 # --- dp: building MDPs
 ("finite_mdp P shape", lambda: dp.finite_mdp(np.ones((3, 2)), R, 0.9), "P"),
 ("finite_mdp P not stochastic", lambda: dp.finite_mdp(P * 2, R, 0.9), "P"),
 ("finite_mdp P negative", lambda: dp.finite_mdp(P_NEG, R, 0.9), "P"),
 ("finite_mdp r shape", lambda: dp.finite_mdp(P, np.zeros((2, 2)), 0.9), "r"),
 ("finite_mdp r nan", lambda: dp.finite_mdp(P, np.full((3, 2), np.nan), 0.9), "r"),
 ("finite_mdp gamma 1", lambda: dp.finite_mdp(P, R, 1.0), "gamma"),
 ("finite_mdp gamma str", lambda: dp.finite_mdp(P, R, "0.9"), "gamma"),
 ("finite_mdp terminal shape", lambda: dp.finite_mdp(P, R, 0.9, terminal=[True]), "terminal"),
 ("finite_mdp p0 sum", lambda: dp.finite_mdp(P, R, 0.9, p0=[0.5, 0.5, 0.5]), "p0"),
 ("random_mdp states 0", lambda: dp.random_mdp(jax.random.key(0), 0, 2), "num_states"),
 ("random_mdp gamma", lambda: dp.random_mdp(jax.random.key(0), 3, 2, gamma=1.5), "gamma"),
 ("random_mdp branching", lambda: dp.random_mdp(jax.random.key(0), 3, 2, branching=5), "branching"),
 ("uniform_policy 0", lambda: dp.uniform_policy(0, 2), "num_states"),
 ("deterministic_policy range", lambda: dp.deterministic_policy([0, 5, 1], 2), "actions"),
 # --- dp: operators and solvers
 ("solve not mdp", lambda: dp.solve("mdp"), "mdp"),
 ("solve max_iterations", lambda: dp.solve(M, max_iterations=0), "max_iterations"),
 ("policy_evaluation pi shape", lambda: dp.policy_evaluation(M, np.ones((2, 2)) / 2), "pi"),
 ("policy_evaluation pi not dist", lambda: dp.policy_evaluation(M, np.ones((3, 2))), "pi"),
 ("bellman v shape", lambda: dp.bellman(M, jnp.zeros(4)), "v"),
 ("greedy_policy tie", lambda: dp.greedy_policy(jnp.zeros((3, 2)), tie="random"), "tie"),
 ("greedy_policy tol", lambda: dp.greedy_policy(jnp.zeros((3, 2)), tol=-1.0), "tol"),
 ("value_iteration tol", lambda: dp.value_iteration(M, tol=-1.0), "tol"),
 ("alpha_optimal alpha range", lambda: dp.alpha_optimal(M, 1.5, PI), "alpha"),
 ("alpha_optimal alpha shape", lambda: dp.alpha_optimal(M, np.zeros(5), PI), "alpha"),
 ("alpha_optimal pi0 shape", lambda: dp.alpha_optimal(M, 0.1, np.ones((3, 3)) / 3), "pi0"),
 ("alpha_surrogate pi0 not dist", lambda: dp.alpha_surrogate(M, 0.1, np.ones((3, 2))), "pi0"),
 ("mixture_value pi", lambda: dp.mixture_value(M, np.ones((3, 2)), 0.1, PI), "pi"),
 # each of these was computed before, silently: α outside [0, 1] mixes into no policy, a NaN v0 stopped value
 # iteration at its first step, a NaN q had a "greedy" action, a π0 that is no distribution gave an L
 ("mixture alpha range", lambda: dp.mixture(PI, PI, -1.0), "alpha"),
 ("mixture shapes", lambda: dp.mixture(PI, np.ones((3, 3)) / 3, 0.1), "pi1"),
 ("mixture_value alpha range", lambda: dp.mixture_value(M, PI, 2.0, PI), "alpha"),
 ("value_iteration v0 nan", lambda: dp.value_iteration(M, v0=jnp.full(3, jnp.nan)), "v0"),
 ("greedy_policy q nan", lambda: dp.greedy_policy(jnp.full((3, 2), jnp.nan)), "q"),
 ("bellman_pi pi not dist", lambda: dp.bellman_pi(M, np.ones((3, 2)), V), "pi"),
 ("lipschitz pi0 not dist", lambda: dp.lipschitz(M, 3 * PI), "pi0"),
 ("solve_many none", lambda: dp.solve_many(), "mdps"),
 ("explore_value q shape", lambda: dp.explore_value(jnp.zeros((3, 5)), 0.1, PI), "q"),
 # --- dp: bounds
 ("alpha_bias_bound alpha", lambda: dp.alpha_bias_bound(1.0, 2.0, 0.9), "alpha"),
 ("alpha_bias_bound gamma", lambda: dp.alpha_bias_bound(1.0, 0.1, 1.0), "gamma"),
 ("alpha_sensitivity_bound delta", lambda: dp.alpha_sensitivity_bound(0.1, 0.9, -1.0), "delta"),
 ("sigma_bias_bound sigma", lambda: dp.sigma_bias_bound(1.0, 1.0, 1.0, 0.9, -0.1), "sigma"),
 ("sigma_sensitivity_bound gamma", lambda: dp.sigma_sensitivity_bound(1.2, 0.1, 0.0, 0.0, 0.1), "gamma"),
 # --- dp: state-dependent α (each was computed before: a floor above the budget gave α < 0)
 ("level_map floor above budget", lambda: sa.level_map(jnp.ones(3), jnp.ones(3) / 3, 0.3, 0.5, 1.0), "floor"),
 ("level_map d not dist", lambda: sa.level_map(jnp.ones(3), jnp.ones(3), 0.3, 0.0, 1.0), "d"),
 ("level_price L nan", lambda: sa.level_price(jnp.full(3, jnp.nan), jnp.ones(3) / 3, 0.3, 0.0, 1.0), "L"),
 ("level_family floors", lambda: sa.level_family(jnp.ones(3), jnp.ones(3) / 3, 0.3, 0.0, 1.0, floors=0), "floors"),
 # --- dp: continuous actions
 ("continuous_action_mdp low>high", lambda: sg.continuous_action_mdp(lambda s, a: 0.0, lambda s, a: s, 3, 1.0, -1.0, 0.9), "low"),
 ("action_grid num", lambda: sg.action_grid(-1.0, 1.0, 0), "num"),
 ("action_grid nan", lambda: sg.action_grid(np.nan, 1.0, 5), "low"),  # was a grid of NaNs
 ("gaussian_box_quadrature_1d sigma", lambda: sg.gaussian_box_quadrature_1d(jnp.zeros(()), -1.0, jnp.asarray(-1.0), jnp.asarray(1.0)), "sigma"),
 ("sigma_optimal sigma", lambda: sg.sigma_optimal(pe.no_improvement_continuous(), sg.action_grid(-8, 8, 5), -1.0), "sigma"),
 ("sigma_optimal num_nodes", lambda: sg.sigma_optimal(pe.no_improvement_continuous(), sg.action_grid(-8, 8, 5), 0.1, num_nodes=0), "num_nodes"),
 # --- envs
 ("t_cliff_walking gamma", lambda: cliff.t_cliff_walking(gamma=1.0), "gamma"),
 ("t_cliff_walking layout", lambda: cliff.t_cliff_walking(layout="nope"), "layout"),
 ("t_cliff_walking green_cols", lambda: cliff.t_cliff_walking(green_cols=(99,)), "green_cols"),
 ("tight_sensitivity delta", lambda: pe.tight_sensitivity(delta=-1.0), "delta"),
 ("control.make name", lambda: control.make("hopper_typo"), "env"),
 ("control.make backend", lambda: control.make("inverted_pendulum", backend="physx"), "backend"),
 ("control.make bandit target nan", lambda: control.make("quadratic_bandit", target=[np.nan, 0.0]), "target"),
 ("control.make bandit no actions", lambda: control.make("quadratic_bandit", target=[]), "target"),
 ("control.make lqr c 0", lambda: control.make("linear_quadratic", c=0.0), "c"),
 ("gym.make name", lambda: gym.make("Pong-MinAtar"), "env"),
 ("FiniteMDPEnv mdp", lambda: FiniteMDPEnv("mdp"), "mdp"),
 # --- tabular learner
 ("qlearning_config lr", lambda: ql.qlearning_config(CLIFF, lr=0.0), "lr"),
 ("qlearning_config alpha range", lambda: ql.qlearning_config(CLIFF, alpha=1.5), "alpha"),
 ("qlearning_config alpha shape", lambda: ql.qlearning_config(CLIFF, alpha=np.zeros(3)), "alpha"),
 ("qlearning_config criterion", lambda: ql.qlearning_config(CLIFF, criterion="greedy"), "criterion"),
 ("qlearning_config eval_every", lambda: ql.qlearning_config(CLIFF, num_steps=1000, eval_every=300), "eval_every"),
 ("qlearning_config num_steps type", lambda: ql.qlearning_config(CLIFF, num_steps=1000.5, eval_every=500), "num_steps"),
 ("qlearning_config pi0", lambda: ql.qlearning_config(CLIFF, pi0=np.ones((3, 2))), "pi0"),
 ("qlearning_config max_episodes", lambda: ql.qlearning_config(CLIFF, max_episodes=0), "max_episodes"),
 # each of these was taken before: a NaN q_init (every q NaN), a bool as a number (lr=True: 1.0), a string
 # switch ("no" is truthy), a width that is no integer or a second MinAtar width (dropped)
 ("qlearning_config q_init nan", lambda: ql.qlearning_config(CLIFF, q_init=np.nan), "q_init"),
 ("qlearning_config lr bool", lambda: ql.qlearning_config(CLIFF, lr=True), "lr"),
 ("qlearning_config decaying_lr str", lambda: ql.qlearning_config(CLIFF, decaying_lr="no"), "decaying_lr"),
 ("ddqn_config lr bool", lambda: ddqn.ddqn_config("CartPole-v1", lr=True), "lr"),
 ("ddqn_config hidden negative", lambda: ddqn.ddqn_config("CartPole-v1", hidden=(-1, 4)), "hidden"),
 ("ddqn_config hidden float", lambda: ddqn.ddqn_config("CartPole-v1", hidden=(1.5,)), "hidden"),
 ("ddqn_config minatar two widths", lambda: ddqn.ddqn_config("Breakout-MinAtar", hidden=(64, 64)), "hidden"),
 ("ddpg_config hidden float", lambda: ddpg.ddpg_config("quadratic_bandit", hidden=(1.5,)), "hidden"),
 ("ddqn_config num_steps int32", lambda: ddqn.ddqn_config("CartPole-v1", num_steps=2**31, eval_every=2**30), "num_steps"),
 ("ddpg_config num_steps int32", lambda: ddpg.ddpg_config("quadratic_bandit", num_steps=2**32), "num_steps"),
 ("qlearning_config num_steps int32", lambda: ql.qlearning_config(CLIFF, num_steps=2**31, eval_every=2**30), "num_steps"),
 ("ddpg_config layer_norm str", lambda: ddpg.ddpg_config("quadratic_bandit", layer_norm="False"), "layer_norm"),
 ("ddpg_config random_warmup int", lambda: ddpg.ddpg_config("quadratic_bandit", random_warmup=2), "random_warmup"),
 ("qlearning_config mdp", lambda: ql.qlearning_config("cliff"), "mdp"),
 # --- deep learners
 ("ddqn_config env", lambda: ddqn.ddqn_config("Pong-MinAtar"), "env"),
 ("ddqn_config alpha", lambda: ddqn.ddqn_config("CartPole-v1", alpha=1.5), "alpha"),
 ("ddqn_config alpha type", lambda: ddqn.ddqn_config("CartPole-v1", alpha="0.1"), "alpha"),
 ("ddqn_config num_envs", lambda: ddqn.ddqn_config("CartPole-v1", num_envs=0), "num_envs"),
 ("ddqn_config network", lambda: ddqn.ddqn_config("CartPole-v1", network="transformer"), "network"),
 ("ddqn_config unknown kw", lambda: ddqn.ddqn_config("CartPole-v1", learning_rate=1e-3), "learning_rate"),
 ("ddpg_config env", lambda: ddpg.ddpg_config("hopper_typo"), "env"),
 ("ddpg_config sigma", lambda: ddpg.ddpg_config("quadratic_bandit", sigma=-0.1), "sigma"),
 ("ddpg_config criterion", lambda: ddpg.ddpg_config("quadratic_bandit", criterion="surrogat"), "criterion"),
 ("ddpg_config tau", lambda: ddpg.ddpg_config("quadratic_bandit", tau=1.5), "tau"),
 ("ddpg_config hidden", lambda: ddpg.ddpg_config("quadratic_bandit", hidden=(0,)), "hidden"),
 ("ddpg_config backend", lambda: ddpg.ddpg_config("inverted_pendulum", backend="physx"), "backend"),
 ("ddpg_config unknown kw", lambda: ddpg.ddpg_config("quadratic_bandit", learning_rate=1e-3), "learning_rate"),
 ("replay init capacity", lambda: replay.init({"x": jnp.zeros(2)}, 0), "capacity"),
 ("replay sample batch", lambda: replay.sample(replay.init({"x": jnp.zeros(2)}, 4), jax.random.key(0), 0), "batch_size"),
 # --- sweeps
 ("axis empty", lambda: axis("alpha", []), "alpha"),
 ("axis labels", lambda: axis("alpha", [0.1, 0.2], labels=["a"]), "labels"),
 ("axis name", lambda: axis("", [0.1]), "name"),
 ("zipped lengths", lambda: zipped(alpha=[0.1, 0.2], lr=[0.1]), "zipped"),
 ("grid duplicate", lambda: grid(axis("alpha", [0.1]), alpha=[0.2]), "alpha"),
 ("sweep run not callable", lambda: sweep("train", QCFG, None, seeds=2), "run"),
 ("sweep unknown axis", lambda: sweep(ql.train, QCFG, grid(gama=[0.9]), seeds=2), "gama"),
 ("sweep axis shape", lambda: sweep(ql.train, QCFG, grid(alpha=np.zeros((2, CLIFF.num_states + 1))), seeds=2), "alpha"),
 # nested axes pass the builder's checks (these ran before): P rows summing to 2, NaN rewards, γ > 1
 ("sweep mdp.P rows", lambda: sweep(ql.train, QCFG, grid(**{"mdp.P": [2 * np.asarray(CLIFF.P)]}), seeds=2), "mdp.P"),
 ("sweep mdp.r nan", lambda: sweep(ql.train, QCFG, grid(**{"mdp.r": [np.full(CLIFF.r.shape, np.nan)]}), seeds=2), "mdp.r"),
 ("sweep mdp.gamma", lambda: sweep(ql.train, QCFG, grid(**{"mdp.gamma": [0.5, 1.5]}), seeds=2), "mdp.gamma"),
 ("sweep pi0", lambda: sweep(ql.train, QCFG, grid(pi0=[np.full(PI_CLIFF.shape, 0.5)]), seeds=2), "pi0"),
 # an integer leaf takes integers (1.5 and 0.99 ran as 1 and 0 before) or the criterion's names
 ("sweep criterion float", lambda: sweep(ql.train, QCFG, grid(criterion=[1.5, 0.99]), seeds=2), "criterion"),
 # a point given twice: one config's agents, counted as twice the seeds by a summary over the axis (ran before)
 # two points of one label: summaries group rows by it, so they were read as one point with twice the seeds
 ("axis labels twice", lambda: axis("alpha", [0.1, 0.3], labels=["low", "low"]), "labels"),
 ("sweep point twice", lambda: sweep(ql.train, QCFG, grid(alpha=[0.1, 0.3, 0.1]), seeds=2), "alpha"),
 ("sweep one float32 twice", lambda: sweep(ql.train, QCFG32, grid(lr=[0.1, 0.1000000001]), seeds=2), "lr"),
 ("sweep zipped point twice", lambda: sweep(ql.train, QCFG, grid(zipped(alpha=[0.1, 0.1], lr=[0.5, 0.5])), seeds=2),
  "alpha"),
 ("sweep criterion alias twice", lambda: sweep(ql.train, QCFG, grid(criterion=["ddqn", "standard"]), seeds=2),
  "criterion"),
 ("sweep criterion name", lambda: sweep(ql.train, QCFG, grid(criterion=["greedy"]), seeds=2), "criterion"),
 ("sweep int leaf float", lambda: sweep(ddqn.train, DCFG, grid(target_period=[10.5]), seeds=2), "target_period"),
 ("sweep static int float", lambda: sweep(ql.train, QCFG, grid(max_episodes=[2.5]), seeds=2), "max_episodes"),
 ("sweep derived env param", lambda: sweep(ddqn.train, DCFG, grid(**{"env_params.masscart": [2.0]}), seeds=2), "env_params.total_mass"),
 ("sweep seeds huge", lambda: sweep(ql.train, QCFG, None, seeds=10**9, memory_budget="1GB"), "memory_budget"),
 ("sweep memory_budget inf", lambda: sweep(toy, None, None, seeds=2, memory_budget=float("inf")), "memory_budget"),
 ("sweep memory_budget 1e400GB", lambda: sweep(toy, None, None, seeds=2, memory_budget="1e400GB"), "memory_budget"),
 ("sweep value range", lambda: sweep(ql.train, QCFG, grid(lr=[0.1, -1.0]), seeds=2), "lr"),
 ("sweep seeds 0", lambda: sweep(toy, None, None, seeds=0), "seeds"),
 ("sweep seeds float", lambda: sweep(toy, None, None, seeds=2.5), "seeds"),
 ("sweep seeds negative", lambda: sweep(toy, None, None, seeds=[-1, 2]), "seeds"),
 ("sweep seeds repeated", lambda: sweep(toy, None, None, seeds=[1, 1]), "seeds"),
 ("sweep batch_size", lambda: sweep(toy, None, None, seeds=2, batch_size=1), "batch_size"),
 ("sweep chunk_size", lambda: sweep(toy, None, None, seeds=2, chunk_size=1), "chunk_size"),
 ("sweep chunk_size type", lambda: sweep(toy, None, None, seeds=2, chunk_size="4"), "chunk_size"),
 ("sweep pad_to", lambda: sweep(toy, None, None, seeds=2, pad_to=1), "pad_to"),
 ("sweep memory_budget str", lambda: sweep(toy, None, None, seeds=2, memory_budget="lots"), "memory_budget"),
 ("sweep memory_budget negative", lambda: sweep(toy, None, None, seeds=2, memory_budget=-5), "memory_budget"),
 ("sweep memory_budget under a byte", lambda: sweep(toy, None, None, seeds=2, memory_budget=0.5), "memory_budget"),
 ("sweep memory_budget 0.1B", lambda: sweep(toy, None, None, seeds=2, memory_budget="0.1B"), "memory_budget"),
 ("sweep memory_budget tiny", lambda: sweep(ql.train, QCFG, None, seeds=2, memory_budget=100), "memory_budget"),
 ("sweep devices", lambda: sweep(toy, None, None, seeds=2, devices="gpu"), "devices"),
 ("sweep devices many", lambda: sweep(toy, None, None, seeds=2, devices=99), "devices"),
 ("sweep split_axes", lambda: sweep(ql.train, QCFG, grid(criterion=[0, 1]), seeds=2, split_axes=["lr"]), "split_axes"),
 ("sweep common_random_numbers", lambda: sweep(ql.train, QCFG, grid(criterion=[0, 1]), seeds=2, common_random_numbers=["lr"]), "common_random_numbers"),
 ("sweep step_axes", lambda: sweep(toy, None, None, seeds=2, step_axes={"curve": 5}), "step_axes"),
 # a misspelt curve's steps were dropped, and steps of another length drawn against the wrong points (ran before)
 ("sweep step_axes unknown", lambda: sweep(ql.train, QCFG, None, seeds=2, step_axes={"v_greedi": [0, 500, 1000]}),
  "step_axes"),
 ("sweep step_axes length", lambda: sweep(ql.train, QCFG, None, seeds=2, step_axes={"v_greedy": [0, 1]}), "step_axes"),
 ("sweep resume is a file", lambda: (open("f", "w").close(), sweep(toy, None, None, seeds=2, resume="f")), "resume"),
 ("sweep progress type", lambda: sweep(toy, None, None, seeds=2, progress="yes"), "progress"),
 ("save name", lambda: save(sweep(toy, None, None, seeds=2), "../up", root="."), "name"),
 ("load missing", lambda: load("no/such/dir"), "path"),
]


@pytest.fixture
def empty_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    yield tmp_path
    leftovers = [p.name for p in tmp_path.iterdir() if p.name != "f"]  # "f": a case's own file
    assert not leftovers, f"files written: {leftovers}"


@pytest.mark.parametrize("name, call, arg", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_refused_with_the_argument_named_and_nothing_written(name, call, arg, empty_cwd):
    with pytest.raises((ValueError, TypeError)) as e:
        call()
    msg = str(e.value)
    assert any(s in msg for s in (f"'{arg}'", f"argument {arg}", f"{arg}()")), msg


SCRIPTS = [
    ("cliff_learning", ["--seeds", "1"], "--seeds"),
    ("cliff_learning", ["--steps", "1000", "--eval-every", "300"], "--eval-every"),
    ("cliff_learning", ["--lr", "0"], "--lr"),
    ("cliff_learning", ["--lr", "inf"], "--lr"),  # a traceback from the config, after the imports
    ("cliff_learning", ["--q-init", "nan"], "--q-init"),
    ("state_alpha", ["--deltas", "nan"], "--deltas"),  # was run: δ = NaN through the tradeoff measure
    ("minatar_tradeoff", ["--lr", "inf"], "--lr"),
    ("minatar_tradeoff", ["--buffer-size", "0"], "--buffer-size"),
    ("state_alpha_learning", ["--lr", "inf"], "--lr"),
    ("mujoco_ddpg", ["--sigmas", "nan", "0.2"], "--sigmas"),  # was run, the NaN met hours later on its grid env
    ("cliff_tradeoff", ["--alphas", "1"], "--alphas"),
    ("cliff_tradeoff", ["--gamma", "1.0"], "--gamma"),
    ("minatar_tradeoff", ["--games", "Pong-MinAtar"], "--games"),
    ("minatar_tradeoff", ["--alphas", "1.5"], "--alphas"),
    ("minatar_tradeoff", ["--paper-alphas", "0.5"], "--paper-alphas"),
    ("minatar_tradeoff", ["--steps", "1000", "--eval-every", "300"], "--eval-every"),
    ("state_alpha", ["--budgets", "0"], "--budgets"),
    ("state_alpha", ["--floors", "1"], "--floors"),
    ("mujoco_ddpg", ["--envs", "hopper_typo"], "--envs"),
    ("mujoco_ddpg", ["--sigmas", "-0.1", "0.2"], "--sigmas"),
    ("mujoco_ddpg", ["--criteria", "greedy"], "--criteria"),
    ("mujoco_ddpg", ["--schedule", "reference", "--eval-every", "150", "--steps", "300"], "--eval-every"),
    ("state_alpha_minatar", ["--budgets", "0.5", "--alpha-max", "0.4"], "--budgets"),
    ("state_alpha_minatar", ["--rate", "0"], "--rate"),
    ("state_alpha_minatar", ["--steps", "1000", "--eval-every", "300"], "--eval-every"),
    ("bench_tabular", ["--batch-size", "1"], "--batch-size"),
    ("bench_ddqn", ["--steps", "500"], "--steps"),
    ("bench_ddqn", ["--repeats", "0"], "--repeats"),
    ("bench_ddpg", ["--backend", "physx"], "--backend"),
    ("bench_ddpg", ["--repeats", "0"], "--repeats"),
    ("bench_ddpg_rejax", ["--repeats", "0"], "--repeats"),
    ("bench_ddqn_rejax", ["--repeats", "0"], "--repeats"),
    ("bench_ddpg", ["--envs", "halfcheetah", "--rejax-python", sys.executable], "--backend"),  # rejax: Brax only
    ("bench_layer_norm", ["--rows", "0"], "--rows"),
    ("bench_scaling", ["--families", "nope"], "--families"),
    ("bench_scaling", ["--tabular-agents", "0"], "--tabular-agents"),
    ("bench_memory", ["--agents", "1"], "--agents"),
    ("bench_ceiling", ["--agents", "0"], "--agents"),
    ("bench_custom_call", ["--agents", "0"], "--agents"),
    ("bench_memory_growth", ["--agents", "3"], "--agents"),
    ("bench_memory_growth", ["--steps", "150"], "--steps"),
    ("bench_custom_call", ["--calls", "0"], "--calls"),
    ("bench_custom_call", ["--repeats", "0"], "--repeats"),
    ("bench_tabular", ["--seeds", "1"], "--seeds"),
    ("bench_tabular", ["--agree-sigmas", "0"], "--agree-sigmas"),
    ("bench_paper_table", ["--steps", "150"], "--steps"),
    ("bench_paper_table", ["--tasks", "hoper"], "--tasks"),
    ("bench_compile", ["--agents", "0"], "--agents"),
    ("bench_compile", ["--baseline", "/nonexistent/checkout"], "--baseline"),
    ("bench_compile", ["--record", "../compile"], "--record"),
    ("bench_paper_table", ["--variants", "devices/ffi", "devices/ffi"], "--variants"),
    ("bench_paper_table", ["--variants", "cluster/ffi"], "--variants"),
    ("bench_paper_table", ["--env-side", "--variants", "processes/ffi"], "--env-side"),
    ("bench_host_calls", ["--envs", "3"], "--envs"),
    ("bench_host_calls", ["--tasks", "cheetah"], "--tasks"),
    ("bench_host_calls", ["--repeats", "0"], "--repeats"),
]


@pytest.mark.parametrize("script, argv, flag", SCRIPTS, ids=[f"{s}{' '.join(a)}" for s, a, _ in SCRIPTS])
def test_experiment_scripts_refuse_bad_flags_before_any_work(script, argv, flag, empty_cwd, capsys):
    mod = __import__(script)
    entry = getattr(mod, "main", None) or getattr(mod, "parse_args")
    with pytest.raises(SystemExit) as e:
        entry(argv)
    assert e.value.code == 2
    assert flag in capsys.readouterr().err

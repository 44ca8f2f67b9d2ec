"""The native MuJoCo backend (ecjax.envs.mujoco) against gymnasium's own v5 envs, MJX, itself, and bad input."""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from ecjax.envs import control
from ecjax.envs import mujoco as native

gym = pytest.importorskip("gymnasium")
pytest.importorskip("imageio")  # gymnasium's MuJoCo envs import it

EPISODE = 1_000  # gymnasium's time limit for every one of these tasks


def _rollout(task, key, actions):
    """``reset(key)``, then ``step`` along ``actions [T, d]`` in one ``lax.scan``: the reset state and the
    stacked states after each step."""
    def body(s, a):
        s = task.step(s, a)
        return s, s

    s0 = task.reset(key)
    return s0, jax.lax.scan(body, s0, actions)[1]


def _actions(task, key, T):
    return jax.random.uniform(key, (T, task.action_size), jnp.float32, -1.0, 1.0)


def _qpos_qvel(task, rows):
    nq, nv = task.model.nq, task.model.nv
    return rows[..., 1:1 + nq], rows[..., 1 + nq:1 + nq + nv]


@pytest.mark.parametrize("name", native.NAMES)
def test_episode_matches_gymnasium(name):
    """gymnasium's env, set to our reset state and given the same controls, gives the same observations,
    rewards and terminations over a whole episode (1,000 steps; both keep stepping after a termination,
    so the comparison covers the fallen states too) and the very same float64 physics."""
    task = native.make(name)
    acts = _actions(task, jax.random.key(7), EPISODE)
    s0, traj = jax.jit(lambda k, a: _rollout(task, k, a))(jax.random.key(11), acts)
    env = gym.make(native.GYMNASIUM_IDS[name]).unwrapped
    env.reset(seed=0)
    qpos0, qvel0 = _qpos_qvel(task, task.physics_state(s0))
    # the reset noise is gymnasium's: qpos within ±noise of the model's qpos0
    assert np.all(np.abs(qpos0 - task.model.qpos0) <= task.spec.reset_noise * (1 + 1e-6))
    env.set_state(qpos0, qvel0)
    np.testing.assert_allclose(np.asarray(s0.obs), env._get_obs(), rtol=1e-6, atol=1e-6)
    # the controls MuJoCo got: ctrl(action) is one float32 multiply (or the action itself)
    ctrl = np.asarray(acts, np.float32) * np.float32(0.5) * (task.ctrl_high - task.ctrl_low)
    obs, rew, term, qs = [], [], [], []
    for u in ctrl:
        o, r, t, _, _ = env.step(u.astype(np.float64))
        obs.append(o), rew.append(r), term.append(t), qs.append(np.concatenate([env.data.qpos, env.data.qvel]))
    np.testing.assert_allclose(np.asarray(traj.obs), np.array(obs), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(traj.reward), np.array(rew), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(traj.done) > 0.5, np.array(term))
    q, v = _qpos_qvel(task, task.physics_state(traj))
    np.testing.assert_array_equal(np.concatenate([q, v], -1), np.array(qs))  # bit for bit
    if name in ("hopper", "walker2d", "ant", "humanoid", "inverted_pendulum"):
        assert any(term), "random actions should end these episodes: the termination rule went untested"


def test_actions_map_onto_ctrlrange():
    """Actions in [-1, 1] map onto each actuator's range (Humanoid's ±0.4, InvertedPendulum's ±3)."""
    for name in ("humanoid", "inverted_pendulum"):
        task = native.make(name)
        ends = np.asarray(task.ctrl(jnp.array([[-1.0] * task.action_size, [1.0] * task.action_size])))
        np.testing.assert_allclose(ends, task.model.actuator_ctrlrange.T, rtol=1e-6)


def test_vmapped_rollout_is_bitwise_reproducible_and_batch_independent():
    """A vmapped rollout (one callback a step for the whole batch) gives the same bits on a rerun, and each
    env's trajectory is the one it has when stepped alone."""
    task = native.make("hopper")
    keys = jax.random.split(jax.random.key(3), 6)
    acts = jax.vmap(lambda k: _actions(task, k, 50))(keys)
    run = jax.jit(jax.vmap(lambda k, a: _rollout(task, k, a)[1]))
    a, b = run(keys, acts), run(keys, acts)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    alone = jax.jit(lambda k, a: _rollout(task, k, a)[1])(keys[4], acts[4])
    np.testing.assert_array_equal(np.asarray(alone.physics.raw), np.asarray(a.physics.raw[4]))
    np.testing.assert_array_equal(np.asarray(alone.reward), np.asarray(a.reward[4]))


def test_engine_steps_from_several_threads_at_once():
    """The engine's MjData pool: batches stepped from four threads at once (as sweep(devices=...)'s blocks call
    back) give the bits each gives stepped alone."""
    import threading

    task = native.make("halfcheetah")
    e, m = task.engine, task.model
    rng = np.random.default_rng(0)
    starts = [e.reset(m.qpos0 + rng.uniform(-0.1, 0.1, (5, m.nq)), rng.normal(0, 0.1, (5, m.nv)))[0] for _ in range(4)]
    ctrls = rng.uniform(-1, 1, (4, 20, 5, m.nu))

    def run(i, out):
        s = starts[i]
        for u in ctrls[i]:
            s, _ = e.step(s, u)
        out[i] = s

    alone, together = {}, {}
    for i in range(4):
        run(i, alone)
    threads = [threading.Thread(target=run, args=(i, together)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i in range(4):
        np.testing.assert_array_equal(alone[i], together[i])
    assert not np.array_equal(alone[0], alone[1])


@struct.dataclass
class _RunConfig:
    """A sweepable config: a scale on random actions (a leaf), the task static."""

    scale: jax.Array = 1.0
    env: str = struct.field(pytree_node=False, default="halfcheetah")

    def check(self):
        pass


def _sweep_run(cfg, key):
    task = native.make(cfg.env)
    k_reset, k_act = jax.random.split(key)
    s0, traj = _rollout(task, k_reset, cfg.scale * _actions(task, k_act, 30))
    return {"return": jnp.sum(traj.reward), "x": traj.physics.hi["qpos"][-1, 0]}


def test_sweep_chunks_are_bitwise_reproducible():
    """Inside sweep (jit(vmap) over agents; in chunks of 2 through the same compiled call, or all at once):
    the same bits whatever the chunking, so a rerun, of any row alone or in any chunk, gives them too."""
    from ecjax.sweeps import sweep

    cfg = _RunConfig(scale=jnp.float32(1.0))
    grid = {"scale": np.array([0.3, 0.6, 0.9], np.float32)}
    chunked = sweep(_sweep_run, cfg, grid, seeds=2, chunk_size=2)
    whole = sweep(_sweep_run, cfg, grid, seeds=2)
    assert len(chunked) == 6
    for m in ("return", "x"):
        np.testing.assert_array_equal(chunked.metric(m), whole.metric(m))
    assert len(np.unique(chunked.metric("return"))) == 6  # six different agents, not one repeated


_DEVICES_SCRIPT = textwrap.dedent("""
    import os, sys
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    import jax, numpy as np
    sys.path.insert(0, sys.argv[1])
    from test_mujoco_native import _RunConfig, _sweep_run
    from ecjax.sweeps import sweep
    grid = {"scale": np.array([0.3, 0.6, 0.9], np.float32)}
    cfg = _RunConfig(scale=np.float32(1.0))
    out = {d: sweep(_sweep_run, cfg, grid, seeds=2, devices=d).metric("return") for d in (None, 2)}
    assert len(jax.devices()) == 2
    np.save(sys.argv[2], np.stack([out[None], out[2]]))
""")


@pytest.mark.slow
def test_sweep_on_two_host_devices_matches_one(tmp_path):
    """sweep(devices=2) (shard_map: each device's block calls back from its own thread, at the same time)
    gives the rows of the one-device sweep, bit for bit."""
    out = tmp_path / "r.npy"
    subprocess.run([sys.executable, "-c", _DEVICES_SCRIPT, os.path.dirname(__file__), str(out)], check=True,
                   timeout=600)
    one, two = np.load(out)
    np.testing.assert_array_equal(one, two)
    assert len(np.unique(one)) == 6


@pytest.mark.slow
@pytest.mark.parametrize("name, T, tol64, tol32", [("inverted_pendulum", 20, (1e-12, 1e-12), (1e-5, 1e-5)),
                                                   ("halfcheetah", 20, (1e-6, 1e-5), (1e-3, 1e-2))])
def test_short_horizon_matches_mjx(name, T, tol64, tol32):
    """MJX on the same model, from the same state and controls: qpos and qvel agree over T env steps to the
    stated (qpos, qvel) tolerance, for MJX in float64 (this test session's x64) or float32.  Measured at 20
    steps, float64: InvertedPendulum 1.3e-15 and 4e-15, HalfCheetah (contacts; MJX's solver is not MuJoCo's)
    7e-9 and 1.6e-7; float32: 8e-7 and 2.4e-6, 1.5e-4 and 2.7e-3."""
    from mujoco import mjx

    task = native.make(name)
    mx = mjx.put_model(task.model)
    s0 = task.reset(jax.random.key(3))
    q0, v0 = _qpos_qvel(task, task.physics_state(s0))
    d0 = mjx.make_data(mx)  # float64 under jax_enable_x64 (the test session's), float32 otherwise
    d0 = d0.replace(qpos=jnp.asarray(q0, d0.qpos.dtype), qvel=jnp.asarray(v0, d0.qvel.dtype))
    acts = _actions(task, jax.random.key(5), T)

    def mjx_step(d, a):
        d = d.replace(ctrl=task.ctrl(a).astype(d.ctrl.dtype))
        d = jax.lax.fori_loop(0, task.spec.frame_skip, lambda i, d: mjx.step(mx, d), d)
        return d, (d.qpos, d.qvel)

    qx, vx = jax.jit(lambda d, a: jax.lax.scan(mjx_step, d, a)[1])(d0, acts)
    _, traj = jax.jit(lambda k, a: _rollout(task, k, a))(jax.random.key(3), acts)
    qn, vn = _qpos_qvel(task, task.physics_state(traj))
    tol_qpos, tol_qvel = tol64 if d0.qpos.dtype == jnp.float64 else tol32
    assert np.max(np.abs(np.asarray(qx) - qn)) < tol_qpos
    assert np.max(np.abs(np.asarray(vx) - vn)) < tol_qvel
    assert np.max(np.abs(qn[-1] - q0)) > 10 * tol_qpos  # the bodies moved: the comparison is not vacuous


def _one_line_error(fn, *words):
    with pytest.raises(ValueError) as e:
        fn()
    msg = str(e.value)
    assert "\n" not in msg and all(w in msg for w in words), msg


def test_bad_input_is_refused_before_any_work():
    """An unknown task or a wrongly shaped action: one ValueError line naming the argument and what is allowed,
    raised while tracing, before MuJoCo runs."""
    _one_line_error(lambda: control.make("pong", backend="mujoco"), "argument 'env'", "halfcheetah")
    _one_line_error(lambda: native.make("Hopper-v5"), "argument 'env'", "'hopper'")
    _one_line_error(lambda: native.make(["hopper"]), "argument 'env'", "'hopper'")
    _one_line_error(lambda: control.make("hopper", backend="bullet"), "argument 'backend'", "'mujoco'")
    _one_line_error(lambda: control.make("hopper", backend="mujoco", frame_skip=2), "argument 'env_kwargs'")
    task = native.make("halfcheetah")
    calls = []
    step = task.engine.step
    task.engine.step = lambda *a: calls.append(1) or step(*a)
    try:
        s0 = task.reset(jax.random.key(0))
        _one_line_error(lambda: jax.jit(task.step)(s0, jnp.zeros(3)), "argument 'action'", "(6,)", "(3,)")
        _one_line_error(lambda: jax.vmap(task.step)(jax.tree.map(lambda x: x[None], s0), jnp.zeros((1, 7))),
                        "argument 'action'", "(6,)", "(7,)")
        assert calls == []
    finally:
        task.engine.step = step


def test_ddpg_takes_the_backend():
    """ddpg_config(..., backend="mujoco") builds the learner on the native task: its sizes are the task's."""
    from ecjax.deep import ddpg

    cfg = ddpg.ddpg_config("hopper", backend="mujoco", num_steps=256, eval_every=128, learning_starts=64,
                           buffer_size=256)
    task = cfg.env.make() if hasattr(cfg.env, "make") else cfg.env  # ddpg may hold a lazy handle to the task
    assert isinstance(task, native.MujocoTask) and (cfg.obs_size, cfg.action_size) == (11, 3)
    ddpg._check_task(task)  # the learner's own shape check (abstract: nothing runs)
    # HalfCheetah's, Hopper's and Walker2d's default backend is native MuJoCo (control.ENV_BACKENDS); the others'
    # stay Brax's
    for name, obs in (("halfcheetah", 17), ("hopper", 11), ("walker2d", 17)):
        cfg = ddpg.ddpg_config(name, num_steps=256, eval_every=128, learning_starts=64, buffer_size=256)
        made = cfg.env.make() if hasattr(cfg.env, "make") else cfg.env
        assert isinstance(made, native.MujocoTask) and cfg.obs_size == obs
    native_default = {n for n in control.BRAX if control.default_backend(n) == "mujoco"}
    assert native_default == {"halfcheetah", "hopper", "walker2d"}


@pytest.mark.slow
def test_ddpg_trains_on_the_native_task():
    """A short σ-DDPG run on native InvertedPendulum: finite losses, returns within the episode's bounds."""
    from ecjax.deep import ddpg

    cfg = ddpg.ddpg_config("inverted_pendulum", backend="mujoco", num_steps=256, eval_every=128,
                           learning_starts=64, buffer_size=256, eval_envs=2, eval_steps=50)
    out = jax.jit(ddpg.train)(cfg, jax.random.key(0))
    assert np.all(np.isfinite(out["critic_loss"])) and not bool(out["diverged"])
    assert np.all(out["test_return"] >= 1) and np.all(out["test_return"] <= 50)

"""The paper's MuJoCo tasks on native MuJoCo, as jittable, vmappable functions (gymnasium's v5 definitions).

``make(name)`` gives a task with the learners' explicit-state API (:mod:`ecjax.envs.control`):
``reset(key) -> State`` and ``step(state, action) -> State``, actions in ``[-1, 1]^action_size``
(mapped affinely onto the actuators' ``ctrlrange``).  The physics runs in native MuJoCo through
one host call per step for the whole batch (``vmap_method="broadcast_all"``, so under any nesting of ``vmap`` (envs,
agents) it receives every state at once and steps them in one ``mj_step`` loop on one ``MjData`` of a pool): by
default an XLA FFI handler compiled by Numba (:mod:`ecjax.envs.mujoco_kernels`: no Python and no GIL on the call, so
several host devices step at once); ``MujocoTask(name, host_calls="ffi")`` runs the same loop in Python
(:class:`Engine`, through :class:`ecjax.host_call.HostFunction`) and ``host_calls="pure_callback"`` through
``jax.pure_callback`` (:data:`HOST_CALLS`; the same bits every way, tested; the benchmarks compare them).

The physics state crosses as arrays, so a task is a pure function of ``(state, action)``:

* ``Physics.raw``: the exact float64 bits (as ``uint32`` pairs, so that it needs no ``jax_enable_x64``)
  of MuJoCo's state ``(time, qpos, qvel, act, history, plugin, qacc_warmstart)``: everything
  ``mj_step`` reads that the task does not hold fixed.  The warm start is part of it because the
  constraint solver starts from it: without it a step would not be the step gymnasium's env takes.
* ``Physics.hi`` / ``Physics.lo``: each MjData field the observation and reward read, after the step
  (``mj_step`` then ``mj_rnePostConstraint``, as gymnasium's ``do_simulation``), as float32 ``hi`` and
  its residual ``lo = float32(x - hi)``.  Observations use ``hi``; a forward velocity is a difference
  of positions, taken as ``(hi' - hi) + (lo' - lo)``, which keeps the float64 difference's digits.

Observations, rewards and terminations are computed here in JAX from those fields, as gymnasium's v5
envs compute them; the 1,000-step time limit is the learner's (``max_episode_steps``).  ``docs/mujoco.md``
lists where v5 differs from the v2-era tasks of the paper.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import os
import threading
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from ecjax.host_call import HostFunction

# ----------------------------------------------------------------------------------------------- tasks
# Static per task: gymnasium v5's model file, frame skip, reset noise and reward constants, and the MjData
# fields (beyond qpos and qvel) its observation and reward read.


@dataclasses.dataclass(frozen=True)
class Spec:
    """One task as gymnasium v5 defines it (the defaults of its constructor)."""

    xml: str
    frame_skip: int
    reset_noise: float
    qvel_noise: str                       # "uniform" (U(±noise)) or "normal" (noise · N(0, 1))
    fields: tuple[str, ...]               # the MjData fields read, after each step
    obs: Callable                         # (task, Physics) -> obs [O]
    reward_done: Callable                 # (task, Physics before, Physics after, ctrl [nu]) -> (reward, done)


def _delta(before, after, name):
    """``after - before`` of field ``name``, float32, from the float64 values' hi/lo parts."""
    return (after.hi[name] - before.hi[name]) + (after.lo[name] - before.lo[name])


def _ctrl_cost(weight, ctrl):
    return weight * jnp.sum(ctrl**2)


def _within(x, lo, hi):
    # gymnasium's open intervals: lo < x < hi
    return (x > lo) & (x < hi)


def _qvel_clipped_obs(task, p):
    # Hopper, Walker2d: qpos without the x position, qvel clipped to ±10
    return jnp.concatenate([p.hi["qpos"][1:], jnp.clip(p.hi["qvel"], -10.0, 10.0)])


def _cheetah_obs(task, p):
    return jnp.concatenate([p.hi["qpos"][1:], p.hi["qvel"]])


def _cheetah_reward(task, before, after, ctrl):
    # forward_reward_weight 1, ctrl_cost_weight 0.1, no termination
    vx = _delta(before, after, "qpos")[0] / task.dt
    return vx - _ctrl_cost(0.1, ctrl), jnp.zeros((), bool)


def _hopper_reward(task, before, after, ctrl):
    # healthy: every entry of (qpos[2:], qvel) in (-100, 100), z = qpos[1] > 0.7, angle = qpos[2] in (-0.2, 0.2);
    # v5 pays the healthy reward only while healthy, and terminates when unhealthy.
    q, v = after.hi["qpos"], after.hi["qvel"]
    state = jnp.concatenate([q[2:], v])
    healthy = jnp.all(_within(state, -100.0, 100.0)) & (q[1] > 0.7) & _within(q[2], -0.2, 0.2)
    vx = _delta(before, after, "qpos")[0] / task.dt
    return vx + healthy.astype(jnp.float32) - _ctrl_cost(1e-3, ctrl), ~healthy


def _walker_reward(task, before, after, ctrl):
    q = after.hi["qpos"]
    healthy = _within(q[1], 0.8, 2.0) & _within(q[2], -1.0, 1.0)
    vx = _delta(before, after, "qpos")[0] / task.dt
    return vx + healthy.astype(jnp.float32) - _ctrl_cost(1e-3, ctrl), ~healthy


def _ant_obs(task, p):
    # qpos without x, y; qvel; the external contact forces of every body but the world, clipped to ±1
    cf = jnp.clip(p.hi["cfrc_ext"].reshape(-1, 6)[1:], -1.0, 1.0)
    return jnp.concatenate([p.hi["qpos"][2:], p.hi["qvel"], cf.reshape(-1)])


def _ant_reward(task, before, after, ctrl):
    # x velocity of the torso (body 1, "main_body"), healthy while finite and 0.2 <= z <= 1.0 (closed),
    # ctrl cost 0.5 Σu², contact cost 5e-4 Σ clip(cfrc_ext, ±1)²
    q, v = after.hi["qpos"], after.hi["qvel"]
    healthy = jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(v)) & (q[2] >= 0.2) & (q[2] <= 1.0)
    vx = _delta(before, after, "xpos").reshape(-1, 3)[1, 0] / task.dt
    contact = 5e-4 * jnp.sum(jnp.clip(after.hi["cfrc_ext"], -1.0, 1.0) ** 2)
    return vx + healthy.astype(jnp.float32) - _ctrl_cost(0.5, ctrl) - contact, ~healthy


def _humanoid_obs(task, p):
    h = p.hi
    # each per-body field without the world body: cinert [nbody, 10], cvel and cfrc_ext [nbody, 6]
    body = lambda name, k: h[name].reshape(-1, k)[1:].reshape(-1)
    return jnp.concatenate([h["qpos"][2:], h["qvel"], body("cinert", 10), body("cvel", 6), h["qfrc_actuator"][6:],
                            body("cfrc_ext", 6)])


def _humanoid_reward(task, before, after, ctrl):
    # forward reward 1.25 · the x velocity of the mass centre (Σ m_b xipos_b / Σ m_b), healthy 5 while
    # 1 < z < 2, ctrl cost 0.1 Σu², contact cost min(5e-7 Σ cfrc_ext², 10)
    mass = task.body_mass
    vx = jnp.sum(mass * _delta(before, after, "xipos").reshape(-1, 3)[:, 0]) / jnp.sum(mass) / task.dt
    z = after.hi["qpos"][2]
    healthy = _within(z, 1.0, 2.0)
    contact = jnp.minimum(5e-7 * jnp.sum(after.hi["cfrc_ext"] ** 2), 10.0)
    return 1.25 * vx + 5.0 * healthy.astype(jnp.float32) - _ctrl_cost(0.1, ctrl) - contact, ~healthy


def _pendulum_obs(task, p):
    return jnp.concatenate([p.hi["qpos"], p.hi["qvel"]])


def _pendulum_reward(task, before, after, ctrl):
    # terminated once the observation is not finite or the pole leaves |angle| <= 0.2; v5 pays 1 per step
    # survived and 0 on the terminating step
    obs = _pendulum_obs(task, after)
    terminated = ~jnp.all(jnp.isfinite(obs)) | (jnp.abs(obs[1]) > 0.2)
    return (~terminated).astype(jnp.float32), terminated


SPECS = {
    "halfcheetah": Spec("half_cheetah.xml", 5, 0.1, "normal", ("qpos", "qvel"), _cheetah_obs, _cheetah_reward),
    "hopper": Spec("hopper.xml", 4, 5e-3, "uniform", ("qpos", "qvel"), _qvel_clipped_obs, _hopper_reward),
    "walker2d": Spec("walker2d_v5.xml", 4, 5e-3, "uniform", ("qpos", "qvel"), _qvel_clipped_obs, _walker_reward),
    "ant": Spec("ant.xml", 5, 0.1, "normal", ("qpos", "qvel", "xpos", "cfrc_ext"), _ant_obs, _ant_reward),
    "humanoid": Spec("humanoid.xml", 5, 1e-2, "uniform",
                     ("qpos", "qvel", "xipos", "cinert", "cvel", "qfrc_actuator", "cfrc_ext"),
                     _humanoid_obs, _humanoid_reward),
    "inverted_pendulum": Spec("inverted_pendulum.xml", 2, 1e-2, "uniform", ("qpos", "qvel"), _pendulum_obs,
                              _pendulum_reward),
}
NAMES = tuple(SPECS)
#: gymnasium's id of each task (the oracle the tests compare against)
GYMNASIUM_IDS = {"halfcheetah": "HalfCheetah-v5", "hopper": "Hopper-v5", "walker2d": "Walker2d-v5",
                 "ant": "Ant-v5", "humanoid": "Humanoid-v5", "inverted_pendulum": "InvertedPendulum-v5"}


def asset_path(xml: str) -> str:
    """The path of one of gymnasium's MJCF files (gymnasium ships them; it is imported for nothing else)."""
    import importlib.util

    spec = importlib.util.find_spec("gymnasium")
    if spec is None or spec.origin is None:
        raise ImportError("the native MuJoCo tasks read gymnasium's MJCF files: pip install gymnasium")
    return os.path.join(os.path.dirname(spec.origin), "envs", "mujoco", "assets", xml)


# ---------------------------------------------------------------------------------------------- engine
# What crosses into and out of a step: every part of MuJoCo's state mj_step reads and advances, except the
# inputs the task holds fixed (ctrl is set from the action each step; applied forces and mocap stay zero).
STATE_SPEC = int(mujoco.mjtState.mjSTATE_FULLPHYSICS) | int(mujoco.mjtState.mjSTATE_WARMSTART)
#: how jitted code calls MuJoCo (``MujocoTask(host_calls=...)``): ``"compiled"`` (the default), handlers compiled by
#: Numba (:mod:`ecjax.envs.mujoco_kernels`: no Python, no GIL); ``"ffi"``, :class:`Engine` in Python through
#: :class:`ecjax.host_call.HostFunction`; ``"pure_callback"``, the same through ``jax.pure_callback``
HOST_CALLS = ("compiled", "ffi", "pure_callback")


class Engine:
    """Native MuJoCo for one model: batched reset and step on float64 state rows, in numpy.

    Holds the compiled ``MjModel`` and a pool of ``MjData``, one taken for each call (under ``sweep(devices=...)``
    each host device's block calls at the same time, from its own thread).  Every function takes and returns arrays
    with any leading batch shape ``[...]``.
    """

    def __init__(self, model: mujoco.MjModel, frame_skip: int, fields: tuple[str, ...]):
        self.model, self.frame_skip, self.fields = model, int(frame_skip), tuple(fields)
        self.state_spec = STATE_SPEC
        self.nstate = mujoco.mj_stateSize(model, STATE_SPEC)
        probe = mujoco.MjData(model)
        self.shapes = {f: (int(np.asarray(getattr(probe, f)).size),) for f in self.fields}
        # cfrc_ext (and cacc, cfrc_int) are computed only by mj_rnePostConstraint, which gymnasium calls after
        # every step; it changes nothing mj_step reads, so tasks that do not read them skip it.
        self.rne = "cfrc_ext" in self.fields
        # Not a threading.local: XLA runs callbacks on its own threads, whose Python thread state is torn down
        # after each call, and an MjData freed there crashes the interpreter.  The pool's MjData live as long as
        # the engine, and one call holds one at a time.
        self._lock = threading.Lock()
        self._pool: list[mujoco.MjData] = []

    @contextlib.contextmanager
    def _data(self):
        with self._lock:
            d = self._pool.pop() if self._pool else mujoco.MjData(self.model)
        try:
            yield d
        finally:
            with self._lock:
                self._pool.append(d)

    def _read(self, d, out, i):
        for f in self.fields:
            out[f][i] = np.asarray(getattr(d, f)).reshape(-1)

    def _outputs(self, n):
        return np.empty((n, self.nstate)), {f: np.empty((n, *s)) for f, s in self.shapes.items()}

    def reset(self, qpos: np.ndarray, qvel: np.ndarray):
        """``qpos [..., nq]``, ``qvel [..., nv]`` -> ``(state [..., nstate], {field: [..., size]})``: gymnasium's
        reset (``mj_resetData``, set qpos and qvel, ``mj_forward``)."""
        batch = qpos.shape[:-1]
        qp, qv = qpos.reshape(-1, self.model.nq), qvel.reshape(-1, self.model.nv)
        m = self.model
        state, fields = self._outputs(qp.shape[0])
        with self._data() as d:
            for i in range(qp.shape[0]):
                mujoco.mj_resetData(m, d)
                d.qpos[:], d.qvel[:] = qp[i], qv[i]
                mujoco.mj_forward(m, d)
                mujoco.mj_getState(m, d, state[i], STATE_SPEC)
                self._read(d, fields, i)
        return state.reshape(*batch, -1), {f: v.reshape(*batch, -1) for f, v in fields.items()}

    def step(self, state: np.ndarray, ctrl: np.ndarray):
        """``state [..., nstate]``, ``ctrl [..., nu]`` -> the state and fields after ``frame_skip`` substeps
        (``mj_step``, then ``mj_rnePostConstraint`` where a field needs it, as gymnasium's ``do_simulation``)."""
        batch = state.shape[:-1]
        st, u = state.reshape(-1, self.nstate), ctrl.reshape(-1, self.model.nu)
        m = self.model
        new, fields = self._outputs(st.shape[0])
        with self._data() as d:
            for i in range(st.shape[0]):
                mujoco.mj_setState(m, d, st[i], STATE_SPEC)
                d.ctrl[:] = u[i]
                mujoco.mj_step(m, d, nstep=self.frame_skip)
                if self.rne:
                    mujoco.mj_rnePostConstraint(m, d)
                mujoco.mj_getState(m, d, new[i], STATE_SPEC)
                self._read(d, fields, i)
        return new.reshape(*batch, -1), {f: v.reshape(*batch, -1) for f, v in fields.items()}


def _to_bits(x: np.ndarray) -> np.ndarray:
    """float64 ``[..., n]`` -> its bits, uint32 ``[..., 2n]`` (JAX carries them without x64)."""
    return np.ascontiguousarray(x, np.float64).view(np.uint32)


def _from_bits(b) -> np.ndarray:
    return np.ascontiguousarray(b, np.uint32).view(np.float64)


def _split(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float64 -> (hi, lo) float32 with hi + lo = x to about 48 bits."""
    hi = x.astype(np.float32)
    with np.errstate(invalid="ignore"):
        lo = (x - hi.astype(np.float64)).astype(np.float32)
    return hi, lo


# ---------------------------------------------------------------------------------------------- the env
@struct.dataclass
class Physics:
    """The physics part of a :class:`State` (see the module docstring).

    ``raw [2·nstate]`` uint32 (float64 bits of MuJoCo's state); ``hi``, ``lo``: ``{field: [size]}`` float32.
    """

    raw: jax.Array
    hi: dict
    lo: dict


@struct.dataclass
class State:
    """``obs [O]`` float32, ``reward`` and ``done`` (1.0 on a termination) float32 scalars, ``physics``."""

    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    physics: Physics


class MujocoTask:
    """One task of :data:`SPECS` on native MuJoCo: ``reset(key)``, ``step(state, action)``,
    ``observation_size``, ``action_size`` (all jittable and vmappable; see the module docstring)."""

    def __init__(self, name: str, host_calls: str = "compiled"):
        if host_calls not in HOST_CALLS:
            raise ValueError(f"argument 'host_calls' must be one of {list(HOST_CALLS)}; got {host_calls!r}")
        self.name, self.spec, self.host_calls = name, SPECS[name], host_calls
        self.model = mujoco.MjModel.from_xml_path(asset_path(self.spec.xml))
        self.engine = Engine(self.model, self.spec.frame_skip, self.spec.fields)
        e = self.engine
        self._host_reset = lambda qp, qv: self._host(e.reset, np.asarray(qp, np.float64), np.asarray(qv, np.float64))
        self._host_step = lambda raw, u: self._host(e.step, _from_bits(raw), np.asarray(u, np.float64))
        if host_calls == "ffi":
            self._ffi = {"reset": HostFunction(self._host_reset, f"mujoco.{name}.reset"),
                         "step": HostFunction(self._host_step, f"mujoco.{name}.step")}
        elif host_calls == "compiled":
            from ecjax.envs import mujoco_kernels  # Numba, imported only here

            self._kernel = mujoco_kernels.Kernel(self.engine)
        self.dt = float(self.model.opt.timestep) * self.spec.frame_skip
        self.action_size = int(self.model.nu)
        lo, hi = self.model.actuator_ctrlrange.T
        self.ctrl_low, self.ctrl_high = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
        self.qpos0 = np.asarray(self.model.qpos0, np.float32)
        self.body_mass = jnp.asarray(self.model.body_mass, jnp.float32)
        self._reset_shape = jax.eval_shape(self.reset, jax.random.key(0))
        self.observation_size = int(self._reset_shape.obs.shape[-1])

    def abstract_reset(self):
        """``jax.eval_shape(reset)`` (what ddpg's config checks read)."""
        return self._reset_shape

    _argument_dtypes = {"reset": (jnp.float32, jnp.float32), "step": (jnp.uint32, jnp.float32)}

    # The two host calls: shapes of one env; under vmap JAX adds the batch axes ("broadcast_all").
    def _physics_shapes(self):
        width = sum(size for size, in self.engine.shapes.values())
        f32 = jax.ShapeDtypeStruct((width,), jnp.float32)
        return jax.ShapeDtypeStruct((2 * self.engine.nstate,), jnp.uint32), f32, f32

    def _host(self, fn, *args):
        # Every field in one row of hi and one of lo: each array crossing the bridge costs it a few µs a call.
        state, fields = fn(*args)
        hi, lo = _split(np.concatenate([fields[f] for f in self.engine.fields], axis=-1))
        return _to_bits(state), hi, lo

    def _physics(self, which: str, *args) -> Physics:
        """One engine call from jitted code (``which``: ``"reset"`` or ``"step"``), batched as ``broadcast_all``."""
        shapes = self._physics_shapes()
        fn = self._host_reset if which == "reset" else self._host_step
        on_host = lambda *xs: jax.pure_callback(fn, shapes, *xs, vmap_method="broadcast_all")
        if self.host_calls == "ffi":
            raw, hi, lo = self._ffi[which](shapes, *args)
        elif self.host_calls == "compiled":
            # The kernels read their arguments as these dtypes; off the CPU the data goes through the host.
            args = [jnp.asarray(x, d) for x, d in zip(args, self._argument_dtypes[which])]
            raw, hi, lo = jax.lax.platform_dependent(*args, cpu=lambda *xs: self._kernel(which, shapes, *xs),
                                                     default=on_host)
        else:
            raw, hi, lo = on_host(*args)
        return Physics(raw=raw, hi=self._fields(hi), lo=self._fields(lo))

    def _fields(self, packed: jax.Array) -> dict:
        """``[..., Σ sizes]`` -> ``{field: [..., size]}``, in ``Engine.fields`` order."""
        out, start = {}, 0
        for f in self.engine.fields:
            (size,) = self.engine.shapes[f]
            out[f], start = packed[..., start:start + size], start + size
        return out

    def ctrl(self, action: jax.Array) -> jax.Array:
        """``[-1, 1]^nu`` -> the actuators' ``ctrlrange``, affinely.

        Every task here has symmetric ranges, so this is one multiply by the half-width (exactly the action
        where the range is ``[-1, 1]``): one rounding, the same under ``jit`` as eagerly or in numpy, so a
        test can hand gymnasium the very controls MuJoCo got."""
        if np.all(self.ctrl_low == -self.ctrl_high):
            half = 0.5 * (self.ctrl_high - self.ctrl_low)
            return action if np.all(half == 1.0) else action * half
        return self.ctrl_low + (action + 1.0) * (0.5 * (self.ctrl_high - self.ctrl_low))

    def reset(self, key) -> State:
        """gymnasium's reset: ``qpos0 + U(±noise)``, ``qvel`` as :attr:`Spec.qvel_noise`, then ``mj_forward``."""
        s, m = self.spec, self.model
        k_pos, k_vel = jax.random.split(key)
        qpos = self.qpos0 + jax.random.uniform(k_pos, (m.nq,), jnp.float32, -s.reset_noise, s.reset_noise)
        if s.qvel_noise == "normal":
            qvel = s.reset_noise * jax.random.normal(k_vel, (m.nv,), jnp.float32)
        else:
            qvel = jax.random.uniform(k_vel, (m.nv,), jnp.float32, -s.reset_noise, s.reset_noise)
        p = self._physics("reset", qpos, qvel)
        zero = jnp.zeros((), jnp.float32)
        return State(obs=s.obs(self, p).astype(jnp.float32), reward=zero, done=zero, physics=p)

    def step(self, state: State, action: jax.Array) -> State:
        """``frame_skip`` MuJoCo substeps at ``ctrl(action)``; gymnasium v5's observation, reward, termination."""
        if tuple(jnp.shape(action)) != (self.action_size,):
            raise ValueError(f"argument 'action' must have shape ({self.action_size},) for {self.name!r} (one "
                             f"env; vmap for a batch); got {tuple(jnp.shape(action))}")
        ctrl = self.ctrl(jnp.asarray(action, jnp.float32))
        p = self._physics("step", state.physics.raw, ctrl)
        reward, done = self.spec.reward_done(self, state.physics, p, ctrl)
        return State(obs=self.spec.obs(self, p).astype(jnp.float32), reward=jnp.asarray(reward, jnp.float32),
                     done=jnp.asarray(done, jnp.float32), physics=p)

    def physics_state(self, state: State) -> np.ndarray:
        """The float64 MuJoCo state rows of a (batched) :class:`State`, ``[..., nstate]`` (layout ``STATE_SPEC``)."""
        return _from_bits(np.asarray(state.physics.raw))


def make(name: str) -> MujocoTask:
    """The native MuJoCo task ``name`` (one of :data:`NAMES`); cached, so a task is compiled once a process."""
    if not isinstance(name, str) or name not in SPECS:
        raise ValueError(f"argument 'env' must be one of {list(NAMES)} for backend 'mujoco'; got {name!r}")
    return _make(name)


@functools.lru_cache(maxsize=None)
def _make(name: str) -> MujocoTask:
    return MujocoTask(name)

"""ecjax.envs.mujoco_kernels: native MuJoCo's reset and step as XLA FFI handlers compiled by Numba.

The same bits as the Python engine through either Python bridge; calls from several threads at once sharing a pool
of MjData, a pool of one included; XLA's handshake and a foreign FFI API version answered from fabricated call
frames; the struct offsets checked against ecjax.host_call's ctypes mirrors."""

import ctypes
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecjax import host_call
from ecjax.envs import mujoco as native
from ecjax.envs import mujoco_kernels as kernels


def _rollout(task, keys, steps):
    """Reset, then ``steps`` random actions, over a batch ``keys [A, E]`` (nested vmap: agents and envs)."""
    def one(key):
        def body(s, k):
            s = task.step(s, jax.random.uniform(k, (task.action_size,), jnp.float32, -1.0, 1.0))
            return s, (s.physics.raw, s.obs, s.reward, s.done, s.physics.hi, s.physics.lo)
        s0 = task.reset(key)
        return (s0.physics.raw, s0.obs, s0.physics.hi, s0.physics.lo), jax.lax.scan(body, s0, jax.random.split(key,
                                                                                                            steps))[1]
    return jax.jit(jax.vmap(jax.vmap(one)))(keys)


@pytest.mark.parametrize("name", ["hopper", "ant", "humanoid"])
def test_every_bridge_gives_the_same_bits(name):
    """Compiled kernels (the default), the Python engine through the FFI bridge and through jax.pure_callback:
    the same reset states and fields, and after each step the same states, observations, rewards, terminations
    and fields, bit for bit (Hopper terminates; Ant and Humanoid read mj_rnePostConstraint's contact forces)."""
    assert native.make(name).host_calls == "compiled"
    keys = jax.random.split(jax.random.key(7), 6).reshape(2, 3)
    runs = [_rollout(native.make(name), keys, 25)]
    runs += [_rollout(native.MujocoTask(name, host_calls=h), keys, 25) for h in ("ffi", "pure_callback")]
    for other in runs[1:]:
        for a, b in zip(jax.tree.leaves(runs[0]), jax.tree.leaves(other)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    rewards = np.asarray(runs[0][1][2])
    assert rewards.shape == (2, 3, 25) and len(np.unique(rewards)) > 100  # every env moved its own way


def _kernel_calls(kernel, engine, nstate, starts, ctrls):
    """Steps each batch of ``starts [B, n, 2·nstate]`` along ``ctrls [B, T, n, nu]`` through ``kernel`` in one
    jitted scan per batch, each batch from its own Python thread at once; the final raw states ``[B, n, ...]``."""
    width = sum(size for size, in engine.shapes.values())
    shapes = (jax.ShapeDtypeStruct((2 * nstate,), jnp.uint32), jax.ShapeDtypeStruct((width,), jnp.float32),
              jax.ShapeDtypeStruct((width,), jnp.float32))

    @jax.jit
    def run(raw, u):
        step = jax.vmap(lambda r, c: kernel("step", shapes, r, c)[0])
        return jax.lax.scan(lambda r, c: (step(r, c), None), raw, u)[0]

    jax.block_until_ready(run(starts[0], ctrls[0]))  # compiled before the threads start
    out = [None] * len(starts)

    def call(i):
        out[i] = np.asarray(run(starts[i], ctrls[i]))

    threads = [threading.Thread(target=call, args=(i,)) for i in range(len(starts))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return np.stack(out), np.stack([np.asarray(run(s, c)) for s, c in zip(starts, ctrls)])


@pytest.mark.parametrize("slots", [1, 3])
def test_calls_at_once_share_the_pool(slots):
    """Four threads calling at once through a kernel of ``slots`` MjData (one: each call waits its turn): each
    batch ends where it ends called alone, and where the Python engine takes it."""
    task = native.make("halfcheetah")
    e, m = task.engine, task.model
    kernel = kernels.Kernel(e, slots=slots)
    rng = np.random.default_rng(slots)
    starts = [e.reset(m.qpos0 + rng.uniform(-0.1, 0.1, (5, m.nq)), rng.normal(0, 0.1, (5, m.nv)))[0]
              for _ in range(4)]
    ctrls = rng.uniform(-1, 1, (4, 30, 5, m.nu)).astype(np.float32)
    together, alone = _kernel_calls(kernel, e, e.nstate, [s.view(np.uint32) for s in starts], ctrls)
    np.testing.assert_array_equal(together, alone)
    for i in range(4):
        s = starts[i]
        for u in ctrls[i]:
            s, _ = e.step(s, u.astype(np.float64))
        np.testing.assert_array_equal(together[i], s.view(np.uint32))
    assert not np.array_equal(together[0], together[1])


def test_offsets_match_host_calls_mirrors():
    """The handlers' literal offsets in XLA's structs are those of ecjax.host_call's ctypes mirrors; a kernel whose
    offsets differ is refused when made, before any call."""
    assert kernels._LAYOUT == host_call.ffi_layout()
    engine = native.make("hopper").engine
    saved = dict(kernels._LAYOUT)
    try:
        kernels._LAYOUT["frame.attrs.attrs"] += 8
        with pytest.raises(RuntimeError, match=r"offsets in XLA's FFI structs differ .* \['frame.attrs.attrs'\]"):
            kernels.Kernel(engine)
    finally:
        kernels._LAYOUT.clear()
        kernels._LAYOUT.update(saved)
    with pytest.raises(ValueError, match="argument 'slots' must be >= 1; got 0"):
        kernels.Kernel(engine, slots=0)


# Fabricated call frames, laid out by ecjax.host_call's ctypes mirrors of xla/ffi/api/c_api.h.
_call = ctypes.CFUNCTYPE(ctypes.c_int64, ctypes.c_int64)


def test_the_handshake_is_answered():
    """XLA's first call carries the metadata extension: the handler writes the API version it reads (0.3) and no
    traits, and steps nothing."""
    meta = host_call._Metadata(ctypes.sizeof(host_call._Metadata), host_call._ApiVersion(), 7, 0)
    ext = host_call._MetadataExtension(host_call._ExtensionBase(ctypes.sizeof(host_call._MetadataExtension), 1, None),
                                       ctypes.pointer(meta))
    frame = host_call._CallFrame()
    frame.extension_start = ctypes.cast(ctypes.pointer(ext), ctypes.POINTER(host_call._ExtensionBase))
    for handler in (kernels._reset_handler, kernels._step_handler):
        meta.api_version.major_version, meta.api_version.minor_version, meta.traits = -1, -1, 7
        assert _call(handler.address)(ctypes.addressof(frame)) == 0
        assert (meta.api_version.major_version, meta.api_version.minor_version, meta.traits) == (0, 3, 0)


def test_another_ffi_api_is_an_error():
    """An executing call from an XLA whose FFI API has another major version returns the error XLA's
    ``error_create`` makes of a message naming the version; a stage other than execute does nothing."""
    kernel = kernels.Kernel(native.make("hopper").engine, slots=1)
    made = []

    @ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.POINTER(host_call._ErrorCreateArgs))
    def error_create(args):
        made.append((args.contents.message.decode(), args.contents.errc))
        return 4242

    api = host_call._Api(ctypes.sizeof(host_call._Api), None, host_call._ApiVersion(24, None, 1, 0), None,
                         ctypes.cast(error_create, host_call._ErrorCreate))
    value = ctypes.c_uint64(kernel.context.ctypes.data)
    scalar = host_call._Scalar(9, ctypes.cast(ctypes.pointer(value), ctypes.c_void_p))
    items = (ctypes.c_void_p * 1)(ctypes.cast(ctypes.pointer(scalar), ctypes.c_void_p))
    frame = host_call._CallFrame()
    frame.api = ctypes.pointer(api)
    frame.attrs.size, frame.attrs.attrs = 1, ctypes.cast(items, ctypes.POINTER(ctypes.c_void_p))
    frame.stage = 1  # instantiate: nothing to do
    assert _call(kernels._step_handler.address)(ctypes.addressof(frame)) == 0 and made == []
    frame.stage = 3  # execute
    assert _call(kernels._step_handler.address)(ctypes.addressof(frame)) == 4242
    assert made == [("XLA's FFI API is not 0.x, which ecjax.envs.mujoco_kernels reads", 13)]
    assert kernel.flags.tolist() == [0]  # no MjData was taken


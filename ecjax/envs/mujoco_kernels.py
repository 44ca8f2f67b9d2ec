"""MuJoCo's batched reset and step as XLA FFI handlers compiled by Numba: no Python and no GIL on the call.

:class:`ecjax.envs.mujoco.Engine` steps each env from Python, and the bridge into it
(:class:`ecjax.host_call.HostFunction`) is Python too: every call takes the GIL, so two host devices of one process
step their envs partly one at a time (a σ-DDPG sweep on HalfCheetah ran 1.4× faster with two processes than with two
devices; ``docs/studies/performance.md``, "Host calls to MuJoCo").  Here the two handlers XLA calls are machine code:
Numba compiles them (``numba.cfunc``, cached on disk) from the loop below, which reads XLA's call frame
(``xla/ffi/api/c_api.h``, API 0.x, as :mod:`ecjax.host_call` mirrors it) and calls MuJoCo's C API in the very
library the ``mujoco`` package loaded, through function pointers.  Per env the calls are those of ``Engine``
(``mj_setState``, ``ctrl``, ``frame_skip`` × ``mj_step``, ``mj_rnePostConstraint`` where a field needs it,
``mj_getState``; a reset: ``mj_resetData``, ``qpos``, ``qvel``, ``mj_forward``), so the numbers are the same bits
(tests/test_mujoco_kernels.py checks them against ``Engine`` through both Python bridges; tests/test_mujoco_native.py
against gymnasium).

The two handlers are registered once a process (:data:`TARGETS`).  A :class:`Kernel` holds, for one model, a context:
an int64 array whose address the call carries as its FFI attribute ``engine``: the model, the task's sizes, MuJoCo's
function addresses, a pool of ``MjData`` with the addresses of the fields read.  A call takes a free ``MjData`` of the
pool with an atomic compare-and-swap (XLA may run calls of several devices at once) and gives it back when done; the
pool has one per core and two more, and a call that finds none free waits for one.

Inputs and outputs, one env (under ``vmap`` with ``vmap_method="broadcast_all"`` the batch axes lead each of them):
reset ``(qpos [nq] f32, qvel [nv] f32) -> (raw [2·nstate] u32, hi [W] f32, lo [W] f32)``; step
``(raw [2·nstate] u32, ctrl [nu] f32) -> (raw, hi, lo)``; ``raw`` is the float64 state (``mujoco.STATE_SPEC``) as
uint32 pairs, ``hi``/``lo`` every field read (in ``Engine.fields`` order) split as float32 ``hi`` and
``lo = float32(x - hi)``.
"""

from __future__ import annotations

import ctypes
import glob
import os

import jax
import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from ecjax.host_call import FFI_MAJOR, FFI_MINOR, ffi_layout, register_cpu_handler

# -------------------------------------------------------------------------------------------- context
# The context, int64 words: the header, then per MjData of the pool _PER_SLOT + nfields addresses (the MjData, its
# ctrl, qpos, qvel, then each field read), then the fields' sizes.
(_MODEL, _FRAME_SKIP, _RNE, _NSTATE, _NQ, _NV, _NU, _NFIELDS, _SLOTS, _FLAGS, _SPEC, _MESSAGE,
 _MJ_STEP, _MJ_FORWARD, _MJ_RESET, _MJ_RNE, _MJ_SET, _MJ_GET, _HEADER) = range(19)
_FUNCTIONS = {_MJ_STEP: "mj_step", _MJ_FORWARD: "mj_forward", _MJ_RESET: "mj_resetData",
              _MJ_RNE: "mj_rnePostConstraint", _MJ_SET: "mj_setState", _MJ_GET: "mj_getState"}
_PER_SLOT = 4

# XLA's structs (xla/ffi/api/c_api.h, API 0.x): the byte offsets read, literal so that Numba's cache follows this
# file; Kernel checks them against ecjax.host_call's ctypes mirrors (ffi_layout) before a handler can run.
_LAYOUT = {
    "frame.extension_start": 8, "frame.api": 16, "frame.stage": 32, "frame.args.items": 72, "frame.rets.items": 112,
    "frame.attrs.attrs": 160, "buffer.data": 24, "buffer.rank": 32, "buffer.dims": 40, "extension.type": 8,
    "metadata_extension.metadata": 24, "metadata.api_version.major_version": 24,
    "metadata.api_version.minor_version": 28, "metadata.traits": 32, "api.api_version.major_version": 32,
    "api.error_create": 48, "scalar.value": 8, "error_create_args.size": 32, "error_create_args.message": 16,
    "error_create_args.errc": 24,
}
# by name, so that the constants cannot follow the dict's order
_FRAME_EXT, _FRAME_API, _FRAME_STAGE = (_LAYOUT[k] for k in ("frame.extension_start", "frame.api", "frame.stage"))
_ARGS_ITEMS, _RETS_ITEMS, _ATTRS = (_LAYOUT[k] for k in ("frame.args.items", "frame.rets.items", "frame.attrs.attrs"))
_BUFFER_DATA, _BUFFER_RANK, _BUFFER_DIMS = (_LAYOUT[k] for k in ("buffer.data", "buffer.rank", "buffer.dims"))
_EXT_TYPE, _EXT_METADATA = _LAYOUT["extension.type"], _LAYOUT["metadata_extension.metadata"]
_META_MAJOR, _META_MINOR, _META_TRAITS = (_LAYOUT[f"metadata.{k}"] for k in ("api_version.major_version",
                                                                               "api_version.minor_version", "traits"))
_API_MAJOR, _API_ERROR_CREATE = _LAYOUT["api.api_version.major_version"], _LAYOUT["api.error_create"]
_SCALAR_VALUE = _LAYOUT["scalar.value"]
_ERROR_ARGS_SIZE, _ERROR_ARGS_MESSAGE, _ERROR_ARGS_ERRC = (_LAYOUT[f"error_create_args.{k}"]
                                                           for k in ("size", "message", "errc"))
_METADATA_EXTENSION, _EXECUTE, _ERROR_INTERNAL = 1, 3, 13


def _library() -> ctypes.CDLL:
    """The MuJoCo library the ``mujoco`` package loaded (the same file: one copy of MuJoCo in the process)."""
    import mujoco

    here = os.path.dirname(mujoco.__file__)
    found = sorted(glob.glob(os.path.join(here, "libmujoco.so*")) + glob.glob(os.path.join(here, "libmujoco*.dylib"))
                   + glob.glob(os.path.join(here, "mujoco.dll")))
    if not found:
        raise ImportError(f"MuJoCo's shared library was not found next to the mujoco package ({here}); use "
                          "MujocoTask(name, host_calls='ffi')")
    return ctypes.CDLL(found[0])


# ----------------------------------------------------------------------------------- memory and calls
# Numba intrinsics: an int64 address as a typed pointer, an atomic take / give of a pool flag, and calls to C
# functions at an address (pointers passed as int64, which is how the ABI passes them).
_i8p, _i32, _i64 = ir.IntType(8).as_pointer(), ir.IntType(32), ir.IntType(64)


def _pointer_to(nbtype):
    @intrinsic
    def as_pointer(typingctx, addr):
        def codegen(context, builder, signature, args):
            return builder.inttoptr(args[0], context.get_value_type(signature.return_type))
        return types.CPointer(nbtype)(addr), codegen
    return as_pointer


_words, _ints, _f64s, _f32s = (_pointer_to(t) for t in (types.int64, types.int32, types.float64, types.float32))


@intrinsic
def _take(typingctx, addr):
    """Atomically 0 -> 1 at the int64 at ``addr``; true if it was 0 (the caller holds it now)."""
    def codegen(context, builder, signature, args):
        old = builder.cmpxchg(builder.inttoptr(args[0], _i64.as_pointer()), _i64(0), _i64(1), "acq_rel", "monotonic")
        return builder.extract_value(old, 1)
    return types.boolean(addr), codegen


@intrinsic
def _give(typingctx, addr):
    """Atomically 0 at ``addr``, after (release) everything the holder wrote."""
    def codegen(context, builder, signature, args):
        builder.store_atomic(_i64(0), builder.inttoptr(args[0], _i64.as_pointer()), "release", 8)
        return context.get_dummy_value()
    return types.void(addr), codegen


@intrinsic
def _call_md(typingctx, fn, m, d):
    """``void fn(const mjModel*, mjData*)``: mj_step, mj_forward, mj_resetData, mj_rnePostConstraint."""
    def codegen(context, builder, signature, args):
        f = builder.inttoptr(args[0], ir.FunctionType(ir.VoidType(), [_i8p, _i8p]).as_pointer())
        builder.call(f, [builder.inttoptr(a, _i8p) for a in args[1:]])
        return context.get_dummy_value()
    return types.void(fn, m, d), codegen


@intrinsic
def _call_state(typingctx, fn, m, d, state, spec):
    """``void fn(const mjModel*, mjData*, mjtNum* state, int spec)``: mj_setState, mj_getState."""
    def codegen(context, builder, signature, args):
        f = builder.inttoptr(args[0], ir.FunctionType(ir.VoidType(), [_i8p, _i8p, _i8p, _i32]).as_pointer())
        builder.call(f, [builder.inttoptr(a, _i8p) for a in args[1:4]] + [builder.trunc(args[4], _i32)])
        return context.get_dummy_value()
    return types.void(fn, m, d, state, spec), codegen


@intrinsic
def _call_error(typingctx, fn, create_args):
    """``XLA_FFI_Error* fn(XLA_FFI_Error_Create_Args*)``, the result as int64."""
    def codegen(context, builder, signature, args):
        f = builder.inttoptr(args[0], ir.FunctionType(_i8p, [_i8p]).as_pointer())
        return builder.ptrtoint(builder.call(f, [builder.inttoptr(args[1], _i8p)]), _i64)
    return types.int64(fn, create_args), codegen


# -------------------------------------------------------------------------------------- the handlers
@numba.njit(nogil=True, cache=True)
def _load(addr):
    """The int64 at ``addr``."""
    return numba.carray(_words(addr), 1)[0]


@numba.njit(nogil=True, cache=True)
def _preamble(frame):
    """True when the call is to execute; false when it is answered here (the metadata handshake XLA's first call
    makes, or a stage with nothing to do)."""
    ext = _load(frame + _FRAME_EXT)
    if ext != 0 and numba.carray(_ints(ext + _EXT_TYPE), 1)[0] == _METADATA_EXTENSION:
        meta = _load(ext + _EXT_METADATA)
        numba.carray(_ints(meta + _META_MAJOR), 1)[0] = FFI_MAJOR
        numba.carray(_ints(meta + _META_MINOR), 1)[0] = FFI_MINOR
        numba.carray(_ints(meta + _META_TRAITS), 1)[0] = 0
        return False
    return numba.carray(_ints(frame + _FRAME_STAGE), 1)[0] == _EXECUTE


@numba.njit(nogil=True, cache=True)
def _api_error(frame, ctx):
    """An ``XLA_FFI_Error`` when XLA's FFI API is not the major version these handlers read; else 0."""
    api = _load(frame + _FRAME_API)
    if numba.carray(_ints(api + _API_MAJOR), 1)[0] == FFI_MAJOR:
        return 0
    create = np.zeros(_ERROR_ARGS_SIZE // 8, np.int64)  # XLA_FFI_Error_Create_Args, extension_start null
    create[0] = _ERROR_ARGS_SIZE
    create[_ERROR_ARGS_MESSAGE // 8], create[_ERROR_ARGS_ERRC // 8] = ctx[_MESSAGE], _ERROR_INTERNAL
    return _call_error(_load(api + _API_ERROR_CREATE), create.ctypes.data)


@numba.njit(nogil=True, cache=True)
def _context(frame):
    """The kernel's context: the address its call carries as its one attribute (an XLA_FFI_Scalar of uint64)."""
    scalar = _load(_load(frame + _ATTRS))
    addr = _load(_load(scalar + _SCALAR_VALUE))
    nslots, nfields = _load(addr + 8 * _SLOTS), _load(addr + 8 * _NFIELDS)
    return numba.carray(_words(addr), _HEADER + nslots * (_PER_SLOT + nfields) + nfields)


@numba.njit(nogil=True, cache=True)
def _data(items, i):
    """The data address of buffer ``i`` of an ``XLA_FFI_Args`` / ``XLA_FFI_Rets`` item list."""
    return _load(_load(items + 8 * i) + _BUFFER_DATA)


@numba.njit(nogil=True, cache=True)
def _batch(items):
    """The number of envs in a call: the product of buffer 0's dims but the last."""
    b = _load(items)
    dims = numba.carray(_words(_load(b + _BUFFER_DIMS)), _load(b + _BUFFER_RANK))
    n = 1
    for k in range(dims.size - 1):
        n *= dims[k]
    return n


@numba.njit(nogil=True, cache=True)
def _acquire(ctx):
    """A free slot of the pool, taken (waits while every slot is in use)."""
    while True:
        for j in range(ctx[_SLOTS]):
            if _take(ctx[_FLAGS] + 8 * j):
                return j


@numba.njit(nogil=True, cache=True)
def _read_fields(ctx, base, hi, lo, offset):
    """The fields read, from the MjData of the slot at word ``base``, into ``hi``/``lo`` from ``offset`` on."""
    nfields = ctx[_NFIELDS]
    sizes = ctx[ctx.size - nfields:]
    for k in range(nfields):
        src = numba.carray(_f64s(ctx[base + _PER_SLOT + k]), sizes[k])
        for j in range(sizes[k]):
            h = np.float32(src[j])
            hi[offset + j] = h
            lo[offset + j] = np.float32(src[j] - np.float64(h))
        offset += sizes[k]


@numba.njit(nogil=True, cache=True)
def _run(frame, reset):
    """One call: a batched reset (``reset``) or step; returns 0 or an ``XLA_FFI_Error*``."""
    if not _preamble(frame):
        return 0
    ctx = _context(frame)
    err = _api_error(frame, ctx)
    if err != 0:
        return err
    args, rets = _load(frame + _ARGS_ITEMS), _load(frame + _RETS_ITEMS)
    n, nfields = _batch(args), ctx[_NFIELDS]
    m, ns, nu, nq, nv, spec = ctx[_MODEL], ctx[_NSTATE], ctx[_NU], ctx[_NQ], ctx[_NV], ctx[_SPEC]
    width = np.sum(ctx[ctx.size - nfields:])
    state_out = _data(rets, 0)
    hi, lo = numba.carray(_f32s(_data(rets, 1)), n * width), numba.carray(_f32s(_data(rets, 2)), n * width)
    slot = _acquire(ctx)
    base = _HEADER + slot * (_PER_SLOT + nfields)
    d = ctx[base]
    if reset:  # gymnasium's reset: mj_resetData, qpos and qvel set, mj_forward
        qpos_in, qvel_in = numba.carray(_f32s(_data(args, 0)), n * nq), numba.carray(_f32s(_data(args, 1)), n * nv)
        qpos, qvel = numba.carray(_f64s(ctx[base + 2]), nq), numba.carray(_f64s(ctx[base + 3]), nv)
        for i in range(n):
            _call_md(ctx[_MJ_RESET], m, d)
            for j in range(nq):
                qpos[j] = np.float64(qpos_in[nq * i + j])
            for j in range(nv):
                qvel[j] = np.float64(qvel_in[nv * i + j])
            _call_md(ctx[_MJ_FORWARD], m, d)
            _call_state(ctx[_MJ_GET], m, d, state_out + 8 * ns * i, spec)
            _read_fields(ctx, base, hi, lo, width * i)
    else:  # gymnasium's do_simulation: ctrl set, frame_skip mj_step, mj_rnePostConstraint where a field needs it
        state_in, u = _data(args, 0), numba.carray(_f32s(_data(args, 1)), n * nu)
        ctrl = numba.carray(_f64s(ctx[base + 1]), nu)
        for i in range(n):
            _call_state(ctx[_MJ_SET], m, d, state_in + 8 * ns * i, spec)
            for j in range(nu):
                ctrl[j] = np.float64(u[nu * i + j])
            for _ in range(ctx[_FRAME_SKIP]):
                _call_md(ctx[_MJ_STEP], m, d)
            if ctx[_RNE]:
                _call_md(ctx[_MJ_RNE], m, d)
            _call_state(ctx[_MJ_GET], m, d, state_out + 8 * ns * i, spec)
            _read_fields(ctx, base, hi, lo, width * i)
    _give(ctx[_FLAGS] + 8 * slot)
    return 0


@numba.cfunc(types.int64(types.int64), nopython=True, cache=True)  # XLA_FFI_Error* (XLA_FFI_CallFrame*)
def _reset_handler(frame):
    return _run(frame, True)


@numba.cfunc(types.int64(types.int64), nopython=True, cache=True)
def _step_handler(frame):
    return _run(frame, False)


# ---------------------------------------------------------------------------------------------- kernel
# One pair of targets a process serves every kernel: each call's context comes as its attribute.
TARGETS = {"reset": "ecjax_mujoco_reset", "step": "ecjax_mujoco_step"}
_registered: list[bool] = []
_KEEP: list["Kernel"] = []  # XLA's executables hold a kernel's context address: kernels live as long as the process


def _register() -> None:
    if not _registered:
        register_cpu_handler(TARGETS["reset"], _reset_handler.address)
        register_cpu_handler(TARGETS["step"], _step_handler.address)
        _registered.append(True)


class Kernel:
    """The compiled reset and step of one ``Engine``'s model, callable from jitted CPU code (see the module).

    ``kernel(which, result_shape_dtypes, *args)`` with ``which`` ``"reset"`` or ``"step"``.  Made once per model
    and kept for the process's life (compiled programs hold its address); ``slots`` MjData in its pool (default: one
    per core, and two more).
    """

    def __init__(self, engine, slots: int | None = None):
        import mujoco

        found = {k: v for k, v in ffi_layout().items() if _LAYOUT.get(k) != v}
        if found:
            raise RuntimeError(f"{__name__}'s offsets in XLA's FFI structs differ from ecjax.host_call's mirrors "
                               f"at {sorted(found)}: use MujocoTask(name, host_calls='ffi')")
        m = engine.model
        self.slots = int(slots) if slots is not None else (os.cpu_count() or 1) + 2
        if self.slots < 1:
            raise ValueError(f"argument 'slots' must be >= 1; got {slots}")
        self.engine, self.datas = engine, [mujoco.MjData(m) for _ in range(self.slots)]
        self.flags = np.zeros(self.slots, np.int64)
        lib = _library()
        self.message = np.frombuffer(f"XLA's FFI API is not {FFI_MAJOR}.x, which {__name__} reads\0".encode(),
                                     np.uint8).copy()
        head = np.zeros(_HEADER, np.int64)
        head[[_MODEL, _FRAME_SKIP, _RNE, _NSTATE, _NQ, _NV, _NU, _NFIELDS, _SLOTS, _FLAGS, _SPEC, _MESSAGE]] = [
            m._address, engine.frame_skip, int(engine.rne), engine.nstate, m.nq, m.nv, m.nu, len(engine.fields),
            self.slots, self.flags.ctypes.data, engine.state_spec, self.message.ctypes.data]
        for index, name in _FUNCTIONS.items():
            head[index] = ctypes.cast(getattr(lib, name), ctypes.c_void_p).value
        slots_words = [[d._address, d.ctrl.ctypes.data, d.qpos.ctypes.data, d.qvel.ctypes.data]
                       + [np.asarray(getattr(d, f)).ctypes.data for f in engine.fields] for d in self.datas]
        sizes = [engine.shapes[f][0] for f in engine.fields]
        self.context = np.concatenate([head, np.asarray(slots_words, np.int64).reshape(-1),
                                       np.asarray(sizes, np.int64)])
        _register()
        _KEEP.append(self)

    def __call__(self, which: str, result_shape_dtypes, *args):
        call = jax.ffi.ffi_call(TARGETS[which], result_shape_dtypes, vmap_method="broadcast_all")
        return call(*args, engine=np.uint64(self.context.ctypes.data))

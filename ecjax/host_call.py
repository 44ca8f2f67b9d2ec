"""A numpy function called from jitted code on the CPU, as ``jax.pure_callback`` would, without its copies.

``HostFunction(fn, name)`` wraps ``fn(*numpy arrays) -> pytree of numpy arrays`` once; calling it,
``host(result_shape_dtypes, *args)``, inside ``jit`` / ``vmap`` / ``shard_map`` runs ``fn`` on the host, with
``vmap_method="broadcast_all"`` semantics (under ``vmap`` the batch axes lead every argument and result).

Why not ``jax.pure_callback``: on every call it first ``device_put``-s its arguments onto CPU device 0 and hands
``fn`` jax.Arrays.  That cost 43–82 µs a call on one device, and with several host devices each device's calls
queue on device 0: a native-MuJoCo env step loop ran 2× slower on two devices than on one
(``docs/studies/performance.md``, "Host calls to MuJoCo").  Here ``fn`` is registered as an XLA FFI target
(``jax.ffi.register_ffi_target``) whose handler is a ``ctypes`` function: it reads XLA's call frame through
``ctypes`` mirrors of ``xla/ffi/api/c_api.h`` (API 0.x, the header jaxlib ships at ``jax.ffi.include_dir()``),
hands ``fn`` read-only numpy views of the argument buffers (no copy), and copies ``fn``'s results into XLA's
result buffers, checking their tree structure, shapes and dtypes.  A Python exception becomes an XLA error
carrying its message (the jitted call raises it).  ``ctypes`` takes the GIL for the call; ``fn`` should release it
for long work (MuJoCo's ``mj_step`` does), or calls from several devices run one at a time.

Off the CPU (a GPU backend) the same call lowers to ``jax.pure_callback``, which moves the data to the host.
"""

from __future__ import annotations

import ctypes
import itertools
import threading
from typing import Any, Callable

import jax
import numpy as np

# ------------------------------------------------------------------------- xla/ffi/api/c_api.h, API 0.x
FFI_MAJOR, FFI_MINOR = 0, 3  # the version these mirrors follow (handlers built for 0.3 run on later 0.x)
_METADATA_EXTENSION, _EXECUTE, _BUFFER = 1, 3, 1
_ERROR_INVALID_ARGUMENT, _ERROR_INTERNAL = 3, 13
_DTYPES = {k: np.dtype(v) for k, v in {1: np.bool_, 2: np.int8, 3: np.int16, 4: np.int32, 5: np.int64, 6: np.uint8,
                                      7: np.uint16, 8: np.uint32, 9: np.uint64, 10: np.float16, 11: np.float32,
                                      12: np.float64}.items()}


class _ExtensionBase(ctypes.Structure):
    pass


_ExtensionBase._fields_ = [("struct_size", ctypes.c_size_t), ("type", ctypes.c_int),
                           ("next", ctypes.POINTER(_ExtensionBase))]


class _ApiVersion(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("major_version", ctypes.c_int), ("minor_version", ctypes.c_int)]


class _Metadata(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("api_version", _ApiVersion), ("traits", ctypes.c_uint32),
                ("state_type_id", ctypes.c_int64)]


class _MetadataExtension(ctypes.Structure):
    _fields_ = [("extension_base", _ExtensionBase), ("metadata", ctypes.POINTER(_Metadata))]


class _ErrorCreateArgs(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("message", ctypes.c_char_p), ("errc", ctypes.c_int)]


_ErrorCreate = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.POINTER(_ErrorCreateArgs))


class _Api(ctypes.Structure):  # only the leading fields read here
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("api_version", _ApiVersion), ("internal_api", ctypes.c_void_p), ("error_create", _ErrorCreate)]


class _Buffer(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p), ("dtype", ctypes.c_int),
                ("data", ctypes.c_void_p), ("rank", ctypes.c_int64), ("dims", ctypes.POINTER(ctypes.c_int64))]


class _List(ctypes.Structure):  # XLA_FFI_Args and XLA_FFI_Rets
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p), ("size", ctypes.c_int64),
                ("types", ctypes.POINTER(ctypes.c_int)), ("items", ctypes.POINTER(ctypes.c_void_p))]


class _Attrs(ctypes.Structure):  # XLA_FFI_Attrs
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p), ("size", ctypes.c_int64),
                ("types", ctypes.POINTER(ctypes.c_int)), ("names", ctypes.c_void_p),
                ("attrs", ctypes.POINTER(ctypes.c_void_p))]


class _Scalar(ctypes.Structure):  # XLA_FFI_Scalar, an attribute's value
    _fields_ = [("dtype", ctypes.c_int), ("value", ctypes.c_void_p)]


class _CallFrame(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.POINTER(_ExtensionBase)),
                ("api", ctypes.POINTER(_Api)), ("ctx", ctypes.c_void_p), ("stage", ctypes.c_int),
                ("args", _List), ("rets", _List), ("attrs", _Attrs)]  # future follows; not read


def ffi_layout() -> dict[str, int]:
    """Byte offsets and sizes in XLA's FFI structs (API 0.x, this platform's C layout), from the mirrors above: what a
    handler compiled elsewhere reads (:mod:`ecjax.envs.mujoco_kernels` checks its constants against these)."""
    at = lambda outer, field, inner=None, sub=None: getattr(outer, field).offset + (
        0 if inner is None else getattr(inner, sub).offset)
    return {
        "frame.extension_start": at(_CallFrame, "extension_start"), "frame.api": at(_CallFrame, "api"),
        "frame.stage": at(_CallFrame, "stage"), "frame.args.items": at(_CallFrame, "args", _List, "items"),
        "frame.rets.items": at(_CallFrame, "rets", _List, "items"),
        "frame.attrs.attrs": at(_CallFrame, "attrs", _Attrs, "attrs"),
        "buffer.data": at(_Buffer, "data"), "buffer.rank": at(_Buffer, "rank"), "buffer.dims": at(_Buffer, "dims"),
        "extension.type": at(_ExtensionBase, "type"), "metadata_extension.metadata": at(_MetadataExtension, "metadata"),
        "metadata.api_version.major_version": at(_Metadata, "api_version", _ApiVersion, "major_version"),
        "metadata.api_version.minor_version": at(_Metadata, "api_version", _ApiVersion, "minor_version"),
        "metadata.traits": at(_Metadata, "traits"),
        "api.api_version.major_version": at(_Api, "api_version", _ApiVersion, "major_version"),
        "api.error_create": at(_Api, "error_create"), "scalar.value": at(_Scalar, "value"),
        "error_create_args.size": ctypes.sizeof(_ErrorCreateArgs),
        "error_create_args.message": at(_ErrorCreateArgs, "message"),
        "error_create_args.errc": at(_ErrorCreateArgs, "errc"),
    }


_Handler = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.POINTER(_CallFrame))  # XLA_FFI_Error* (XLA_FFI_CallFrame*)


class _Pointer:
    """An ``__array_interface__`` over memory XLA owns: numpy wraps it without a copy (and faster than a
    ``ctypes`` array type made per call)."""

    __slots__ = ("__array_interface__",)

    def __init__(self, data: int, shape: tuple, typestr: str, readonly: bool):
        self.__array_interface__ = {"data": (data, readonly), "shape": shape, "typestr": typestr, "version": 3}


def _array(item: int, writeable: bool, what: str) -> np.ndarray:
    """A numpy view of one ``XLA_FFI_Buffer``."""
    buf = _Buffer.from_address(item)
    dtype = _DTYPES.get(buf.dtype)
    if dtype is None:
        raise TypeError(f"{what} has an XLA dtype this bridge does not map ({buf.dtype})")
    shape = tuple(buf.dims[:buf.rank])
    if not buf.data or 0 in shape:
        return np.empty(shape, dtype)
    return np.asarray(_Pointer(buf.data, shape, dtype.str, not writeable))


def _buffers(lst: _List, what: str, writeable: bool) -> list[np.ndarray]:
    """Numpy views of an ``XLA_FFI_Args`` or ``XLA_FFI_Rets`` list, all of whose entries must be buffers."""
    out = []
    for i in range(lst.size):
        if lst.types[i] != _BUFFER:
            raise TypeError(f"{what} {i} is not an array buffer (type {lst.types[i]})")
        out.append(_array(lst.items[i], writeable, f"{what} {i}"))
    return out


class HostFunction:
    """``fn(*arrays) -> pytree of arrays``, callable from jitted code: ``host(result_shape_dtypes, *args)``.

    Args:
      fn: a pure numpy function.  It receives read-only numpy arrays, valid only during the call (copy what it
        keeps), and returns arrays of exactly the shapes and dtypes of ``result_shape_dtypes``.
      name: a label for error messages and the FFI target's name.

    Registered once per instance, for the process's life: make one per function, not one per call.  Every call of
    one instance declares results of the same tree structure (the handler checks ``fn``'s against it).
    """

    _ids = itertools.count()
    _lock = threading.Lock()

    def __init__(self, fn: Callable[..., Any], name: str):
        if not callable(fn):
            raise TypeError(f"argument 'fn' must be callable; got {type(fn).__name__}")
        self.fn, self.name = fn, str(name)
        self._treedef = None
        with HostFunction._lock:
            self.target = f"ecjax_host_{next(HostFunction._ids)}_{''.join(c if c.isalnum() else '_' for c in name)}"
        self._handler = _Handler(self._handle)  # kept alive as long as XLA may call it: the instance's life
        register_cpu_handler(self.target, ctypes.cast(self._handler, ctypes.c_void_p).value)
        _KEEP.append(self)

    def __repr__(self) -> str:
        return f"HostFunction({self.name!r})"

    def __call__(self, result_shape_dtypes, *args):
        flat, treedef = jax.tree.flatten(result_shape_dtypes)
        if self._treedef is None:
            self._treedef = treedef
        elif treedef != self._treedef:
            raise ValueError(f"argument 'result_shape_dtypes' of {self.name} must have the structure of its first "
                             f"call, {self._treedef}; got {treedef}")
        shapes = [jax.ShapeDtypeStruct(np.shape(s), np.dtype(s.dtype)) for s in flat]

        def on_cpu(*xs):
            out = jax.ffi.ffi_call(self.target, shapes, vmap_method="broadcast_all")(*xs)
            return jax.tree.unflatten(treedef, out)

        def elsewhere(*xs):
            return jax.pure_callback(lambda *a: self.fn(*map(np.asarray, a)), result_shape_dtypes, *xs,
                                     vmap_method="broadcast_all")

        return jax.lax.platform_dependent(*args, cpu=on_cpu, default=elsewhere)

    # ------------------------------------------------------------------------------------- the handler
    def _handle(self, frame_p):
        frame = frame_p.contents
        try:
            if frame.extension_start and frame.extension_start.contents.type == _METADATA_EXTENSION:
                # XLA's first call asks which API version the handler was written for.
                meta = ctypes.cast(frame.extension_start, ctypes.POINTER(_MetadataExtension)).contents.metadata
                meta.contents.api_version.major_version = FFI_MAJOR
                meta.contents.api_version.minor_version = FFI_MINOR
                meta.contents.traits = 0
                return None
            if frame.stage != _EXECUTE:
                return None
            if frame.api.contents.api_version.major_version != FFI_MAJOR:
                return _error(frame, _ERROR_INTERNAL, f"XLA FFI API {frame.api.contents.api_version.major_version}"
                              f".x; {__name__} mirrors {FFI_MAJOR}.x")
            args = _buffers(frame.args, "argument", writeable=False)
            rets = _buffers(frame.rets, "result", writeable=True)
            out, tree = jax.tree.flatten(self.fn(*args))
            if tree != self._treedef:
                return _error(frame, _ERROR_INVALID_ARGUMENT, f"{self.name} returned a {tree}; "
                              f"result_shape_dtypes is a {self._treedef}")
            for i, (value, ret) in enumerate(zip(out, rets)):
                value = np.asarray(value)
                if value.shape != ret.shape or value.dtype != ret.dtype:
                    return _error(frame, _ERROR_INVALID_ARGUMENT, f"{self.name}'s result {i} is {value.dtype}"
                                  f"{list(value.shape)}; result_shape_dtypes says {ret.dtype}{list(ret.shape)}")
                np.copyto(ret, value)
            return None
        except BaseException as e:  # nothing may escape into XLA's thread: report it as the call's error
            return _error(frame, _ERROR_INTERNAL, f"{self.name} raised {type(e).__name__}: {e}")


def register_cpu_handler(target: str, address: int) -> None:
    """Registers the XLA FFI handler at ``address`` (a C function ``XLA_FFI_Error* (XLA_FFI_CallFrame*)``, which must
    outlive every program calling it) as the CPU target ``target`` of ``jax.ffi.ffi_call``."""
    new_capsule = ctypes.pythonapi.PyCapsule_New
    new_capsule.restype = ctypes.py_object
    new_capsule.argtypes = (ctypes.c_void_p, ctypes.c_char_p, ctypes.c_void_p)
    jax.ffi.register_ffi_target(target, new_capsule(address, b"xla._CUSTOM_CALL_TARGET", None), platform="cpu")


_KEEP: list[HostFunction] = []  # registered handlers live as long as the process: XLA holds their addresses


def _error(frame: _CallFrame, code: int, message: str) -> int:
    """An ``XLA_FFI_Error`` for ``message`` (XLA copies the text), the handler's return value."""
    args = _ErrorCreateArgs(ctypes.sizeof(_ErrorCreateArgs), None, message.encode("utf-8", "replace"), code)
    return frame.api.contents.error_create(ctypes.byref(args))

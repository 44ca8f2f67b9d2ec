"""The Numba handlers of :mod:`ecjax.deep.fused_norm`: ``relu(LayerNorm(x))`` forward and its backward pass, each one
loop per row, and Expected's noise draws through the critic's last norm, one loop per draw; called from XLA through
its typed FFI on the CPU.  Imported (and compiled, or loaded from Numba's cache) when a program with the fused norm
is first traced for the CPU, so that importing the learners does not import Numba.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import types
from numba.extending import intrinsic

from ecjax.deep.fused_norm import TARGETS
from ecjax.host_call import FFI_MAJOR, FFI_MINOR, ffi_layout, register_cpu_handler

# XLA's structs (xla/ffi/api/c_api.h, API 0.x): the byte offsets read, literal so that Numba's cache follows this
# file; checked against ecjax.host_call's ctypes mirrors (ffi_layout) before a handler is registered.
_LAYOUT = {"frame.extension_start": 8, "frame.args.items": 72, "frame.rets.items": 112, "buffer.data": 24,
           "buffer.rank": 32, "buffer.dims": 40, "extension.type": 8, "metadata_extension.metadata": 24,
           "metadata.api_version.major_version": 24, "metadata.api_version.minor_version": 28, "metadata.traits": 32}
_FRAME_EXT, _ARGS, _RETS = (_LAYOUT[k] for k in ("frame.extension_start", "frame.args.items", "frame.rets.items"))
_DATA, _RANK, _DIMS = (_LAYOUT[k] for k in ("buffer.data", "buffer.rank", "buffer.dims"))
_EXT_TYPE, _EXT_METADATA = _LAYOUT["extension.type"], _LAYOUT["metadata_extension.metadata"]
_META_MAJOR, _META_MINOR, _META_TRAITS = (_LAYOUT[f"metadata.{k}"] for k in ("api_version.major_version",
                                                                               "api_version.minor_version", "traits"))
_METADATA_EXTENSION = 1
# Reassociation lets LLVM vectorise the row sums; no flag that assumes finite values: a diverged agent's NaNs
# must come through as they do from jax.numpy (ecjax.deep.health looks for them).
_FASTMATH = {"reassoc", "contract"}


@intrinsic
def pointer(typingctx, addr):
    """An int64 address as a ``void*`` in Numba code (Numba has no cast of its own); also what
    ``experiments/bench_custom_call.py``'s kernels read XLA's buffers with."""
    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(types.voidptr))
    return types.voidptr(types.int64), codegen


@numba.njit(inline="always")
def word(addr):
    """The int64 at ``addr``."""
    return numba.carray(pointer(addr), (1,), np.int64)[0]


@numba.njit(inline="always")
def _answered_metadata(frame):
    """XLA first calls a handler with a metadata extension, asking which FFI version it was built for."""
    ext = word(frame + _FRAME_EXT)
    if ext == 0:
        return False
    if numba.carray(pointer(ext + _EXT_TYPE), (1,), np.int32)[0] == _METADATA_EXTENSION:
        meta = word(ext + _EXT_METADATA)
        numba.carray(pointer(meta + _META_MAJOR), (1,), np.int32)[0] = FFI_MAJOR
        numba.carray(pointer(meta + _META_MINOR), (1,), np.int32)[0] = FFI_MINOR
        numba.carray(pointer(meta + _META_TRAITS), (1,), np.uint32)[0] = 0
    return True


@numba.njit(inline="always")
def _buffer(frame, items, i, rows):
    """The ``i``-th argument (``items`` = _ARGS) or result (_RETS) as float32 ``[G, R, H]``: ``H`` its last axis,
    ``R`` its second last (with ``rows``; else 1: one vector per group, a parameter), ``G`` the product of the
    rest (the batch axes ``vmap`` put in front)."""
    buf = word(word(frame + items) + 8 * i)
    rank = word(buf + _RANK)
    dims = numba.carray(pointer(word(buf + _DIMS)), (rank,), np.int64)
    H = dims[rank - 1]
    R = dims[rank - 2] if rows and rank >= 2 else 1
    size = 1
    for k in range(rank):
        size *= dims[k]
    return numba.carray(pointer(word(buf + _DATA)), (size // (R * H), R, H), np.float32)


@numba.cfunc(types.int64(types.int64), nopython=True, fastmath=_FASTMATH, cache=True)
def _forward(frame):
    """Args ``x [G, R, H]``, ``scale, bias [G, H]``; results ``y = relu(LN(x)) [G, R, H]``, ``x̂ [G, R, H]``,
    ``1/σ [G, R]``."""
    if _answered_metadata(frame):
        return 0
    x, scale, bias = _buffer(frame, _ARGS, 0, True), _buffer(frame, _ARGS, 1, False), _buffer(frame, _ARGS, 2, False)
    y, xhat, rstd = _buffer(frame, _RETS, 0, True), _buffer(frame, _RETS, 1, True), _buffer(frame, _RETS, 2, False)
    G, R, H = x.shape
    inv = np.float32(1.0) / np.float32(H)
    for g in range(G):
        for i in range(R):
            s, s2 = np.float32(0.0), np.float32(0.0)
            for j in range(H):
                v = x[g, i, j]
                s += v
                s2 += v * v
            mean = s * inv
            var = s2 * inv - mean * mean
            if var < 0:  # rounding; NaN stays NaN, as in jnp.maximum
                var = np.float32(0.0)
            r = np.float32(1.0) / np.sqrt(var + np.float32(1e-6))
            rstd[g, 0, i] = r
            for j in range(H):
                u = (x[g, i, j] - mean) * r
                xhat[g, i, j] = u
                z = u * scale[g, 0, j] + bias[g, 0, j]
                y[g, i, j] = np.float32(0.0) if z <= 0 else z  # relu; NaN stays NaN
    return 0


@numba.cfunc(types.int64(types.int64), nopython=True, fastmath=_FASTMATH, cache=True)
def _backward(frame):
    """Args ``∂y [G, R, H]``, ``x̂ [G, R, H]``, ``1/σ [G, R]``, ``scale, bias [G, H]``; results ``∂x [G, R, H]``,
    ``∂scale, ∂bias [G, H]``."""
    if _answered_metadata(frame):
        return 0
    dy, xhat, rstd = _buffer(frame, _ARGS, 0, True), _buffer(frame, _ARGS, 1, True), _buffer(frame, _ARGS, 2, False)
    scale, bias = _buffer(frame, _ARGS, 3, False), _buffer(frame, _ARGS, 4, False)
    dx, dscale, dbias = _buffer(frame, _RETS, 0, True), _buffer(frame, _RETS, 1, False), _buffer(frame, _RETS, 2, False)
    G, R, H = dy.shape
    inv = np.float32(1.0) / np.float32(H)
    for g in range(G):
        for j in range(H):
            dscale[g, 0, j] = 0.0
            dbias[g, 0, j] = 0.0
        for i in range(R):
            m1, m2 = np.float32(0.0), np.float32(0.0)
            for j in range(H):
                u = xhat[g, i, j]
                dz = dy[g, i, j] if u * scale[g, 0, j] + bias[g, 0, j] > 0 else np.float32(0.0)  # jax's relu'
                dscale[g, 0, j] += dz * u
                dbias[g, 0, j] += dz
                du = dz * scale[g, 0, j]
                m1 += du
                m2 += du * u
            m1 *= inv
            m2 *= inv
            r = rstd[g, 0, i]
            for j in range(H):
                u = xhat[g, i, j]
                dz = dy[g, i, j] if u * scale[g, 0, j] + bias[g, 0, j] > 0 else np.float32(0.0)
                dx[g, i, j] = r * (dz * scale[g, 0, j] - m1 - u * m2)
    return 0


@numba.cfunc(types.int64(types.int64), nopython=True, fastmath=_FASTMATH, cache=True)
def _draws(frame):
    """Expected's D draws through the critic's normalised last hidden layer (:func:`ecjax.deep.ddpg.draws_q`'s
    one-pass sums, there written in ``jax.numpy``).  Args ``u [G, B, H]``, ``k_a [G, d, H]``, ``a [G, D, B, d]``,
    ``scale, beta, w [G, H]``, ``b0 [G, 1]``; results ``q [G, D, B]``, ``∂q/∂a [G, D, B, d]``."""
    if _answered_metadata(frame):
        return 0
    u, k_a, a = _buffer(frame, _ARGS, 0, True), _buffer(frame, _ARGS, 1, True), _buffer(frame, _ARGS, 2, True)
    scale, beta, w = _buffer(frame, _ARGS, 3, False), _buffer(frame, _ARGS, 4, False), _buffer(frame, _ARGS, 5, False)
    b0, q, dq = _buffer(frame, _ARGS, 6, False), _buffer(frame, _RETS, 0, True), _buffer(frame, _RETS, 1, True)
    G, B, H = u.shape
    d, D = k_a.shape[1], q.shape[1]
    inv, zero, one = np.float32(1.0) / np.float32(H), np.float32(0.0), np.float32(1.0)
    # per agent: the kernel's action rows centred (k), times w·scale (kw), their Gram matrix / H; per state: u
    # centred, its variance and cross terms with k; per draw: t, the ReLU mask m
    k, kw, gram = np.empty((d, H), np.float32), np.empty((d, H), np.float32), np.empty((d, d), np.float32)
    ws, wb, uc = np.empty(H, np.float32), np.empty(H, np.float32), np.empty(H, np.float32)
    t, m = np.empty(H, np.float32), np.empty(H, np.float32)
    X, K, aG = np.empty(d, np.float32), np.empty(d, np.float32), np.empty(d, np.float32)
    for g in range(G):
        for h in range(H):
            ws[h] = w[g, 0, h] * scale[g, 0, h]
            wb[h] = w[g, 0, h] * beta[g, 0, h]
        for i in range(d):
            s = zero
            for h in range(H):
                s += k_a[g, i, h]
            mean = s * inv
            for h in range(H):
                k[i, h] = k_a[g, i, h] - mean
                kw[i, h] = ws[h] * k[i, h]
        for i in range(d):
            for j in range(d):
                s = zero
                for h in range(H):
                    s += k[i, h] * k[j, h]
                gram[i, j] = s * inv
        for b in range(B):
            s = zero
            for h in range(H):
                s += u[g, b, h]
            mean = s * inv
            vu = zero
            for h in range(H):
                uc[h] = u[g, b, h] - mean
                vu += uc[h] * uc[h]
            vu *= inv
            for i in range(d):
                s = zero
                for h in range(H):
                    s += uc[h] * k[i, h]
                X[i] = s * inv
            for n in range(D):
                row = g * D + n
                var = vu
                for i in range(d):
                    s = zero
                    for j in range(d):
                        s += a[row, b, j] * gram[j, i]
                    aG[i] = s
                    var += np.float32(2.0) * a[row, b, i] * X[i] + a[row, b, i] * s
                r = one / np.sqrt((zero if var < 0 else var) + np.float32(1e-6))  # NaN stays NaN
                for h in range(H):
                    t[h] = uc[h]
                for i in range(d):
                    ai = a[row, b, i]
                    for h in range(H):
                        t[h] += ai * k[i, h]
                p, c = zero, zero
                for h in range(H):
                    m[h] = one if t[h] * r * scale[g, 0, h] + beta[g, 0, h] > 0 else zero
                    p += m[h] * ws[h] * uc[h]
                    c += m[h] * wb[h]
                for i in range(d):
                    s = zero
                    for h in range(H):
                        s += m[h] * kw[i, h]
                    K[i] = s
                    p += a[row, b, i] * s
                q[g, n, b] = r * p + c + b0[g, 0, 0]
                f = p * r * r * r * (one if var > 0 else zero)  # a product: NaN in var stays NaN in ∂q/∂a
                for i in range(d):
                    dq[row, b, i] = r * K[i] - f * (X[i] + aG[i])
    return 0


_registered: list[bool] = []


def register() -> None:
    """Registers the handlers as CPU FFI targets (once per process), after checking the offsets they read."""
    if not _registered:
        found = {k: v for k, v in ffi_layout().items() if k in _LAYOUT and _LAYOUT[k] != v}
        if found:
            raise RuntimeError(f"{__name__}'s offsets in XLA's FFI structs differ from ecjax.host_call's mirrors "
                               f"at {sorted(found)}")
        register_cpu_handler(TARGETS["forward"], _forward.address)
        register_cpu_handler(TARGETS["backward"], _backward.address)
        register_cpu_handler(TARGETS["draws"], _draws.address)
        _registered.append(True)

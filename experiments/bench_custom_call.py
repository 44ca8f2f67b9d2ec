"""Does a hand-written kernel, called from XLA as a custom call, multiply the learners' small batched matrices faster
than XLA:CPU does?  (Issue 18, part 3: "find out whether ... a custom call reaches a faster batched small-matmul
kernel; say what you found either way".)

Each case is one batched product ``[A, M, K] @ [A, K, N] -> [A, M, N]`` (A agents, each with its own weights) at a
shape one of the learners multiplies, timed three ways inside one compiled loop of ``--calls`` products (so that
no dispatch from Python is timed):

* ``xla``: ``jnp.einsum``, as the learners write their layers (jaxlib 0.10.2 hands it to YNNPACK);
* ``dot`` and ``blocked``: Numba kernels called through JAX's typed FFI
  (``jax.ffi.ffi_call``; the handler reads XLA's call frame itself, so nothing is compiled at install).  ``dot``
  is the textbook loop, one dot product per output, its reduction over K vectorised (fast math); ``blocked``
  keeps four output rows in registers and streams the weights once per four rows, vectorised over N.

GFLOP/s = 2·A·M·K·N·calls / the fastest of ``--repeats`` runs (``_timing.timed``); every kernel's product is
checked against a float64 one.  Run it pinned to one core (``taskset -c 0``) on a quiet machine; only the ratios
within one run count.  Writes ``results/benchmarks/custom_call.{json,md}``.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from _timing import timed
from ecjax.host_call import FFI_MAJOR, FFI_MINOR, ffi_layout
from ecjax.sweeps.store import provenance, save_json

# (label, M, K, N): the rows of a batch times a layer's fan-in and fan-out.
SHAPES = (
    ("σ-DDPG hidden 64 → 64, batch 64", 64, 64, 64),
    ("σ-DDPG critic join 64 + 1 → 64 (InvertedPendulum)", 64, 65, 64),
    ("σ-DDPG input 4 → 64 (InvertedPendulum)", 64, 4, 64),
    ("σ-DDPG input 17 → 64 (HalfCheetah)", 64, 17, 64),
    ("σ-DDPG critic output 64 → 1", 64, 64, 1),
    ("α-DDQN input 400 → 64 (MinAtar 10×10×4), batch 32", 32, 400, 64),
    ("α-DDQN output 64 → 3, batch 32", 32, 64, 3),
)
# Offsets in XLA's FFI structs, from ecjax.host_call's ctypes mirrors of xla/ffi/api/c_api.h: XLA_FFI_CallFrame's
# extension_start, args.args and rets.rets (in int64 words); XLA_FFI_Buffer's data and dims (bytes); the metadata
# extension's parts (bytes).
_L = ffi_layout()
_FRAME_EXT, _FRAME_ARGS, _FRAME_RETS = (_L[k] // 8 for k in ("frame.extension_start", "frame.args.items",
                                                              "frame.rets.items"))
_BUF_DATA, _BUF_DIMS = _L["buffer.data"], _L["buffer.dims"]
_EXT_TYPE, _EXT_METADATA = _L["extension.type"], _L["metadata_extension.metadata"]
_META_VERSION, _META_TRAITS = _L["metadata.api_version.major_version"], _L["metadata.traits"]
FFI_VERSION = (FFI_MAJOR, FFI_MINOR)


def kernels() -> dict:
    """``{name: PyCapsule}`` of the typed-FFI handlers (Numba ``cfunc``), registered once per process."""
    import numba as nb
    from numba import types

    from ecjax.deep.norm_kernels import pointer as ptr, word

    @nb.njit(inline="always")
    def buffer3(buf):
        dims = nb.carray(ptr(word(buf + _BUF_DIMS)), (3,), np.int64)
        return nb.carray(ptr(word(buf + _BUF_DATA)), (dims[0], dims[1], dims[2]), np.float32)

    @nb.njit(inline="always")
    def frame_buffers(frame_p):
        frame = nb.carray(frame_p, (_FRAME_RETS + 1,), np.int64)
        args, rets = frame[_FRAME_ARGS], frame[_FRAME_RETS]
        return buffer3(word(args)), buffer3(word(args + 8)), buffer3(word(rets))

    @nb.njit(inline="always")
    def answered_metadata(frame_p) -> bool:
        # XLA first calls a handler with a metadata extension, asking which FFI version it was built for.
        ext = nb.carray(frame_p, (2,), np.int64)[_FRAME_EXT]
        if ext == 0:
            return False
        if nb.carray(ptr(ext + _EXT_TYPE), (1,), np.int32)[0] == 1:
            meta = word(ext + _EXT_METADATA)
            version = nb.carray(ptr(meta + _META_VERSION), (2,), np.int32)
            version[0], version[1] = FFI_VERSION
            nb.carray(ptr(meta + _META_TRAITS), (1,), np.uint32)[0] = 0
        return True

    sig = types.voidptr(types.voidptr)  # XLA_FFI_Error* handler(XLA_FFI_CallFrame*); NULL is success

    @nb.cfunc(sig, fastmath=True)  # reassociation lets LLVM vectorise the reduction over K
    def dot(frame_p):
        if answered_metadata(frame_p):
            return ptr(0)
        x, w, o = frame_buffers(frame_p)
        for a in range(x.shape[0]):
            for i in range(x.shape[1]):
                for j in range(w.shape[2]):
                    s = np.float32(0.0)
                    for k in range(x.shape[2]):
                        s += x[a, i, k] * w[a, k, j]
                    o[a, i, j] = s
        return ptr(0)

    @nb.cfunc(sig, fastmath={"contract"})
    def blocked(frame_p):
        if answered_metadata(frame_p):
            return ptr(0)
        x, w, o = frame_buffers(frame_p)
        M, K, N = x.shape[1], x.shape[2], w.shape[2]
        acc = np.empty((4, N), np.float32)
        for a in range(x.shape[0]):
            for i in range(0, M, 4):  # M is a multiple of 4 at every shape here
                acc[:] = 0.0
                for k in range(K):
                    x0, x1, x2, x3 = x[a, i, k], x[a, i + 1, k], x[a, i + 2, k], x[a, i + 3, k]
                    for j in range(N):
                        wv = w[a, k, j]
                        acc[0, j] += x0 * wv
                        acc[1, j] += x1 * wv
                        acc[2, j] += x2 * wv
                        acc[3, j] += x3 * wv
                for r in range(4):
                    for j in range(N):
                        o[a, i + r, j] = acc[r, j]
        return ptr(0)

    new_capsule = ctypes.pythonapi.PyCapsule_New
    new_capsule.restype = ctypes.py_object
    new_capsule.argtypes = (ctypes.c_void_p, ctypes.c_char_p, ctypes.c_void_p)
    return {f"ecjax_bench_{k.__name__}": new_capsule(k.address, b"xla._CUSTOM_CALL_TARGET", None)
            for k in (dot, blocked)}


def products(A: int, M: int, K: int, N: int) -> dict:
    """``{method: (x, w) -> x @ w}`` for ``x [A, M, K]``, ``w [A, K, N]``."""
    out = jax.ShapeDtypeStruct((A, M, N), jnp.float32)
    methods = {"xla": lambda x, w: jnp.einsum("amk,akn->amn", x, w)}
    for name in ("dot", "blocked"):
        methods[name] = jax.ffi.ffi_call(f"ecjax_bench_{name}", out)
    return methods


def loop(product, calls: int):
    """``calls`` products, each on an input the previous one changed (nothing is loop-invariant)."""
    def run(x, w):
        def body(c, _):
            y = product(x + c, w)
            return c + 1e-7 * y[0, 0, 0], None
        return jax.lax.scan(body, jnp.float32(0.0), None, length=calls)[0]
    return run


def case(A: int, M: int, K: int, N: int, calls: int, repeats: int) -> dict:
    kx, kw = jax.random.split(jax.random.key(A * 1_000_003 + M * 1009 + K * 31 + N))
    x, w = jax.random.normal(kx, (A, M, K), jnp.float32), jax.random.normal(kw, (A, K, N), jnp.float32)
    exact = np.einsum("amk,akn->amn", np.asarray(x, np.float64), np.asarray(w, np.float64))
    row = {}
    for name, product in products(A, M, K, N).items():
        got = np.asarray(jax.jit(product)(x, w))
        err = float(np.abs(got - exact).max())
        if not err < 1e-4 * max(1.0, float(np.abs(exact).max())):
            raise RuntimeError(f"{name} at {(A, M, K, N)}: max |error| {err} against the float64 product")
        seconds = timed(loop(product, calls), x, w, repeats=repeats)[0]
        row[name] = {"gflops": 2 * A * M * K * N * calls / seconds / 1e9, "us_per_call": seconds / calls * 1e6,
                     "max_abs_error": err}
    row["best_kernel_over_xla"] = max(row[k]["gflops"] for k in ("dot", "blocked")) / row["xla"]["gflops"]
    return row


def markdown(rec) -> str:
    dev = rec["device"]
    lines = ["# A custom-call kernel against XLA:CPU at the learners' batched shapes", "",
             f"{dev['cpu_model']}, {len(rec['cpu_affinity'])} core(s) usable, jax {rec['versions']['jax']}, "
             f"{rec['settings']['calls']} products per timed loop. GFLOP/s (the fastest of "
             f"{rec['settings']['repeats']} runs); `kernel / XLA` is the faster Numba kernel over `jnp.einsum`.", "",
             "| product [A, M, K] @ [A, K, N] | A | XLA | dot | blocked | kernel / XLA |",
             "| --- | --- | --- | --- | --- | --- |"]
    for label, rows in rec["cases"].items():
        for A, r in rows.items():
            lines.append(f"| {label} | {A} | {r['xla']['gflops']:.1f} | {r['dot']['gflops']:.1f} | "
                         f"{r['blocked']['gflops']:.1f} | {r['best_kernel_over_xla']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agents", type=int, nargs="+", default=[1, 10, 100])
    p.add_argument("--calls", type=int, default=200, help="products per timed loop")
    p.add_argument("--repeats", type=int, default=3, help="timed runs after an untimed one; the fastest counts")
    p.add_argument("--out", default="results/benchmarks")
    a = p.parse_args(argv)
    if min(a.agents) < 1:
        p.error(f"argument --agents must be >= 1; got {a.agents}")
    if a.calls < 1:
        p.error(f"argument --calls must be >= 1; got {a.calls}")
    if a.repeats < 1:
        p.error(f"argument --repeats must be >= 1; got {a.repeats}")
    try:
        capsules = kernels()
    except ImportError as e:
        p.error(f"needs Numba (a dependency of ecjax): pip install -e . ({e})")
    for name, capsule in capsules.items():
        jax.ffi.register_ffi_target(name, capsule, platform="cpu")
    t0 = time.perf_counter()
    rec = {"settings": vars(a), "cpu_affinity": sorted(os.sched_getaffinity(0)), "cases": {}}
    for label, M, K, N in SHAPES:
        rec["cases"][label] = {}
        for A in a.agents:
            r = rec["cases"][label][str(A)] = case(A, M, K, N, a.calls, a.repeats)
            print(f"{label}, {A} agents: XLA {r['xla']['gflops']:.1f}, dot {r['dot']['gflops']:.1f}, "
                  f"blocked {r['blocked']['gflops']:.1f} GFLOP/s", file=sys.stderr, flush=True)
    rec["wall_s"] = time.perf_counter() - t0
    rec.update(provenance())
    out = Path(a.out)
    save_json(rec, out / "custom_call.json")
    (out / "custom_call.md").write_text(markdown(rec))
    print(f"written to {out}/custom_call.{{json,md}} in {rec['wall_s']:.0f}s")


if __name__ == "__main__":
    main()

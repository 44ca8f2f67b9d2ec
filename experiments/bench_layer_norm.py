"""Benchmark: what layer norm costs on XLA:CPU at σ-DDPG's shapes, the bound on its paper setting's speed.

One hidden layer of the learners' networks, ``relu(norm(x @ W))`` with W ``[64, 64]``, forward + backward
(the gradient of ``sum(y · c)`` w.r.t. W and the norm's scale and bias, then an SGD step), ``jax.vmap``-ed
over agents (per-agent weights and data, as the sweeps run them) at 1, 10 and 100 agents, with 64 rows
(DDPG's batch) and 640 (Expected's 10 draws per transition).  The norms:

* ``none``: no norm (the shared setting's layer);
* ``flax``: ``flax.linen.LayerNorm`` (what ``ddpg.Actor`` / ``ddpg.Critic`` used until 5df3702; E[x²] − E[x]²,
  ε = 1e-6);
* ``custom_vjp``: the same function with a hand-written backward (two row reductions, one pass), to see
  whether autodiff's backward is what costs;
* ``fused``: ``ecjax.deep.fused_norm.layer_norm_relu``, what ``ddpg.Actor`` / ``ddpg.Critic`` use now: the norm
  and its ReLU as one kernel forward and one backward (Numba, called through XLA's FFI).

Each case is one jitted ``fori_loop`` (``--iters`` steps at 10 agents × 64 rows, as many as the same work
elsewhere), warmed up, then timed ``--repeats`` times
interleaved with the other cases (the minimum is kept).  Each ``--xla-flags`` variant runs in a fresh
process (``XLA_FLAGS`` is read once, when the backend starts).  The ratio ``none / norm`` is the fastest a
network with the norm after every hidden layer can run relative to one without, if everything else were
free.  Writes ``results/benchmarks/layer_norm.json`` and ``layer_norm.md``.

    python experiments/bench_layer_norm.py          # ~3 minutes on 2 cores
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp

from ecjax.deep.fused_norm import layer_norm_relu

VARIANTS = ("", "--xla_cpu_experimental_ynn_fusion_type=-reduce,-eltwise",
            "--xla_cpu_experimental_ynn_fusion_type=-dot,-reduce,-eltwise")
EPS = 1e-6


def flax_norm(x, g, b):
    return nn.LayerNorm(epsilon=EPS).apply({"params": {"scale": g, "bias": b}}, x)


def _norm_fwd(x, g, b):
    mu = jnp.mean(x, -1, keepdims=True)
    r = jax.lax.rsqrt(jnp.maximum(jnp.mean(x * x, -1, keepdims=True) - mu * mu, 0.0) + EPS)
    xhat = (x - mu) * r
    return xhat * g + b, (xhat, r, g)


def _norm_bwd(res, dy):
    xhat, r, g = res
    lead = tuple(range(dy.ndim - 1))
    dxh = dy * g
    dx = r * (dxh - jnp.mean(dxh, -1, keepdims=True) - xhat * jnp.mean(dxh * xhat, -1, keepdims=True))
    return dx, jnp.sum(dy * xhat, lead), jnp.sum(dy, lead)


@jax.custom_vjp
def custom_norm(x, g, b):
    return _norm_fwd(x, g, b)[0]


custom_norm.defvjp(_norm_fwd, _norm_bwd)
# each the norm and its ReLU
NORMS = {"none": lambda x, g, b: jax.nn.relu(x), "flax": lambda *a: jax.nn.relu(flax_norm(*a)),
         "custom_vjp": lambda *a: jax.nn.relu(custom_norm(*a)), "fused": layer_norm_relu}


def program(norm, agents: int, rows: int, iters: int, width: int = 64):
    """A compiled ``fori_loop`` of ``iters`` SGD steps of one layer, vmapped over agents, and its inputs."""
    def loss(p, x, c):
        return jnp.sum(norm(x @ p["w"], p["g"], p["b"]) * c)

    def run(p, x, c):
        step = lambda i, p: jax.tree.map(lambda a, d: a - 1e-3 * d, p, jax.grad(loss)(p, x, c))
        return jax.lax.fori_loop(0, iters, step, p)

    k = jax.random.split(jax.random.key(0), 3)
    p = {"w": jax.random.normal(k[0], (agents, width, width)) / 8, "g": jnp.ones((agents, width)),
         "b": jnp.zeros((agents, width))}
    args = (p, jax.random.normal(k[1], (agents, rows, width)), jax.random.normal(k[2], (agents, rows, width)))
    return jax.jit(jax.vmap(run)).lower(*args).compile(), args


def worker(a) -> dict:
    out = {}
    for agents in a.agents:
        for rows in a.rows:
            iters = max(5, a.iters * 640 // (agents * rows))  # about the same work per call at every shape
            progs = {name: program(f, agents, rows, iters) for name, f in NORMS.items()}
            best = {name: float("inf") for name in progs}
            for _ in range(a.repeats):
                for name, (f, args) in progs.items():
                    jax.block_until_ready(f(*args))
                    t = time.perf_counter()
                    jax.block_until_ready(f(*args))
                    best[name] = min(best[name], time.perf_counter() - t)
            us = {name: 1e6 * s / iters for name, s in best.items()}
            out[f"{agents}x{rows}"] = {"us_per_step": us,
                                       "speed_vs_none": {n: us["none"] / us[n] for n in us if n != "none"}}
            print(agents, rows, {n: f"{v:.1f}us" for n, v in us.items()}, file=sys.stderr, flush=True)
    return out


def markdown(rec) -> str:
    lines = ["# Layer norm on XLA:CPU at σ-DDPG's shapes", "",
             f"{rec['device']['cpu_model']} ({rec['device']['cpu_count']} cores), jax {rec['versions']['jax']}.  "
             "One 64-wide hidden layer, forward + backward + SGD, "
             "vmapped over agents; µs per step (minimum of the interleaved repeats) and the speed with the norm as a "
             "fraction of the speed without (`none / norm`).", "",
             "| XLA_FLAGS | agents × rows | none µs | flax LayerNorm µs (fraction) | custom-VJP norm µs (fraction) "
             "| fused kernels µs (fraction) |", "|---|---|---:|---:|---:|---:|"]
    for flags, res in rec["variants"].items():
        for shape, r in res.items():
            us, fr = r["us_per_step"], r["speed_vs_none"]
            lines.append(f"| `{flags or 'default'}` | {shape} | {us['none']:.1f} | {us['flax']:.1f} ({fr['flax']:.2f}) | "
                         f"{us['custom_vjp']:.1f} ({fr['custom_vjp']:.2f}) | {us['fused']:.1f} ({fr['fused']:.2f}) |")
    lines += ["", "    python experiments/bench_layer_norm.py", ""]
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agents", type=int, nargs="+", default=[1, 10, 100])
    p.add_argument("--rows", type=int, nargs="+", default=[64, 640])
    p.add_argument("--iters", type=int, default=200, help="steps per timed call at 10 agents x 64 rows (scaled "
                   "inversely with agents x rows elsewhere, at least 5)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--xla-flags", nargs="*", default=list(VARIANTS), help="XLA_FLAGS variants ('' = the default)")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--out", default="results/benchmarks")
    a = p.parse_args(argv)
    for name, v in (("--agents", a.agents), ("--rows", a.rows)):
        if min(v) < 1:
            p.error(f"argument {name} must be >= 1; got {v}")
    if a.iters < 1 or a.repeats < 1:
        p.error(f"arguments --iters and --repeats must be >= 1; got {a.iters}, {a.repeats}")
    if a.worker:
        print(json.dumps(worker(a)))
        return
    from ecjax.sweeps.store import provenance, save_json

    t0 = time.perf_counter()
    rec = {"settings": {k: v for k, v in vars(a).items() if k != "worker"}, "variants": {}}
    for flags in a.xla_flags:
        cmd = [sys.executable, __file__, "--worker", "--agents", *map(str, a.agents), "--rows", *map(str, a.rows),
               "--iters", str(a.iters), "--repeats", str(a.repeats)]
        done = subprocess.run(cmd, env={**os.environ, "XLA_FLAGS": flags}, stdout=subprocess.PIPE, text=True, check=True)
        rec["variants"][flags] = json.loads(done.stdout.strip().splitlines()[-1])
    rec["wall_s"] = time.perf_counter() - t0
    rec.update(provenance())
    out = Path(a.out)
    save_json(rec, out / "layer_norm.json")
    (out / "layer_norm.md").write_text(markdown(rec))
    print(f"written to {out}/layer_norm.{{json,md}} in {rec['wall_s']:.0f}s")


if __name__ == "__main__":
    main()

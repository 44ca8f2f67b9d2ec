"""Resident memory while one σ-DDPG program runs, per criterion and host-device count (docs/known_issues.md).

Each case runs in a fresh process: ``jit(shard_map(vmap(ddpg.train)))`` over ``--agents`` agents on the quadratic
bandit (no physics, so the memory is the learner's alone), the reference schedule (50 updates after every 100 env
steps), compiled first; then the run is sampled every second for its resident memory (``/proc/self/status``) and,
before and after, glibc's ``mallinfo2`` (memory in use and free inside the malloc arenas).  The growth rate is the
slope of the resident memory over the last two thirds of the run.  Cases with ``MALLOC_ARENA_MAX`` set start their
process with it; ``ECJAX_BENCH_XLA_FLAGS`` adds XLA flags to the case's process.
Writes ``results/benchmarks/memory_growth.json``.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

# (name, criterion, host devices, extra environment)
CASES = (
    ("ddpg, 2 devices", 0, 2, {}),
    ("surrogate, 2 devices", 2, 2, {}),
    ("expected, 1 device", 1, 1, {}),
    ("expected, 2 devices", 1, 2, {}),
    ("expected, 2 devices, MALLOC_ARENA_MAX=2", 1, 2, {"MALLOC_ARENA_MAX": "2"}),
    ("expected, 2 devices, YNNPACK reduce fusions off", 1, 2,
     {"ECJAX_BENCH_XLA_FLAGS": "--xla_cpu_experimental_ynn_fusion_type=-reduce"}),
)


class _MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks",
                                                "uordblks", "fordblks", "keepcost")]


def _arenas() -> dict[str, float]:
    """glibc's totals over all arenas, MB: ``in_use`` (allocated chunks) and ``free`` (free chunks)."""
    libc = ctypes.CDLL("libc.so.6")
    libc.mallinfo2.restype = _MallInfo2
    m = libc.mallinfo2()
    return {"in_use_mb": m.uordblks / 2**20, "free_mb": m.fordblks / 2**20}


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def worker(criterion: int, devices: int, agents: int, steps: int) -> dict:
    """One case, in this (fresh) process."""
    os.environ["XLA_FLAGS"] = (f"--xla_force_host_platform_device_count={devices} "
                               + os.environ.get("ECJAX_BENCH_XLA_FLAGS", ""))
    import jax
    import numpy as np
    from jax.sharding import Mesh, PartitionSpec

    from ecjax.deep import ddpg

    cfg = ddpg.ddpg_config("quadratic_bandit", criterion=criterion, num_steps=steps, eval_every=steps,
                           train_every=100, updates_per_train=50, learning_starts=200, buffer_size=steps, eval_envs=1,
                           eval_steps=10, test_sigmas=[])
    keys = jax.random.split(jax.random.key(0), agents)
    f = jax.vmap(ddpg.train, in_axes=(None, 0))
    if devices > 1:
        mesh = Mesh(np.array(jax.devices()[:devices]), ("agents",))
        f = jax.shard_map(f, mesh=mesh, in_specs=(PartitionSpec(), PartitionSpec("agents")),
                          out_specs=PartitionSpec("agents"), check_vma=False)
    compiled = jax.jit(f).lower(cfg, keys).compile()
    samples, done = [], threading.Event()

    def sample():
        t0 = time.perf_counter()
        while not done.is_set():
            samples.append((time.perf_counter() - t0, _rss_mb()))
            done.wait(1.0)

    before = _arenas()
    thread = threading.Thread(target=sample, daemon=True)
    t = time.perf_counter()
    thread.start()
    jax.block_until_ready(compiled(cfg, keys))
    run_s = time.perf_counter() - t
    done.set()
    thread.join()
    a = np.asarray(samples)
    tail = a[len(a) // 3:]
    slope = float(np.polyfit(tail[:, 0], tail[:, 1], 1)[0]) if len(tail) >= 3 else float("nan")
    return {"run_s": run_s, "rss_start_mb": float(a[0, 1]), "rss_end_mb": float(a[-1, 1]), "rss_mb_per_s": slope,
            "arenas_before": before, "arenas_after": _arenas(), "samples": len(a)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agents", type=int, default=8)
    p.add_argument("--steps", type=int, default=24_000, help="env steps per agent (a multiple of 100, > 200)")
    p.add_argument("--out", default="results/benchmarks")
    p.add_argument("--worker", nargs=2, type=int, metavar=("CRITERION", "DEVICES"), help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.agents < 2 or a.agents % 2:
        p.error(f"argument --agents must be an even number >= 2 (split over 2 devices); got {a.agents}")
    if a.steps <= 200 or a.steps % 100:
        p.error(f"argument --steps must be a multiple of 100 above 200; got {a.steps}")
    if a.worker:
        print(json.dumps(worker(*a.worker, a.agents, a.steps)))
        return
    from ecjax.sweeps.store import provenance, save_json

    rec, t0 = {"settings": {"agents": a.agents, "steps": a.steps}, "cases": {}}, time.perf_counter()
    for name, criterion, devices, env in CASES:
        cmd = [sys.executable, __file__, "--worker", str(criterion), str(devices), "--agents", str(a.agents),
               "--steps", str(a.steps)]
        done = subprocess.run(cmd, env={**os.environ, **env}, stdout=subprocess.PIPE, text=True, check=True)
        r = rec["cases"][name] = {**json.loads(done.stdout.strip().splitlines()[-1]), "environment": env}
        print(f"{name}: {r['run_s']:.1f} s, resident {r['rss_start_mb']:.0f} -> {r['rss_end_mb']:.0f} MB "
              f"({r['rss_mb_per_s']:.2f} MB/s); arenas free {r['arenas_before']['free_mb']:.0f} -> "
              f"{r['arenas_after']['free_mb']:.0f} MB, in use {r['arenas_before']['in_use_mb']:.0f} -> "
              f"{r['arenas_after']['in_use_mb']:.0f} MB", flush=True)
    rec["wall_s"] = time.perf_counter() - t0
    rec.update(provenance())
    save_json(rec, Path(a.out) / "memory_growth.json")
    print(f"written to {a.out}/memory_growth.json in {rec['wall_s']:.0f}s")


if __name__ == "__main__":
    main()

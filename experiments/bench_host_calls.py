"""Benchmark: the bridge from jitted code to native MuJoCo, on one host device, on two, and in two processes.

Native MuJoCo runs on the host through one call per env step (``ecjax.envs.mujoco``).  This times, per task,
``--envs`` envs stepped ``--steps`` times with random actions in one ``jit(lax.scan)``, through each bridge:

* ``compiled`` (the default): reset and step as XLA FFI handlers compiled by Numba (``ecjax.envs.mujoco_kernels``:
  no Python, no GIL on the call);
* ``ffi``: the Python engine through ``ecjax.host_call.HostFunction`` (an XLA FFI target with a ``ctypes`` handler);
* ``pure_callback``: the Python engine through ``jax.pure_callback``, which first copies each call's arguments onto
  CPU device 0;

laid out as one device (every env in one call), two forced host devices (``shard_map``: half the envs each, each
device's block calling from its own thread) and two processes of one device each (pinned to a core each, started
together, half the envs each: two Pythons, two GILs).  Also the bare cost of a call that does nothing, through
each bridge, on one device and on two.  The programs of one process are timed in the same interleaved rounds
(``experiments/_timing.py``); the bridges are checked to give the same physics bits at the same layout.  The no-op
call is timed through the two Python bridges.
Writes ``results/benchmarks/host_calls.{json,md}``.

    python experiments/bench_host_calls.py                  # ~4 minutes on 2 cores
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from _timing import timed_rounds, workers

BRIDGES = ("compiled", "ffi", "pure_callback")
NOOP_BRIDGES = ("ffi", "pure_callback")


def _programs(task_name: str, envs: int, steps: int, devices: int) -> dict:
    """``{(bridge, layout): (fn, state, key)}`` of the env loop, and the no-op calls' programs."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, PartitionSpec as P

    from ecjax.envs import control
    from ecjax.envs import mujoco
    from ecjax.host_call import HostFunction

    mesh = Mesh(np.array(jax.devices()[:devices]), ("d",)) if devices > 1 else None
    layout = lambda f, specs: f if mesh is None else jax.shard_map(f, mesh=mesh, in_specs=specs, out_specs=P("d"),
                                                                  check_vma=False)
    out = {}
    for bridge in BRIDGES:
        task = mujoco.make(task_name) if bridge == "compiled" else mujoco.MujocoTask(task_name, host_calls=bridge)
        st0 = control.strong(jax.jit(jax.vmap(task.reset))(jax.random.split(jax.random.key(0), envs)))

        def run(st, key, task=task):
            def body(st, k):
                a = jax.random.uniform(k, (st.obs.shape[0], task.action_size), jnp.float32, -1.0, 1.0)
                st = control.strong(jax.vmap(task.step)(st, a))
                return st, st.reward.sum()
            st, r = jax.lax.scan(body, st, jax.random.split(key, steps))
            return st.physics.raw, (r.sum() + st.obs.sum())[None]  # the state too: nothing is dead code

        out[(bridge, "env")] = (layout(run, (P("d"), P())), st0, jax.random.key(1))

    def noop_program(call):
        def run(x):
            return jax.lax.scan(lambda x, _: (call(x) * 1.0001 + 1.0, None), x, None, length=steps)[0]
        return layout(run, P("d"))

    host = HostFunction(lambda x: x, "noop")
    shape = lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype)
    x = jnp.ones((envs, 8), jnp.float32)
    out[("ffi", "noop")] = (noop_program(lambda x: host(shape(x), x)), x)
    out[("pure_callback", "noop")] = (noop_program(
        lambda x: jax.pure_callback(np.asarray, shape(x), x, vmap_method="broadcast_all")), x)
    return out


def worker(a) -> dict:
    """One process: every program at ``a.devices`` device(s); env-steps/s (calls/s for the no-ops)."""
    import jax
    import numpy as np


    res = {"devices": jax.device_count(), "pid": os.getpid()}
    for task in a.tasks:
        progs = _programs(task, a.envs, a.steps, a.devices)
        times = timed_rounds({f"{b}/{kind}": p for (b, kind), p in progs.items()}, repeats=a.repeats)
        outs = {b: jax.jit(progs[(b, "env")][0])(*progs[(b, "env")][1:])[0] for b in BRIDGES}
        res[task] = {name: {"run_s": s, "compile_s": c, "per_s": a.envs * a.steps / s, "us_per_step": 1e6 * s / a.steps}
                     for name, (s, c) in times.items()}
        res[task]["same_bits"] = all(np.array_equal(np.asarray(outs[BRIDGES[0]]), np.asarray(outs[b])) for b in BRIDGES)
    return res


def _command(a, devices: int, envs: int, core: int | None = None) -> list[str]:
    """One worker process: ``devices`` host devices, ``envs`` envs, pinned to ``core`` (by itself, before JAX
    starts) if one is given."""
    return [sys.executable, __file__, "--worker", "--tasks", *a.tasks, "--envs", str(envs), "--steps", str(a.steps),
            "--repeats", str(a.repeats), "--devices", str(devices)] + ([] if core is None else ["--core", str(core)])


def _env(devices: int) -> dict:
    return {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}",
            "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")])}


def markdown(rec) -> str:
    lines = ["# The bridge to native MuJoCo: one device, two devices, two processes", "",
             f"{rec['device']['cpu_model']}, {rec['device']['cpu_count']} cores; {rec['settings']['envs']} envs "
             f"in all, {rec['settings']['steps']} steps; env-steps/s (the no-op: µs per loop step, one call per "
             "device; two processes: the slower one).", "",
             "| task | bridge | one device | two devices | two processes (together) | same bits |",
             "|---|---|---:|---:|---:|---|"]
    for task in rec["settings"]["tasks"]:
        for kind, bridges in (("env", BRIDGES), ("noop", NOOP_BRIDGES)):
            for b in bridges:
                name = f"{b}/{kind}"
                one, two = rec["one_device"][task][name], rec["two_devices"][task][name]
                runs = [q[task][name] for q in rec["two_processes"]]
                if kind == "env":
                    same = rec["one_device"][task]["same_bits"] and rec["two_devices"][task]["same_bits"]
                    cells = [f"{one['per_s']:,.0f}", f"{two['per_s']:,.0f}", f"{sum(r['per_s'] for r in runs):,.0f}",
                             "yes" if same else "NO"]
                else:
                    cells = [f"{one['us_per_step']:.0f} µs", f"{two['us_per_step']:.0f} µs",
                             f"{max(r['us_per_step'] for r in runs):.0f} µs", ""]
                label = task if kind == "env" else f"{task}: a no-op call"
                lines.append(f"| {label} | {b} | " + " | ".join(cells) + " |")
    lines += ["", "    python experiments/bench_host_calls.py", ""]
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["halfcheetah", "humanoid"])
    p.add_argument("--envs", type=int, default=10, help="envs in all (even: the two-way layouts take half each)")
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--devices", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--core", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--out", default="results/benchmarks")
    a = p.parse_args(argv)
    from ecjax.envs import mujoco

    bad = [t for t in a.tasks if t not in mujoco.NAMES]
    if bad:
        p.error(f"argument --tasks must name tasks of {list(mujoco.NAMES)}; got {bad}")
    if a.steps < 1 or a.repeats < 1:
        p.error(f"arguments --steps and --repeats must be >= 1; got {a.steps}, {a.repeats}")
    if a.worker:  # a two-process worker steps half the envs
        if a.core is not None:
            os.sched_setaffinity(0, {a.core})  # before JAX starts its threads
        print(json.dumps(worker(a)))
        return
    if a.envs < 2 or a.envs % 2:
        p.error(f"argument --envs must be an even number >= 2; got {a.envs}")
    if len(os.sched_getaffinity(0)) < 2:
        p.error("this benchmark needs 2 usable cores (two devices, two processes)")
    from ecjax.sweeps.store import provenance, save_json

    t0 = time.perf_counter()
    rec = {"settings": {k: v for k, v in vars(a).items() if k not in ("worker", "devices", "core")},
           "one_device": workers([_command(a, 1, a.envs)], _env(1))[0],
           "two_devices": workers([_command(a, 2, a.envs)], _env(2))[0]}
    cores = sorted(os.sched_getaffinity(0))[:2]
    rec["two_processes"] = workers([_command(a, 1, a.envs // 2, c) for c in cores], _env(1))
    rec["wall_s"] = time.perf_counter() - t0
    rec.update(provenance())
    out = Path(a.out)
    save_json(rec, out / "host_calls.json")
    (out / "host_calls.md").write_text(markdown(rec))
    print(markdown(rec))


if __name__ == "__main__":
    main()

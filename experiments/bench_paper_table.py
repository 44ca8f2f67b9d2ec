"""Benchmark: how long the paper's MuJoCo table would take on this machine (issue 18's goal).

The paper's DDPG table: 5 tasks × 3 criteria (DDPG, Expected and Surrogate σ-DDPG) × 10 seeds × 1M env
steps = 150M env steps; within 3 hours that needs 14k agent-env-steps/s end to end.  This runs, per task,
the study's own sweep call (``grid(criterion=[0, 1, 2])``, 10 seeds, ``split_axes=("criterion",)`` so that
only Expected pays for its noise draws, every core: one host device per core) for ``--steps`` env steps of
training in the paper's setting (ecjax's defaults: layer norm, critic L2, Adam 1e-3 / 1e-4, batch 64,
D1 = D2 = 10) with the reference code's update schedule (50 gradient steps after every 100 env steps,
0.5 updates per env step), on native MuJoCo (gymnasium v5's models, ``backend="mujoco"``).  The warm-up is
cut to ``--learning-starts`` steps and the evaluation to one short episode, so that the timed steps are
training steps.  Per task: agent-env-steps/s of the run (compile excluded), the compile time, and the hours
1M steps would take at that rate; over the table: the hours, and the rate against the 14k goal.

Each ``--variants`` entry is ``LAYOUT/BRIDGE``, timed one after the other per task (the first gives the table):

* layout ``devices``: one process, one host device per core (``ecjax.host.use_all_cores``), the sweep sharded over
  them; ``processes``: one process per core, pinned, one device each, the same sweep over all of them
  (``jax.distributed`` on loopback, as ``ecjax sweep --num-processes``): each process its own Python;
* bridge ``compiled`` (the default: handlers compiled by Numba, ``ecjax.envs.mujoco_kernels``), ``ffi`` (the Python
  engine through ``ecjax.host_call``) or ``pure_callback``: how the jitted learner calls MuJoCo
  (``ecjax.envs.mujoco.MujocoTask(host_calls=...)``).

Writes ``results/benchmarks/paper_table.json``.

    python experiments/bench_paper_table.py                 # ~10 minutes on 2 quiet cores
    python experiments/bench_paper_table.py --tasks halfcheetah --seeds 2 --steps 300 --out /tmp/r   # a look
    python experiments/bench_paper_table.py --variants devices/compiled devices/ffi processes/compiled
    python experiments/bench_paper_table.py --env-side      # and the share of each run outside its updates
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import time
from pathlib import Path

from _timing import workers

TASKS = ("halfcheetah", "hopper", "walker2d", "ant", "humanoid")
VARIANTS = tuple(f"{layout}/{bridge}" for layout in ("devices", "processes")
                 for bridge in ("compiled", "ffi", "pure_callback"))
GOAL_HOURS, TABLE_STEPS = 3.0, 1_000_000


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--steps", type=int, default=2_000, help="timed env steps per agent (a multiple of 100)")
    p.add_argument("--learning-starts", type=int, default=200)
    p.add_argument("--variants", nargs="+", default=["devices/compiled"], choices=VARIANTS, metavar="LAYOUT/BRIDGE",
                   help=f"how each task is run, each timed in turn (the first gives the table); of {VARIANTS}")
    p.add_argument("--env-side", action="store_true",
                   help="also time each task's first variant with the updates only in the last 100 steps: the share "
                        "of the run that is not the updates (the physics, acting, buffer, evaluation)")
    p.add_argument("--out", default="results")
    p.add_argument("--process", nargs=4, type=int, default=None, help=argparse.SUPPRESS)  # id, count, port, core
    a = p.parse_args(argv)
    if len(set(a.variants)) != len(a.variants):
        p.error(f"argument --variants must not repeat a variant; got {a.variants}")
    if a.env_side and not a.variants[0].startswith("devices/"):
        p.error(f"argument --env-side times the first of --variants in this process: it must be a devices/ one; "
                f"got {a.variants[0]}")
    if a.seeds < 1:
        p.error(f"argument --seeds must be >= 1; got {a.seeds}")
    if a.steps < 100 or a.steps % 100:
        p.error(f"argument --steps must be a positive multiple of 100 (the update schedule's unit); got {a.steps}")
    if not 0 <= a.learning_starts < a.steps:
        p.error(f"argument --learning-starts must lie in [0, --steps); got {a.learning_starts}")
    return a


def run_task(a, task: str, bridge: str, learning_starts: int | None = None) -> dict:
    """One task's sweep (3 criteria x seeds) on this process's devices (all processes' under jax.distributed)."""
    from ecjax.deep import ddpg
    from ecjax.envs import mujoco
    from ecjax.sweeps import grid, sweep

    cfg = ddpg.ddpg_config(task, backend="mujoco", num_steps=a.steps, eval_every=a.steps, train_every=100,
                           updates_per_train=50, buffer_size=a.steps,
                           learning_starts=a.learning_starts if learning_starts is None else learning_starts,
                           eval_envs=1, eval_steps=10, test_sigmas=[])
    env = mujoco.make(task) if bridge == "compiled" else mujoco.MujocoTask(task, host_calls=bridge)
    res = sweep(ddpg.train, cfg.replace(env=env), grid(criterion=[0, 1, 2]), seeds=a.seeds,
                split_axes=("criterion",))
    n, t = len(res), res.timing
    rate = n * a.steps / t["run_s"]
    return {"agents": n, "devices": t["devices"], "compile_s": t["compile_s"], "run_s": t["run_s"],
            "agent_env_steps_per_s": rate, "hours_for_1M_steps": n * TABLE_STEPS / rate / 3600}


def in_processes(a, task: str, bridge: str, count: int) -> dict:
    """``run_task`` in ``count`` fresh processes, one per core (pinned), one sweep over all of them.

    Each process times its own calls, which end in a gather across processes: the one that finished compiling
    first also counts its wait for the others.  The row is the process with the shortest run (its wait the
    least); every process's run seconds are kept beside it."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cores = sorted(os.sched_getaffinity(0))
    rows = workers([[sys.executable, __file__, "--tasks", task, "--seeds", str(a.seeds), "--steps", str(a.steps),
                     "--learning-starts", str(a.learning_starts), "--variants", f"processes/{bridge}",
                     "--process", str(i), str(count), str(port), str(cores[i % len(cores)])] for i in range(count)])
    return {**min(rows, key=lambda r: r["run_s"]), "run_s_by_process": [r["run_s"] for r in rows]}


def main(argv=None) -> None:
    a = parse_args(argv)
    import jax

    from ecjax import host

    if a.process is not None:  # one of in_processes' workers: print this process's row
        pid, count, port, core = a.process
        os.sched_setaffinity(0, {core})  # before JAX starts its threads
        jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=count, process_id=pid)
        row = run_task(a, a.tasks[0], a.variants[0].split("/")[1])
        print(json.dumps(row))
        return
    host.use_all_cores()  # before any JAX operation: the devices layout shards over every core
    from ecjax.sweeps.store import provenance, save_json

    rows, t0 = {}, time.perf_counter()
    for task in a.tasks:
        runs = {}
        for variant in a.variants:
            layout, bridge = variant.split("/")
            runs[variant] = (run_task(a, task, bridge) if layout == "devices"
                             else in_processes(a, task, bridge, host.cpu_cores()))
            r = runs[variant]
            print(f"{task} ({variant}): {r['agents']} agents x {a.steps} steps on {r['devices']} device(s): "
                  f"{r['agent_env_steps_per_s']:,.0f} agent-env-steps/s, compile {r['compile_s']:.0f}s -> "
                  f"{r['hours_for_1M_steps']:.1f} h for 1M steps", flush=True)
        rows[task] = dict(runs[a.variants[0]])
        if a.env_side:
            side = run_task(a, task, a.variants[0].split("/")[1], learning_starts=a.steps - 100)
            rows[task]["env_side"] = {"run_s": side["run_s"], "share": side["run_s"] / rows[task]["run_s"]}
            print(f"{task}: the run without its updates took {rows[task]['env_side']['share']:.0%} of its time",
                  flush=True)
        if len(runs) > 1:
            first = rows[task]["agent_env_steps_per_s"]
            rows[task]["variants"] = runs
            rows[task]["rate_over_first"] = {v: r["agent_env_steps_per_s"] / first for v, r in runs.items()}
    hours = sum(r["hours_for_1M_steps"] for r in rows.values())
    total_steps = sum(r["agents"] for r in rows.values()) * TABLE_STEPS
    record = {
        "benchmark": "the paper's σ-DDPG MuJoCo table (1M env steps per agent), extrapolated from timed training",
        "tasks": rows, "seeds": a.seeds, "timed_steps": a.steps, "learning_starts": a.learning_starts,
        "variants": a.variants, "env_side": a.env_side,
        "setting": {"backend": "mujoco", "train_every": 100, "updates_per_train": 50, "layer_norm": True,
                    "criteria": ["standard", "expected", "surrogate"], "split_axes": ["criterion"]},
        "table_hours": hours, "goal_hours": GOAL_HOURS,
        "table_agent_env_steps_per_s": total_steps / (hours * 3600),
        "goal_agent_env_steps_per_s": total_steps / (GOAL_HOURS * 3600),
        "wall_s": time.perf_counter() - t0, **provenance(),
    }
    if len(a.variants) > 1:
        record["table_hours_by_variant"] = {v: sum(r["variants"][v]["hours_for_1M_steps"] for r in rows.values())
                                            for v in a.variants}
    out = Path(a.out) / "benchmarks" / "paper_table.json"
    save_json(record, out)
    print(f"the table: {hours:.1f} h at {record['table_agent_env_steps_per_s']:,.0f} agent-env-steps/s (goal "
          f"{GOAL_HOURS:.0f} h, {record['goal_agent_env_steps_per_s']:,.0f}/s) -> {out}")


if __name__ == "__main__":
    main()

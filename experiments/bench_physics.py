"""Benchmark: the physics behind σ-DDPG's MuJoCo tasks, side by side in one run.

1. Env-steps per second at each agent count (``--agents``, default 1 10 100 300; one env per agent,
   vmapped, random actions, one ``jit(lax.scan)`` over ``--steps`` steps) for native MuJoCo (the
   host callback inside jit, ``backend="mujoco"``) and each Brax backend (``spring``, ``positional``,
   ``generalized``, ``mjx``), per task.  Compile time is reported apart and not counted.
2. The callback's overhead: the same batch stepped outside JAX, by ``mujoco.rollout`` (its C++ loop on
   the calling thread, as the callback's loop runs) and by the engine's own numpy loop
   (``ecjax.envs.mujoco.Engine.step``), against the callback inside jit.
3. σ-DDPG end to end (``jit(vmap(ddpg.train))``, plain DDPG, ``--ddpg-agents`` agents of one env each,
   ``--ddpg-steps`` env steps) on native MuJoCo against the same learner on Brax's default backend.
4. A learning check for part 5 (``--learn-tasks``, ``--learn-steps``): one σ-DDPG agent (the paper's
   setting, ecjax's defaults) on native MuJoCo, tested every ``--learn-steps / 4`` steps.

The Brax backends run Brax's own models and rewards, native MuJoCo gymnasium v5's; MJX (Brax's ``mjx``
pipeline) runs Brax's model on MuJoCo's dynamics.  Only ratios within one run count: the machine,
its load average (before and after), versions and the git commit are written beside the figures (each
figure the fastest of ``--repeats`` calls: other load on a shared machine only ever slows a call down),
to ``results/benchmarks/physics.json`` and ``physics.md``.

    python experiments/bench_physics.py                   # the default, about 10 minutes on 2 quiet cores
    # what results/benchmarks/physics.learn.* holds: three HalfCheetah agents' learning check
    python experiments/bench_physics.py --tasks --ddpg-tasks --learn-tasks halfcheetah --learn-seeds 3 \\
        --out results/benchmarks/physics.learn
    # what results/benchmarks/physics.tasks.* holds: the other four tasks, and learning checks on two more
    python experiments/bench_physics.py --tasks walker2d ant humanoid inverted_pendulum --agents 10 100 \\
        --backends mujoco spring generalized --ddpg-tasks --learn-tasks halfcheetah hopper \\
        --out results/benchmarks/physics.tasks
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ecjax.deep import ddpg
from ecjax.envs import control
from ecjax.envs import mujoco as native
from ecjax.host import cpu_model
from ecjax.sweeps.store import provenance, save_json

BRAX_BACKENDS = ("spring", "positional", "generalized", "mjx")


REPEATS = 1  # calls per measurement, the fastest kept (--repeats); a call over REPEAT_UNDER_S is not repeated
REPEAT_UNDER_S = 10.0


def best_of(fn) -> float:
    """The fastest of up to REPEATS timed calls of ``fn()``: on a shared machine the other load only ever adds."""
    best = np.inf
    for _ in range(REPEATS):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
        if best > REPEAT_UNDER_S:
            break
    return best


def timed(fn, *args) -> tuple[float, float, object]:
    """(run seconds, compile seconds, output) of a call, compiled ahead of time; the run the best of REPEATS."""
    t = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    c = time.perf_counter() - t
    out = []
    sec = best_of(lambda: out.append(jax.block_until_ready(compiled(*args))))
    return sec, c, out[0]


def env_rate(task, n: int, steps: int) -> dict[str, float]:
    """Env-steps/s of ``n`` vmapped envs over ``steps`` steps of random actions (reset outside the timing)."""
    keys = jax.random.split(jax.random.key(0), n)
    st0 = jax.block_until_ready(control.strong(jax.jit(jax.vmap(task.reset))(keys)))

    def run(st, key):
        def body(st, k):
            a = jax.random.uniform(k, (n, task.action_size), jnp.float32, -1.0, 1.0)
            st = control.strong(jax.vmap(task.step)(st, a))
            return st, st.reward.sum()

        st, r = jax.lax.scan(body, st, jax.random.split(key, steps))
        return r.sum() + st.obs.sum()  # the final state too, or XLA may drop constant-reward physics

    sec, comp, _ = timed(run, st0, jax.random.key(1))
    return {"steps_per_s": n * steps / sec, "compile_s": comp, "run_s": sec}


def host_rates(task: native.MujocoTask, n: int, steps: int, callback_s: float) -> dict[str, float]:
    """The same batch outside JAX: ``mujoco.rollout`` (nthread 0: the calling thread, as the callback) and the
    engine's numpy loop, ``steps`` env steps each; the callback's overhead against both."""
    import mujoco
    from mujoco import rollout

    m, e = task.model, task.engine
    rng = np.random.default_rng(0)
    state, _ = e.reset(np.tile(m.qpos0, (n, 1)) + rng.uniform(-0.01, 0.01, (n, m.nq)),
                       rng.uniform(-0.01, 0.01, (n, m.nv)))
    ctrl = rng.uniform(-1, 1, (steps, n, m.nu)) * 0.5 * (task.ctrl_high - task.ctrl_low)
    def engine():
        s = state
        for u in ctrl:
            s, _ = e.step(s, u)

    engine_s = best_of(engine)
    full = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
    d = mujoco.MjData(m)
    init = np.empty((n, mujoco.mj_stateSize(m, full)))
    for i in range(n):  # the same start states, in rollout's layout (the warm start passed apart)
        mujoco.mj_setState(m, d, state[i], native.STATE_SPEC)
        mujoco.mj_getState(m, d, init[i], full)
    ws = np.zeros((n, m.nv))
    fs = task.spec.frame_skip
    with rollout.Rollout(nthread=0) as r:
        r.rollout(m, d, init, np.repeat(ctrl[0][:, None], fs, 1), nstep=fs, initial_warmstart=ws)  # warm up
        def bare():
            x = init
            for u in ctrl:
                out, _ = r.rollout(m, d, x, np.repeat(u[:, None], fs, 1), nstep=fs, initial_warmstart=ws)
                x = out[:, -1]

        rollout_s = best_of(bare)
    return {"rollout_steps_per_s": n * steps / rollout_s, "engine_steps_per_s": n * steps / engine_s,
            "callback_over_rollout": callback_s / rollout_s, "callback_over_engine": callback_s / engine_s}


def ddpg_rate(env: str, backend: str, agents: int, steps: int) -> dict[str, float]:
    """σ-DDPG (plain DDPG, the paper's setting) end to end: agent-env-steps/s of ``jit(vmap(train))``."""
    cfg = ddpg.ddpg_config(env, backend=backend, num_steps=steps, eval_every=steps, eval_envs=1, eval_steps=1,
                           learning_starts=min(1_000, steps // 2), buffer_size=steps)
    keys = jax.random.split(jax.random.key(0), agents)
    sec, comp, out = timed(lambda k: jax.vmap(lambda kk: ddpg.train(cfg, kk))(k), keys)
    return {"steps_per_s": agents * steps / sec, "compile_s": comp, "run_s": sec,
            "finite": bool(np.all(np.isfinite(np.asarray(out["critic_loss"]))))}


def learn_check(env: str, steps: int, seeds: int = 1) -> dict:
    """σ-DDPG agents (ecjax's defaults, σ = 0.2; ``seeds`` of them, vmapped) on native MuJoCo: the noise-free test
    return every steps/4, per seed and its mean (``test_return``, ``train_return``: means over seeds)."""
    every = steps // 4
    cfg = ddpg.ddpg_config(env, backend="mujoco", num_steps=steps, eval_every=every, eval_envs=5)
    keys = jax.random.split(jax.random.key(0), seeds)
    sec, comp, out = timed(lambda k: jax.vmap(lambda kk: ddpg.train(cfg, kk))(k), keys)
    test, train = np.asarray(out["test_return"]), np.asarray(out["train_return"])
    return {"steps": np.asarray(out["steps"])[0].tolist(), "seeds": seeds, "test_return": test.mean(0).tolist(),
            "train_return": np.nanmean(train, 0).tolist(), "test_return_seeds": test.tolist(),
            "train_return_seeds": train.tolist(), "run_s": sec, "compile_s": comp}


def machine() -> dict:
    return {"platform": platform.platform(), "processor": platform.processor(), "cpus": os.cpu_count(),
            "cpu_model": cpu_model()}


def markdown(res: dict) -> str:
    lines = [f"# Physics benchmark ({res['provenance']['created_utc']})", "",
             f"Command: `python {' '.join(res['provenance']['argv'])}`  ",
             f"Machine: {res['machine']['cpu_model']}, {res['machine']['cpus']} CPUs; load average before "
             f"{res['load_before']}, after {res['load_after']}  ",
             f"Commit: {res['provenance']['git']['commit']} (dirty: {res['provenance']['git']['dirty']}); "
             f"mujoco {res['provenance']['versions'].get('mujoco')}, jax {res['provenance']['versions'].get('jax')}, "
             f"brax {res['provenance']['versions'].get('brax')}"]
    agents = res["args"]["agents"]
    if res["env"]:
        lines += ["", "## Env-steps/s (one env per agent, vmapped, random actions; compile excluded)", ""]
    for task, by in res["env"].items():
        lines += [f"### {task}", "", "| backend | " + " | ".join(f"{n} agents" for n in agents) + " |",
                  "|---" * (len(agents) + 1) + "|"]
        for b, row in by.items():
            lines.append(f"| {b} | " + " | ".join(f"{row[str(n)]['steps_per_s']:,.0f}" if str(n) in row else "-"
                                                   for n in agents) + " |")
        lines.append("")
    if any(res["overhead"].values()):
        lines += ["## The callback against the same batch stepped outside JAX", "",
                  "| task | agents | callback in jit | mujoco.rollout | engine loop | callback / rollout time |",
                  "|---|---|---|---|---|---|"]
    for task, by in res["overhead"].items():
        for n, o in by.items():
            lines.append(f"| {task} | {n} | {res['env'][task]['mujoco'][n]['steps_per_s']:,.0f} | "
                         f"{o['rollout_steps_per_s']:,.0f} | {o['engine_steps_per_s']:,.0f} | "
                         f"{o['callback_over_rollout']:.2f} |")
    if res["ddpg"]:
        lines += ["", f"## σ-DDPG end to end ({res['args']['ddpg_agents']} agents × {res['args']['ddpg_steps']} "
                  "env steps, agent-env-steps/s)", "", "| task | backend | steps/s | compile s |", "|---|---|---|---|"]
        for task, by in res["ddpg"].items():
            for b, r in by.items():
                lines.append(f"| {task} | {b} | {r['steps_per_s']:,.0f} | {r['compile_s']:.0f} |")
    if res["learn"]:
        steps = next(iter(res["learn"].values()))["steps"]
        seeds = next(iter(res["learn"].values())).get("seeds", 1)
        lines += ["", f"## Learning check: σ-DDPG on native MuJoCo, mean of {seeds} agent(s) (noise-free test return; "
                  "train return)",
                  "", "| task | " + " | ".join(f"{s:,} steps" for s in steps) + " |", "|---" * (len(steps) + 1) + "|"]
        for task, r in res["learn"].items():
            lines.append(f"| {task} | " + " | ".join(f"{x:.0f}; {y:.0f}" for x, y in zip(r["test_return"],
                                                                                      r["train_return"])) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", nargs="*", default=["halfcheetah", "hopper"], choices=native.NAMES)
    p.add_argument("--backends", nargs="+", default=["mujoco", *BRAX_BACKENDS], choices=["mujoco", *BRAX_BACKENDS])
    p.add_argument("--agents", nargs="+", type=int, default=[1, 10, 100, 300])
    p.add_argument("--steps", type=int, default=100, help="env steps per measurement (each agent)")
    p.add_argument("--ddpg-tasks", nargs="*", default=["halfcheetah", "hopper"], choices=native.NAMES)
    p.add_argument("--ddpg-agents", type=int, default=10)
    p.add_argument("--ddpg-steps", type=int, default=2_000)
    p.add_argument("--learn-tasks", nargs="*", default=["inverted_pendulum"], choices=native.NAMES)
    p.add_argument("--learn-steps", type=int, default=20_000)
    p.add_argument("--learn-seeds", type=int, default=1, help="agents per learning check (their mean is shown)")
    p.add_argument("--repeats", type=int, default=3, help="timed calls per measurement, the fastest kept")
    p.add_argument("--out", default="results/benchmarks/physics", help="writes OUT.json and OUT.md")
    a = p.parse_args(argv)
    if any(n < 1 for n in a.agents) or a.steps < 1:
        p.error("argument --agents and --steps must be positive")
    global REPEATS
    REPEATS = max(1, a.repeats)
    res = {"args": vars(a), "machine": machine(), "load_before": os.getloadavg(), "env": {}, "overhead": {},
           "ddpg": {}, "learn": {}}
    t0 = time.time()
    for task_name in a.tasks:
        res["env"][task_name], res["overhead"][task_name] = {}, {}
        for b in a.backends:
            task = control.make(task_name, backend=b)
            res["env"][task_name][b] = {}
            for n in a.agents:
                r = env_rate(task, n, a.steps)
                res["env"][task_name][b][str(n)] = r
                print(f"{task_name:>17} {b:>11} {n:>4} agents: {r['steps_per_s']:>9,.0f} steps/s "
                      f"(compile {r['compile_s']:.0f} s)", flush=True)
                if b == "mujoco":
                    o = host_rates(task, n, a.steps, r["run_s"])
                    res["overhead"][task_name][str(n)] = o
                    print(f"{'':>34} rollout {o['rollout_steps_per_s']:,.0f}, engine {o['engine_steps_per_s']:,.0f}"
                          f" steps/s; callback/rollout time {o['callback_over_rollout']:.2f}", flush=True)
    for task_name in a.ddpg_tasks:
        res["ddpg"][task_name] = {}
        for b in ("mujoco", control.default_backend(task_name) if control.default_backend(task_name) != "mujoco"
                  else "spring"):
            r = ddpg_rate(task_name, b, a.ddpg_agents, a.ddpg_steps)
            res["ddpg"][task_name][b] = r
            print(f"ddpg {task_name:>12} {b:>11}: {r['steps_per_s']:,.0f} agent-steps/s (compile {r['compile_s']:.0f} s)",
                  flush=True)
    for task_name in a.learn_tasks:
        r = learn_check(task_name, a.learn_steps, max(1, a.learn_seeds))
        res["learn"][task_name] = r
        print(f"learn {task_name}: test return {np.round(r['test_return'], 1)} at {r['steps']}", flush=True)
    res["load_after"] = os.getloadavg()
    res["wall_s"] = time.time() - t0
    res["provenance"] = provenance()
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_json(res, f"{out}.json")
    Path(f"{out}.md").write_text(markdown(res))
    print(f"wrote {out}.json and .md ({res['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()

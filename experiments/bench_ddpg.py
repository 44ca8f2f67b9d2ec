"""Benchmark: σ-DDPG agent-env-steps per second on Brax envs, side by side in one run.

At 1, 10, 100 and 300 agents (one env each, vmapped), for the same number of env steps, per env:

1. ecjax end to end (``jit(vmap(ddpg.train))``), plain DDPG in the shared setting below;
2. its parts alone, vmapped the same way: the env stepping with random actions (the learner's own
   env step) and the learner's update (a batch sampled from a buffer of random transitions, critic
   target, critic and actor gradients, Adam, soft targets; as many as the run takes), each timed as its
   loop alone (its initial state made before).  What the end-to-end run spends beyond their sum is the
   acting (actor, noise, buffer writes, observation statistics, resets), the initial state and the
   bookkeeping;
3. rejax 0.1.3's TD3 set up as DDPG (``bench_ddpg_rejax.py``, in its own virtual environment, given
   with ``--rejax-python``): same env, backend, steps, agents, batch, buffer and warm-up;
4. ecjax in the paper's setting (layer norm, critic L2, actor 1e-4), DDPG and Expected σ-DDPG
   (D1 = D2 = 10), end to end, at the agent counts of ``--paper-agents``;
5. each Brax backend's env stepping alone, 64 batched envs, random actions (the default backend's case).

The shared setting: 64-64 ReLU actor and critic without layer norm, observation normalisation,
batch 64, buffer 10,000, 250 uniform-action warm-up steps, then one gradient step per env step, τ 0.01,
Gaussian noise 0.2, Adam 1e-3 for both nets, no critic L2.  Each env's default backend
(``ecjax.envs.control.default_backend``; ``--backend`` for another: rejax needs one of Brax's).  Writes
``results/bench_ddpg/benchmark.json`` and ``scaling.png`` (``--name`` picks the sub-folder).  Every time is
the fastest of ``--repeats`` calls after an untimed one (``_timing.py``; rejax's alike); at each agent count
ecjax's run, its parts and its paper settings are timed in the same interleaved rounds.

    python experiments/bench_ddpg.py --rejax-python .venv-rejax/bin/python
    # what results/bench_ddpg/ holds: one env per core, both libraries pinned alike
    taskset -c 0 python experiments/bench_ddpg.py --envs inverted_pendulum --name bench_ddpg/inverted_pendulum \
        --rejax-python .venv-rejax/bin/python &
    taskset -c 1 python experiments/bench_ddpg.py --envs halfcheetah --backend spring --name bench_ddpg/halfcheetah \
        --rejax-python .venv-rejax/bin/python
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from _timing import fastest, prepared, random_rows, read_only_buffer_scan, timed, timed_rounds, worker_record

from ecjax import prng
from ecjax.deep import ddpg, replay
from ecjax.envs import control
from ecjax.sweeps.store import provenance, save_json

PARTS = ("env", "update")


def configs(env: str, backend: str, steps: int, learning_starts: int, buffer_size: int):
    common = dict(sigma=0.2, backend=backend, num_steps=steps, eval_every=steps, eval_steps=1, eval_envs=1,
                  buffer_size=buffer_size, learning_starts=learning_starts, batch_size=64, tau=0.01,
                  random_warmup=True)
    shared = ddpg.ddpg_config(env, criterion="standard", layer_norm=False, actor_lr=1e-3, critic_lr=1e-3,
                              critic_l2=0.0, **common)
    paper = {c: ddpg.ddpg_config(env, criterion=c, **common) for c in ("standard", "expected")}
    return shared, paper


def end_to_end(cfg, n: int) -> tuple:
    """``(fn, cfg, keys)``: ``vmap(train)`` over n agents' keys, as research code (and rejax's benchmark) calls it."""
    return jax.vmap(ddpg.train, in_axes=(None, 0)), cfg, jax.random.split(jax.random.key(0), n)


def parts(cfg, n: int, repeats: int, names=PARTS) -> dict[str, float]:
    """Seconds for the parts in ``names`` alone (n agents vmapped), timed in rounds: see :func:`part_programs`."""
    return fastest(part_programs(cfg, n, names), repeats)


def part_programs(cfg, n: int, names=PARTS) -> dict[str, tuple]:
    """``{name: (fn, states)}`` for the env stepping alone and the network updates alone, each as the learner
    runs it: its random numbers (``prng.fast``, as ``train`` wraps its key), and its ``update`` (a batch
    sampled from the buffer, the critic target, the critic and actor gradients, Adam, the soft targets) on a
    buffer of random transitions that grows as the run's does, so that no batch is loop-invariant and each
    update samples among as many rows as the run's update at that step.  Each part's initial state (``init``,
    the buffer's fill) is made here, once per agent (``_timing.prepared``): the timed program is the part's
    loop alone."""
    T = cfg.num_steps
    keys = jax.random.split(jax.random.key(0), n)
    rows = min(T * cfg.num_envs, cfg.buffer_size)
    unit, burst = cfg.train_every * cfg.num_envs, cfg.updates_per_train

    def env_setup(key):
        key = prng.fast(key)
        ts = ddpg.init(cfg, key)
        return ts.env_state, ts.t_episode, ts.reset_pool, key

    def env_only(state):
        def body(c, k):
            st, t = c
            a = jax.random.uniform(k, (cfg.num_envs, cfg.action_size), jnp.float32, -1.0, 1.0)
            st, t, terminated, truncated = ddpg.step_envs(cfg, st, t, a)
            # an ended episode restarts from the pool's state, as the learner's do (a fallen pendulum's
            # physics, stepped on, ran to NaN)
            done = terminated | truncated
            st = jax.tree.map(lambda p, x: jnp.where(done.reshape(done.shape + (1,) * (x.ndim - 1)), p, x), pool, st)
            return (st, jnp.where(done, 0, t)), st.reward.sum()

        st, t, pool, key = state
        (st, _), r = jax.lax.scan(body, (st, t), jax.random.split(key, T))
        # The final state joins the output: InvertedPendulum's reward is a constant 1, and XLA would
        # otherwise drop the physics from the loop as dead code.
        return r.sum() + st.obs.sum()

    def update_setup(key):
        k_fill, key = jax.random.split(prng.fast(key))
        ts = ddpg.init(cfg, key)
        return ts.replace(buffer=replay.add(ts.buffer, random_rows(ts.buffer.data, k_fill, rows))), key

    def update_only(state):
        ts, key = state
        # the run's buffer holds learning_starts + (u + 1) · unit transitions at the bursts of its u-th unit
        size_at = lambda i: jnp.minimum(cfg.learning_starts + (i // burst + 1) * unit, rows)
        ts = read_only_buffer_scan(lambda ts, i: ddpg.update(cfg, ts, jax.random.fold_in(key, i))[0], ts,
                                   (T - cfg.learning_starts) // unit * burst, size_at)
        return jax.tree.leaves(ts.actor)[0].sum()

    parts = {"env": (env_setup, env_only), "update": (update_setup, update_only)}
    return {name: prepared(*parts[name], keys) for name in names}


def backend_rates(env: str, repeats: int, n_envs: int = 64, steps: int = 500) -> dict[str, float]:
    """Env steps per second of each Brax backend, ``n_envs`` batched envs, random actions: the
    figures behind the per-env default backend."""
    rates = {}
    for backend in control.BACKENDS:
        task = control.make(env, backend=backend)

        def run(key):
            st = control.strong(jax.vmap(task.reset)(jax.random.split(key, n_envs)))

            def body(st, k):
                a = jax.random.uniform(k, (n_envs, task.action_size), jnp.float32, -1.0, 1.0)
                st = control.strong(jax.vmap(task.step)(st, a))
                return st, st.reward.sum()

            st, r = jax.lax.scan(body, st, jax.random.split(key, steps))
            return r.sum() + st.obs.sum()  # the final state too, or XLA may drop constant-reward physics

        rates[backend] = n_envs * steps / timed(run, jax.random.key(0), repeats=repeats)[0]
    return rates


def rejax_rates(python: str, env: str, backend: str, agents, steps, learning_starts, buffer_size,
                repeats: int) -> dict:
    cmd = [python, str(Path(__file__).with_name("bench_ddpg_rejax.py")), "--env", env, "--backend", backend,
           "--agents", *map(str, agents), "--steps", str(steps), "--learning-starts", str(learning_starts),
           "--buffer-size", str(buffer_size), "--repeats", str(repeats)]
    done = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return worker_record(done.stdout)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", nargs="+", default=["inverted_pendulum", "halfcheetah"])
    p.add_argument("--backend", default=None, help="Brax backend (default: the env's default, see ecjax.envs.control)")
    p.add_argument("--agents", type=int, nargs="+", default=[1, 10, 100, 300])
    p.add_argument("--paper-agents", type=int, nargs="*", default=[10, 100])
    p.add_argument("--steps", type=int, default=1_000, help="env steps per agent")
    p.add_argument("--learning-starts", type=int, default=250)
    p.add_argument("--buffer-size", type=int, default=10_000)
    p.add_argument("--rejax-python", default=None, help="python of a virtual environment with rejax 0.1.3 and brax")
    p.add_argument("--backends", action=argparse.BooleanOptionalAction, default=True,
                   help="also time every Brax backend's env stepping (64 envs, random actions)")
    p.add_argument("--repeats", type=int, default=2, help="timed calls after an untimed one; the fastest counts")
    p.add_argument("--out", default="results")
    p.add_argument("--name", default="bench_ddpg", help="results sub-folder (may be nested, e.g. bench_ddpg/hc)")
    a = p.parse_args(argv)
    for e in a.envs:
        if e not in control.BRAX:
            p.error(f"argument --envs: {e!r} is not one of {list(control.BRAX)}")
    if a.backend is not None and a.backend not in control.BACKENDS:
        p.error(f"argument --backend must be one of {list(control.BACKENDS)}; got {a.backend!r}")
    if a.steps <= a.learning_starts or a.learning_starts < 64:
        p.error(f"arguments --steps and --learning-starts: need steps > learning_starts >= 64; got {a.steps}, "
                f"{a.learning_starts}")
    if a.repeats < 1:
        p.error(f"argument --repeats must be >= 1; got {a.repeats}")
    if min(a.agents + a.paper_agents) < 1:
        p.error("arguments --agents and --paper-agents must be >= 1")
    if a.buffer_size < 64:
        p.error(f"argument --buffer-size must be >= the batch (64); got {a.buffer_size}")
    if a.rejax_python is not None and not Path(a.rejax_python).exists():
        p.error(f"argument --rejax-python: no such file {a.rejax_python}")
    brax_backends = [b for b in control.BACKENDS if b != "mujoco"]
    native = [e for e in a.envs if (a.backend or control.default_backend(e)) not in brax_backends]
    if a.rejax_python is not None and native:
        p.error(f"argument --backend: rejax steps Brax's backends only ({', '.join(brax_backends)}), and "
                f"{native} would run on {a.backend or 'its default, native MuJoCo'}; pass --backend spring")

    t0 = time.perf_counter()
    out = {"settings": vars(a), "envs": {}}
    for env in a.envs:
        backend = a.backend or control.default_backend(env)
        shared, paper = configs(env, backend, a.steps, a.learning_starts, a.buffer_size)
        rows = {}
        for n in sorted(set(a.agents) | set(a.paper_agents)):
            # the run, its parts and the paper settings in the same rounds: their ratios are what the table reports
            programs = {"run": end_to_end(shared, n), **part_programs(shared, n)} if n in a.agents else {}
            if n in a.paper_agents:
                programs.update({f"paper_{c}": end_to_end(cfg, n) for c, cfg in paper.items()})
            secs = timed_rounds(programs, a.repeats)
            row = rows.setdefault(str(n), {})
            if n in a.agents:
                (e2e, comp), env_s, update_s = secs["run"], secs["env"][0], secs["update"][0]
                row.update({
                    "ecjax_agent_steps_per_s": n * a.steps / e2e, "ecjax_compile_s": comp,
                    "env_alone_steps_per_s": n * a.steps / env_s,
                    "update_alone_updates_per_s": n * (a.steps - a.learning_starts) / update_s,
                    "overhead_vs_parts": e2e / (env_s + update_s) - 1.0,
                })
            for c in paper if n in a.paper_agents else ():
                row[f"paper_{c}_agent_steps_per_s"] = n * a.steps / secs[f"paper_{c}"][0]
            print(env, n, json.dumps(row), flush=True)
        if a.rejax_python:
            rj = rejax_rates(a.rejax_python, env, backend, a.agents, a.steps, a.learning_starts, a.buffer_size,
                             a.repeats)
            out.setdefault("rejax_versions", rj["versions"])
            for n in a.agents:
                r = rows[str(n)]
                r["rejax_agent_steps_per_s"] = rj["agent_steps_per_s"][str(n)]
                r["rejax_compile_s"] = rj["compile_s"][str(n)]
                r["speedup_vs_rejax"] = r["ecjax_agent_steps_per_s"] / r["rejax_agent_steps_per_s"]
                print(env, n, f"rejax {r['rejax_agent_steps_per_s']:.0f}/s, ecjax/rejax {r['speedup_vs_rejax']:.2f}x",
                      flush=True)
        out["envs"][env] = rows
        out.setdefault("backend", {})[env] = backend
        if a.backends:
            out.setdefault("backends_64_envs_steps_per_s", {})[env] = backend_rates(env, a.repeats)
            print(env, "backends (64 envs):", out["backends_64_envs_steps_per_s"][env], flush=True)
    out["wall_s"] = time.perf_counter() - t0
    out["cpu_affinity"] = sorted(os.sched_getaffinity(0))
    out.update(provenance())
    root = Path(a.out) / a.name
    save_json(out, root / "benchmark.json")
    plot(out, a, root / "scaling.png")
    print(f"written to {root}/ in {out['wall_s']:.0f}s")


def plot(out, a, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(out["envs"]), figsize=(5 * len(out["envs"]), 3.6), squeeze=False)
    for ax, (env, rows) in zip(axes[0], out["envs"].items()):
        n = [int(k) for k in rows if "ecjax_agent_steps_per_s" in rows[k]]
        for key, label, style in (("ecjax_agent_steps_per_s", "ecjax DDPG end to end", "o-"),
                                  ("update_alone_updates_per_s", "update alone (updates/s)", "s--"),
                                  ("env_alone_steps_per_s", "env alone", "^--"),
                                  ("rejax_agent_steps_per_s", "rejax TD3 as DDPG", "x-")):
            ys = [rows[str(k)].get(key) for k in n]
            if all(y is not None for y in ys):
                ax.plot(n, ys, style, label=label)
        pn = [int(k) for k in rows if "paper_expected_agent_steps_per_s" in rows[k]]
        for c, style in (("standard", "d:"), ("expected", "v:")):
            if pn:
                ax.plot(pn, [rows[str(k)][f"paper_{c}_agent_steps_per_s"] for k in pn], style,
                        label=f"ecjax {'DDPG' if c == 'standard' else 'Expected σ-DDPG'}, paper setting")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("agents (one env each, vmapped)")
        ax.set_title(f"{env} ({out['backend'][env]}), {a.steps} steps per agent", fontsize=9)
    axes[0, 0].set_ylabel("agent-env-steps per second")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()

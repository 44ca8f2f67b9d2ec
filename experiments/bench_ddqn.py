"""Benchmark: α-DDQN agent-env-steps per second on Breakout-MinAtar, side by side in one run.

At 1, 8, 32 and 128 agents (one env each, vmapped by ``sweep``), for the same number of env steps:

1. ecjax end to end (``sweep(ddqn.train, ...)``, Expected α-DDQN, the most expensive target);
2. its parts alone, vmapped the same way: the env stepping with random actions, the acting
   forward pass, and the learner's update (a batch sampled from a buffer of random transitions,
   the gradient step, the target sync; as many as the run takes), each timed as its loop alone (its
   initial state made before).  What the end-to-end run spends beyond their sum is the buffer writes,
   the exploration, the initial state and the bookkeeping;
3. rejax 0.1.3's DQN with double Q (``bench_ddqn_rejax.py``, in its own virtual environment,
   given with ``--rejax-python``), with the same game, network, steps and agents.

The shared setting is rejax's shape of DQN: MLP (64, 64) ReLU on the flattened frame, one gradient
step per env step, batch 32, buffer 10,000, 1,000 warm-up steps, target period 1,000, Adam 1e-4.
Every time is the fastest of ``--repeats`` calls after an untimed one (``_timing.py``; rejax's alike); at each
agent count ecjax's run, its parts and its paper setting are timed in the same interleaved rounds.
ecjax's paper setting (MinAtar's convolutional network, one update per 4 env steps) is measured
too, end to end.  Writes ``results/bench_ddqn/benchmark.json`` and ``scaling.png``.

    python experiments/bench_ddqn.py --rejax-python .venv-rejax/bin/python
"""

from __future__ import annotations

import argparse
import subprocess
from pathlib import Path

import jax
import jax.numpy as jnp

from _timing import fastest, prepared, random_rows, read_only_buffer_scan, worker_record

from ecjax import prng
from ecjax.deep import ddqn, replay
from ecjax.sweeps.store import provenance, save_json

GAME = "Breakout-MinAtar"
PARTS = ("env", "forward", "update")


def configs(steps: int):
    common = dict(alpha=0.01, criterion="expected", num_steps=steps, eval_every=steps, eval_steps=1, eval_envs=1,
                  buffer_size=10_000, learning_starts=1_000, batch_size=32, lr=1e-4, target_period=1_000,
                  eps_anneal_steps=steps // 10, max_grad_norm=10.0)
    shared = ddqn.ddqn_config(GAME, network="mlp", hidden=(64, 64), train_every=1, **common)
    paper = ddqn.ddqn_config(GAME, train_every=4, **common)
    return shared, paper


def end_to_end(cfg, n: int) -> tuple:
    """``(fn, cfg, keys)``: ``vmap(train)`` over n agents' keys, as research code (and rejax's benchmark) calls it.

    (``sweep`` runs the same function; it pads a lone agent to two for bitwise reproducibility,
    which would double the n = 1 figure's work.)
    """
    return jax.vmap(ddqn.train, in_axes=(None, 0)), cfg, jax.random.split(jax.random.key(0), n)


def parts(cfg, n: int, repeats: int, names=PARTS) -> dict[str, float]:
    """Seconds for the parts in ``names`` alone (n agents vmapped), timed in rounds: see :func:`part_programs`."""
    return fastest(part_programs(cfg, n, names), repeats)


def part_programs(cfg, n: int, names=PARTS) -> dict[str, tuple]:
    """``{name: (fn, states)}`` for the env alone, the acting forward passes alone, the updates alone, each as
    the learner runs it: its random numbers (``prng.fast``, as ``train`` wraps its key), and its ``update``
    (a batch sampled from the buffer, the double-Q targets, the gradient step, the target sync) on a buffer
    of random transitions that grows as the run's does, so that no batch is loop-invariant and each update
    samples as many rows as the run's update at that step.  Each part's initial state (``init``, the buffer's
    fill, the forward pass's frames) is made here, once per agent (``_timing.prepared``): the timed program is
    the part's loop alone."""
    T = cfg.num_steps
    net = ddqn.network(cfg)
    keys = jax.random.split(jax.random.key(0), n)
    unit = cfg.train_every * cfg.num_envs
    n_updates = (T - cfg.learning_starts) // unit
    rows = min(T * cfg.num_envs, cfg.buffer_size)

    def env_setup(key):
        key = prng.fast(key)
        return ddqn.init(cfg, net, key).env_state, key

    def env_only(state):  # the learner's own env step (num_envs envs per agent), random actions
        def body(st, k):
            ka, ks = jax.random.split(k)
            a = jax.random.randint(ka, (cfg.num_envs,), 0, cfg.num_actions)
            obs, st, r, *_ = ddqn.step_envs(cfg, ks, st, a)
            return st, r

        st, key = state
        return jax.lax.scan(body, st, jax.random.split(key, T))[1].sum()

    def forward_setup(key):
        key = prng.fast(key)
        ts = ddqn.init(cfg, net, key)
        # 64 random frames, one per step in turn: the frames cost nothing in the loop (the learner's are its env's)
        return ts.params, jax.random.bernoulli(key, 0.1, (64, 1, *ts.obs.shape[1:])).astype(jnp.float32)

    def forward_only(state):
        params, frames = state
        act = lambda c, i: (c, jnp.argmax(net.apply(params, frames[i % frames.shape[0]]), -1))
        return jax.lax.scan(act, 0, jnp.arange(T))[1].sum()

    def update_setup(key):
        k_fill, key = jax.random.split(prng.fast(key))
        ts = ddqn.init(cfg, net, key)
        fill = random_rows(ts.buffer.data, k_fill, rows, int_high=cfg.num_actions)
        return ts.replace(buffer=replay.add(ts.buffer, fill)), key

    def update_only(state):
        ts, key = state
        t_at = lambda i: cfg.learning_starts + (i + 1) * unit
        # the run's buffer holds t transitions at this update: its batches come from that many rows
        ts = read_only_buffer_scan(lambda ts, i: ddqn.update(cfg, net, ts, jax.random.fold_in(key, i), t_at(i))[0],
                                   ts, n_updates, lambda i: jnp.minimum(t_at(i), rows))
        return jax.tree.leaves(ts.params)[0].sum()

    parts = {"env": (env_setup, env_only), "forward": (forward_setup, forward_only),
             "update": (update_setup, update_only)}
    return {name: prepared(*parts[name], keys) for name in names}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agents", type=int, nargs="+", default=[1, 8, 32, 128])
    p.add_argument("--steps", type=int, default=5_000, help="env steps per agent (> 1,000 warm-up steps)")
    p.add_argument("--rejax-python", default=None, help="python of a virtual environment with rejax 0.1.3")
    p.add_argument("--repeats", type=int, default=2, help="timed calls after an untimed one; the fastest counts")
    p.add_argument("--out", default="results")
    a = p.parse_args(argv)
    if a.steps <= 1_000 or a.steps % 10:
        p.error(f"argument --steps must be > 1000 and a multiple of 10; got {a.steps}")
    if min(a.agents) < 1:
        p.error("argument --agents must be >= 1")
    if a.repeats < 1:
        p.error(f"argument --repeats must be >= 1; got {a.repeats}")
    if a.rejax_python is not None and not Path(a.rejax_python).exists():
        p.error(f"argument --rejax-python: no such file {a.rejax_python}")
    shared, paper = configs(a.steps)

    rows = {}
    for n in a.agents:
        # the run, its parts and the paper setting in the same rounds: their ratios are what the table reports
        pt = fastest({"run": end_to_end(shared, n), "paper": end_to_end(paper, n), **part_programs(shared, n)},
                     a.repeats)
        t_e2e, t_paper = pt.pop("run"), pt.pop("paper")
        overhead = 1.0 - sum(pt.values()) / t_e2e
        rows[str(n)] = {
            "ecjax_shared_setting": n * a.steps / t_e2e,
            "ecjax_paper_setting": n * a.steps / t_paper,
            "env_alone": n * a.steps / pt["env"],
            "parts_s": pt, "end_to_end_s": t_e2e,
            "buffer_exploration_bookkeeping_share": overhead,
        }
        print(f"{n:4d} agents: ecjax {rows[str(n)]['ecjax_shared_setting']:8.0f}/s (paper setting "
              f"{rows[str(n)]['ecjax_paper_setting']:.0f}/s), env alone {rows[str(n)]['env_alone']:.0f}/s, "
              f"parts {', '.join(f'{k} {v:.2f}s' for k, v in pt.items())} of {t_e2e:.2f}s: "
              f"overhead {100 * overhead:.0f}%", flush=True)

    rejax = None
    if a.rejax_python:
        cmd = [a.rejax_python, str(Path(__file__).with_name("bench_ddqn_rejax.py")), "--steps", str(a.steps),
               "--agents", *map(str, a.agents), "--repeats", str(a.repeats)]
        proc = subprocess.run(cmd, capture_output=True, text=True, check=True)
        rejax = worker_record(proc.stdout)
        for n in a.agents:
            r = rejax["agent_steps_per_s"][str(n)]
            rows[str(n)]["rejax_dqn"] = r
            rows[str(n)]["ecjax_over_rejax"] = rows[str(n)]["ecjax_shared_setting"] / r
            print(f"{n:4d} agents: rejax {r:8.0f}/s, ecjax/rejax {rows[str(n)]['ecjax_over_rejax']:.2f}x", flush=True)

    out = Path(a.out) / "bench_ddqn"
    record = {
        "benchmark": "alpha-DDQN on Breakout-MinAtar: agent-env-steps per second",
        "steps_per_agent": a.steps, "agents": a.agents, "repeats": a.repeats, "rows": rows,
        "shared_setting": "MLP (64, 64) ReLU, 1 update per env step, batch 32, buffer 10k, warm-up 1k, target 1k",
        "paper_setting": "MinAtar conv net (16 ch, 128 units), 1 update per 4 env steps, otherwise the same",
        "targets": {"overhead_share_below": 0.2, "ecjax_over_rejax_at_least": 2.0},
        "rejax": rejax, **provenance(),
    }
    save_json(record, out / "benchmark.json")
    plot(rows, a.agents, out / "scaling.png")
    print(f"written to {out}/")


def plot(rows, agents, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for key, label in (("ecjax_shared_setting", "ecjax α-DDQN (MLP, 1 update/step)"),
                       ("ecjax_paper_setting", "ecjax α-DDQN (MinAtar net, 1 update/4 steps)"),
                       ("rejax_dqn", "rejax 0.1.3 DQN (MLP, 1 update/step)"), ("env_alone", "env alone")):
        if key in rows[str(agents[0])]:
            ax.plot(agents, [rows[str(n)][key] for n in agents], marker="o", label=label)
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("agents in one call")
    ax.set_ylabel("agent-env-steps / s")
    ax.set_title("Breakout-MinAtar, 2-core CPU")
    ax.legend(fontsize=7)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(tmp, dpi=120)
    tmp.replace(path)


if __name__ == "__main__":
    main()

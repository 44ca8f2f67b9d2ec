"""Benchmark: agent-steps per second of the tabular learners, side by side in one run.

1. ecjax, the full study configuration: 12,000 agents (2 α settings × 3 algorithms × 2,000 seeds)
   in one ``sweep`` call (``jit(vmap(train))``), evaluation only at the start and the end; once with
   all agents in one vmap and once run ``--batch-size`` at a time inside the same jit (``lax.map``),
   which keeps each slice's state in cache (results identical, checked here).
2. The same jitted learner run one agent at a time in a Python loop over seeds.
3. A plain NumPy implementation of the same update, vectorised over the 12,000 agents,
   with a Python loop over steps.

Writes ``results/bench_tabular/benchmark.json`` (figures, ratios, provenance).

    python experiments/bench_tabular.py
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ecjax.envs.cliff import t_cliff_walking
from ecjax.sweeps import axis, grid, sweep
from ecjax.sweeps.store import provenance, save_json
from ecjax.tabular.qlearning import qlearning_config, train


def numpy_learner(mdp, alpha_maps, criteria, steps, lr, q_init, rng):
    """Q-learning / Expected / Surrogate α-QL for N agents at once, one Python iteration per step."""
    P, r, term, gamma = (np.asarray(mdp.P), np.asarray(mdp.r), np.asarray(mdp.terminal), float(mdp.gamma))
    N, S, A = alpha_maps.shape[0], r.shape[0], r.shape[1]
    succ = P.argmax(-1)  # T-Cliff-Walking is deterministic; a general sampler would be slower still
    pi0 = np.full(A, 1.0 / A)
    q = np.where(term[None, :, None], 0.0, np.full((N, S, A), q_init))
    qa = q.copy()
    s = np.zeros(N, np.int64)
    idx = np.arange(N)
    start = int(np.asarray(mdp.p0).argmax())
    for _ in range(steps):
        u = rng.random((N, 2))
        a_chosen = q[idx, s].argmax(-1)
        X = u[:, 0] < 1.0 - alpha_maps[idx, s]
        a_env = np.where(X, a_chosen, (u[:, 1] * A).astype(np.int64))
        rew, s2 = r[s, a_env], succ[s, a_env]
        done = term[s2]
        qn = q[idx, s2]
        expl = (1 - alpha_maps[idx, s2]) * qn.max(-1) + alpha_maps[idx, s2] * (qn @ pi0)
        v = np.where(criteria == 0, qn.max(-1), expl)
        y = rew + gamma * (1 - done) * v
        y_a = rew + gamma * (1 - done) * qa[idx, s2].max(-1)
        ya_all = np.where(np.arange(A)[None] == a_chosen[:, None], y_a[:, None],
                          np.where(X[:, None], q[idx, s], y_a[:, None]))
        sur = criteria == 2
        qa[idx[sur], s[sur]] = (1 - lr) * qa[idx[sur], s[sur]] + lr * ya_all[sur]
        q[idx, s, a_env] = (1 - lr) * q[idx, s, a_env] + lr * y
        s = np.where(done, start, s2)
    return q, qa


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=2000)
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--loop-agents", type=int, default=12, help="agents run one at a time in the Python loop")
    p.add_argument("--numpy-steps", type=int, default=300)
    p.add_argument("--batch-size", type=int, default=250, help="agents per lax.map slice in the second sweep")
    p.add_argument("--out", default="results")
    a = p.parse_args(argv)
    if min(a.seeds, a.steps, a.loop_agents, a.numpy_steps) < 1:
        p.error("all counts must be >= 1")
    if a.batch_size < 2:
        p.error(f"argument --batch-size must be >= 2; got {a.batch_size}")

    mdp, layout = t_cliff_walking(dtype=np.float32)
    S = mdp.num_states
    maps = np.stack([np.full(S, 0.3), layout.prior_alpha()])
    cfg = qlearning_config(mdp, alpha=0.3, lr=0.1, q_init=1.0, num_steps=a.steps, eval_every=a.steps, max_episodes=1)
    g = grid(axis("alpha", maps, labels=["0.3", "prior"]), criterion=[0, 1, 2])
    final = lambda c, k: train(c, k)["v_mix"][-1]

    whole = sweep(final, cfg, g, seeds=a.seeds)
    n = len(whole)
    vmapped_whole = n * a.steps / whole.timing["run_s"]
    print(f"ecjax sweep, one vmap: {n} agents × {a.steps} steps, run {whole.timing['run_s']:.2f}s: "
          f"{vmapped_whole:.3g} agent-steps/s")
    res = sweep(final, cfg, g, seeds=a.seeds, batch_size=a.batch_size)
    vmapped = n * a.steps / res.timing["run_s"]
    identical = bool(np.array_equal(res.metrics["value"], whole.metrics["value"]))
    print(f"ecjax sweep, {a.batch_size} agents at a time: run {res.timing['run_s']:.2f}s: {vmapped:.3g} agent-steps/s "
          f"(results identical to one vmap: {identical})")

    one = jax.jit(final)
    c1 = cfg.replace(criterion=jnp.asarray(1), alpha=jnp.asarray(maps[1], jnp.float32))
    jax.block_until_ready(one(c1, jax.random.key(0)))  # compile
    t = time.perf_counter()
    for seed in range(a.loop_agents):
        jax.block_until_ready(one(c1, jax.random.key(seed)))
    loop = a.loop_agents * a.steps / (time.perf_counter() - t)
    print(f"Python loop over agents (jitted learner): {loop:.3g} agent-steps/s")

    rng = np.random.default_rng(0)
    crits = np.tile(np.repeat(np.arange(3), a.seeds), 2)
    amaps = np.repeat(maps, 3 * a.seeds, axis=0)
    t = time.perf_counter()
    numpy_learner(mdp, amaps, crits, a.numpy_steps, 0.1, 1.0, rng)
    npy = amaps.shape[0] * a.numpy_steps / (time.perf_counter() - t)
    print(f"NumPy, vectorised over agents: {npy:.3g} agent-steps/s")

    out = Path(a.out) / "bench_tabular"
    record = {
        "benchmark": "tabular learners on T-Cliff-Walking, full study configuration",
        "agents": n, "steps": a.steps,
        "agent_steps_per_s": {"ecjax_vmapped_sweep": vmapped, "ecjax_one_vmap": vmapped_whole,
                              "python_loop_jitted": loop, "numpy_vectorised": npy},
        "ratios": {"vmapped_over_loop": vmapped / loop, "vmapped_over_numpy": vmapped / npy,
                   "sliced_over_one_vmap": vmapped / vmapped_whole},
        "batch_size": a.batch_size, "sliced_results_identical": identical,
        "target_agent_steps_per_s": 1e7, "meets_target": vmapped >= 1e7,
        "sweep_timing": res.timing, "one_vmap_timing": whole.timing, "numpy_steps": a.numpy_steps, "loop_agents": a.loop_agents,
        **provenance(),
    }
    save_json(record, out / "benchmark.json")
    print(f"ratios: vmapped/loop {vmapped / loop:.1f}x, vmapped/numpy {vmapped / npy:.1f}x; written to {out}/benchmark.json")


if __name__ == "__main__":
    main()

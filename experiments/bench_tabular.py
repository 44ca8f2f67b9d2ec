"""Benchmark: agent-steps per second of the tabular learners, per core and on every core, side by side.

The workload is the study configuration: T-Cliff-Walking, 2 α maps (0.3 and the paper's prior) × 3
algorithms (Q-learning, Expected, Surrogate) × ``--seeds`` seeds, ``--steps`` steps each, lr 0.1,
q_init 1, float32, evaluated exactly only at the start and the end.  Each implementation runs in a
fresh process with its own CPU affinity (the device count is fixed when JAX starts):

* ``ecjax``: one ``sweep`` call, ``--batch-size`` agents at a time inside the jit (``lax.map``),
  on one core (1 host device), on every core with one host device per core (the default of the
  ``ecjax`` command and of ``experiments/``, :func:`ecjax.host.use_all_cores`), and on every core
  with a single device (a research script that did not call it);  on one core also with all agents
  in one ``vmap`` and as a Python loop over agents of the jitted learner;
* ``numba``: a compiled loop over agents (``prange``) and steps, the same algorithm box line by line
  (ecjax's sampling tables, two uniforms per step, each serving two draws), one xorshift RNG per agent:
  the "hand-compiled" baseline, on one core and on every core;
* ``numpy``: the update vectorised over agents, a Python loop over steps (``--numpy-steps`` steps);
* ``ecjax`` on one core again with ``XLA_FLAGS=--xla_cpu_prefer_vector_width=512`` (XLA:CPU's default is 256-bit
  vectors, AVX-512 has 512), checked bitwise against the default.

Checked, and recorded: the sweep's values are bitwise the same on one device and on one per core; Numba
runs the same algorithm (per cell, the mean exact value v of π^α(π̂, π0) at the start, computed by the
DP engine from each implementation's final q or q_α, and the mean final q agree within
``--agree-sigmas`` standard errors of the seed-to-seed spread).

Writes ``results/bench_tabular/benchmark.json`` (figures, ratios, the checks, provenance).

    python experiments/bench_tabular.py      # ~3 minutes on 2 quiet cores
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

WORKERS = ("ecjax", "numba", "numpy")
VECTOR512 = "--xla_cpu_prefer_vector_width=512"


# ---------------------------------------------------------------------------------------------- the workload


def workload(a):
    """The MDP, the two α maps ``[2, S]`` and the config (no JAX operation runs here)."""
    from ecjax.envs.cliff import t_cliff_walking
    from ecjax.tabular.qlearning import qlearning_config

    mdp, layout = t_cliff_walking(dtype=np.float32)
    maps = np.stack([np.full(mdp.num_states, 0.3), layout.prior_alpha()]).astype(np.float32)
    cfg = qlearning_config(mdp, alpha=0.3, lr=0.1, q_init=1.0, num_steps=a.steps, eval_every=a.steps, max_episodes=1)
    return mdp, maps, cfg


def agents(a, maps):
    """Each agent's α map ``[N, S]`` and criterion ``[N]``, in the sweep's row order (map, criterion, seed)."""
    crits = np.tile(np.repeat(np.arange(3), a.seeds), len(maps))
    return np.repeat(maps, 3 * a.seeds, axis=0), crits


# ---------------------------------------------------------------------------------------------- ecjax


def run_ecjax(a, devices: int) -> dict:
    from ecjax import host

    host.use_all_cores(devices)
    import jax
    import jax.numpy as jnp

    from ecjax.sweeps import axis, grid, sweep
    from ecjax.tabular.qlearning import train

    _, maps, cfg = workload(a)
    g = grid(axis("alpha", maps, labels=["0.3", "prior"]), criterion=[0, 1, 2])

    def final(c, k):
        out = train(c, k)
        return {"value": out["v_mix"][-1], "q_mean": jnp.mean(out["q"]), "q_alpha_mean": jnp.mean(out["q_alpha"])}

    res = sweep(final, cfg, g, seeds=a.seeds, batch_size=a.batch_size, devices="all")
    n = len(res)
    rec = {"devices": res.timing["devices"], "agents": n, "rate": n * a.steps / res.timing["run_s"],
           "timing": res.timing, "metrics": {k: np.asarray(v).tolist() for k, v in res.metrics.items()}}
    if a.one_core_extras:
        whole = sweep(final, cfg, g, seeds=a.seeds)
        rec["one_vmap_rate"] = n * a.steps / whole.timing["run_s"]
        rec["one_vmap_identical"] = bool(np.array_equal(whole.metrics["value"], res.metrics["value"]))
        one = jax.jit(final)
        c1 = cfg.replace(criterion=jnp.asarray(1), alpha=jnp.asarray(maps[1]))
        jax.block_until_ready(one(c1, jax.random.key(0)))
        t = time.perf_counter()
        for seed in range(a.loop_agents):
            jax.block_until_ready(one(c1, jax.random.key(seed)))
        rec["python_loop_rate"] = a.loop_agents * a.steps / (time.perf_counter() - t)
    return rec


# ---------------------------------------------------------------------------------------------- numba


def numba_kernel():
    import numba

    @numba.njit(inline="always")
    def uniform(state):  # xorshift64*, the top 24 bits as a float32 in [0, 1)
        x = state[0]
        x ^= x >> np.uint64(12)
        x ^= x << np.uint64(25)
        x ^= x >> np.uint64(27)
        state[0] = x
        return np.float32((x * np.uint64(2685821657736338717)) >> np.uint64(40)) * np.float32(1.0 / 16777216.0)

    @numba.njit(inline="always")
    def draw(cdf, u):  # inverse-CDF draw and the rescaled remainder (as ecjax's _sample_and_rest)
        n = cdf.shape[0]
        k = 0
        while k < n - 1 and cdf[k] < u:
            k += 1
        lo = cdf[k - 1] if k > 0 else np.float32(0.0)
        width = cdf[k] - lo
        rest = (u - lo) / width if width > 0 else u - lo
        return k, min(max(rest, np.float32(0.0)), np.float32(1.0 - 2.0 ** -24))

    @numba.njit(parallel=True)
    def learn(r, gamma, term, succ, succ_cdf, p0_succ, p0_cdf, pi0, pi0_cdf, alpha, crit, steps, lr, q_init, seeds):
        N, (S, A) = alpha.shape[0], r.shape
        q = np.empty((N, S, A), np.float32)
        qa = np.empty((N, S, A), np.float32)
        ret = np.zeros(N, np.float32)
        one = np.float32(1.0)
        for i in numba.prange(N):
            rng = np.array([seeds[i]], np.uint64)
            for s in range(S):
                for b in range(A):
                    q[i, s, b] = 0.0 if term[s] else q_init
                    qa[i, s, b] = q[i, s, b]
            k0, _ = draw(p0_cdf, uniform(rng))
            s = p0_succ[k0]
            ep_ret, ep_disc = np.float32(0.0), one
            ai, ci = alpha[i], crit[i]
            for _ in range(steps):
                u0, u1 = uniform(rng), uniform(rng)
                best = 0
                for b in range(1, A):
                    if q[i, s, b] > q[i, s, best]:
                        best = b
                X = u0 < one - ai[s]
                if X:
                    a_env = best
                else:
                    a_env, _ = draw(pi0_cdf[s], (u0 - (one - ai[s])) / max(ai[s], np.float32(1e-38)))
                rew = r[s, a_env]
                j, u_rest = draw(succ_cdf[s, a_env], u1)
                s2 = succ[s, a_env, j]
                cont = np.float32(0.0) if term[s2] else one
                vmax, vpi, vamax = q[i, s2, 0], np.float32(0.0), qa[i, s2, 0]
                for b in range(A):
                    vmax = max(vmax, q[i, s2, b])
                    vamax = max(vamax, qa[i, s2, b])
                    vpi += pi0[s2, b] * q[i, s2, b]
                v = vmax if ci == 0 else (one - ai[s2]) * vmax + ai[s2] * vpi
                if ci == 2:  # Surrogate's q_α row, from q before its update
                    ya = rew + gamma * cont * vamax
                    for b in range(A):
                        yb = ya if (b == best or not X) else q[i, s, b]
                        qa[i, s, b] = (one - lr) * qa[i, s, b] + lr * yb
                y = rew + gamma * cont * v
                q[i, s, a_env] = (one - lr) * q[i, s, a_env] + lr * y
                ep_ret += ep_disc * rew
                if cont == 0.0:
                    ret[i] = ep_ret
                    ep_ret, ep_disc = np.float32(0.0), one
                    k0, _ = draw(p0_cdf, u_rest)
                    s = p0_succ[k0]
                else:
                    ep_disc *= gamma
                    s = s2
        return q, qa, ret

    return learn


def run_numba(a, threads: int) -> dict:
    import numba

    numba.set_num_threads(threads)
    mdp, maps, cfg = workload(a)
    from ecjax.tabular.qlearning import sampling_tables

    tab = sampling_tables(cfg)  # the same tables ecjax samples from (one small JAX computation)
    t_ = {k: np.asarray(v) for k, v in vars(tab).items()}
    alpha, crits = agents(a, maps)
    seeds = (np.arange(len(crits), dtype=np.uint64) + np.uint64(1)) * np.uint64(0x9E3779B97F4A7C15)
    args = (np.asarray(mdp.r), np.float32(mdp.gamma), np.asarray(mdp.terminal), t_["succ"], t_["succ_cdf"],
            t_["p0_succ"], t_["p0_cdf"], np.asarray(cfg.pi0), t_["pi0_cdf"], alpha, crits.astype(np.int64))
    learn = numba_kernel()
    tc = time.perf_counter()
    learn(*args, 10, np.float32(0.1), np.float32(1.0), seeds)  # compile
    compile_s = time.perf_counter() - tc
    t = time.perf_counter()
    q, qa, _ = learn(*args, a.steps, np.float32(0.1), np.float32(1.0), seeds)
    run_s = time.perf_counter() - t
    np.savez(a.arrays, q=q, q_alpha=qa)
    return {"threads": threads, "agents": len(crits), "rate": len(crits) * a.steps / run_s, "run_s": run_s,
            "compile_s": compile_s}


# ---------------------------------------------------------------------------------------------- numpy


def run_numpy(a) -> dict:
    """Q-learning / Expected / Surrogate α-QL for N agents at once, one Python iteration per step."""
    mdp, maps, _ = workload(a)
    alpha, criteria = agents(a, maps)
    P, r, term, gamma = (np.asarray(mdp.P), np.asarray(mdp.r), np.asarray(mdp.terminal), float(mdp.gamma))
    N, A = alpha.shape[0], r.shape[1]
    succ = P.argmax(-1)  # T-Cliff-Walking is deterministic; a general sampler would be slower still
    pi0 = np.full(A, 1.0 / A)
    q = np.where(term[None, :, None], 0.0, np.full((N, *r.shape), 1.0))
    qa, s, idx = q.copy(), np.zeros(N, np.int64), np.arange(N)
    start, rng, lr = int(np.asarray(mdp.p0).argmax()), np.random.default_rng(0), 0.1
    t = time.perf_counter()
    for _ in range(a.numpy_steps):
        u = rng.random((N, 2))
        a_chosen = q[idx, s].argmax(-1)
        X = u[:, 0] < 1.0 - alpha[idx, s]
        a_env = np.where(X, a_chosen, (u[:, 1] * A).astype(np.int64))
        rew, s2 = r[s, a_env], succ[s, a_env]
        done = term[s2]
        qn = q[idx, s2]
        expl = (1 - alpha[idx, s2]) * qn.max(-1) + alpha[idx, s2] * (qn @ pi0)
        v = np.where(criteria == 0, qn.max(-1), expl)
        y = rew + gamma * (1 - done) * v
        y_a = rew + gamma * (1 - done) * qa[idx, s2].max(-1)
        ya_all = np.where(np.arange(A)[None] == a_chosen[:, None], y_a[:, None],
                          np.where(X[:, None], q[idx, s], y_a[:, None]))
        sur = criteria == 2
        qa[idx[sur], s[sur]] = (1 - lr) * qa[idx[sur], s[sur]] + lr * ya_all[sur]
        q[idx, s, a_env] = (1 - lr) * q[idx, s, a_env] + lr * y
        s = np.where(done, start, s2)
    return {"agents": N, "steps": a.numpy_steps, "rate": N * a.numpy_steps / (time.perf_counter() - t)}


# ---------------------------------------------------------------------------------------------- checks


def exact_values(a, q: np.ndarray, q_alpha: np.ndarray) -> np.ndarray:
    """``[N]`` the exact v of π^α(π̂, π0) at the start, π̂ greedy in q (q_α for Surrogate), by the DP engine."""
    import jax
    import jax.numpy as jnp

    from ecjax.dp import alpha as al
    from ecjax.dp import operators as bm

    mdp, maps, cfg = workload(a)
    alpha, crits = agents(a, maps)
    qq = np.where((crits == 2)[:, None, None], q_alpha, q)

    @jax.jit
    @jax.vmap
    def value(qi, ai):
        pi = bm.greedy_policy(qi).astype(mdp.r.dtype)
        return jnp.dot(mdp.p0, bm.policy_evaluation(mdp, al.mixture(pi, cfg.pi0, ai)))

    return np.asarray(value(jnp.asarray(qq), jnp.asarray(alpha)))


def agreement(a, ecjax_metrics: dict, numba_q: np.ndarray, numba_qa: np.ndarray) -> dict:
    """Per cell (map × criterion): the means of both, their difference in standard errors, and a verdict."""
    n_val = exact_values(a, numba_q, numba_qa)
    sides = {"value": (np.asarray(ecjax_metrics["value"]), n_val),
             "q_mean": (np.asarray(ecjax_metrics["q_mean"]), numba_q.mean((1, 2))),
             "q_alpha_mean": (np.asarray(ecjax_metrics["q_alpha_mean"]), numba_qa.mean((1, 2)))}
    cells, ok = [], True
    for c in range(6):
        rows = slice(c * a.seeds, (c + 1) * a.seeds)
        cell = {"map": ["0.3", "prior"][c // 3], "criterion": ["standard", "expected", "surrogate"][c % 3]}
        for name, (e, n) in sides.items():
            if name == "q_alpha_mean" and c % 3 != 2:  # only Surrogate learns q_α
                continue
            e, n = e[rows].astype(np.float64), n[rows].astype(np.float64)
            se = np.sqrt(e.var(ddof=1) / e.size + n.var(ddof=1) / n.size)
            z = abs(e.mean() - n.mean()) / se if se > 0 else (0.0 if e.mean() == n.mean() else np.inf)
            cell[name] = {"ecjax": e.mean(), "numba": n.mean(), "z": float(z)}
            ok &= bool(z <= a.agree_sigmas)
        cells.append(cell)
    return {"same_algorithm": ok, "threshold_standard_errors": a.agree_sigmas, "cells": cells}


# ---------------------------------------------------------------------------------------------- driver


def spawn(a, worker: str, cores: set[int], count: int, arrays: Path, xla_flags: str = "") -> dict:
    """Runs one worker in a fresh process pinned to ``cores`` (with ``xla_flags`` as XLA_FLAGS); returns its record."""
    from _timing import pinned_worker

    argv = [sys.executable, __file__, "--worker", worker, "--count", str(count), "--arrays", str(arrays),
            "--seeds", str(a.seeds), "--steps", str(a.steps), "--batch-size", str(a.batch_size),
            "--numpy-steps", str(a.numpy_steps), "--loop-agents", str(a.loop_agents)]
    if a.one_core_extras_for == (worker, len(cores), count):
        argv.append("--one-core-extras")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    if xla_flags:
        env["XLA_FLAGS"] = xla_flags
    return pinned_worker(argv, cores, env)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=2000)
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--loop-agents", type=int, default=12, help="agents run one at a time in the Python loop")
    p.add_argument("--numpy-steps", type=int, default=300)
    p.add_argument("--batch-size", type=int, default=250, help="agents per lax.map slice of the sweep")
    p.add_argument("--agree-sigmas", type=float, default=4.0,
                   help="how many standard errors ecjax's and Numba's cell means may differ by")
    p.add_argument("--out", default="results")
    p.add_argument("--worker", choices=WORKERS, help=argparse.SUPPRESS)
    p.add_argument("--count", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--arrays", default=None, help=argparse.SUPPRESS)
    p.add_argument("--one-core-extras", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if min(a.seeds, a.steps, a.loop_agents, a.numpy_steps) < 1:
        p.error("arguments --seeds, --steps, --loop-agents, --numpy-steps must be >= 1")
    if a.seeds < 2:
        p.error(f"argument --seeds must be >= 2 (the agreement check needs a spread); got {a.seeds}")
    if a.batch_size < 2:
        p.error(f"argument --batch-size must be >= 2; got {a.batch_size}")
    if not a.agree_sigmas > 0:
        p.error(f"argument --agree-sigmas must be > 0; got {a.agree_sigmas}")
    if a.worker is not None:  # a child process: one measurement, its record on the last stdout line
        rec = {"ecjax": lambda: run_ecjax(a, a.count), "numba": lambda: run_numba(a, a.count),
               "numpy": lambda: run_numpy(a)}[a.worker]()
        print(json.dumps(rec))
        return
    try:
        import numba  # noqa: F401
    except ImportError:
        p.error("the Numba baseline needs numba (a dependency of ecjax): pip install -e .")

    from ecjax.sweeps.store import provenance, save_json

    cores = sorted(os.sched_getaffinity(0))
    one, every = {cores[0]}, set(cores)
    C = len(cores)
    a.one_core_extras_for = ("ecjax", 1, 1)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        arr = Path(tmp) / "numba.npz"
        runs = {
            "ecjax_one_core": spawn(a, "ecjax", one, 1, arr),
            "ecjax_all_cores": spawn(a, "ecjax", every, C, arr),
            "ecjax_all_cores_one_device": spawn(a, "ecjax", every, 1, arr),
            "numba_one_core": spawn(a, "numba", one, 1, arr),
            "numba_all_cores": spawn(a, "numba", every, C, arr),  # its arrays are the ones checked
            "numpy_one_core": spawn(a, "numpy", one, 1, arr),
            # XLA:CPU vectorises with 256-bit registers by default; AVX-512 machines have 512
            "ecjax_one_core_vector512": spawn(a, "ecjax", one, 1, arr, VECTOR512),
        }
        with np.load(arr) as z:
            numba_q, numba_qa = z["q"], z["q_alpha"]
    a.one_core_extras_for = None
    e1, eC, e1d = runs["ecjax_one_core"], runs["ecjax_all_cores"], runs["ecjax_all_cores_one_device"]
    n1, nC = runs["numba_one_core"], runs["numba_all_cores"]
    same = lambda r: all(np.array_equal(np.asarray(e1["metrics"][k]), np.asarray(r["metrics"][k])) for k in e1["metrics"])
    bitwise, e512 = same(eC), runs["ecjax_one_core_vector512"]
    agree = agreement(a, e1["metrics"], numba_q, numba_qa)
    rates = {"ecjax_one_core": e1["rate"], "ecjax_all_cores": eC["rate"], "ecjax_all_cores_one_device": e1d["rate"],
             "ecjax_one_core_one_vmap": e1["one_vmap_rate"], "ecjax_one_core_python_loop": e1["python_loop_rate"],
             "numba_one_core": n1["rate"], "numba_all_cores": nC["rate"], "numpy_one_core": runs["numpy_one_core"]["rate"],
             "ecjax_one_core_vector512": e512["rate"]}
    ratios = {
        "ecjax_all_cores_over_one_core": eC["rate"] / e1["rate"],
        "ecjax_all_cores_over_one_device": eC["rate"] / e1d["rate"],
        "numba_over_ecjax_per_core": n1["rate"] / e1["rate"],
        "numba_over_ecjax_all_cores": nC["rate"] / eC["rate"],
        "ecjax_over_numpy_per_core": e1["rate"] / runs["numpy_one_core"]["rate"],
        "ecjax_sliced_over_one_vmap": e1["rate"] / e1["one_vmap_rate"],
        "ecjax_vmapped_over_python_loop": e1["rate"] / e1["python_loop_rate"],
        "ecjax_vector512_over_default": e512["rate"] / e1["rate"],
        "numba_over_ecjax_vector512_per_core": n1["rate"] / e512["rate"],
    }
    record = {
        "benchmark": "tabular learners on T-Cliff-Walking, the study configuration, per core and on every core",
        "agents": e1["agents"], "steps": a.steps, "cores": C, "batch_size": a.batch_size,
        "agent_steps_per_s": rates, "ns_per_agent_step_per_core": {
            "ecjax": 1e9 / e1["rate"], "numba": 1e9 / n1["rate"]},
        "ratios": ratios,
        "targets": {"ecjax_all_cores_over_one_core_at_least": 1.9, "numba_over_ecjax_per_core_at_most": 1.5,
                    "met": {"all_cores": ratios["ecjax_all_cores_over_one_core"] >= 1.9,
                            "per_core": ratios["numba_over_ecjax_per_core"] <= 1.5}},
        "checks": {"one_device_and_one_per_core_bitwise_equal": bitwise,
                   "one_vmap_and_slices_bitwise_equal": e1["one_vmap_identical"], "numba_agreement": agree,
                   "vector512_bitwise_equal": same(e512), "vector512_flags": VECTOR512},
        "devices": {"ecjax_one_core": e1["devices"], "ecjax_all_cores": eC["devices"],
                    "ecjax_all_cores_one_device": e1d["devices"]},
        "sweep_timing": {k: runs[k]["timing"] for k in ("ecjax_one_core", "ecjax_all_cores", "ecjax_all_cores_one_device")},
        "numba": {k: {"compile_s": runs[k]["compile_s"], "run_s": runs[k]["run_s"], "threads": runs[k]["threads"]}
                  for k in ("numba_one_core", "numba_all_cores")},
        "numpy_steps": a.numpy_steps, "loop_agents": a.loop_agents, "wall_s": time.perf_counter() - t0,
        "load_average": os.getloadavg(),
        **provenance(),
    }
    out = Path(a.out) / "bench_tabular"
    save_json(record, out / "benchmark.json")
    for k, v in rates.items():
        print(f"{k:32s} {v / 1e6:8.2f} M agent-steps/s")
    print(f"all cores / one core {ratios['ecjax_all_cores_over_one_core']:.2f}x; Numba / ecjax per core "
          f"{ratios['numba_over_ecjax_per_core']:.2f}x, on all cores {ratios['numba_over_ecjax_all_cores']:.2f}x; "
          f"bitwise across devices: {bitwise}; Numba the same algorithm: {agree['same_algorithm']}")
    print(f"written to {out}/benchmark.json")


if __name__ == "__main__":
    main()

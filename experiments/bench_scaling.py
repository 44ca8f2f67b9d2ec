"""Benchmark: how a sweep scales with the agents per call, and what chunking, sharding and progress cost.

For each learner family, one ``sweep`` call per agent count on one device (tabular α-Q-learning on
T-Cliff-Walking, 1 to 10,000 agents; σ-DDPG on InvertedPendulum, 1 to 300; α-DDQN on Breakout-MinAtar,
1 to 128): agent-steps per second (the compiled call alone), compile time, and memory (XLA's figure for
the compiled call, beside the estimate the sweep plans chunks with).  Then, at the largest count and side
by side in the same process, against that one unchunked call on one device:

* chunked: the same agents in 4 calls (``chunk_size = N / 4``): the chunking overhead;
* progress: with the in-loop progress callbacks on (``progress=True``);
* sharded: on ``--host-devices`` devices, one per core (the process makes them with
  ``XLA_FLAGS=--xla_force_host_platform_device_count`` set before JAX starts; ``sweep``'s default).

One device is not one core: XLA:CPU runs a program's larger kernels on a thread pool, and one device
kept 1.4 of 2 cores busy for the deep learners.  So the sharding overhead is taken against one core:
the same one-device call in a worker process started on one core alone (its CPU affinity, so that
XLA sizes its threads to it), ``1 - rate_sharded / (devices · rate_one_core)``, the share of the
ideal speed-up that is lost; the speed-up over one device on every core is recorded beside it.

The variants run interleaved (the one-core worker once per round, reusing the run's compilation
cache), ``--repeats`` times each; the median is kept.  Writes ``results/benchmarks/scaling.json``
and ``scaling.png``.

    python experiments/bench_scaling.py                       # all three families (about 21 min, 2 cores)
    python experiments/bench_scaling.py --families tabular    # one family
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

FAMILIES = ("tabular", "ddpg", "ddqn")
DEFAULT_AGENTS = {"tabular": [1, 10, 100, 1_000, 10_000], "ddpg": [1, 10, 30, 100, 300], "ddqn": [1, 8, 32, 128]}
DEFAULT_STEPS = {"tabular": 10_000, "ddpg": 1_000, "ddqn": 2_000}


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--families", nargs="+", default=list(FAMILIES), help=f"any of {list(FAMILIES)}")
    for f in FAMILIES:
        p.add_argument(f"--{f}-agents", type=int, nargs="+", default=DEFAULT_AGENTS[f], help="agents per call")
        p.add_argument(f"--{f}-steps", type=int, default=DEFAULT_STEPS[f], help="env steps per agent")
    p.add_argument("--repeats", type=int, default=2, help="runs of each overhead variant (median kept)")
    p.add_argument("--host-devices", type=int, default=2, help="forced host devices for the sharded variant")
    p.add_argument("--out", default="results")
    p.add_argument("--one-core-worker", nargs=2, metavar=("FAMILY", "AGENTS"), help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    for f in a.families:
        if f not in FAMILIES:
            p.error(f"argument --families: {f!r} is not one of {list(FAMILIES)}")
    for f in FAMILIES:
        if min(getattr(a, f"{f}_agents")) < 1:
            p.error(f"argument --{f}-agents: counts must be >= 1; got {getattr(a, f'{f}_agents')}")
    if a.ddqn_steps <= 1_000 or a.ddqn_steps % 10 or a.ddpg_steps <= 250 or a.tabular_steps < 2 or a.tabular_steps % 2:
        p.error("arguments --*-steps: need ddqn > 1000 (warm-up) and a multiple of 10, ddpg > 250, tabular even >= 2")
    if a.repeats < 1:
        p.error(f"argument --repeats must be >= 1; got {a.repeats}")
    if a.host_devices < 2:
        p.error(f"argument --host-devices must be >= 2; got {a.host_devices}")
    if a.one_core_worker is None and len(os.sched_getaffinity(0)) < a.host_devices:
        p.error(f"argument --host-devices ({a.host_devices}) is more than the {len(os.sched_getaffinity(0))} "
                "core(s) this process may run on: the sharded variant would share cores")
    return a


def learner(fam: str, steps: int):
    """``(train, config)`` of a family, in the settings of the per-family benchmarks."""
    import numpy as np

    if fam == "tabular":
        from ecjax.envs.cliff import t_cliff_walking
        from ecjax.tabular import qlearning

        mdp, _ = t_cliff_walking(dtype=np.float32)
        return qlearning.train, qlearning.qlearning_config(mdp, alpha=0.1, criterion="expected", lr=0.1, q_init=1.0,
                                                           num_steps=steps, eval_every=steps // 2, max_episodes=1)
    if fam == "ddpg":  # bench_ddpg.py's shared setting (plain DDPG: Expected's D1 + D2 noise draws cost ~5x)
        from ecjax.deep import ddpg

        return ddpg.train, ddpg.ddpg_config("inverted_pendulum", sigma=0.2, criterion="standard", layer_norm=False,
                                            actor_lr=1e-3, critic_lr=1e-3, critic_l2=0.0, num_steps=steps,
                                            eval_every=steps, eval_steps=1, eval_envs=1, buffer_size=10_000,
                                            learning_starts=250, batch_size=64, tau=0.01, random_warmup=True)
    from ecjax.deep import ddqn  # bench_ddqn.py's shared setting

    return ddqn.train, ddqn.ddqn_config("Breakout-MinAtar", network="mlp", hidden=(64, 64), train_every=1,
                                        alpha=0.01, criterion="expected", num_steps=steps, eval_every=steps,
                                        eval_steps=1, eval_envs=1, buffer_size=10_000, learning_starts=1_000,
                                        batch_size=32, lr=1e-4, target_period=1_000, eps_anneal_steps=steps // 10)


def measure(run, cfg, n: int, steps: int, devices=None, **kw) -> dict:
    """One ``sweep`` call of ``n`` agents: on the default device alone unless ``devices`` is given (``sweep``'s
    own default is every device)."""
    from ecjax.sweeps import sweep

    res = sweep(run, cfg, None, seeds=n, devices=devices, **kw)
    t = res.timing
    calls = t["calls"][0]
    xla = calls["xla_agent_bytes"]
    return {"agents": n, "devices": t["devices"], "run_s": t["run_s"], "compile_s": t["compile_s"],
            "chunks": t["chunks"], "chunk_width": calls["chunk_width"], "agent_steps_per_s": n * steps / t["run_s"],
            "xla_call_bytes": None if xla is None else xla * calls["chunk_width"],
            "estimate_call_bytes": calls["agent_bytes_estimate"] * calls["chunk_width"],
            "peak_rss_bytes": _peak_rss()}


def one_core(fam: str, n: int, a) -> dict:
    """The one-device call (:func:`measure`) in a worker process on one core alone, the first of this process's
    (its CPU affinity, set before it starts: XLA sizes its threads to it); returns ``run_s``, ``devices``, ``cores``."""
    from _timing import pinned_worker

    core = min(os.sched_getaffinity(0))
    steps = str(getattr(a, f"{fam}_steps"))
    cmd = [sys.executable, __file__, "--one-core-worker", fam, str(n), f"--{fam}-steps", steps]
    return pinned_worker(cmd, {core})


def _worker(a) -> None:
    fam, n = a.one_core_worker[0], int(a.one_core_worker[1])
    steps = getattr(a, f"{fam}_steps")
    run, cfg = learner(fam, steps)
    m = measure(run, cfg, n, steps)
    print(json.dumps({"run_s": m["run_s"], "devices": m["devices"], "cores": sorted(os.sched_getaffinity(0))}))


def _peak_rss() -> int:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux reports KiB


def main(argv=None):
    a = parse(argv)
    if a.one_core_worker is None:  # a worker inherits the flag
        flags = os.environ.get("XLA_FLAGS", "")
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={a.host_devices}"
    # Repeats reuse the compiled programs (a cache for this run and its workers only): they measure the run alone.
    os.environ.setdefault("ECJAX_BENCH_CACHE", tempfile.mkdtemp(prefix="ecjax-bench-cache-"))
    import jax
    import numpy as np

    jax.config.update("jax_compilation_cache_dir", os.environ["ECJAX_BENCH_CACHE"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    if a.one_core_worker is not None:
        return _worker(a)
    from ecjax.sweeps.store import provenance, save_json

    t_start = time.perf_counter()
    out: dict = {"benchmark": "sweep scaling, chunking, sharding and progress overheads", "families": {},
                 "host_devices": a.host_devices, "repeats": a.repeats, "target_overhead": 0.05}
    for fam in a.families:
        steps = getattr(a, f"{fam}_steps")
        run, cfg = learner(fam, steps)
        curve = []
        for n in getattr(a, f"{fam}_agents"):
            m = measure(run, cfg, n, steps)
            curve.append(m)
            print(f"{fam:8s} {n:6d} agents: {m['agent_steps_per_s']:12,.0f} agent-steps/s, "
                  f"compile {m['compile_s']:.1f}s, "
                  f"XLA {(m['xla_call_bytes'] or 0) / 2**20:8.1f} MiB", flush=True)
        N = max(getattr(a, f"{fam}_agents"))
        chunk = max(2, N // 4)
        variants = {"one_call": {}, "chunked": {"chunk_size": chunk}, "sharded": {"devices": a.host_devices},
                    "progress": {"progress": True}}
        runs: dict[str, list] = {k: [] for k in variants}
        one_core_runs = []
        for _ in range(a.repeats):
            for k, kw in variants.items():
                runs[k].append(measure(run, cfg, N, steps, **kw))
            one_core_runs.append(one_core(fam, N, a))
        one_core_s = [r["run_s"] for r in one_core_runs]
        med = {k: float(np.median([r["run_s"] for r in v])) for k, v in runs.items()}
        med["one_call_one_core"] = float(np.median(one_core_s))
        rate = {k: N * steps / s for k, s in med.items()}
        over = {"chunked": med["chunked"] / med["one_call"] - 1.0,
                "sharded": 1.0 - rate["sharded"] / (a.host_devices * rate["one_call_one_core"]),
                "progress": med["progress"] / med["one_call"] - 1.0}
        out["families"][fam] = {
            "steps_per_agent": steps, "config": repr(cfg)[:2000], "curve": curve,
            "overheads_at": N, "chunk_size": chunk, "chunks": runs["chunked"][0]["chunks"],
            "median_run_s": med, "agent_steps_per_s": rate, "overhead": over,
            "runs_s": {**{k: [r["run_s"] for r in v] for k, v in runs.items()}, "one_call_one_core": one_core_s},
            "devices": {**{k: v[0]["devices"] for k, v in runs.items()},
                        "one_call_one_core": one_core_runs[0]["devices"]},
            "one_core_worker_cores": one_core_runs[0]["cores"],
            "sharded_speedup": {"over_one_core": rate["sharded"] / rate["one_call_one_core"],
                                "over_one_device_every_core": rate["sharded"] / rate["one_call"]},
            "meets_target": {k: bool(v < out["target_overhead"]) for k, v in over.items()},
        }
        print(f"{fam:8s} at {N} agents: chunked {over['chunked']:+.1%}, sharded over {a.host_devices} devices "
              f"{over['sharded']:+.1%} of the ideal {a.host_devices}x over one core "
              f"({rate['sharded'] / rate['one_call']:.2f}x one device on every core), progress "
              f"{over['progress']:+.1%}", flush=True)
    out["wall_s"] = time.perf_counter() - t_start
    out.update(provenance())
    folder = os.path.join(a.out, "benchmarks")
    save_json(out, os.path.join(folder, "scaling.json"))
    plot(out, os.path.join(folder, "scaling.png"))
    print(f"-> {folder}/scaling.json, scaling.png")
    return out


def plot(out: dict, path: str) -> None:
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fams = list(out["families"])
    fig, axes = plt.subplots(2, len(fams), figsize=(4.2 * len(fams), 6.4), squeeze=False)
    for j, fam in enumerate(fams):
        d = out["families"][fam]
        n = [c["agents"] for c in d["curve"]]
        ax = axes[0, j]
        ax.loglog(n, [c["agent_steps_per_s"] for c in d["curve"]], "o-")
        ax.set_title(f"{fam}: agent-steps/s ({d['steps_per_agent']:,} steps each)", fontsize=9)
        ax2 = ax.twinx()
        ax2.semilogx(n, [c["compile_s"] for c in d["curve"]], "s--", color="C1")
        ax2.set_ylabel("compile s", color="C1", fontsize=8)
        ax = axes[1, j]
        ax.loglog(n, [(c["xla_call_bytes"] or np.nan) / 2**20 for c in d["curve"]], "o-", label="XLA")
        ax.loglog(n, [c["estimate_call_bytes"] / 2**20 for c in d["curve"]], "x--", label="estimate")
        ax.set_xlabel("agents per call")
        ax.set_ylabel("MiB per call", fontsize=8)
        ax.legend(fontsize=7)
        o = d["overhead"]
        ax.set_title(f"at {d['overheads_at']}: chunked {o['chunked']:+.1%}, "
                     f"sharded {o['sharded']:+.1%} of 2x one core,\n"
                     f"progress {o['progress']:+.1%}", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main(sys.argv[1:])

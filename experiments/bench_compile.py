"""Benchmark: how long a σ-DDPG sweep takes to compile, against its agent count and physics backend.

Each case is a fresh process (no compilation cache) that builds the paper-setting σ-DDPG config (ecjax's
defaults; a short run: ``--steps`` env steps, one evaluation) and runs one ``sweep`` call of N agents on one
device; the sweep's ``compile_s`` (tracing, lowering and XLA's compile of the one program) is recorded with
the time the run took.  Issue 18's target: under 20 s at 100 agents, flat in the agent count.

Writes ``results/benchmarks/compile.json``.

    python experiments/bench_compile.py          # ~6 minutes on 2 cores
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CASES = {"inverted_pendulum/generalized": ("inverted_pendulum", "generalized"),
         "inverted_pendulum/mujoco": ("inverted_pendulum", "mujoco"),
         "halfcheetah/mujoco": ("halfcheetah", "mujoco"),
         "quadratic_bandit": ("quadratic_bandit", None)}

CHILD = """
import json, jax
from ecjax.deep import ddpg
from ecjax.sweeps import sweep
kw = {{}} if {backend!r} == "None" else {{"backend": {backend!r}}}
cfg = ddpg.ddpg_config({env!r}, num_steps={steps}, eval_every={steps}, learning_starts={starts}, eval_envs=1,
                       eval_steps=10, **kw)
r = sweep(ddpg.train, cfg, None, seeds={agents}, devices=None)
print("RESULT " + json.dumps({{"compile_s": r.timing["compile_s"], "run_s": r.timing["run_s"], "agents": len(r)}}))
"""


def run_case(env: str, backend: str | None, agents: int, steps: int) -> dict:
    code = CHILD.format(env=env, backend=str(backend), agents=agents, steps=steps, starts=steps // 2)
    environ = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR")}
    environ["PYTHONPATH"] = str(ROOT) + os.pathsep + environ.get("PYTHONPATH", "")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=environ)
    line = next((x for x in done.stdout.splitlines() if x.startswith("RESULT ")), None)
    if done.returncode or line is None:
        raise SystemExit(f"bench_compile: {env} ({backend}) at {agents} agents failed:\n{done.stderr[-2000:]}")
    return json.loads(line[len("RESULT "):])


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    p.add_argument("--agents", type=int, nargs="+", default=[2, 20, 100])
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--out", default="results")
    a = p.parse_args(argv)
    if min(a.agents) < 1:
        p.error(f"argument --agents must be >= 1; got {a.agents}")
    if a.steps < 2:
        p.error(f"argument --steps must be >= 2; got {a.steps}")

    from ecjax.sweeps.store import provenance, save_json

    rows = {}
    for case in a.cases:
        env, backend = CASES[case]
        rows[case] = {str(n): run_case(env, backend, n, a.steps) for n in a.agents}
        print(case, {n: round(r["compile_s"], 1) for n, r in rows[case].items()}, "s to compile", flush=True)
    biggest = str(max(a.agents))
    record = {"benchmark": "σ-DDPG sweep compile time (fresh process, no cache, one device) per agent count",
              "cases": rows, "steps": a.steps, "target_compile_s_at_100_agents": 20.0,
              "met": {c: r[biggest]["compile_s"] < 20.0 for c, r in rows.items()},
              "load_average": os.getloadavg(), **provenance()}
    save_json(record, Path(a.out) / "benchmarks" / "compile.json")
    print(json.dumps(record["met"]))


if __name__ == "__main__":
    main()

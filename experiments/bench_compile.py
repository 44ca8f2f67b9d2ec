"""Benchmark: how long a sweep takes to compile, against its agent count, learner and physics backend.

Each case is a fresh process (no compilation cache) that builds a config and runs one ``sweep`` call of N
agents on one device: the paper-setting σ-DDPG config (ecjax's defaults; a short run: ``--steps`` env steps,
one evaluation) on each task, α-DDQN's on CartPole (ecjax's defaults, the same short run) and tabular
Q-learning's on T-Cliff-Walking (10 × ``--steps`` steps, two exact evaluations).  Recorded: ``before_run_s``,
the sweep call's wall time before its run (making the task, the checks, the memory estimate's trace, then
tracing, lowering and XLA's compile of the one program: what a user waits for), the sweep's ``compile_s``
(the last three alone) and the time the run took.  Issue 18's target: under 20 s at 100 agents, flat in the
agent count.

With ``--baseline TREE`` (another checkout, e.g. ``git worktree add /tmp/before <commit>``) every case
also runs from that tree's ecjax, alternating with this one's, so that the two are timed side by side.

Writes ``results/benchmarks/compile.json`` (``--record NAME``: ``NAME.json``).

    python experiments/bench_compile.py                                 # ~6 minutes on 2 cores
    python experiments/bench_compile.py --baseline /tmp/before          # ~12 minutes
    python experiments/bench_compile.py --cases t_cliff/qlearning cartpole/ddqn quadratic_bandit \
        --baseline /tmp/before --record compile_learners                # the learners without physics
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CASES = {"inverted_pendulum/generalized": ("ddpg", "inverted_pendulum", "generalized"),
         "inverted_pendulum/mujoco": ("ddpg", "inverted_pendulum", "mujoco"),
         "halfcheetah/mujoco": ("ddpg", "halfcheetah", "mujoco"),
         "quadratic_bandit": ("ddpg", "quadratic_bandit", None),
         "cartpole/ddqn": ("ddqn", "CartPole-v1", None),
         "t_cliff/qlearning": ("tabular", "T-Cliff-Walking", None)}

CHILD = """
import json, jax, ecjax
import numpy as np
from ecjax.sweeps import sweep
family, kw = {family!r}, {{}} if {backend!r} == "None" else {{"backend": {backend!r}}}
if family == "ddpg":
    from ecjax.deep import ddpg as learner
    cfg = learner.ddpg_config({env!r}, num_steps={steps}, eval_every={steps}, learning_starts={starts}, eval_envs=1,
                              eval_steps=10, **kw)
elif family == "ddqn":
    from ecjax.deep import ddqn as learner
    cfg = learner.ddqn_config({env!r}, num_steps={steps}, eval_every={steps}, learning_starts={starts}, eval_envs=1,
                              eval_steps=10)
else:
    from ecjax.envs.cliff import t_cliff_walking
    from ecjax.tabular import qlearning as learner
    cfg = learner.qlearning_config(t_cliff_walking(dtype=np.float32)[0], num_steps=10 * {steps},
                                   eval_every=5 * {steps})
r = sweep(learner.train, cfg, None, seeds={agents}, devices=None)
t = r.timing
print("RESULT " + json.dumps({{"compile_s": t["compile_s"], "run_s": t["run_s"],
                              "before_run_s": t["wall_s"] - t["run_s"], "agents": len(r), "ecjax": ecjax.__file__}}))
"""


def run_case(family: str, env: str, backend: str | None, agents: int, steps: int, tree: Path = ROOT) -> dict:
    """One fresh process running the case with ``tree``'s ecjax; its sweep's timings."""
    code = CHILD.format(family=family, env=env, backend=str(backend), agents=agents, steps=steps, starts=steps // 2)
    environ = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR")}
    environ["PYTHONPATH"] = str(tree) + os.pathsep + environ.get("PYTHONPATH", "")
    # run in the tree: `python -c` puts its working directory first on the path, ahead of PYTHONPATH
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=environ, cwd=tree)
    line = next((x for x in done.stdout.splitlines() if x.startswith("RESULT ")), None)
    if done.returncode or line is None:
        raise SystemExit(f"bench_compile: {env} ({backend}) at {agents} agents failed:\n{done.stderr[-2000:]}")
    out = json.loads(line[len("RESULT "):])
    if Path(out.pop("ecjax")).resolve().parents[1] != tree.resolve():
        raise SystemExit(f"bench_compile: the case imported another checkout's ecjax than {tree}")
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    p.add_argument("--agents", type=int, nargs="+", default=[2, 20, 100])
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--baseline", default=None, help="another checkout whose ecjax runs every case too, alternately")
    p.add_argument("--out", default="results")
    p.add_argument("--record", default="compile", help="the record's name: results/benchmarks/NAME.json")
    a = p.parse_args(argv)
    if a.baseline is not None and not (Path(a.baseline) / "ecjax" / "__init__.py").is_file():
        p.error(f"argument --baseline: {a.baseline} has no ecjax/ package")
    if min(a.agents) < 1:
        p.error(f"argument --agents must be >= 1; got {a.agents}")
    if a.steps < 2:
        p.error(f"argument --steps must be >= 2; got {a.steps}")
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", a.record):
        p.error(f"argument --record must be a plain file name (letters, digits, _ . -); got {a.record!r}")

    from ecjax.sweeps.store import git_commit, provenance, save_json

    rows, baseline = {}, {}
    for case in a.cases:
        rows[case], baseline[case] = {}, {}
        for n in a.agents:
            if a.baseline is not None:
                baseline[case][str(n)] = run_case(*CASES[case], n, a.steps, Path(a.baseline))
            rows[case][str(n)] = run_case(*CASES[case], n, a.steps)
        print(case, {n: round(r["before_run_s"], 1) for n, r in rows[case].items()}, "s before the run", flush=True)
        if a.baseline is not None:
            print("  baseline", {n: round(r["before_run_s"], 1) for n, r in baseline[case].items()}, flush=True)
    biggest = str(max(a.agents))
    extra = {} if a.baseline is None else {
        "baseline": {"tree": a.baseline, "commit": git_commit(a.baseline)["commit"], "cases": baseline,
                     "before_run_s_ratio": {c: {n: baseline[c][n]["before_run_s"] / r["before_run_s"]
                                                for n, r in rs.items()} for c, rs in rows.items()}}}
    record = {"benchmark": "sweep compile time (fresh process, no cache, one device) per learner and agent count",
              "cases": rows, **extra, "steps": a.steps, "target_before_run_s_at_100_agents": 20.0,
              "met": {c: r[biggest]["before_run_s"] < 20.0 for c, r in rows.items() if CASES[c][0] == "ddpg"},
              "load_average": os.getloadavg(), **provenance()}
    save_json(record, Path(a.out) / "benchmarks" / f"{a.record}.json")
    print(json.dumps(record["met"]))


if __name__ == "__main__":
    main()

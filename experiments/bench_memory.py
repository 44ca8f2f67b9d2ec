"""Does ``--budget`` bound a sweep's memory?  Peak resident memory of ``ecjax sweep`` against its budget.

Each sweep runs in its own process (``python -m ecjax.cli sweep ...``); its peak resident set size is
read from the kernel (``getrusage(RUSAGE_CHILDREN)`` after it exits, one process at a time).  The
fixed cost of a process that imports JAX and compiles the learner is measured by the same command
with 2 agents; what the budget bounds is the rest: the sweep's host tables (keys, rows, every agent's
results), one compiled call, and the saved table.  A sweep whose results alone exceed the budget is
refused before any work (its peak is recorded too).

    python experiments/bench_memory.py                       # 50,010 T-Cliff agents under 200MB
    python experiments/bench_memory.py --agents 5001 --budget 100MB

Writes ``results/benchmarks/memory.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def peak_of(argv: list[str]) -> dict:
    """Runs one ``ecjax`` command in a fresh process: its exit status, wall time and peak RSS (MiB, that
    process's own, from ``wait4``)."""
    t0 = time.perf_counter()
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen([sys.executable, "-m", "ecjax.cli", *argv], stdout=out, stderr=err,
                                env={**os.environ, "PYTHONPATH": str(ROOT)})
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0), err.seek(0)
        stdout, stderr = out.read(), err.read()
    return {"argv": argv, "rc": proc.returncode, "wall_s": round(time.perf_counter() - t0, 1),
            "peak_rss_mib": round(usage.ru_maxrss / 1024, 1), "stdout": stdout.strip()[-300:],
            "stderr": stderr.strip()[-300:]}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agents", type=int, default=50_010)
    p.add_argument("--budget", default="200MB")
    p.add_argument("--max-episodes", type=int, default=100, help="episode returns kept per agent (5.4 KiB of "
                   "results per agent at the CLI's default 1,000: 50,010 agents' results alone exceed 200MB, and are refused)")
    p.add_argument("--out", default=str(ROOT / "results" / "benchmarks"))
    a = p.parse_args(argv)
    if a.agents < 2:
        p.error("argument --agents must be >= 2")
    if a.max_episodes < 1:
        p.error("argument --max-episodes must be >= 1")
    return a


def command(a, case: str, out: str) -> list[str]:
    seeds = 2 if case == "fixed" else a.agents
    extra = [] if case == "refused" else ["--set", f"max_episodes={a.max_episodes}"]
    return ["sweep", "cliff-qlearning", "--seeds", str(seeds), "--budget", a.budget, *extra, "--name", case,
            "--out", out, "--quiet"]


def main(argv=None) -> int:
    a = parse_args(argv)
    from ecjax.sweeps import memory
    from ecjax.sweeps.store import provenance, save_json

    budget = memory.parse_budget(a.budget)
    with tempfile.TemporaryDirectory() as tmp:
        cases = {c: peak_of(command(a, c, tmp)) for c in ("fixed", "refused", "sweep")}
    fixed = cases["fixed"]["peak_rss_mib"]
    swept = cases["sweep"]["peak_rss_mib"]
    record = {
        "what": "peak resident memory of `ecjax sweep cliff-qlearning` against its --budget",
        "agents": a.agents, "budget": a.budget, "budget_mib": round(budget / 2**20, 1),
        "max_episodes": a.max_episodes, "cases": cases,
        "fixed_cost_mib": fixed,
        "sweep_over_fixed_mib": round(swept - fixed, 1),
        "ratio_to_budget": round((swept - fixed) / (budget / 2**20), 2),
        "refused_before_work": cases["refused"]["rc"] == 2,
        **provenance(),
    }
    out = Path(a.out) / "memory.json"
    save_json(record, out)
    print(json.dumps({k: record[k] for k in ("fixed_cost_mib", "sweep_over_fixed_mib", "ratio_to_budget",
                                             "refused_before_work")}))
    print(f"-> {out}")
    return 0 if cases["sweep"]["rc"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())

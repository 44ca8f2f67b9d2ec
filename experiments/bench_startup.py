"""Start-up benchmark: how long building each kind of config takes, each in a fresh process.

    python experiments/bench_startup.py                      # this checkout -> results/benchmarks/startup.json
    python experiments/bench_startup.py --tree /tmp/old --label before --commit <sha>   # another checkout

Per case and fresh process: ``import_s`` (importing the learner's module, after JAX itself is imported and
has made its first array, so that JAX's own start is not counted against ecjax), ``build_s`` (the first
config built: what a user waits for before anything runs), ``rebuild_s`` (the same config again) and, for
Brax tasks, ``task_s`` (making the task the config names, which a lazy config defers to the first trace
of ``train``).  Each case runs ``--repeats`` times; the JSON keeps each run's figures and their median,
under ``--label`` (other labels already in the file are kept, so before and after sit side by side).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# label -> (import statement, config-building expression); `cfg` is the built config.
CASES = {
    "qlearning T-Cliff-Walking": ("from ecjax.tabular import qlearning as m; "
                                  "from ecjax.envs.cliff import t_cliff_walking", "m.qlearning_config(t_cliff_walking()[0])"),
    "ddqn CartPole-v1": ("from ecjax.deep import ddqn as m", "m.ddqn_config('CartPole-v1')"),
    "ddqn Breakout-MinAtar": ("from ecjax.deep import ddqn as m", "m.ddqn_config('Breakout-MinAtar')"),
    "ddqn T-Cliff-Walking": ("from ecjax.deep import ddqn as m", "m.ddqn_config('T-Cliff-Walking')"),
    # gymnax's package import (its bsuite and pong modules import matplotlib.pyplot and seaborn for rendering),
    # alone and as ecjax imports it (ecjax.envs.gym.import_gymnax: those two deferred to their first use)
    "gymnax's own import": ("import importlib", "importlib.import_module('gymnax')"),
    "gymnax through ecjax": ("from ecjax.envs import gym", "gym.import_gymnax()"),
    "ddpg quadratic_bandit": ("from ecjax.deep import ddpg as m", "m.ddpg_config('quadratic_bandit')"),
    "ddpg inverted_pendulum (Brax generalized)": ("from ecjax.deep import ddpg as m",
                                                  "m.ddpg_config('inverted_pendulum')"),
    "ddpg halfcheetah (Brax spring)": ("from ecjax.deep import ddpg as m", "m.ddpg_config('halfcheetah')"),
}

# Run in the child: times the import, the first build, a rebuild and (Brax) making the task; prints JSON.
CHILD = """
import json, sys, time, warnings
warnings.simplefilter("ignore")
import jax, jax.numpy as jnp
jnp.zeros(1).block_until_ready()
t0 = time.perf_counter(); {imports}
t1 = time.perf_counter(); cfg = {build}
t2 = time.perf_counter(); cfg = {build}
t3 = time.perf_counter()
out = {{"import_s": t1 - t0, "build_s": t2 - t1, "rebuild_s": t3 - t2, "brax_loaded_by_build": "brax" in sys.modules}}
if {brax}:  # the Brax task itself (a lazy config makes it here, an eager one already has)
    t4 = time.perf_counter(); int(cfg.env.observation_size); out["task_s"] = time.perf_counter() - t4
print("RESULT " + json.dumps(out))
"""


def run_case(name: str, tree: Path) -> dict:
    """One fresh process building the config of case ``name`` from ``tree``'s ecjax; its timings."""
    imports, build = CASES[name]
    env = {**os.environ, "PYTHONPATH": str(tree) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    code = CHILD.format(imports=imports, build=build, brax="(Brax" in name)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tree)
    line = next((x for x in done.stdout.splitlines() if x.startswith("RESULT ")), None)
    if done.returncode or line is None:
        raise RuntimeError(f"case {name!r} failed ({done.returncode}): {done.stderr.strip().splitlines()[-1:]}")
    return json.loads(line[len("RESULT "):])


def summarise(runs: list[dict]) -> dict:
    """Each timing's median over the runs (and the runs themselves)."""
    keys = [k for k in runs[0] if k.endswith("_s")]
    return {**{k: round(statistics.median(r[k] for r in runs), 4) for k in keys},
            "brax_loaded_by_build": runs[0]["brax_loaded_by_build"], "runs": runs}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tree", default=str(ROOT), help="the checkout whose ecjax/ is timed (default: this one)")
    p.add_argument("--label", default="after", help="the name these figures are kept under in the JSON")
    p.add_argument("--commit", default=None, help="the commit --tree holds (default: git rev-parse in --tree)")
    p.add_argument("--repeats", type=int, default=3, help="fresh processes per case (default 3)")
    p.add_argument("--cases", nargs="+", default=None, metavar="CASE", help=f"a subset of: {list(CASES)}")
    p.add_argument("--out", default=str(ROOT / "results" / "benchmarks" / "startup.json"))
    args = p.parse_args(argv)
    tree = Path(args.tree)
    if not (tree / "ecjax" / "__init__.py").is_file():
        p.error(f"argument --tree: {tree} has no ecjax/ package")
    if args.repeats < 1:
        p.error(f"argument --repeats must be a positive integer; got {args.repeats}")
    bad = [c for c in args.cases or [] if c not in CASES]
    if bad:
        p.error(f"argument --cases: unknown {bad}; choose from {list(CASES)}")
    from ecjax.sweeps.store import git_commit  # the parent only: each case runs in a fresh process

    out = Path(args.out)
    results = {}
    for name in args.cases or CASES:
        runs = [run_case(name, tree) for _ in range(args.repeats)]
        results[name] = summarise(runs)
        r = results[name]
        print(f"{name:45s} import {r['import_s']:6.2f}s  build {r['build_s']:6.2f}s  rebuild {r['rebuild_s']:6.3f}s"
              + (f"  task {r['task_s']:6.2f}s" if "task_s" in r else ""), flush=True)
    stored = json.loads(out.read_text()) if out.is_file() else {}
    before = stored.setdefault("labels", {}).get(args.label, {})
    stored["labels"][args.label] = {  # cases of an earlier run under this label are kept (a --cases rerun)
        "commit": args.commit or git_commit(tree)["commit"], "tree": str(tree), "repeats": args.repeats,
        "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "load_average": os.getloadavg(),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
        "cases": {**before.get("cases", {}), **results},
    }
    stored["what"] = ("seconds per fresh process: import_s = importing the learner module (after JAX's own "
                      "start), build_s = the first config built, rebuild_s = the same again, task_s = making a "
                      "Brax task (deferred to the first trace of train by the lazy config); medians of the runs")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(stored, indent=1) + "\n")
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

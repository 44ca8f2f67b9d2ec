"""Benchmark: how long reading a sweep takes (``ecjax show``, ``plot``, ``report``, ``compare``), start to end.

Each case is a fresh process running one command of the ``ecjax`` CLI on a results folder of this checkout
(``results/cliff_tradeoff``: 101 α values × 3 criteria × 10 seeds, 14 panels; ``results/cliff_learning`` for
``compare``, 2,000 seeds per method): the seconds from the process's start to its end (Python's own start, the
imports, reading the folder, the statistics, drawing and writing the file), and which heavy packages it imported
(JAX, ``scipy.stats``).  With ``--baseline TREE`` (another checkout, e.g. ``git worktree add /tmp/before
<commit>``) every case also runs from that tree's ecjax, alternating with this one's, round by round.

Writes ``results/benchmarks/reading.json``: per case and tree each round's seconds and their median, and the
baseline's median over this tree's.

    python experiments/bench_reading.py                            # ~1 minute on 2 cores
    python experiments/bench_reading.py --baseline /tmp/before     # ~2 minutes
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# name -> the command's arguments; {out} is a temporary folder for what it writes
CASES = {"show": ["show", str(ROOT / "results" / "cliff_tradeoff")],
         "plot": ["plot", str(ROOT / "results" / "cliff_tradeoff"), "--out", "{out}/plot.png"],
         "report": ["report", str(ROOT / "results" / "cliff_tradeoff"), "--out", "{out}/report.html"],
         "compare": ["compare", str(ROOT / "results" / "cliff_learning"), "--metric", "v_greedy"]}
HEAVY = ("jax", "scipy.stats")

CHILD = """
import json, sys
from ecjax import cli
code = cli.main(sys.argv[1:])
print("RESULT " + json.dumps({"rc": code, "imported": [m for m in %r if m in sys.modules], "ecjax": cli.__file__}))
""" % (HEAVY,)


def run_case(name: str, tree: Path, out: str) -> dict:
    """One fresh process running case ``name`` with ``tree``'s ecjax: its wall seconds and heavy imports."""
    environ = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    environ["PYTHONPATH"] = str(tree) + os.pathsep + environ.get("PYTHONPATH", "")
    argv = [a.format(out=out) for a in CASES[name]]
    t = time.perf_counter()
    # run in the tree: `python -c` puts its working directory first on the path, ahead of PYTHONPATH
    done = subprocess.run([sys.executable, "-c", CHILD, *argv], capture_output=True, text=True, env=environ, cwd=tree)
    wall = time.perf_counter() - t
    line = next((x for x in done.stdout.splitlines() if x.startswith("RESULT ")), None)
    if done.returncode or line is None or json.loads(line[len("RESULT "):])["rc"] != 0:
        raise SystemExit(f"bench_reading: ecjax {' '.join(argv)} failed:\n{done.stderr[-2000:]}")
    got = json.loads(line[len("RESULT "):])
    if Path(got["ecjax"]).resolve().parents[1] != tree.resolve():
        raise SystemExit(f"bench_reading: the case imported another checkout's ecjax than {tree}")
    return {"wall_s": wall, "imported": got["imported"]}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    p.add_argument("--rounds", type=int, default=3, help="fresh processes per case and tree (default 3)")
    p.add_argument("--baseline", default=None, help="another checkout whose ecjax runs every case too, alternately")
    p.add_argument("--out", default="results")
    a = p.parse_args(argv)
    if a.baseline is not None and not (Path(a.baseline) / "ecjax" / "__init__.py").is_file():
        p.error(f"argument --baseline: {a.baseline} has no ecjax/ package")
    if a.rounds < 1:
        p.error(f"argument --rounds must be a positive integer; got {a.rounds}")

    from ecjax.sweeps.store import git_commit, provenance, save_json

    trees = {"this": ROOT, **({} if a.baseline is None else {"baseline": Path(a.baseline)})}
    runs = {t: {c: [] for c in a.cases} for t in trees}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(a.rounds):
            for case in a.cases:
                for t, tree in trees.items():
                    runs[t][case].append(run_case(case, tree, tmp))
    record = {"benchmark": "reading a sweep: seconds from a fresh process's start to its end, per ecjax command",
              "commands": {c: ["ecjax", *CASES[c]] for c in a.cases}, "rounds": a.rounds}
    for t, tree in trees.items():
        record[t] = {"tree": str(tree), "commit": git_commit(tree)["commit"],
                     "cases": {c: {"median_s": statistics.median(r["wall_s"] for r in rs),
                                   "runs_s": [r["wall_s"] for r in rs], "imported": rs[0]["imported"]}
                               for c, rs in runs[t].items()}}
    if a.baseline is not None:
        record["baseline_over_this"] = {c: record["baseline"]["cases"][c]["median_s"] / r["median_s"]
                                        for c, r in record["this"]["cases"].items()}
    for c in a.cases:
        print(f"{c:8s}", *(f"{t} {record[t]['cases'][c]['median_s']:5.2f} s {record[t]['cases'][c]['imported']}"
                           for t in trees), flush=True)
    record.update(load_average=os.getloadavg(), **provenance())
    save_json(record, Path(a.out) / "benchmarks" / "reading.json")


if __name__ == "__main__":
    main()

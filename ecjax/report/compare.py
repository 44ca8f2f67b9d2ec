"""``ecjax compare DIR [DIR ...]``: methods compared the way the field does (Agarwal et al., 2021).

    ecjax compare results/minatar_tradeoff/*/main --baseline criterion=ddqn --where alpha=0.1
    ecjax compare results/cliff_learning --metric v_greedy --figure compare.png

One task per folder (a game, an env), one method per value of ``--by`` (the criterion), one table per
setting (each combination of the other axes' values, e.g. per α; ``--pool`` pools them into the runs
instead).  Per method: the IQM and the mean with stratified bootstrap CIs, the probability that a run
of it beats a run of the baseline (P(X > Y), per task, averaged over tasks), and runs × tasks.  With
several folders the scores are min-max normalised per task first (``--normalize``); the scale is
printed with the numbers.  The statistics are :mod:`ecjax.report.stats` (rliable underneath).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

HELP = "IQM, P(improvement) over a baseline and performance profiles with bootstrap CIs (rliable)"


def add_parser(sub) -> None:
    """Registers the ``compare`` subcommand on an argparse subparsers object."""
    import argparse

    c = sub.add_parser("compare", help=HELP, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("results", nargs="+", metavar="RESULTS_DIR", help="one results folder per task")
    c.add_argument("--baseline", default=None, metavar="AXIS=VALUE",
                   help="the method compared against (default criterion=standard; ddqn, qlearning, ddpg or 0 "
                        "name it too)")
    c.add_argument("--metric", default=None,
                   help="a scalar or curve metric; NAME[j] picks index j of a trailing axis (default: test_return, "
                        "else v_greedy)")
    c.add_argument("--at", default="final", help="where on a curve: final, last:K (mean of the last K points), or "
                                                 "an env step (default final)")
    c.add_argument("--by", default="criterion", help="the axis whose values are the methods (default criterion)")
    c.add_argument("--where", action="append", metavar="AXIS=VALUE", help="keep only these rows (repeatable)")
    c.add_argument("--pool", action="store_true", help="pool the other axes into the runs (one table, not one per "
                                                        "setting)")
    c.add_argument("--normalize", default=None, metavar="{none,minmax,baseline}",
                   help="per-task scale: minmax (default with several folders: 0 = a task's worst run, 1 = its "
                        "best), baseline (÷ the baseline's IQM), none (default with one folder)")
    c.add_argument("--reps", default="2000", help="bootstrap resamples (default 2000)")
    c.add_argument("--seed", default="0", help="the bootstrap's seed (default 0)")
    c.add_argument("--level", default="0.95", help="CI coverage (default 0.95)")
    c.add_argument("--figure", default=None, metavar="PATH",
                   help="write a PNG: aggregate intervals and performance profiles per setting")
    c.set_defaults(fn=cmd_compare)


# ------------------------------------------------------------------------------------------ parsing
def _int(text: str, name: str, minimum: int) -> int:
    try:
        v = int(text)
    except ValueError:
        v = minimum - 1
    if v < minimum:
        raise ValueError(f"argument {name} must be an integer >= {minimum}; got {text!r}")
    return v


def _at(text: str) -> str | int:
    text = text.strip()
    if text.lstrip("-").isdigit():
        return int(text)
    if text != "final" and not text.startswith("last:"):
        raise ValueError(f"argument --at must be 'final', 'last:K' or an env step; got {text!r}")
    return text


def _pair(text: str, name: str) -> tuple[str, str]:
    if "=" not in text or text.startswith("="):
        raise ValueError(f"argument {name}: expected AXIS=VALUE; got {text!r}")
    k, v = text.split("=", 1)
    return k.strip(), v.strip()


def _where(items: list[str] | None) -> dict[str, Any]:
    out = {}
    for item in items or []:
        k, v = _pair(item, "--where")
        if k in out:  # one value per axis: the first was dropped
            raise ValueError(f"argument --where: '{k}' is given twice; give each axis once")
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def _task_names(paths: list[str]) -> list[str]:
    names = [Path(p).resolve().name for p in paths]
    return [n if names.count(n) == 1 else str(p) for n, p in zip(names, paths)]


def _load_all(paths: list[str]):
    from ecjax.sweeps import load

    results = {}
    for name, p in zip(_task_names(paths), paths):
        if not Path(p).is_dir():
            raise ValueError(f"argument RESULTS_DIR: {p} is not a folder")
        if name in results:
            raise ValueError(f"argument RESULTS_DIR: {p} is given twice")
        results[name] = load(p)
    return results


# ------------------------------------------------------------------------------------------ command
def _decimals(*vs: float) -> int:
    """Decimals giving three significant digits to the largest of ``vs`` (none past the point above 100)."""
    big = max((abs(v) for v in vs if np.isfinite(v)), default=0.0)
    return 2 if big == 0 else int(max(0, 2 - np.floor(np.log10(big))))


def _num(v: float, d: int | None = None) -> str:
    """``v`` with ``d`` decimals (default: three significant digits), never in exponent notation."""
    return str(v) if not np.isfinite(v) else f"{v:.{_decimals(v) if d is None else d}f}"


def _ci(v: float, lo: float, hi: float) -> str:
    """``v [lo, hi]``, all three with the same decimals."""
    d = _decimals(v, lo, hi)
    return f"{_num(v, d)} [{_num(lo, d)}, {_num(hi, d)}]"


def _tag(mode: str, metric: str, baseline: str) -> str:
    """The scale in a few words, for column headers and axis labels."""
    return {"none": f"raw {metric}", "minmax": "min-max normalised", "baseline": f"/ {baseline}'s IQM"}[mode]


def cmd_compare(args) -> int:
    from ecjax.report import stats

    reps = _int(args.reps, "--reps", 1)
    seed = _int(args.seed, "--seed", 0)
    try:
        level = float(args.level)
    except ValueError:
        raise ValueError(f"argument --level must be a number in (0, 1), e.g. 0.95; got {args.level!r}") from None
    if not 0 < level < 1:
        raise ValueError(f"argument --level must lie in (0, 1), e.g. 0.95; got {args.level!r}")
    at = _at(args.at)
    if args.normalize is not None and args.normalize not in stats.NORMALIZE:
        raise ValueError(f"argument --normalize must be one of {list(stats.NORMALIZE)}; got {args.normalize!r}")
    where = _where(args.where)
    if args.baseline is None and args.by != "criterion":
        raise ValueError(f"argument --baseline: give {args.by}=VALUE (the default names a criterion)")
    axis, value = _pair(args.baseline, "--baseline") if args.baseline else ("criterion", "standard")
    if axis != args.by:
        raise ValueError(f"argument --baseline: '{axis}' is not the --by axis '{args.by}'; give {args.by}=VALUE")
    if args.figure is not None and not args.figure.lower().endswith(".png"):
        raise ValueError(f"argument --figure: write a .png file; got {args.figure!r}")

    results = _load_all(args.results)
    raw = stats.score_matrices(results, args.metric, at=at, by=args.by, split=not args.pool, where=where)
    baseline = stats.resolve_method(raw, args.by, value)
    mode = args.normalize or ("minmax" if len(raw.tasks) > 1 else "none")
    scores = stats.normalize(raw, mode, baseline)

    pct = f"{level * 100:g}%"
    at_text = {"final": "final value"}.get(at, f"mean of the last {str(at)[5:]} points" if str(at).startswith("last:")
                                               else f"at env step {at}")
    print(f"{scores.metric} ({at_text}) by {scores.by}; baseline {baseline}; {len(scores.tasks)} task(s): "
          f"{', '.join(scores.tasks)}")
    print(f"scale of IQM and mean: {scores.scale}")
    print(f"{pct} CIs: stratified bootstrap over runs within each task (rliable), {reps} resamples, seed {seed}; "
          "P(X > baseline) is per task, free of scale")
    tables = {}
    for setting, s in scores.settings.items():
        agg = stats.aggregate(s, reps=reps, seed=seed, level=level)
        imp = stats.improvement(s, baseline, reps=reps, seed=seed, level=level)
        tables[setting] = (s, agg, imp)
        runs, tasks = next(iter(s.values())).shape
        print(f"\n[{setting}]  {runs} runs x {tasks} task(s) per method")
        tag = _tag(mode, scores.metric, baseline)
        head = ["method", f"IQM ({tag}) [{pct} CI]", f"mean ({tag}) [{pct} CI]", f"P(X > {baseline}) [{pct} CI]", "runs x tasks"]
        rows = [[m, _ci(*(agg.at[m, f"iqm{x}"] for x in ("", "_lo", "_hi"))),
                 _ci(*(agg.at[m, f"mean{x}"] for x in ("", "_lo", "_hi"))),
                 _ci(imp.at[m, "p"], imp.at[m, "p_lo"], imp.at[m, "p_hi"]) if m in imp.index else "(baseline)",
                 f"{int(agg.at[m, 'runs'])} x {int(agg.at[m, 'tasks'])}"] for m in agg.index]
        width = [max(len(str(r[i])) for r in [head] + rows) for i in range(len(head))]
        for r in [head] + rows:
            print("  ".join(str(c).ljust(w) for c, w in zip(r, width)).rstrip())
    if args.figure:
        from ecjax.report import figures

        fig = figures.aggregate_figure(scores, tables, baseline, _tag(mode, scores.metric, baseline), reps=reps,
                                       seed=seed, level=level)
        Path(args.figure).parent.mkdir(parents=True, exist_ok=True)
        out = figures.write_bytes(figures.png_bytes(fig), Path(args.figure))
        print(f"\n-> {out}")
    return 0

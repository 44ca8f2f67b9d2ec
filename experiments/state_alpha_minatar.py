"""State-wise exploration in α-DDQN on MinAtar: ε(s) from the network's own L̂(s), against fixed α.

Per game one ``ecjax.sweep`` call trains, for each exploration budget b, Expected and Surrogate
α-DDQN with

* ``fixed``: ε = α = b in every state (the paper's α-DDQN);
* ``levelled``: ε(s) = clip(c / L̂(s), floor, α_max), L̂(s) = max_a q(s, a; θ) − Σ_a π0(a) q(s, a; θ) of
  the online network, the price c set so that the states the agent visits spend b on average
  (``alpha_rule="levelled"``: the tabular learner's rule, :mod:`ecjax.dp.state_alpha`, priced by
  stochastic approximation on the agent's own visits; Expected's target uses α(s') of the map).

The same seeds, networks and settings for every cell (criterion and rule share their random numbers:
``common_random_numbers``), the same budget of env steps; the settings are those of
``experiments/minatar_tradeoff.py`` (an MLP (64, 64), Adam 2.5e-4, ε from 1 to the map over 10,000
steps, ...).  Reported per game and budget: the train return (the training episodes of the last
half, played with the agent's own exploration), the test return (ε = 0.001) and at ε = b/2, each an
IQM over seeds with a 95% stratified bootstrap CI (rliable), P(levelled > fixed) with its CI, and
the exploration actually spent (the mean ε over the last half's acting steps: the fixed rule spends
b exactly, the levelled one about b), beside the untrained network's and the random policy's scores.

    python experiments/state_alpha_minatar.py            # about 35 minutes on 2 cores (80 agents per game)
    python experiments/state_alpha_minatar.py --steps 10000 --seeds 2 --budgets 0.3 --games Breakout-MinAtar \\
        --name state_alpha_minatar_smoke                 # a minute or two

A killed run is picked up where it stopped (``OUT/.NAME.resume/<game>``).  Writes
``results/<name>/<game>/`` (the sweep's table and metadata), ``summary.json``, ``summary.md`` and
``figure.png``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import minatar_tradeoff as mt  # noqa: E402  (the shared MinAtar settings and baselines)

from ecjax import host  # noqa: E402
from ecjax.deep import ddqn  # noqa: E402
from ecjax.report import figures, stats  # noqa: E402
from ecjax.sweeps import grid, load, save, sweep, zipped  # noqa: E402
from ecjax.sweeps.cli import add_output_arguments, check_output_arguments  # noqa: E402
from ecjax.sweeps.store import save_json  # noqa: E402

RULES = ("fixed", "levelled")
CRITERIA = ("expected", "surrogate")
LABELS = {"expected": "Expected α-DDQN", "surrogate": "Surrogate α-DDQN"}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--games", nargs="+", default=["Breakout-MinAtar", "SpaceInvaders-MinAtar"])
    p.add_argument("--budgets", type=float, nargs="+", default=[0.1, 0.3],
                   help="exploration budgets b: the fixed α, and the levelled map's mean over visited states")
    p.add_argument("--floor", type=float, default=0.01, help="the levelled map's floor")
    p.add_argument("--alpha-max", type=float, default=1.0, help="the levelled map's ceiling")
    p.add_argument("--rate", type=float, default=0.01, help="η, the price's step per visited state")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--steps", type=int, default=100_000, help="env steps per agent")
    p.add_argument("--eval-every", type=int, default=50_000)
    p.add_argument("--reps", type=int, default=2_000, help="bootstrap resamples")
    p.add_argument("--report-only", action="store_true",
                   help="rebuild summary, tables and figure from the saved sweeps (runs no training)")
    add_output_arguments(p, "state_alpha_minatar")
    a = p.parse_args(argv)
    if len(set(a.budgets)) != len(a.budgets) or any(not a.floor <= b <= a.alpha_max for b in a.budgets):
        p.error(f"argument --budgets must be distinct values in [--floor, --alpha-max] = [{a.floor}, "
                f"{a.alpha_max}]; got {a.budgets}")
    if not 0.0 <= a.floor or not a.alpha_max <= 1.0 or not 0.0 < a.budgets[0]:
        p.error(f"arguments --floor, --alpha-max and --budgets must satisfy 0 <= floor <= b <= alpha_max <= 1 and "
                f"b > 0; got {a.floor}, {a.budgets}, {a.alpha_max}")
    if not 0.0 < a.rate <= 1.0:
        p.error(f"argument --rate must lie in (0, 1]; got {a.rate}")
    check_output_arguments(p, a)
    # the shared MinAtar settings, checked by their own script's rules
    a.mt = mt.parse_args(["--games", *a.games, "--alphas", *map(str, a.budgets), "--paper-alphas", "--seeds",
                          str(a.seeds), "--steps", str(a.steps), "--eval-every", str(a.eval_every), "--reps",
                          str(a.reps), "--out", a.out, "--name", a.name])
    return a


def config(game: str, a) -> ddqn.DDQNConfig:
    """The game's agent: minatar_tradeoff's settings, the levelled rule's own (rule, b, β by the grid)."""
    return mt.config(game, a.mt).replace(alpha_floor=a.floor, alpha_max=a.alpha_max, alpha_rate=a.rate,
                                         alpha_budget=a.budgets[0])


def method_grid(a):
    """Each budget b twice, fixed and levelled (α = b, the levelled map's first block too), its test
    explorations β = (0, 1/4, 1/2, 3/4, 1) b; × the criteria."""
    rows = [(rule, b) for b in a.budgets for rule in RULES]
    block = zipped(alpha_rule=[r for r, _ in rows], alpha=[b for _, b in rows], alpha_budget=[b for _, b in rows],
                   betas=[[f * b for f in mt.BETA_FRACTIONS] for _, b in rows])
    return grid(block, criterion=list(CRITERIA))


def run_game(game: str, a, root: Path) -> dict:
    cfg = config(game, a)
    resume = Path(a.out) / f".{a.name}.resume" / game
    t0 = time.perf_counter()
    res = sweep(ddqn.train, cfg, method_grid(a), seeds=a.seeds, common_random_numbers=("criterion", "alpha_rule"),
                name=f"{a.name}/{game}", resume=resume, progress=True)
    save(res, "main", config=cfg, root=root / game, overwrite=True,
         extra={"experiment": "state_alpha_minatar", "game": game,
                "settings": {k: v for k, v in vars(a).items() if k != "mt"}})
    shutil.rmtree(resume, ignore_errors=True)  # the folder is whole: its chunks are no longer needed
    return {**mt.sweep_timing(res, a.steps), "wall_s": time.perf_counter() - t0}


def scores(r) -> dict[str, np.ndarray]:
    """One cell's final numbers per seed (in seed order): train, test, test at ε = b/2, the ε spent."""
    order = np.argsort(r.seeds)
    beta = r.value("test_return_beta")[order]
    return {"train": r.value("train_return")[order], "test": r.value("test_return")[order],
            "test_half": beta[:, list(mt.BETA_FRACTIONS).index(0.5)],
            "explore_rate": r.value("explore_rate")[order], "price": r.value("alpha_price")[order]}


def game_summary(root: Path, game: str, a) -> dict:
    """Per budget and criterion: each rule's IQMs with CIs, the spend, and P(levelled > fixed)."""
    res = load(root / game / "main")
    out = {}
    for b in a.budgets:
        for c in CRITERIA:
            per = {rule: scores(res.select(alpha_rule=rule, alpha_budget=b, criterion=c)) for rule in RULES}
            cell = {rule: {k: mt.iqm(v, a.reps) for k, v in s.items() if k not in ("explore_rate", "price")}
                    | {"explore_rate": {"mean": float(np.mean(s["explore_rate"])),
                                        "min": float(np.min(s["explore_rate"])),
                                        "max": float(np.max(s["explore_rate"]))}}
                    for rule, s in per.items()}
            for part in ("train", "test", "test_half"):
                p = stats.improvement({rule: s[part][:, None] for rule, s in per.items()}, "fixed", reps=a.reps)
                cell["levelled"][f"p_beats_fixed_{part}"] = {k: float(p.loc["levelled", k])
                                                             for k in ("p", "p_lo", "p_hi")}
            out[f"b={b:g}/{c}"] = cell
    return out


def main(argv=None) -> Path:
    a = parse_args(argv)
    t0 = time.perf_counter()
    root = Path(a.out) / a.name
    summary = {"settings": {k: v for k, v in vars(a).items() if k != "mt"}, "minatar_settings": vars(a.mt),
               "scale": "game score (MinAtar points per episode), IQM over seeds with 95% stratified bootstrap CIs",
               "games": {}}
    for game in a.games:
        timing = ({"main": mt.sweep_timing(load(root / game / "main"), a.steps)} if a.report_only
                  else run_game(game, a, root))
        summary["games"][game] = {"timing": timing, "baseline": mt.untrained(game, a.mt),
                                  "cells": game_summary(root, game, a)}
        print(f"{game}: {timing}", flush=True)
    summary["script_wall_s" if not a.report_only else "report_wall_s"] = time.perf_counter() - t0
    return mt.publish(root, summary, markdown(summary, a), figure(summary, a))


def markdown(summary: dict, a) -> str:
    """Per game, budget and criterion: fixed and levelled side by side, P(levelled > fixed)."""
    cell, p = mt.cell_text, lambda d: f"{d['p']:.2f} [{d['p_lo']:.2f}, {d['p_hi']:.2f}]"
    lines = [f"# State-wise ε(s) in α-DDQN on MinAtar ({summary['scale']}; {a.seeds} seeds, {a.steps:,} env steps "
             f"per agent; levelled map: floor {a.floor:g}, ceiling {a.alpha_max:g}, η {a.rate:g})", ""]
    for game, g in summary["games"].items():
        lines += mt.game_header(game, g["baseline"]) + [
                  "| budget b | method | rule | ε spent (mean [min, max] over seeds) | train | test (ε = 0.001) "
                  "| test ε = b/2 | P(levelled > fixed): train / test |", "|---|---|---|---|---|---|---|---|"]
        for key, c in g["cells"].items():
            b, crit_name = key.split("/")
            for rule in RULES:
                e = c[rule]["explore_rate"]
                ptxt = (" / ".join(p(c[rule][f"p_beats_fixed_{part}"]) for part in ("train", "test"))
                        if rule == "levelled" else "—")
                lines.append(f"| {b[2:]} | {LABELS[crit_name]} | {rule} | {e['mean']:.3f} [{e['min']:.3f}, "
                             f"{e['max']:.3f}] | {cell(c[rule]['train'])} | {cell(c[rule]['test'])} | "
                             f"{cell(c[rule]['test_half'])} | {ptxt} |")
        lines.append("")
    return "\n".join(lines)


def figure(summary: dict, a):
    """Per game: train and test IQM (95% CIs) against the budget, fixed (dashed) and levelled (solid) per
    criterion; the untrained network (dotted) and the random policy (dashed grey)."""
    games = list(summary["games"])
    fig, axes = figures.subplots(2, len(games), width=4.4, height=3.0)
    colors = dict(zip(CRITERIA, figures.label_colors(["standard", *CRITERIA])[1:]))
    for gi, game in enumerate(games):
        g = summary["games"][game]
        for row, part in enumerate(("train", "test")):
            ax = axes[row, gi]
            for c in CRITERIA:
                for rule, ls, shift in (("fixed", "--", 0.97), ("levelled", "-", 1.03)):
                    y = np.array([[g["cells"][f"b={b:g}/{c}"][rule][part][k] for k in ("iqm", "iqm_lo", "iqm_hi")]
                                  for b in a.budgets])
                    ax.errorbar(np.asarray(a.budgets) * shift, y[:, 0], yerr=[y[:, 0] - y[:, 1], y[:, 2] - y[:, 0]],
                                color=colors[c], ls=ls, marker="o", ms=3, capsize=2, lw=1,
                                label=f"{LABELS[c]}, {rule}")
            for key, ls in (("untrained_test", ":"), ("random_policy", "--")):
                ax.axhline(g["baseline"][key]["iqm"], color="0.6", ls=ls, lw=0.8)
            ax.set_title(f"{game}: {part} ({'own exploration' if part == 'train' else 'ε = 0.001'})", fontsize=9)
            ax.set_xlabel("exploration budget b", fontsize=9)
    axes[0, 0].set_ylabel("score, IQM (95% CI)")
    figures.legend(fig)
    fig.suptitle(f"α-DDQN, fixed ε = b (dashed) vs levelled ε(s) spending b (solid): {a.seeds} seeds, "
                 f"{a.steps:,} env steps", fontsize=9)
    return fig


if __name__ == "__main__":
    host.use_all_cores()  # before any JAX operation: the sweep shards over every core
    main()

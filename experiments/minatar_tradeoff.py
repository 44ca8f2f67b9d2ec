"""α-DDQN's bias-sensitivity tradeoff on MinAtar: per game one ``sweep`` of α × criterion × seeds.

For each game, one ``ecjax.sweep`` call trains 6 α × 3 criteria (DDQN, Expected and Surrogate
α-DDQN) × 14 seeds = 252 agents, vmapped, with the same budget and settings for every criterion; a
second call trains Surrogate the paper's way (``surrogate_stores="greedy"``: the greedy action is
stored whatever ε_t, the confound of issue 14) at α ∈ {0.01, 0.1} on the same seeds, so the
confound's size is measured pairwise.  Criteria and the two Surrogate variants share their random
numbers (``common_random_numbers``): at a seed and α every agent starts from the same network and
meets the same env randomness, so the comparisons are paired.

Each agent is tested at the end with ε = 0.001 (the paper's test) and with ε = β for β ∈ {0, α/4,
α/2, 3α/4, α} (the improvement proposition, on learned agents), on 8 fresh envs × the game's 1,000
steps each; the train return is the mean score of the training episodes of the last half (played
with ε = α).  Every number is reported as an IQM over the 14 seeds with a 95% stratified bootstrap
CI (``rliable``, via :mod:`ecjax.report.stats`), and P(Expected > DDQN), P(Surrogate > DDQN) with
their CIs, beside the untrained networks' and the uniform-random policy's scores.

Settings (ecjax's, chosen to fit a 2-core CPU; the same for every criterion): an MLP (64, 64) on
the flattened frame (MinAtar's conv net cost 10x more here: 2.2 ms against 0.23 ms per update of batch
32 and its 4 acting steps, 32 agents vmapped, against a one-layer MLP (64)), Adam 2.5e-4, Huber loss, gradient clip 10, batch 32, buffer 100,000,
5,000 steps before learning, one update every 4 env steps, target period 1,000, γ 0.99, ε from 1
to α over the first 10,000 steps, then α; Expected's target uses the final α (as the paper's code).

    python experiments/minatar_tradeoff.py                   # about 1 hour per game on 2 cores
    python experiments/minatar_tradeoff.py --steps 10000 --seeds 2 --alphas 0 0.1 --games Breakout-MinAtar \\
        --name minatar_tradeoff_smoke                        # a minute

A killed run is picked up where it stopped (``sweep(..., resume=OUT/.NAME.resume/<game>)``).
Writes ``results/<name>/<game>/`` (each sweep's table and metadata), ``summary.json``, ``summary.md``
and ``figure.png``.
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ecjax import host
from ecjax import criterion as crit
from ecjax.deep import ddqn
from ecjax.envs import gym
from ecjax.report import figures, stats
from ecjax.sweeps import grid, load, save, sweep, zipped
from ecjax.sweeps.cli import add_output_arguments, check_output_arguments
from ecjax.sweeps.store import save_json

BETA_FRACTIONS = (0.0, 0.25, 0.5, 0.75, 1.0)
LABELS = {"standard": "DDQN", "expected": "Expected α-DDQN", "surrogate": "Surrogate α-DDQN",
          "surrogate_greedy": "Surrogate, paper's way"}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--games", nargs="+", default=["Breakout-MinAtar", "SpaceInvaders-MinAtar"])
    p.add_argument("--alphas", type=float, nargs="+", default=[0.0, 0.01, 0.03, 0.1, 0.2, 0.3])
    p.add_argument("--paper-alphas", type=float, nargs="*", default=[0.01, 0.1],
                   help="α values at which Surrogate also runs the paper's way (none: skip)")
    p.add_argument("--seeds", type=int, default=14)
    p.add_argument("--steps", type=int, default=100_000, help="env steps per agent")
    p.add_argument("--eval-every", type=int, default=50_000)
    p.add_argument("--hidden", type=int, nargs="+", default=[64, 64], help="the MLP's widths")
    p.add_argument("--train-every", type=int, default=4, help="env steps per update")
    p.add_argument("--lr", type=float, default=2.5e-4)
    p.add_argument("--buffer-size", type=int, default=100_000)
    p.add_argument("--learning-starts", type=int, default=5_000)
    p.add_argument("--reps", type=int, default=2_000, help="bootstrap resamples")
    p.add_argument("--report-only", action="store_true",
                   help="rebuild summary, tables and figure from the saved sweeps (runs no training)")
    add_output_arguments(p, "minatar_tradeoff")
    a = p.parse_args(argv)
    _check(p, a)
    return a


def _check(p, a) -> None:
    for g in a.games:
        if g not in gym.MINATAR:
            p.error(f"argument --games: {g!r} is not one of {list(gym.MINATAR)}")
    if len(set(a.alphas)) != len(a.alphas) or any(not 0.0 <= x < 1.0 for x in a.alphas):
        p.error(f"argument --alphas must be distinct values in [0, 1); got {a.alphas}")
    if any(x not in a.alphas for x in a.paper_alphas):
        p.error(f"argument --paper-alphas must be values of --alphas {a.alphas}; got {a.paper_alphas}")
    if a.seeds < 2:
        p.error(f"argument --seeds must be >= 2 (confidence intervals); got {a.seeds}")
    if a.steps < 1 or a.eval_every < 1 or a.steps % a.eval_every or a.eval_every % a.train_every:
        p.error("arguments --steps and --eval-every: --eval-every must divide --steps and be a multiple of "
                f"--train-every; got {a.steps}, {a.eval_every}, {a.train_every}")
    if a.steps < 2 * min(10_000, a.steps // 10) or a.learning_starts >= a.steps:
        p.error(f"argument --learning-starts must be below --steps; got {a.learning_starts}, {a.steps}")
    if any(h < 1 for h in a.hidden) or a.train_every < 1 or a.reps < 100:
        p.error("arguments --hidden and --train-every must be positive and --reps >= 100")
    if not 0 < a.lr < float("inf"):
        p.error(f"argument --lr must be finite and > 0; got {a.lr}")
    if a.buffer_size < 1:
        p.error(f"argument --buffer-size must be >= 1; got {a.buffer_size}")
    check_output_arguments(p, a)


def config(game: str, a) -> ddqn.DDQNConfig:
    """One game's agent (α, β and the criterion are set by the grid)."""
    return ddqn.ddqn_config(
        game, alpha=a.alphas[0], lr=a.lr, num_steps=a.steps, eval_every=a.eval_every, network="mlp",
        hidden=tuple(a.hidden), train_every=a.train_every, learning_starts=a.learning_starts,
        buffer_size=a.buffer_size, eps_anneal_steps=min(10_000, a.steps // 10), eval_envs=8,
        eval_steps=1_000, betas=[0.0] * len(BETA_FRACTIONS))


def alpha_block(alphas):
    """α zipped with its test explorations β = (0, 1/4, 1/2, 3/4, 1) α."""
    return zipped(alpha=list(alphas), betas=[[f * x for f in BETA_FRACTIONS] for x in alphas])


def run_game(game: str, a, root: Path) -> dict:
    """The game's two sweeps (resumable), saved under ``root/game``; returns their timing."""
    cfg = config(game, a)
    resume = Path(a.out) / f".{a.name}.resume" / game
    t0 = time.perf_counter()
    main = sweep(ddqn.train, cfg, grid(alpha_block(a.alphas), criterion=list(crit.NAMES)), seeds=a.seeds,
                 common_random_numbers=("criterion",), name=f"{a.name}/{game}", resume=resume / "main",
                 progress=True)
    save(main, "main", config=cfg, root=root / game, overwrite=True,
         extra={"experiment": "minatar_tradeoff", "game": game, "settings": vars(a)})
    timing = {"main": sweep_timing(main, a.steps)}
    if a.paper_alphas:
        paper_cfg = cfg.replace(surrogate_stores="greedy")
        paper = sweep(ddqn.train, paper_cfg, grid(alpha_block(a.paper_alphas), criterion=["surrogate"]),
                      seeds=a.seeds, common_random_numbers=("criterion",), name=f"{a.name}/{game}/paper_surrogate",
                      resume=resume / "paper", progress=True)
        save(paper, "paper_surrogate", config=paper_cfg, root=root / game, overwrite=True,
             extra={"experiment": "minatar_tradeoff", "game": game, "settings": vars(a)})
        timing["paper_surrogate"] = sweep_timing(paper, a.steps)
    timing["wall_s"] = time.perf_counter() - t0
    shutil.rmtree(resume, ignore_errors=True)
    return timing


def saved_timing(root: Path, game: str, steps: int) -> dict:
    """The timing of a game's saved sweeps (their metadata), for ``--report-only``."""
    out = {}
    for part in ("main", "paper_surrogate"):
        if (root / game / part).exists():
            out[part] = sweep_timing(load(root / game / part), steps)
    return out


def sweep_timing(res, steps: int) -> dict:
    """A sweep's agents, compile and run seconds, and agent-steps/s."""
    t = res.timing
    return {"agents": len(res), "compile_s": t["compile_s"], "run_s": t["run_s"],
            "agent_steps_per_s": len(res) * steps / t["run_s"]}


def untrained(game: str, a) -> dict:
    """The agents' initial networks (seed by seed, as ``train`` builds them) tested at ε = 0.001, and
    the uniform-random policy (ε = 1): the scores before any learning."""
    cfg = config(game, a).replace(betas=jnp.ones(1, jnp.float32))
    net = ddqn.network(cfg)

    def score(key):
        k_init, _, k_eval = jax.random.split(key, 3)
        ts = ddqn.init(cfg, net, k_init)
        return ddqn.evaluate(cfg, net, ts.params, jax.random.fold_in(k_eval, 0))["mean"]

    res = sweep(lambda c, k: {"score": score(k)}, cfg, None, seeds=a.seeds)
    s = np.asarray(res.metrics["score"])
    return {"untrained_test": iqm(s[:, 0], a.reps), "random_policy": iqm(s[:, 1], a.reps)}


def iqm(x: np.ndarray, reps: int, name: str = "x") -> dict:
    """The IQM of runs ``x [runs]`` with its 95% stratified bootstrap CI (rliable), and the run count."""
    df = stats.aggregate({name: np.asarray(x, float)[:, None]}, reps=reps)
    return {k: float(df.loc[name, k]) for k in ("iqm", "iqm_lo", "iqm_hi")} | {"runs": int(len(x))}


def methods(root: Path, game: str) -> dict[str, object]:
    """``{method: SweepResult}``: the three criteria, and Surrogate the paper's way where it ran."""
    main = load(root / game / "main")
    out = {c: main.select(criterion=c) for c in crit.NAMES}
    if (root / game / "paper_surrogate").exists():
        out["surrogate_greedy"] = load(root / game / "paper_surrogate")
    return out


def scores(r, alpha: float) -> dict[str, np.ndarray]:
    """One method's final scores at ``alpha`` per seed: train, test (ε = 0.001), test at each β, the
    fraction of transitions stored against their executed action."""
    r = r.select(alpha=alpha)
    order = np.argsort(r.seeds)
    beta = r.value("test_return_beta")[order]
    out = {"train": r.value("train_return")[order], "test": r.value("test_return")[order],
           "stored_differs_first_block": r.metrics["stored_differs"][order, 0],
           "stored_differs_last_block": r.metrics["stored_differs"][order, -1]}
    out.update({f"test_beta_{f:g}": beta[:, j] for j, f in enumerate(BETA_FRACTIONS)})
    return out


def game_summary(root: Path, game: str, a) -> dict:
    """IQMs and CIs per (α, method) and P(method > DDQN) per α for one game."""
    by_method = methods(root, game)
    table: dict[str, dict] = {}
    for alpha in a.alphas:
        per = {m: scores(r, alpha) for m, r in by_method.items() if alpha in _alphas(r)}
        cell = {m: {k: iqm(v, a.reps) for k, v in s.items() if not k.startswith("stored")}
                | {k: float(np.mean(v)) for k, v in s.items() if k.startswith("stored")} for m, s in per.items()}
        for part in ("train", "test"):
            p = stats.improvement({m: s[part][:, None] for m, s in per.items()}, "standard", reps=a.reps)
            for m in p.index:
                cell[m][f"p_improves_on_ddqn_{part}"] = {k: float(p.loc[m, k]) for k in ("p", "p_lo", "p_hi")}
        for part in ("train", "test") if "surrogate_greedy" in per else ():
            p = stats.improvement({m: per[m][part][:, None] for m in ("surrogate", "surrogate_greedy")},
                                  "surrogate_greedy", reps=a.reps)
            cell["surrogate"][f"p_improves_on_paper_way_{part}"] = {k: float(p.loc["surrogate", k])
                                                                    for k in ("p", "p_lo", "p_hi")}
        table[f"{alpha:g}"] = cell
    return table


def _alphas(r) -> list[float]:
    return sorted(set(np.asarray(r.axes["alpha"], float).tolist()))


def main(argv=None) -> Path:
    a = parse_args(argv)
    t0 = time.perf_counter()
    root = Path(a.out) / a.name
    summary = {"settings": vars(a), "scale": "game score (MinAtar points per episode), IQM over seeds with 95% "
               "stratified bootstrap CIs", "games": {}}
    for game in a.games:
        timing = saved_timing(root, game, a.steps) if a.report_only else run_game(game, a, root)
        summary["games"][game] = {"timing": timing, "baseline": untrained(game, a), "by_alpha": game_summary(root, game, a)}
        print(f"{game}: {timing}", flush=True)
    summary["script_wall_s" if not a.report_only else "report_wall_s"] = time.perf_counter() - t0
    return publish(root, summary, markdown(summary, a), figure(summary, a))


def publish(root: Path, summary: dict, text: str, fig) -> Path:
    """Writes ``root/summary.json``, ``summary.md`` (``text``, printed too) and ``figure.png``."""
    save_json(summary, root / "summary.json")
    (root / "summary.md").write_text(text)
    fig.savefig(root / "figure.png", dpi=120)
    print(text)
    return root


def cell_text(d: dict) -> str:
    """``IQM [lo, hi]`` to two decimals."""
    return f"{d['iqm']:.2f} [{d['iqm_lo']:.2f}, {d['iqm_hi']:.2f}]"


def game_header(game: str, baseline: dict) -> list[str]:
    """A game's section title and its baselines (the untrained network, the uniform-random policy)."""
    return [f"## {game}", "", f"Untrained network at ε = 0.001: {cell_text(baseline['untrained_test'])}; "
            f"uniform-random policy: {cell_text(baseline['random_policy'])}.", ""]


def markdown(summary: dict, a) -> str:
    """The study's tables: per game and α, each method's train / test IQM, and P(> DDQN)."""
    lines = [f"# α-DDQN tradeoff on MinAtar ({summary['scale']}; {a.seeds} seeds, {a.steps:,} env steps per agent)", ""]
    for game, g in summary["games"].items():
        lines += game_header(game, g["baseline"]) + [
                  "| α | method | train (ε = α) | test (ε = 0.001) | test ε = 0 | test ε = α/2 | P(test > DDQN) "
                  "| stored ≠ executed (first / last block) |", "|---|---|---|---|---|---|---|---|"]
        for alpha, cell in g["by_alpha"].items():
            for m, c in cell.items():
                p = c.get("p_improves_on_ddqn_test")
                ptxt = f"{p['p']:.2f} [{p['p_lo']:.2f}, {p['p_hi']:.2f}]" if p else "—"
                lines.append(f"| {alpha} | {LABELS[m]} | {cell_text(c['train'])} | {cell_text(c['test'])} | "
                             f"{cell_text(c['test_beta_0'])} | {cell_text(c['test_beta_0.5'])} | {ptxt} | "
                             f"{c['stored_differs_first_block']:.3f} / {c['stored_differs_last_block']:.3f} |")
        lines.append("")
        for alpha, cell in g["by_alpha"].items():
            for part in ("train", "test"):
                p = cell.get("surrogate", {}).get(f"p_improves_on_paper_way_{part}")
                if p:
                    lines.append(f"* α = {alpha}: P(Surrogate, M_α data > Surrogate, the paper's way; {part}) = "
                                 f"{p['p']:.2f} [{p['p_lo']:.2f}, {p['p_hi']:.2f}] (paired seeds)")
        lines.append("")
    return "\n".join(lines)


def figure(summary: dict, a):
    """Per game: train and test IQM against α per method (95% CIs), the baselines as lines; and the
    test IQM against β/α (the improvement proposition) at each α > 0."""
    games = list(summary["games"])
    fig, axes = figures.subplots(3, len(games), width=4.4, height=3.0)
    colors = dict(zip(LABELS, figures.label_colors(list(crit.NAMES)) + ["black"]))
    for gi, game in enumerate(games):
        g = summary["games"][game]
        for row, part in enumerate(("train", "test")):
            ax = axes[row, gi]
            for m in LABELS:
                pts = [(float(al), c[m][part]) for al, c in g["by_alpha"].items() if m in c]
                if not pts:
                    continue
                x = np.array([p[0] for p in pts])
                y = np.array([[p[1]["iqm"], p[1]["iqm_lo"], p[1]["iqm_hi"]] for p in pts])
                paper = m == "surrogate_greedy"
                ax.errorbar(x * (1.08 if paper else 1.0), y[:, 0], yerr=[y[:, 0] - y[:, 1], y[:, 2] - y[:, 0]],
                            color=colors[m], marker="x" if paper else "o", ms=4 if paper else 3, capsize=2, lw=1,
                            ls="none" if paper else "-", label=LABELS[m])
            for key, ls in (("untrained_test", ":"), ("random_policy", "--")):
                ax.axhline(g["baseline"][key]["iqm"], color="0.6", ls=ls, lw=0.8)
            ax.set_xscale("symlog", linthresh=0.01)
            ax.set_title(f"{game}: {part} ({'ε = α' if part == 'train' else 'ε = 0.001'})", fontsize=9)
            ax.set_xlabel("α", fontsize=9)
        _draw_improvement(axes[2, gi], g, colors, game)
    axes[0, 0].set_ylabel("score, IQM (95% CI)")
    figures.legend(fig)
    fig.suptitle(f"α-DDQN on MinAtar: {a.seeds} seeds, {a.steps:,} env steps; dotted: untrained net, "
                 "dashed: random policy", fontsize=9)
    return fig


def _draw_improvement(ax, g: dict, colors: dict, game: str) -> None:
    for alpha, cell in g["by_alpha"].items():
        if float(alpha) == 0.0:
            continue
        for m in ("standard", "expected", "surrogate"):
            y = [cell[m][f"test_beta_{f:g}"]["iqm"] for f in BETA_FRACTIONS]
            ax.plot(BETA_FRACTIONS, y, color=colors[m], lw=0.8, alpha=0.35 + 0.65 * float(alpha) / 0.3, marker=".")
    ax.set_title(f"{game}: test IQM at ε = β (darker: larger α)", fontsize=9)
    ax.set_xlabel("β / α", fontsize=9)


if __name__ == "__main__":
    host.use_all_cores()  # before any JAX operation: the sweep shards over every core
    main()

"""The Atari table's analogue at CPU scale: DDQN vs Expected vs Surrogate α-DDQN on the four MinAtar games.

For each game, one ``ecjax.sweep`` call runs 3 criteria × 2 α (0.01, the paper's, and 0.1,
where the criterion should matter more) × 5 seeds = 30 agents vmapped together.  Every
``--eval-every`` env steps each agent is tested with ε = 0.001 (the paper's test) and with
ε = β for β ∈ {0, α/2} (smaller exploration than it trained with), on fresh episodes.

Settings (the paper's DDQN setup scaled to MinAtar): MinAtar's network, Adam 2.5e-4 (MinAtar's
usual rate; the paper's 1e-4 is the library default, too slow for runs this short), Huber loss,
gradient clip 10, batch 32, buffer 100,000, 5,000 steps before learning, one update every 4
steps, target period 1,000, γ 0.99, ε from 1 to α over the first 10% of training, then α;
Expected's target uses the final α throughout (as the paper's code does).

Writes ``results/minatar_ddqn/<game>/`` (table, metadata, per-game figure) and
``results/minatar_ddqn/{summary.json, figure.png}``.

    python experiments/minatar_ddqn.py                       # about an hour on 2 cores
    python experiments/minatar_ddqn.py --steps 20000 --seeds 2 --games Breakout-MinAtar --name minatar_smoke
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ecjax import criterion as crit  # noqa: E402
from ecjax.deep import ddqn  # noqa: E402
from ecjax.envs import gym  # noqa: E402
from ecjax.report import figures  # noqa: E402
from ecjax.sweeps import grid, save, sweep, zipped  # noqa: E402
from ecjax.sweeps.cli import add_output_arguments, check_output_arguments  # noqa: E402
from ecjax.sweeps.stats import ci90  # noqa: E402
from ecjax.sweeps.store import save_json  # noqa: E402

LABELS = {crit.STANDARD: "DDQN", crit.EXPECTED: "Expected α-DDQN", crit.SURROGATE: "Surrogate α-DDQN"}
NAMED = {crit.NAMES[c]: v for c, v in LABELS.items()}  # legend texts by criterion name (colours: ecjax.report)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--games", nargs="+", default=list(gym.MINATAR))
    p.add_argument("--alphas", type=float, nargs="+", default=[0.01, 0.1])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--steps", type=int, default=100_000, help="env steps per agent")
    p.add_argument("--eval-every", type=int, default=10_000)
    p.add_argument("--lr", type=float, default=2.5e-4)
    p.add_argument("--buffer-size", type=int, default=100_000)
    p.add_argument("--learning-starts", type=int, default=5_000)
    p.add_argument("--final-points", type=int, default=3, help="evaluations averaged for the final score")
    add_output_arguments(p, "minatar_ddqn")
    a = p.parse_args(argv)
    for g in a.games:
        if g not in gym.MINATAR:
            p.error(f"argument --games: {g!r} is not one of {list(gym.MINATAR)}")
    if any(not 0.0 <= x <= 1.0 for x in a.alphas):
        p.error(f"argument --alphas must lie in [0, 1]; got {a.alphas}")
    if a.seeds < 2:
        p.error(f"argument --seeds must be >= 2 (confidence intervals); got {a.seeds}")
    if a.steps < 1 or a.eval_every < 1 or a.steps % a.eval_every or a.eval_every % 4:
        p.error(f"arguments --steps and --eval-every: --eval-every must divide --steps and be a multiple of 4; "
                f"got {a.steps}, {a.eval_every}")
    if not 1 <= a.final_points <= a.steps // a.eval_every:
        p.error(f"argument --final-points must lie in [1, steps / eval_every]; got {a.final_points}")
    check_output_arguments(p, a)
    return a


def main(argv=None) -> Path:
    a = parse_args(argv)
    t0 = time.perf_counter()
    root = Path(a.out) / a.name
    steps = np.arange(a.eval_every, a.steps + 1, a.eval_every)
    summary = {"settings": vars(a), "games": {}}
    fig, axes = figures.subplots(len(a.alphas), len(a.games), width=4.2, height=3.2)
    for gi, game in enumerate(a.games):
        _, params = gym.make(game)
        cfg = ddqn.ddqn_config(
            game, alpha=a.alphas[0], lr=a.lr, num_steps=a.steps, eval_every=a.eval_every,
            learning_starts=a.learning_starts, buffer_size=a.buffer_size, eps_anneal_steps=a.steps // 10,
            eval_envs=8, eval_steps=int(params.max_steps_in_episode), betas=[0.0, a.alphas[0] / 2],
        )
        g = grid(zipped(alpha=a.alphas, betas=[[0.0, x / 2] for x in a.alphas]), criterion=[0, 1, 2])
        curve_keys = ("train_return", "test_return", "test_return_beta", "td_loss", "q_mean",
                      "episodes_terminated", "episodes_truncated", "test_episodes")
        res = sweep(ddqn.train, cfg, g, seeds=a.seeds, name=f"{a.name}/{game}",
                    step_axes={k: steps for k in curve_keys})
        print(f"{game}: {len(res)} agents × {a.steps} steps: compile {res.timing['compile_s']:.0f}s, run "
              f"{res.timing['run_s']:.0f}s ({len(res) * a.steps / res.timing['run_s']:.0f} agent-steps/s)", flush=True)
        k = a.final_points
        game_sum = {}
        draw_game(axes[:, gi], res, game, a.alphas)
        for ai, alpha in enumerate(a.alphas):
            for c in (0, 1, 2):
                r = res.select(alpha=alpha, criterion=c)
                train, test = r.metrics["train_return"], r.metrics["test_return"]
                beta = r.metrics["test_return_beta"]
                entry = {
                    "train": ci90(np.nanmean(train[:, -k:], 1)),
                    "test": ci90(np.nanmean(test[:, -k:], 1)),
                    "test_beta0": ci90(np.nanmean(beta[:, -k:, 0], 1)),
                    "test_beta_half_alpha": ci90(np.nanmean(beta[:, -k:, 1], 1)),
                    # the improvement proposition, for learned agents: does acting more greedily help?
                    "greedy_beats_train": float(np.mean(np.nanmean(beta[:, -k:, 0], 1) >= np.nanmean(train[:, -k:], 1))),
                    "episodes_terminated": int(r.metrics["episodes_terminated"].sum()),
                    "episodes_truncated": int(r.metrics["episodes_truncated"].sum()),
                }
                game_sum[f"alpha={alpha}/{crit.NAMES[c]}"] = entry
        summary["games"][game] = {"final": game_sum, "timing": res.timing}
        gfig = game_figure(res, game, a.alphas[0])
        save(res, game, config=cfg, root=root, figure=gfig, overwrite=True,
             extra={"experiment": "minatar_ddqn", "game": game, "final": game_sum})
    axes[0, 0].set_ylabel("score")
    figures.legend(fig)
    fig.suptitle("MinAtar: mean and 90% t-interval over seeds", fontsize=10)
    summary["script_wall_s"] = time.perf_counter() - t0
    save_json(summary, root / "summary.json")
    fig.savefig(root / "figure.png", dpi=120)
    print_table(summary, a.alphas)
    print(f"results written to {root}/ in {summary['script_wall_s']:.0f}s")
    return root


def draw_game(column, res, game: str, alphas) -> None:
    """One game's column of the study figure (:mod:`ecjax.report.figures`): per α, each criterion's test
    (solid) and train (dashed) score, mean and 90% t-interval over seeds."""
    for ax, alpha in zip(column, alphas):
        r = res.select(alpha=alpha)
        n = []
        for key, ls, part in (("test_return", "-", " test"), ("train_return", "--", " train")):
            n += figures.draw_curves(ax, r, key, hue="criterion", level=0.9, linestyle=ls, labels=NAMED, suffix=part)
        ax.set_title(f"{game}, α = {alpha} · n = {min(n)} seeds", fontsize=9)
        ax.set_xlabel("env steps", fontsize=9)


def game_figure(res, game: str, alpha: float):
    """A game's own figure: the test score (ε = 0.001) at ``alpha`` per criterion."""
    return figures.curves_figure(res.select(alpha=alpha), ["test_return"], hue="criterion", level=0.9, labels=NAMED,
                                 xlabel="env steps", ylabel="test score (ε = 0.001)", title=f"{game}, α = {alpha}",
                                 width=4.6, height=3.2)


def print_table(summary, alphas):
    for part in ("train", "test"):
        print(f"\n{part} score (mean ± 90% CI over seeds, last evaluations)")
        for alpha in alphas:
            for game, g in summary["games"].items():
                cells = [f"{g['final'][f'alpha={alpha}/{n}'][part][0]:7.2f} ± {g['final'][f'alpha={alpha}/{n}'][part][1]:5.2f}"
                         for n in crit.NAMES]
                print(f"  α={alpha:<5} {game:24s} " + " | ".join(cells))


if __name__ == "__main__":
    main()

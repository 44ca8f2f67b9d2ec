"""Section 6.1 at full size: Q-learning vs Expected vs Surrogate α-Q-learning on T-Cliff-Walking.

2,000 runs of each algorithm, once with α = ε = 0.3 everywhere and once with the
prior-knowledge map α(s) (0.1 on the corridor and the cell each side of it, 0.3
elsewhere): 12,000 agents in one ``ecjax.sweep`` call.  Every K steps each
agent's greedy policy π̂ and its mixture π^α(π̂, π0) are evaluated exactly.
Writes ``results/cliff_learning/`` (table, metadata, the paper's two-panel figure).

    python experiments/cliff_learning.py                 # the full study (about 10 minutes on 2 cores)
    python experiments/cliff_learning.py --seeds 50 --steps 100000
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np  # noqa: E402
from scipy import stats  # noqa: E402

from ecjax import criterion as crit  # noqa: E402
from ecjax.dp import alpha as al  # noqa: E402
from ecjax.dp import operators as bm  # noqa: E402
from ecjax.envs.cliff import t_cliff_walking  # noqa: E402
from ecjax.report import figures  # noqa: E402
from ecjax.sweeps import axis, grid, save, sweep  # noqa: E402
from ecjax.sweeps.cli import add_output_arguments, check_output_arguments  # noqa: E402
from ecjax.tabular.qlearning import qlearning_config, train  # noqa: E402

LABELS = {crit.STANDARD: "Q-learning", crit.EXPECTED: "Expected (E)", crit.SURROGATE: "Surrogate (S)"}
KEEP = ("v_greedy", "v_mix", "v_beta", "q_err", "q_alpha_err", "train_return", "episodes")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=2000, help="runs per algorithm and α setting")
    p.add_argument("--steps", type=int, default=300_000, help="training steps per run")
    p.add_argument("--eval-every", type=int, default=5_000, help="K: steps between exact evaluations")
    p.add_argument("--lr", type=float, default=0.1, help="constant step size (> 0)")
    p.add_argument("--q-init", type=float, default=1.0, help="initial q (1 = the largest value: optimistic)")
    p.add_argument("--batch-size", type=int, default=250,
                   help="agents run at a time inside the one compiled call (speed only; results do not change)")
    add_output_arguments(p, "cliff_learning")
    a = p.parse_args(argv)
    if a.seeds < 2:
        p.error(f"argument --seeds must be >= 2 (confidence bands); got {a.seeds}")
    if a.steps < 1 or a.eval_every < 1 or a.eval_every > a.steps or a.steps % a.eval_every:
        p.error(f"arguments --steps and --eval-every must be >= 1 with --eval-every dividing --steps; got {a.steps}, {a.eval_every}")
    if not a.lr > 0:
        p.error(f"argument --lr must be > 0; got {a.lr}")
    if a.batch_size < 2:
        p.error(f"argument --batch-size must be >= 2; got {a.batch_size}")
    check_output_arguments(p, a)
    return a


def band(x, level=0.9):
    m = x.mean(0)
    h = stats.t.ppf(0.5 + level / 2, x.shape[0] - 1) * x.std(0, ddof=1) / np.sqrt(x.shape[0])
    return m, h


def learning_figure(res, ref: dict, v_star: float):
    """The paper's two panels (one per α setting) through :mod:`ecjax.report.figures`: each criterion's
    mixture (solid) and greedy (dashed) value, mean and 90% t-interval over seeds, and the exact references."""
    fig = figures.curves_figure(
        res, ["v_mix", "v_greedy"], panels="alpha", hue="criterion", level=0.9, overlay=True,
        labels={crit.NAMES[c]: v for c, v in LABELS.items()}, metric_labels={"v_mix": "mixture", "v_greedy": "greedy"},
        xlabel="training steps", ylabel="exact value at the start state", title="T-Cliff-Walking", width=5.6, height=4.2)
    for ax, lab in zip(fig.ecjax["axes"], [a for a in res.grid.axes if a.name == "alpha"][0].labels):
        ax.axhline(v_star, color="k", lw=0.8, ls=":", label=r"$v^*(s_0)$")
        ax.axhline(ref[lab]["v_alpha"], color="k", lw=0.8, label=r"$v^*_\alpha(s_0)$ (mixture optimum)")
        ax.axhline(ref[lab]["v_greedy"], color="k", lw=0.8, ls="--", label=r"$v^{\pi^*_\alpha}(s_0)$ (its greedy)")
    figures.legend(fig)
    return fig


def main(argv=None) -> Path:
    args = parse_args(argv)
    t0 = time.perf_counter()
    mdp, layout = t_cliff_walking(gamma=0.99, dtype=np.float32)
    S = mdp.num_states
    maps = {"alpha=0.3": np.full(S, 0.3), "prior alpha(s)": layout.prior_alpha()}
    cfg = qlearning_config(mdp, alpha=0.3, lr=args.lr, q_init=args.q_init, num_steps=args.steps,
                           eval_every=args.eval_every, betas=jnp.asarray([0.0, 0.1, 0.2], jnp.float32), max_episodes=1)
    g = grid(axis("alpha", np.stack(list(maps.values())), labels=list(maps)), criterion=[0, 1, 2])
    steps = np.arange(0, args.steps + 1, args.eval_every)
    run = lambda c, key: {k: v for k, v in train(c, key).items() if k in KEEP}
    res = sweep(run, cfg, g, seeds=args.seeds, step_axes={k: steps for k in KEEP if k != "episodes"},
                name=args.name, batch_size=args.batch_size)
    agent_steps = len(res) * args.steps

    # Exact reference values (float64 would change them by < 1e-5).
    pi0 = cfg.pi0
    v_star = float(bm.solve(mdp).v[layout.start])
    ref = {}
    for lab, m in maps.items():
        sol = al.alpha_optimal(mdp, jnp.asarray(m, jnp.float32), pi0)
        ref[lab] = {"v_alpha": float(sol.v[layout.start]), "v_greedy": float(bm.policy_evaluation(mdp, sol.pi)[layout.start])}

    final = {}
    for lab in maps:
        for c in (0, 1, 2):
            r = res.select(alpha=lab, criterion=c)
            for key in ("v_mix", "v_greedy"):
                m, h = band(r.metrics[key])
                final[f"{lab}/{crit.NAMES[c]}/{key}"] = {"mean": float(m[-1]), "ci90": float(h[-1])}
    fig = learning_figure(res, ref, v_star)

    out = save(res, args.name, config=cfg, root=args.out, figure=fig, overwrite=True, extra={
        "experiment": "cliff_learning", "reference": {"v_star": v_star, **ref}, "final": final,
        "agent_steps": agent_steps, "agent_steps_per_s": agent_steps / res.timing["run_s"],
        "script_wall_s": time.perf_counter() - t0,
    })
    print(f"{len(res)} agents × {args.steps} steps in one sweep call: compile {res.timing['compile_s']:.1f}s, "
          f"run {res.timing['run_s']:.1f}s ({agent_steps / res.timing['run_s']:.3g} agent-steps/s, evaluations included)")
    for k, v in final.items():
        print(f"  final {k:40s} {v['mean']:+.4f} ± {v['ci90']:.4f}")
    print("exact:", {"v*": round(v_star, 4), **{k: {a: round(b, 4) for a, b in v.items()} for k, v in ref.items()}})
    print(f"results written to {out}/")
    return out


if __name__ == "__main__":
    main()

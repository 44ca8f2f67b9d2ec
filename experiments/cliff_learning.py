"""Section 6.1 at full size: Q-learning vs Expected vs Surrogate α-Q-learning on T-Cliff-Walking.

2,000 runs of each algorithm, once with α = ε = 0.3 everywhere and once with the
prior-knowledge map α(s) (0.1 on the passage and the state each side of it, 0.3
elsewhere): 12,000 agents in one ``ecjax.sweep`` call.  Every K steps each
agent's greedy policy π̂ and its mixture π^α(π̂, π0) are evaluated exactly, in
float64 (the learners run in float32).  Step 0 is the untrained agent.
Writes ``results/cliff_learning/`` (table, metadata, the paper's two-panel figure).

    python experiments/cliff_learning.py                 # the full study (minutes on 2 cores)
    python experiments/cliff_learning.py --seeds 50 --steps 100000
    python experiments/cliff_learning.py --layout corridor --q-init 1 --name cliff_learning_corridor
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # the exact evaluations run in float64

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from scipy import stats  # noqa: E402

from ecjax import host  # noqa: E402
from ecjax import criterion as crit  # noqa: E402
from ecjax.dp import alpha as al  # noqa: E402
from ecjax.dp import operators as bm  # noqa: E402
from ecjax.envs.cliff import DEFAULT_LAYOUT, LAYOUTS, t_cliff_walking  # noqa: E402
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
    p.add_argument("--q-init", type=float, default=0.0, help="initial q (0; 1 is the largest value: optimistic)")
    p.add_argument("--layout", default=DEFAULT_LAYOUT, help=f"a named layout, one of {sorted(LAYOUTS)}")
    p.add_argument("--batch-size", type=int, default=250,
                   help="agents run at a time inside the one compiled call (speed only; results do not change)")
    p.add_argument("--resume", default=None, help="folder for finished chunks: a killed run picks up from them")
    add_output_arguments(p, "cliff_learning")
    a = p.parse_args(argv)
    if a.seeds < 2:
        p.error(f"argument --seeds must be >= 2 (confidence bands); got {a.seeds}")
    if a.steps < 1 or a.eval_every < 1 or a.eval_every > a.steps or a.steps % a.eval_every:
        p.error(f"arguments --steps and --eval-every must be >= 1 with --eval-every dividing --steps; got {a.steps}, {a.eval_every}")
    if not 0 < a.lr < float("inf"):
        p.error(f"argument --lr must be finite and > 0; got {a.lr}")
    if not abs(a.q_init) < float("inf"):
        p.error(f"argument --q-init must be finite; got {a.q_init}")
    if a.layout not in LAYOUTS:
        p.error(f"argument --layout must be one of {sorted(LAYOUTS)}; got {a.layout!r}")
    if a.batch_size < 2:
        p.error(f"argument --batch-size must be >= 2; got {a.batch_size}")
    check_output_arguments(p, a)
    return a


def band(x, level=0.9):
    m = x.mean(0)
    h = stats.t.ppf(0.5 + level / 2, x.shape[0] - 1) * x.std(0, ddof=1) / np.sqrt(x.shape[0])
    return m, h


def learning_figure(res, ref: dict, v_star: float, untrained: dict, layout: str):
    """The paper's two panels (one per α setting) through :mod:`ecjax.report.figures`: each criterion's
    mixture (solid) and greedy (dashed) value, mean and 90% t-interval over seeds, the exact references
    and the untrained agent (step 0)."""
    fig = figures.curves_figure(
        res, ["v_mix", "v_greedy"], panels="alpha", hue="criterion", level=0.9, overlay=True,
        labels={crit.NAMES[c]: v for c, v in LABELS.items()}, metric_labels={"v_mix": "mixture", "v_greedy": "greedy"},
        xlabel="training steps", ylabel="exact value at the start state",
        title=f"T-Cliff-Walking ({layout})", width=5.6, height=4.2)
    for ax, lab in zip(fig.ecjax["axes"], [a for a in res.grid.axes if a.name == "alpha"][0].labels):
        ax.axhline(v_star, color="k", lw=0.8, ls=":", label=r"$v^*(s_0)$")
        ax.axhline(ref[lab]["v_alpha"], color="k", lw=0.8, label=r"$v^*_\alpha(s_0)$ (mixture optimum)")
        ax.axhline(ref[lab]["v_greedy"], color="k", lw=0.8, ls="--", label=r"$v^{\pi^*_\alpha}(s_0)$ (its greedy)")
        ax.axhline(untrained[lab]["v_mix"], color="0.6", lw=1.2, label="untrained: mixture")
        ax.axhline(untrained[lab]["v_greedy"], color="0.6", lw=1.2, ls="--", label="untrained: greedy")
    figures.legend(fig)
    return fig


def references(mdp, layout, pi0, maps: dict) -> tuple[float, dict]:
    """v*(s0), and per α setting v*_α(s0) and the value of its greedy policy π*_α (in the MDP's float64)."""
    ref = {}
    for lab, m in maps.items():
        sol = al.alpha_optimal(mdp, jnp.asarray(m, jnp.float64), pi0)
        ref[lab] = {"v_alpha": float(sol.v[layout.start]), "v_greedy": float(bm.policy_evaluation(mdp, sol.pi)[layout.start])}
    return float(bm.solve(mdp).v[layout.start]), ref


def finals(res, maps) -> tuple[dict, dict]:
    """The last and the first (untrained) point of every curve: mean and 90% t half-width over seeds."""
    final, untrained = {}, {}
    for lab in maps:
        untrained[lab] = {}
        for c in (0, 1, 2):
            r = res.select(alpha=lab, criterion=c)
            for key in ("v_mix", "v_greedy"):
                m, h = band(r.metrics[key])
                final[f"{lab}/{crit.NAMES[c]}/{key}"] = {"mean": float(m[-1]), "ci90": float(h[-1])}
                # Every agent starts from the same q, so one value (to the float64 rounding of its batch).
                untrained[lab][key] = float(m[0])
                spread = float(np.ptp(r.metrics[key][:, 0]))
                untrained[lab][f"{key}_spread"] = max(spread, untrained[lab].get(f"{key}_spread", 0.0))
                if spread > 1e-12:
                    raise AssertionError(f"untrained agents differ at step 0 ({lab}, {key}): spread {spread:.3g}")
    return final, untrained


def main(argv=None) -> Path:
    args = parse_args(argv)
    t0 = time.perf_counter()
    mdp, layout = t_cliff_walking(gamma=0.99, layout=args.layout, dtype=np.float64)
    S = mdp.num_states
    maps = {"alpha=0.3": np.full(S, 0.3), "prior alpha(s)": layout.prior_alpha()}
    cfg = qlearning_config(mdp, alpha=0.3, lr=args.lr, q_init=args.q_init, num_steps=args.steps,
                           eval_every=args.eval_every, betas=jnp.asarray([0.0, 0.1, 0.2]), max_episodes=1,
                           learner_dtype="float32")
    g = grid(axis("alpha", np.stack(list(maps.values())), labels=list(maps)), criterion=[0, 1, 2])
    steps = np.arange(0, args.steps + 1, args.eval_every)
    run = lambda c, key: {k: v for k, v in train(c, key).items() if k in KEEP}
    res = sweep(run, cfg, g, seeds=args.seeds, step_axes={k: steps for k in KEEP if k != "episodes"},
                name=args.name, batch_size=args.batch_size, resume=args.resume)
    agent_steps = len(res) * args.steps
    v_star, ref = references(mdp, layout, cfg.pi0, maps)
    final, untrained = finals(res, maps)
    fig = learning_figure(res, ref, v_star, untrained, args.layout)
    out = save(res, args.name, config=cfg, root=args.out, figure=fig, overwrite=True, extra={
        "experiment": "cliff_learning", "layout": {"name": args.layout, "barrier": layout.barrier,
                                                   "passage": layout.passage, "picture": layout.picture().split("\n")},
        "q_init": args.q_init, "exact_dtype": "float64", "learner_dtype": cfg.learner_dtype,
        "reference": {"v_star": v_star, **ref}, "untrained": untrained, "final": final,
        "agent_steps": agent_steps, "agent_steps_per_s": agent_steps / res.timing["run_s"],
        "script_wall_s": time.perf_counter() - t0,
    })
    print(f"{len(res)} agents × {args.steps} steps in one sweep call on layout {args.layout!r}, q_init {args.q_init}: "
          f"compile {res.timing['compile_s']:.1f}s, run {res.timing['run_s']:.1f}s "
          f"({agent_steps / res.timing['run_s']:.3g} agent-steps/s, evaluations included)")
    for k, v in final.items():
        print(f"  final {k:40s} {v['mean']:+.4f} ± {v['ci90']:.4f}")
    print("untrained:", untrained)
    print("exact:", {"v*": round(v_star, 4), **{k: {a: round(b, 4) for a, b in v.items()} for k, v in ref.items()}})
    print(f"results written to {out}/")
    return out


if __name__ == "__main__":
    host.use_all_cores()  # before any JAX operation: the sweep shards over every core
    main()

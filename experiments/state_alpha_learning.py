"""Issue 19, part 2: α(s) learned from the agent's own L̂(s), against α = 0.3, the paper's prior and the oracle map.

On T-Cliff-Walking (the default layout), Expected and Surrogate α-Q-learning explore with one of four maps:

* ``alpha=0.3``: the constant map;
* ``prior``: the paper's hand map (0.1 on the passage and the cells beside it, 0.3 elsewhere);
* ``oracle``: :func:`ecjax.dp.state_alpha.oracle_map` at budget 0.3 and δ = 0, from the exact L(s);
* ``levelled``: ``alpha_rule="levelled"``, learned from L̂_t(s) = max_a q_t(s, a) − Σ_a π0(a|s) q_t(s, a) by
  the oracle's own rule at the same budget (``QLearningConfig``'s ``alpha_*`` fields), starting from 0.3.

All maps × both criteria × both initial q (0, and 1, the largest value: optimistic) × ``--seeds`` runs in
one ``sweep`` call; every K steps each agent's π^α(π̂, π0), α its map at that point, is evaluated exactly
in float64 (the learners run in float32).  The budget each method spends is measured, not assumed
(``explore_rate``: the mean of α(s_t) over the steps of a block).  Statistics: IQM of the final exact
value with 95% stratified bootstrap CIs and P(levelled > other) (rliable, :mod:`ecjax.report.stats`).
Writes ``results/state_alpha_learning/`` (table, metadata, summary.json, summary.md, figure.png).

    python experiments/state_alpha_learning.py                       # 2,000 runs per method (about an hour on 2 cores)
    python experiments/state_alpha_learning.py --seeds 50 --steps 20000 --name state_alpha_learning_small
    python experiments/state_alpha_learning.py --report-only         # rebuild the summary from the saved sweep
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # the exact evaluations and the oracle run in float64

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ecjax import host  # noqa: E402
from ecjax import criterion as crit  # noqa: E402
from ecjax.dp import alpha as al  # noqa: E402
from ecjax.dp import state_alpha as sa  # noqa: E402
from ecjax.envs.cliff import t_cliff_walking  # noqa: E402
from ecjax.report import figures, stats  # noqa: E402
from ecjax.sweeps import axis, grid, load, save, sweep, zipped  # noqa: E402
from ecjax.sweeps.store import save_bytes, save_json, write_manifest  # noqa: E402
from ecjax.sweeps.cli import add_output_arguments, check_output_arguments  # noqa: E402
from ecjax.tabular.qlearning import qlearning_config, train  # noqa: E402

KEEP = ("v_mix", "v_greedy", "explore_rate", "alpha_final")
METHODS = ("alpha=0.3", "prior", "oracle", "levelled")
CRITERIA = {crit.EXPECTED: "Expected", crit.SURROGATE: "Surrogate"}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=2000, help="runs per method, criterion and initial q")
    p.add_argument("--steps", type=int, default=100_000, help="training steps per run")
    p.add_argument("--eval-every", type=int, default=2_500,
                   help="K: steps between exact evaluations, and between the levelled rule's map updates")
    p.add_argument("--budget", type=float, default=0.3, help="the exploration budget of the oracle and levelled maps")
    p.add_argument("--floor", type=float, default=0.01, help="the levelled rule's floor (alpha_floor)")
    p.add_argument("--smoothing", type=float, default=0.5, help="the levelled rule's ρ (alpha_smoothing)")
    p.add_argument("--lr", type=float, default=0.1, help="constant step size (> 0)")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap resamples")
    p.add_argument("--batch-size", type=int, default=500, help="agents run at a time (speed only)")
    p.add_argument("--resume", default=None, help="folder for finished chunks: a killed run picks up from them")
    p.add_argument("--report-only", action="store_true", help="rebuild the summary and figure from the saved sweep")
    add_output_arguments(p, "state_alpha_learning")
    a = p.parse_args(argv)
    if a.seeds < 2:
        p.error(f"argument --seeds must be >= 2; got {a.seeds}")
    if a.steps < 1 or a.eval_every < 1 or a.steps % a.eval_every:
        p.error(f"arguments --steps and --eval-every must be >= 1 with --eval-every dividing --steps; got {a.steps}, {a.eval_every}")
    if not 0.0 <= a.floor <= a.budget <= 1.0:
        p.error(f"arguments --floor <= --budget must lie in [0, 1]; got {a.floor}, {a.budget}")
    if not 0.0 < a.smoothing <= 1.0:
        p.error(f"argument --smoothing must lie in (0, 1]; got {a.smoothing}")
    if not 0 < a.lr < float("inf"):
        p.error(f"argument --lr must be finite and > 0; got {a.lr}")
    if a.reps < 100:
        p.error(f"argument --reps must be >= 100; got {a.reps}")
    if a.batch_size < 2:
        p.error(f"argument --batch-size must be >= 2; got {a.batch_size}")
    check_output_arguments(p, a)
    return a


def maps_of(mdp, layout, pi0, budget: float) -> dict[str, np.ndarray]:
    """The fixed maps, and the levelled rule's starting map (the constant budget)."""
    S = mdp.num_states
    oracle = sa.oracle_map(mdp, pi0, budget, 0.0)
    return {"alpha=0.3": np.full(S, 0.3), "prior": np.asarray(layout.prior_alpha()),
            "oracle": np.asarray(oracle.alpha), "levelled": np.full(S, budget)}


def references(mdp, layout, pi0, maps) -> dict:
    """Per fixed map: v^{π^α(π*_α, π0)}(start) (the best its learner can reach) and its exact budget."""
    out = {}
    for m in ("alpha=0.3", "prior", "oracle"):
        a = jnp.asarray(maps[m])
        sol = al.alpha_optimal(mdp, a, pi0)
        out[m] = {"v_alpha_start": float(sol.v[layout.start]),
                  "budget_own_occupancy": float(jnp.sum(sa.agent_occupancy(mdp, pi0, a) * a))}
    return out


def run_sweep(a, mdp, layout):
    pi0 = jnp.full((mdp.num_states, mdp.num_actions), 1.0 / mdp.num_actions)
    maps = maps_of(mdp, layout, pi0, a.budget)
    cfg = qlearning_config(mdp, alpha=0.3, lr=a.lr, num_steps=a.steps, eval_every=a.eval_every, max_episodes=1,
                           learner_dtype="float32", alpha_budget=a.budget, alpha_floor=a.floor,
                           alpha_smoothing=a.smoothing)
    method = zipped(axis("alpha", np.stack([maps[m] for m in METHODS]), labels=list(METHODS)),
                    alpha_rule=["fixed", "fixed", "fixed", "levelled"])
    g = grid(method, criterion=list(CRITERIA), q_init=[0.0, 1.0])
    steps = np.arange(0, a.steps + 1, a.eval_every)
    run = lambda c, key: {k: v for k, v in train(c, key).items() if k in KEEP}
    t0 = time.perf_counter()
    res = sweep(run, cfg, g, seeds=a.seeds, step_axes={k: steps for k in KEEP if k != "alpha_final"},
                name=a.name, batch_size=a.batch_size, resume=a.resume)
    wall = time.perf_counter() - t0
    extra = {"references": references(mdp, layout, pi0, maps), "maps": {m: maps[m].tolist() for m in METHODS},
             "agent_steps_per_s": len(res) * a.steps / wall, "sweep_agents": len(res), "sweep_wall_s": wall,
             "settings": {"budget": a.budget, "floor": a.floor, "smoothing": a.smoothing, "alpha_max": 1.0,
                          "prior_visits": 0.0, "lr": a.lr, "steps": a.steps, "eval_every": a.eval_every,
                          "learner_dtype": "float32", "gamma": float(mdp.gamma), "layout": layout.name}}
    return res, cfg, extra


def summarise(res, extra, reps: int) -> dict:
    """IQM of the final exact v_mix with 95% CIs, P(levelled > each), the spend, per (criterion, q_init)."""
    out = {}
    for c, cname in CRITERIA.items():
        for q0 in (0.0, 1.0):
            scores, rows = {}, {}
            for m in METHODS:
                r = res.select(alpha=m, criterion=c, q_init=q0)
                scores[m] = np.asarray(r.metrics["v_mix"][:, -1], float)[:, None]
                rows[m] = {"untrained": float(np.mean(r.metrics["v_mix"][:, 0])),
                           "explore_rate": float(np.mean(r.metrics["explore_rate"][:, -1])),
                           "explore_rate_all": float(np.mean(r.metrics["explore_rate"][:, 1:])),
                           "greedy_finds_goal": float(np.mean(r.metrics["v_greedy"][:, -1] > 0.5)),
                           "alpha_min": float(np.min(r.metrics["alpha_final"]))}
            agg = stats.aggregate(scores, reps=reps)
            imp = stats.improvement({"levelled": scores["levelled"], **{m: scores[m] for m in METHODS[:3]}},
                                    "levelled", reps=reps)
            for m in METHODS:
                rows[m].update({k: float(agg.loc[m, k]) for k in ("iqm", "iqm_lo", "iqm_hi", "mean", "mean_lo", "mean_hi")})
                if m != "levelled":  # P(levelled > m) = 1 - P(m > levelled)
                    rows[m].update({"p_levelled_better": 1.0 - float(imp.loc[m, "p"]),
                                    "p_lo": 1.0 - float(imp.loc[m, "p_hi"]), "p_hi": 1.0 - float(imp.loc[m, "p_lo"])})
            out[f"{cname}, q_init={q0:g}"] = rows
    return out


def markdown(summary: dict, extra: dict, seeds: int) -> str:
    s = extra["settings"]
    lines = ["# α(s) learned from L̂(s) on T-Cliff-Walking (issue 19, part 2)", "",
             f"Scale: exact discounted values at the start state (goal +1, cliff −1, γ = {s['gamma']}), "
             f"v*(start) = 0.8867. {seeds} runs per cell, {s['steps']:,} steps, K = {s['eval_every']:,}, "
             f"float32 learners, exact float64 evaluation of π^α(π̂, π0) with the agent's map at that point.",
             f"Levelled rule (ecjax's, beyond the paper): budget {s['budget']}, floor {s['floor']}, α_max 1, "
             f"ρ = {s['smoothing']}, no prior visits; map updated every K steps. IQM and 95% stratified "
             "bootstrap CIs (rliable); P(levelled > m) with 95% CIs.", "",
             "| setting | map | untrained | final IQM [95% CI] | P(levelled better) | spend (last block) | greedy finds goal | v^{π^α(π*_α,π0)} |",
             "|---|---|---|---|---|---|---|---|"]
    for setting, rows in summary.items():
        for m, r in rows.items():
            ref = extra["references"].get(m, {}).get("v_alpha_start")
            p = f"{r['p_levelled_better']:.3f} [{r['p_lo']:.3f}, {r['p_hi']:.3f}]" if "p_levelled_better" in r else "—"
            lines.append(f"| {setting} | {m} | {r['untrained']:.3f} | {r['iqm']:.3f} [{r['iqm_lo']:.3f}, {r['iqm_hi']:.3f}] | "
                         f"{p} | {r['explore_rate']:.3f} | {r['greedy_finds_goal']:.2f} | "
                         f"{'—' if ref is None else f'{ref:.3f}'} |")
    lines += ["", "Exact budgets of the fixed maps under their own agent's discounted occupancy: " +
              ", ".join(f"{m} {v['budget_own_occupancy']:.3f}" for m, v in extra["references"].items()) + "."]
    return "\n".join(lines) + "\n"


def figure(res, seeds: int):
    fig = figures.curves_figure(res, ["v_mix"], panels=["criterion", "q_init"], hue="alpha", level=0.95,
                                xlabel="training steps", ylabel="exact v of π^α(π̂, π0) at the start",
                                title=f"T-Cliff-Walking: α(s) learned from L̂ against fixed maps ({seeds} runs per line)",
                                width=4.4, height=3.2)
    figures.legend(fig)
    return fig


def main(argv=None) -> Path:
    a = parse_args(argv)
    mdp, layout = t_cliff_walking(gamma=0.99, dtype=np.float64)
    out = Path(a.out) / a.name
    if a.report_only:
        res = load(out)
        extra = {k: res.metadata[k] for k in ("references", "settings", "maps")}
    else:
        res, cfg, extra = run_sweep(a, mdp, layout)
    seeds = len(res.select(alpha="oracle", criterion=crit.EXPECTED, q_init=0.0))
    summary = summarise(res, extra, a.reps)
    fig = figure(res, seeds)
    if a.report_only:
        fig.savefig(out / "figure.png", dpi=120)
    else:  # the table, metadata and figure land together, or not at all
        save(res, a.name, config=cfg, root=a.out, figure=fig, overwrite=True, extra={**extra, "summary": summary})
    save_json(summary, out / "summary.json")
    text = markdown(summary, extra, seeds)
    save_bytes(text.encode(), out / "summary.md")
    write_manifest(out)  # the summaries (and a rebuilt figure) are listed and verified with the rest
    print(text)
    return out


if __name__ == "__main__":
    host.use_all_cores()  # before any JAX operation: the sweep shards over every core
    main()

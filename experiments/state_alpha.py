"""α(s) chosen from the exact L(s) (issue 19, part 1): the oracle map against every constant α and the
paper's hand prior at the same exploration budget, exactly, on T-Cliff-Walking and random MDPs.

The budget is the mean of α(s) over the states the agent itself visits (the normalised discounted
occupancy of π^α(π*_α, π0) from the start, :func:`ecjax.dp.state_alpha.agent_occupancy`).  For each
budget the maps of the levelled family α(s) = clip(c / L(s), m, 1) spending it (one per floor m; the
last one is the constant map α = budget) are measured exactly with :func:`ecjax.dp.tradeoff.
measure_tradeoff` at each δ: the bias ‖v* - v*_α‖, the worst sensitivity an adversarial search finds,
the total error, and the value of π^α(π*_α, π0) at the start.  Three maps are reported per (budget, δ):
``constant`` (α = budget), ``oracle_bound`` (the family's bound minimiser, :func:`oracle_map`: a rule
that needs L, the budget and δ) and ``oracle_error`` (the family's exact-total-error minimiser, which
needs the exact errors: an upper limit of what any rule in the family can do); on T-Cliff also the
paper's ``prior`` (0.1 on the passage and its neighbours, 0.3 elsewhere), at its own budget.

    python experiments/state_alpha.py                 # a few minutes on 2 cores
    python experiments/state_alpha.py --random 4 --floors 5 --name state_alpha_smoke

Writes ``results/<name>/{summary.json, summary.md, figure.png}``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)  # every exact number in float64

from ecjax import host  # noqa: E402
from ecjax.dp import state_alpha as sa  # noqa: E402
from ecjax.dp import tradeoff as tr  # noqa: E402
from ecjax.dp.mdp import random_mdp  # noqa: E402
from ecjax.envs.cliff import t_cliff_walking  # noqa: E402
from ecjax.report import figures  # noqa: E402
from ecjax.sweeps.cli import add_output_arguments, check_output_arguments  # noqa: E402
from ecjax.sweeps.store import provenance, save_json  # noqa: E402

KEYS = ("bias", "sens_worst", "total_worst", "v_alpha_start", "v_star_start", "tradeoff_bound", "loss_start_worst")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--budgets", type=float, nargs="+", default=[0.1, 0.2, 0.3])
    p.add_argument("--deltas", type=float, nargs="+", default=[0.0, 0.01, 0.05])
    p.add_argument("--floors", type=int, default=17, help="maps in the levelled family per budget")
    p.add_argument("--random", type=int, default=16, help="random MDPs (16 states, 4 actions, γ = 0.9)")
    add_output_arguments(p, "state_alpha")
    a = p.parse_args(argv)
    if any(not 0.0 < b < 1.0 for b in a.budgets) or not all(0 <= d < float("inf") for d in a.deltas):
        p.error(f"arguments --budgets must lie in (0, 1) and --deltas be finite and >= 0; got {a.budgets}, {a.deltas}")
    if a.floors < 2 or a.random < 0:
        p.error(f"arguments --floors must be >= 2 and --random >= 0; got {a.floors}, {a.random}")
    check_output_arguments(p, a)
    return a


def measure(mdp, pi0, maps: jax.Array, delta: float) -> dict[str, np.ndarray]:
    """``{quantity: [M]}``: :func:`measure_tradeoff` of each map ``[M, S]`` at δ (one key for all)."""
    f = jax.vmap(lambda a: tr.measure_tradeoff(tr.TradeoffConfig(mdp=mdp, pi0=pi0, alpha=a, delta=jnp.asarray(delta),
                                                                 num_random=16, num_beta=2), jax.random.key(0)))
    out = jax.jit(f)(maps)
    return {k: np.asarray(out[k]) for k in KEYS}


def compare(mdp, pi0, budgets, deltas, floors: int, prior=None) -> list[dict]:
    """Rows (budget, δ, method, floor, spent, quantities) for one MDP."""
    family = jax.jit(lambda b: sa.own_level_family(mdp, pi0, b, floors=floors))
    spend = jax.jit(jax.vmap(lambda a: jnp.sum(sa.agent_occupancy(mdp, pi0, a) * a)))
    live = ~np.asarray(mdp.terminal)
    todo = [(b, family(b)) for b in budgets]
    if prior is not None:
        b_prior = float(spend(prior[None])[0])
        todo.append((b_prior, jnp.concatenate([family(b_prior), prior[None]])))
    rows = []
    for budget, maps in todo:
        spent = np.asarray(spend(maps))
        for delta in deltas:
            m = measure(mdp, pi0, maps, delta)
            F = floors
            picks = {"constant": F - 1, "oracle_bound": int(np.argmin(m["tradeoff_bound"][:F])),
                     "oracle_error": int(np.argmin(m["total_worst"][:F]))}
            if maps.shape[0] > F:
                picks["prior"] = F
            for method, i in picks.items():
                rows.append({"budget": budget, "delta": delta, "method": method, "spent": float(spent[i]),
                             "floor": float(np.asarray(maps[i])[live].min()), "family_index": i,
                             **{k: float(v[i]) for k, v in m.items()}})
    return rows


def main(argv=None) -> Path:
    a = parse_args(argv)
    t0 = time.perf_counter()
    mdp, layout = t_cliff_walking(dtype=np.float64)
    S, A = mdp.num_states, mdp.num_actions
    pi0 = jnp.full((S, A), 1.0 / A)
    cliff = compare(mdp, pi0, a.budgets, a.deltas, a.floors, prior=jnp.asarray(layout.prior_alpha()))
    oracle_maps = {f"{b:g}": layout.grid(np.asarray(sa.oracle_map(mdp, pi0, b, a.deltas[0], floors=a.floors).alpha))
                   .tolist() for b in a.budgets}
    rand = []
    for i in range(a.random):
        m = random_mdp(jax.random.key(100 + i), 16, 4, gamma=0.9, dtype=jnp.float64)
        m = m.replace(p0=jnp.zeros(16).at[0].set(1.0))
        rand += [{**r, "mdp": i} for r in compare(m, jnp.full((16, 4), 0.25), a.budgets, a.deltas, a.floors)]
    root = Path(a.out) / a.name
    summary = {"settings": vars(a), "cliff": cliff, "cliff_oracle_maps": oracle_maps, "random": rand,
               "random_summary": random_summary(rand), "metadata": provenance(),
               "wall_s": time.perf_counter() - t0,
               "scale": "values are discounted returns of the MDP (T-Cliff: goal +1, cliff -1, γ = 0.99)"}
    publish(root, summary, figure(cliff, oracle_maps, layout))
    print((root / "summary.md").read_text())
    return root


def publish(root: Path, summary: dict, fig) -> None:
    """Writes the folder beside itself, then renames it into place: never a half-written folder."""
    tmp = root.with_name(f".{root.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_json(summary, tmp / "summary.json")
    (tmp / "summary.md").write_text(markdown(summary))
    fig.savefig(tmp / "figure.png", dpi=120)
    if root.exists():
        shutil.rmtree(root)
    os.replace(tmp, root)


def random_summary(rows: list[dict]) -> dict:
    """Per (budget, δ): over the random MDPs, how often each oracle beats the constant map (start value
    higher, total error lower) and the median differences."""
    out = {}
    for key in sorted({(r["budget"], r["delta"]) for r in rows}):
        by = {m: [r for r in rows if (r["budget"], r["delta"]) == key and r["method"] == m]
              for m in ("constant", "oracle_bound", "oracle_error")}
        c = by["constant"]
        cell = {}
        for m in ("oracle_bound", "oracle_error"):
            dv = np.array([x["v_alpha_start"] - y["v_alpha_start"] for x, y in zip(by[m], c)])
            de = np.array([x["total_worst"] - y["total_worst"] for x, y in zip(by[m], c)])
            cell[m] = {"start_value_higher": float(np.mean(dv > 1e-9)), "median_start_value_gain": float(np.median(dv)),
                       "total_error_lower": float(np.mean(de < -1e-9)), "median_total_error_change": float(np.median(de))}
        out[f"budget={key[0]:g}, delta={key[1]:g}"] = cell
    return out


def markdown(s: dict) -> str:
    lines = ["# α(s) from L(s) at a fixed budget, exact (float64)", "", f"Scale: {s['scale']}.", "",
             "## T-Cliff-Walking", "", "| budget | δ | map | floor | spent | bias | worst sensitivity | total error "
             "| v^{π^α(π*_α, π0)}(start) | bound |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in s["cliff"]:
        lines.append(f"| {r['budget']:.3g} | {r['delta']:g} | {r['method']} | {r['floor']:.3f} | {r['spent']:.3f} | "
                     f"{r['bias']:.4f} | {r['sens_worst']:.4f} | {r['total_worst']:.4f} | {r['v_alpha_start']:.4f} | "
                     f"{r['tradeoff_bound']:.3f} |")
    lines += ["", f"v*(start) = {s['cliff'][0]['v_star_start']:.4f}.", "", f"## {s['settings']['random']} random MDPs "
              "(16 states, 4 actions, γ = 0.9): against the constant map", "",
              "| setting | map | start value higher | median gain | total error lower | median change |",
              "|---|---|---|---|---|---|"]
    for k, cell in s["random_summary"].items():
        for m, c in cell.items():
            lines.append(f"| {k} | {m} | {c['start_value_higher']:.2f} | {c['median_start_value_gain']:+.4f} | "
                         f"{c['total_error_lower']:.2f} | {c['median_total_error_change']:+.4f} |")
    return "\n".join(lines) + "\n"


def figure(cliff: list[dict], maps: dict, layout):
    """The oracle maps on the grid, and the start value of each map against the budget (δ = 0)."""
    fig, axes = figures.subplots(1, len(maps) + 1, width=3.6, height=2.4)
    for ax, (b, grid) in zip(axes[0], maps.items()):
        im = ax.imshow(np.asarray(grid, float), vmin=0.0, vmax=1.0, cmap="viridis")
        ax.set_title(f"oracle α(s), budget {b}", fontsize=9)
        ax.set_xticks([]), ax.set_yticks([])
    fig.colorbar(im, ax=axes[0, len(maps) - 1], shrink=0.8)
    ax = axes[0, -1]
    d0 = min(r["delta"] for r in cliff)
    for method, style in (("constant", "o-"), ("oracle_bound", "s-"), ("oracle_error", "^--"), ("prior", "*")):
        pts = sorted((r["budget"], r["v_alpha_start"]) for r in cliff if r["method"] == method and r["delta"] == d0)
        if pts:
            ax.plot(*zip(*pts), style, label=method, ms=5)
    ax.set_xlabel("budget (mean α over the agent's states)", fontsize=8)
    ax.set_ylabel("value at the start", fontsize=8)
    ax.legend(fontsize=7)
    return fig


if __name__ == "__main__":
    host.use_all_cores()  # before any JAX operation: the sweep shards over every core
    main()

"""The main job: the α bias-sensitivity tradeoff on T-Cliff-Walking, computed exactly in one sweep.

For every α on a grid in [0, 1] and every perturbation size δ, exact DP gives
the bias ‖v* - v*_α‖ (against α L / (1-γ)), the sensitivity ‖v*_α - v^{π^α(π̂,π0)}‖
under random and adversarial perturbations of size δ (against 2(1-α)γδ/(1-γ)),
their total against the theorem's sum, and the improvement v^{π^β(π*_α,π0)} over β ≤ α.
One ``ecjax.sweep`` call runs the whole grid; table, metadata and figure go to
``results/cliff_tradeoff/``.

    python experiments/cliff_tradeoff.py                      # the embedded default
    python experiments/cliff_tradeoff.py --alphas 201 --seeds 5
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # exact DP in float64

import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ecjax import host  # noqa: E402
from ecjax.dp.mdp import uniform_policy  # noqa: E402
from ecjax.dp.tradeoff import TradeoffConfig, measure_tradeoff  # noqa: E402
from ecjax.envs.cliff import t_cliff_walking  # noqa: E402
from ecjax.sweeps import grid, save, sweep  # noqa: E402
from ecjax.sweeps.cli import add_output_arguments, check_output_arguments  # noqa: E402

DEFAULT_DELTAS = (0.0, 0.001, 0.003, 0.01, 0.03, 0.1, 0.3)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--alphas", type=int, default=101, help="number of α values, evenly in [0, 1] (>= 101 for the study; default 101)")
    p.add_argument("--deltas", type=float, nargs="+", default=list(DEFAULT_DELTAS), help="perturbation sizes δ >= 0")
    p.add_argument("--seeds", type=int, default=3, help="seeds (each draws --num-random random perturbations)")
    p.add_argument("--num-random", type=int, default=64, help="random perturbations per agent")
    p.add_argument("--gamma", type=float, default=0.99, help="discount, in [0, 1)")
    add_output_arguments(p, "cliff_tradeoff")
    args = p.parse_args(argv)
    # Refuse bad input before any work; nothing is written for a refused call.
    if args.alphas < 2:
        p.error(f"argument --alphas must be an integer >= 2; got {args.alphas}")
    if any(not np.isfinite(d) or d < 0 for d in args.deltas):
        p.error(f"argument --deltas must be finite and >= 0; got {args.deltas}")
    if args.seeds < 1:
        p.error(f"argument --seeds must be >= 1; got {args.seeds}")
    if args.num_random < 1:
        p.error(f"argument --num-random must be >= 1; got {args.num_random}")
    if not 0.0 <= args.gamma < 1.0:
        p.error(f"argument --gamma must lie in [0, 1); got {args.gamma}")
    check_output_arguments(p, args)
    return args


def plot(result, alphas: np.ndarray, deltas: np.ndarray, gamma: float):
    fig, axes = plt.subplots(2, 2, figsize=(12, 9))
    first = result.select(delta=deltas[0], seed=int(result.seeds[0]))
    a = first.axes["alpha"]

    ax = axes[0, 0]
    ax.plot(a, first.metrics["bias"], "k-", label=r"measured $\|v^*-v^*_\alpha\|$")
    ax.plot(a, first.metrics["bias_bound"], "k--", label=r"bound $\alpha L/(1-\gamma)$")
    ax.set_yscale("log")
    ax.set_xlabel(r"$\alpha$")
    ax.set_title("Bias")
    ax.legend()

    shown = [d for d in deltas if d > 0][-4:]
    colors = plt.cm.viridis(np.linspace(0, 0.9, len(shown)))
    ax = axes[0, 1]
    for d, c in zip(shown, colors):
        rows = result.select(delta=d)
        order = np.argsort(rows.axes["alpha"], kind="stable")
        al_, worst, rnd, bnd = (rows.axes["alpha"][order], rows.metrics["sens_worst"][order],
                                rows.metrics["sens_random_mean"][order], rows.metrics["sens_bound"][order])
        ua = np.unique(al_)
        mean = lambda x: np.array([x[al_ == u].max() for u in ua])
        ax.plot(ua, mean(worst), "-", color=c, label=fr"worst found, $\delta$={d:g}")
        ax.plot(ua, np.array([rnd[al_ == u].mean() for u in ua]), ":", color=c)
        ax.plot(ua, mean(bnd), "--", color=c, alpha=0.6)
    ax.set_yscale("symlog", linthresh=1e-3)
    ax.set_xlabel(r"$\alpha$")
    ax.set_title(r"Sensitivity $\|v^*_\alpha - v^{\pi^\alpha(\hat\pi,\pi_0)}\|$ (dotted: random mean, dashed: bound)")
    ax.legend(fontsize=8)

    ax = axes[1, 0]
    for d, c in zip(shown, colors):
        rows = result.select(delta=d)
        ua = np.unique(rows.axes["alpha"])
        at = lambda k, u: rows.metrics[k][np.isclose(rows.axes["alpha"], u)]
        tot = np.array([at("total_worst", u).max() for u in ua])
        start = np.array([at("loss_start_random_mean", u).mean() for u in ua])
        ax.plot(ua, tot, "-", color=c, label=fr"$\delta$={d:g}: sup-norm, worst found (min at $\alpha$={ua[np.argmin(tot)]:.2f})")
        ax.plot(ua, start, ":", color=c, label=fr"$\delta$={d:g}: start state, random (min at $\alpha$={ua[np.argmin(start)]:.2f})")
    ax.plot(a, first.metrics["bias"], "k--", lw=1, label=r"bias $\|v^*-v^*_\alpha\|$")
    ax.plot(a, first.metrics["v_star_start"] - first.metrics["v_alpha_start"], "k:", lw=1, label=r"bias at start $v^*(s_0)-v^*_\alpha(s_0)$")
    ax.set_xlabel(r"$\alpha$")
    ax.set_title(r"Tradeoff: $v^* - v^{\pi^\alpha(\hat\pi,\pi_0)}$, sup-norm and at the start state")
    ax.legend(fontsize=6.5)

    ax = axes[1, 1]
    for al_v in [0.05, 0.1, 0.2, 0.3, 0.5, 0.8]:
        i = int(np.argmin(np.abs(a - al_v)))
        vb = first.metrics["v_beta_start"][i]
        ax.plot(np.linspace(0, 1, len(vb)), vb - vb[-1], "o-", ms=3, label=fr"$\alpha$={a[i]:.2f}")
    ax.axhline(0, color="gray", lw=0.5)
    ax.set_xlabel(r"$\beta/\alpha$")
    ax.set_title(r"Improvement $v^{\pi^\beta(\pi^*_\alpha,\pi_0)}(s_0) - v^*_\alpha(s_0)$")
    ax.legend(fontsize=8)
    fig.suptitle(f"T-Cliff-Walking, uniform $\\pi_0$, $\\gamma$={gamma}: the bias-sensitivity tradeoff, exact DP")
    fig.tight_layout()
    return fig


def main(argv=None) -> Path:
    args = parse_args(argv)
    t0 = time.perf_counter()
    mdp, layout = t_cliff_walking(gamma=args.gamma)
    config = TradeoffConfig(mdp=mdp, pi0=uniform_policy(mdp.num_states, mdp.num_actions, jnp.float64),
                            num_random=args.num_random)
    alphas = np.linspace(0.0, 1.0, args.alphas)
    deltas = np.asarray(args.deltas, dtype=np.float64)
    res = sweep(measure_tradeoff, config, grid(alpha=alphas, delta=deltas), seeds=args.seeds,
                step_axes={"v_beta_start": np.linspace(0, 1, config.num_beta),
                           "improvement_min": np.linspace(0, 1, config.num_beta)},
                name=args.name)
    m = res.metrics
    checks = {
        "bias_within_bound": bool(np.all(m["bias"] <= m["bias_bound"] + 1e-10)),
        "sensitivity_within_bound": bool(np.all(m["sens_worst"] <= m["sens_bound"] + 1e-10)),
        "total_within_bound": bool(np.all(m["total_worst"] <= m["tradeoff_bound"] + 1e-10)),
        # The improvement proposition is for α < 1 (at α = 1 every policy is α-optimal).
        "improvement_nonnegative": bool(np.all(m["improvement_min"][res.axes["alpha"] < 1] >= -1e-10)),
    }
    first = res.select(delta=deltas[0], seed=int(res.seeds[0]))
    summary = {
        "v_star_start": float(first.metrics["v_star_start"][0]),
        "L": float(first.metrics["L"][0]),
        "best_alpha_sup_norm_worst": {
            f"{d:g}": float(alphas[np.argmin([res.metric("total_worst", delta=d, alpha=a).max() for a in alphas])])
            for d in deltas
        },
        "best_alpha_start_random": {
            f"{d:g}": float(alphas[np.argmin([res.metric("loss_start_random_mean", delta=d, alpha=a).mean() for a in alphas])])
            for d in deltas
        },
        "checks": checks,
    }
    fig = plot(res, alphas, deltas, args.gamma)
    out = save(res, args.name, config=config, root=args.out, figure=fig, overwrite=True,
               extra={"experiment": "cliff_tradeoff", "layout": {"name": layout.name, "barrier": layout.barrier,
                                                                 "passage": layout.passage, "cells": layout.cells},
                      "summary": summary, "script_wall_s": time.perf_counter() - t0})
    print(f"{len(res)} agents ({args.alphas} α × {len(deltas)} δ × {args.seeds} seeds) in one sweep call: "
          f"compile {res.timing['compile_s']:.1f}s, run {res.timing['run_s']:.1f}s")
    print(f"v*(start) = {summary['v_star_start']:.4f}, L = {summary['L']:.4f}")
    print("best α per δ, sup-norm error, worst perturbation found:", summary["best_alpha_sup_norm_worst"])
    print("best α per δ, start-state loss, random perturbations:  ", summary["best_alpha_start_random"])
    print("bounds hold:", checks)
    print(f"results written to {out}/ (table.parquet, metadata.json, figure.png)")
    if not all(checks.values()):
        sys.exit("a bound of the paper was violated; see the table")
    return out


if __name__ == "__main__":
    host.use_all_cores()  # before any JAX operation: the sweep shards over every core
    main()

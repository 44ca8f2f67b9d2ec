"""The σ main job: the Gaussian bias-sensitivity tradeoff on a 1-D cliff walk, computed exactly in one sweep.

For every σ on a grid and every perturbation size δ, the surrogate M_σ (quadrature
split at the MDP's kinks, exact to round-off) gives the bias ‖v* - v*_σ‖, the
sensitivity ‖v*_σ - v^{π_{μ̂,σ}}‖ under random and adversarial perturbations of size
δ, their total, and the improvement from acting with σ' < σ around μ*_σ, each against
the proved bounds and the printed ones (see ``ecjax.dp.sigma_tradeoff``).  One
``ecjax.sweep`` call runs the whole grid; the two small examples where the printed
constants fail are computed too.  Table, metadata and figure go to ``results/sigma_tradeoff/``.

    python experiments/sigma_tradeoff.py                     # the embedded default
    python experiments/sigma_tradeoff.py --sigmas 81 --seeds 3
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
from ecjax.dp import bounds  # noqa: E402
from ecjax.dp import sigma as sg  # noqa: E402
from ecjax.dp.sigma_tradeoff import (  # noqa: E402
    SigmaTradeoffConfig,
    abs_reward_one_state,
    cliff_walk_1d,
    measure_sigma_tradeoff,
    threshold_gap,
)
from ecjax.sweeps import grid, save, sweep  # noqa: E402
from ecjax.sweeps.cli import add_output_arguments, check_output_arguments  # noqa: E402

DEFAULT_DELTAS = (0.0, 0.001, 0.003, 0.01, 0.03, 0.1)
TOL = 1e-10


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sigmas", type=int, default=41, help="number of σ values, evenly in [0, --sigma-max] (>= 41 for the study)")
    p.add_argument("--sigma-max", type=float, default=1.0, help="largest σ (in cells; the action box is ±--max-step)")
    p.add_argument("--deltas", type=float, nargs="+", default=list(DEFAULT_DELTAS), help="perturbation sizes δ >= 0")
    p.add_argument("--seeds", type=int, default=2, help="seeds (each draws --num-random random perturbations)")
    p.add_argument("--num-random", type=int, default=32, help="random perturbations per agent")
    p.add_argument("--gamma", type=float, default=0.95, help="discount, in [0, 1)")
    p.add_argument("--length", type=int, default=8, help="cells of the ledge, the goal at the cliff's edge included")
    p.add_argument("--max-step", type=float, default=1.5, help="half-width m of the action box [-m, m] (cells per step)")
    p.add_argument("--penalty", type=float, default=1.0, help="reward -penalty for falling (the goal pays 1)")
    p.add_argument("--means", type=int, default=61, help="grid of means over the action box (odd keeps 0 on it)")
    p.add_argument("--num-nodes", type=int, default=24, help="Legendre nodes per smooth piece of the quadrature")
    add_output_arguments(p, "sigma_tradeoff")
    args = p.parse_args(argv)
    # Refuse bad input before any work; nothing is written for a refused call.
    if args.sigmas < 2:
        p.error(f"argument --sigmas must be an integer >= 2; got {args.sigmas}")
    if not (np.isfinite(args.sigma_max) and args.sigma_max > 0):
        p.error(f"argument --sigma-max must be finite and > 0; got {args.sigma_max}")
    if any(not np.isfinite(d) or d < 0 for d in args.deltas):
        p.error(f"argument --deltas must be finite and >= 0; got {args.deltas}")
    for name in ("seeds", "num_random", "means", "num_nodes"):
        if getattr(args, name) < 1:
            p.error(f"argument --{name.replace('_', '-')} must be >= 1; got {getattr(args, name)}")
    if args.length < 2:
        p.error(f"argument --length must be >= 2; got {args.length}")
    if not 0.0 <= args.gamma < 1.0:
        p.error(f"argument --gamma must lie in [0, 1); got {args.gamma}")
    if not (np.isfinite(args.max_step) and args.max_step > 0):
        p.error(f"argument --max-step must be finite and > 0; got {args.max_step}")
    if not (np.isfinite(args.penalty) and args.penalty >= 0):
        p.error(f"argument --penalty must be finite and >= 0; got {args.penalty}")
    check_output_arguments(p, args)
    return args


def printed_bound_examples() -> dict:
    """The two small MDPs on which the theorem's printed constants fail (the issue's numbers)."""
    gamma, sigma = 0.9, 0.1
    cmdp, c = abs_reward_one_state(gamma)
    means = sg.action_grid(-1.0, 1.0, 41)
    v_star = float(sg.sigma_optimal(cmdp, means, 0.0).v[0])
    v_sig = float(sg.sigma_optimal(cmdp, means, sigma).v[0])
    bias = {"mdp": "one state, r(a) = 1 - |a| on [-1, 1]", "gamma": gamma, "sigma": sigma,
            "bias": v_star - v_sig,
            "bound_proved": float(bounds.sigma_bias_bound(c["L_r"], c["L_p"], c["r_max"], gamma, sigma)),
            "bound_printed": float(bounds.sigma_bias_bound(c["L_r"], c["L_p"], c["r_max"], gamma, sigma, as_printed=True))}

    delta, m, sig, eps = 0.1, 0.5, 1.0, 1e-6
    _, mu_star, mu_hat, gap = threshold_gap(gamma, delta, m, sig, eps)
    d = delta * (1 + eps)
    sens = {"mdp": "two states, a > 0 acts as a1, a <= 0 as a0, a in [-m, m]", "gamma": gamma, "delta": delta,
            "epsilon": eps, "m_over_sigma": m / sig, "mu_star": mu_star[:, 0].tolist(), "mu_hat": mu_hat[:, 0].tolist(),
            "gap": gap,
            "bound_exact_distance": float(bounds.sigma_sensitivity_bound_tv(gamma, d, mu_star, mu_hat, sig)),
            "bound_proved": float(bounds.sigma_sensitivity_bound(gamma, d, mu_star, mu_hat, sig)),
            "bound_printed": float(bounds.sigma_sensitivity_bound(gamma, d, mu_star, mu_hat, sig, as_printed=True))}
    return {"bias": bias, "sensitivity": sens}


def _by_sigma(res, key: str, reduce=np.max, **sel):
    rows = res.select(**sel) if sel else res
    s = rows.axes["sigma"]
    us = np.unique(s)
    return us, np.array([reduce(rows.metrics[key][np.isclose(s, u)]) for u in us])


def plot(res, deltas: np.ndarray, fracs: np.ndarray, examples: dict, title: str):
    fig, axes = plt.subplots(2, 2, figsize=(12, 9))
    first = res.select(delta=deltas[0], seed=int(res.seeds[0]))
    s = first.axes["sigma"]

    ax = axes[0, 0]
    ax.plot(s, first.metrics["bias"], "k-", label=r"measured $\|v^*-v^*_\sigma\|$")
    ax.plot(s, first.metrics["bias_bound"], "k--", label=r"proved $\sqrt{2/\pi}\,\mathcal{L}\sigma/(1-\gamma)^2$")
    ax.plot(s, first.metrics["bias_bound_printed"], "r:", label=r"printed $\mathcal{L}\sigma/(2(1-\gamma)^2)$")
    ax.set_yscale("log")
    ax.set_xlabel(r"$\sigma$")
    b = examples["bias"]
    ax.set_title(f"Bias (one-state $1-|a|$, σ={b['sigma']}: measured {b['bias']:.3f}, "
                 f"proved {b['bound_proved']:.3f}, printed {b['bound_printed']:.3f})", fontsize=9)
    ax.legend(fontsize=8)

    shown = [d for d in deltas if d > 0][-3:]
    colors = plt.cm.viridis(np.linspace(0, 0.9, len(shown)))
    ax = axes[0, 1]
    for d, c in zip(shown, colors):
        us, worst = _by_sigma(res, "sens_worst", delta=d)
        _, tv = _by_sigma(res, "sens_bound_tv", delta=d)
        _, pr = _by_sigma(res, "sens_bound_printed", delta=d)
        ax.plot(us, worst, "-", color=c, label=fr"worst found, $\delta$={d:g}")
        ax.plot(us, tv, "--", color=c, alpha=0.6)
        ax.plot(us, pr, ":", color=c, alpha=0.6)
    ax.set_yscale("symlog", linthresh=1e-3)
    ax.set_xlabel(r"$\sigma$")
    e = examples["sensitivity"]
    ax.set_title(r"Sensitivity $\|v^*_\sigma - v^{\pi_{\hat\mu,\sigma}}\|$ (dashed: exact-distance bound, dotted: printed)"
                 f"\ntwo-state threshold example: gap {e['gap']:.3f}, proved {e['bound_proved']:.3f}, "
                 f"printed {e['bound_printed']:.3f}", fontsize=9)
    ax.legend(fontsize=8)

    ax = axes[1, 0]
    for d, c in zip(shown, colors):
        us, tot = _by_sigma(res, "total_worst", delta=d)
        _, start = _by_sigma(res, "loss_start_random_mean", np.mean, delta=d)
        ax.plot(us, tot, "-", color=c, label=fr"$\delta$={d:g}: sup-norm, worst found (min at $\sigma$={us[np.argmin(tot)]:.3f})")
        ax.plot(us, start, ":", color=c, label=fr"$\delta$={d:g}: start state, random (min at $\sigma$={us[np.argmin(start)]:.3f})")
    ax.plot(s, first.metrics["bias"], "k--", lw=1, label=r"bias $\|v^*-v^*_\sigma\|$")
    ax.set_xlabel(r"$\sigma$")
    ax.set_title(r"Tradeoff: $v^* - v^{\pi_{\hat\mu,\sigma}}$, sup-norm and at the start state", fontsize=9)
    ax.legend(fontsize=6.5)

    ax = axes[1, 1]
    for sv in [0.1, 0.25, 0.5, 0.75, 1.0]:
        i = int(np.argmin(np.abs(s - sv * s.max())))
        vp = first.metrics["v_sigma_prime_start"][i]
        holds = first.metrics["variance_condition_holds"][i] > 0.5
        ax.plot(fracs, vp - vp[-1], "o-" if holds else "s--", ms=3,
                label=fr"$\sigma$={s[i]:.3f} (variance condition {'holds' if holds else 'fails'})")
    ax.axhline(0, color="gray", lw=0.5)
    ax.set_xlabel(r"$\sigma'/\sigma$")
    ax.set_title(r"Improvement $v^{\pi_{\mu^*_\sigma,\sigma'}}(s_0) - v^*_\sigma(s_0)$", fontsize=9)
    ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def main(argv=None) -> Path:
    args = parse_args(argv)
    t0 = time.perf_counter()
    cmdp, consts = cliff_walk_1d(args.length, args.max_step, args.penalty, args.gamma, dtype=jnp.float64)
    means = sg.action_grid(-args.max_step, args.max_step, args.means)
    config = SigmaTradeoffConfig(cmdp=cmdp, actions=jnp.asarray(means), num_random=args.num_random,
                                 num_nodes=args.num_nodes, **consts)
    sigmas = np.linspace(0.0, args.sigma_max, args.sigmas)
    deltas = np.asarray(args.deltas, dtype=np.float64)
    fracs = np.linspace(0.0, 1.0, config.num_sigma_prime)
    res = sweep(measure_sigma_tradeoff, config, grid(sigma=sigmas, delta=deltas), seeds=args.seeds,
                step_axes={"v_sigma_prime_start": fracs, "improvement_min": fracs,
                           "mu_star": np.arange(cmdp.num_states)},
                name=args.name)
    m = res.metrics
    sig = res.axes["sigma"]
    checks = {
        "bias_within_proved_bound": bool(np.all(m["bias"] <= m["bias_bound"] + TOL)),
        "sensitivity_within_exact_distance_bound": bool(np.all(m["sens_excess_tv"] <= TOL)),
        "sensitivity_within_proved_bound": bool(np.all(m["sens_excess"] <= TOL)),
        "total_within_proved_bound": bool(np.all(m["total_worst"] <= m["tradeoff_bound"] + TOL)),
    }
    examples = printed_bound_examples()
    ex_checks = {
        "bias_example_violates_printed": examples["bias"]["bias"] > examples["bias"]["bound_printed"],
        "bias_example_attains_proved": bool(np.isclose(examples["bias"]["bias"], examples["bias"]["bound_proved"], rtol=1e-9)),
        "sensitivity_example_violates_printed": examples["sensitivity"]["gap"] > examples["sensitivity"]["bound_printed"],
        "sensitivity_example_within_proved": examples["sensitivity"]["gap"] <= examples["sensitivity"]["bound_proved"],
        "sensitivity_example_attains_exact_distance":
            bool(np.isclose(examples["sensitivity"]["gap"], examples["sensitivity"]["bound_exact_distance"], rtol=1e-5)),
    }
    checks.update({k: bool(v) for k, v in ex_checks.items()})
    # Round-off check of the quadrature: the same σ-optimal values with four times the nodes.
    probe = [sigmas[1], sigmas[len(sigmas) // 2], sigmas[-1]]
    quad_err = max(float(jnp.max(jnp.abs(sg.sigma_optimal(cmdp, means, s, args.num_nodes).v
                                         - sg.sigma_optimal(cmdp, means, s, 4 * args.num_nodes).v))) for s in probe)
    emp_r, emp_p = bounds.empirical_action_lipschitz(cmdp, sg.action_grid(-args.max_step, args.max_step, 121))
    first = res.select(delta=deltas[0], seed=int(res.seeds[0]))
    live = sig > 0
    summary = {
        "v_star_start": float(first.metrics["v_star_start"][0]),
        "lipschitz": {**consts, "empirical_L_r": emp_r, "empirical_L_p": emp_p,
                      "calL": float(bounds.sigma_lipschitz_constant(consts["L_r"], consts["L_p"], consts["r_max"], args.gamma))},
        "quadrature_max_abs_change_with_4x_nodes": quad_err,
        "bias_over_proved_bound_max": float(np.max(m["bias"][live] / m["bias_bound"][live])),
        "bias_over_printed_bound_max": float(np.max(m["bias"][live] / m["bias_bound_printed"][live])),
        "printed_bias_bound_violations_on_cliff": int(np.sum(m["bias"] > m["bias_bound_printed"] + TOL)),
        "printed_sensitivity_bound_violations_on_cliff": int(np.sum(m["sens_excess_printed"] > TOL)),
        "sens_worst_over_exact_distance_bound_max": float(np.max(np.where(m["sens_bound_tv"] > 0, m["sens_worst"] / np.where(m["sens_bound_tv"] > 0, m["sens_bound_tv"], 1), 0))),
        "improvement_nonnegative_fraction": float(np.mean(np.all(m["improvement_min"] >= -TOL, axis=-1))),
        "improvement_min_overall": float(np.min(m["improvement_min"])),
        "variance_condition_holds_fraction": float(np.mean(m["variance_condition_holds"][live] > 0.5)),
        "variance_condition_largest_sigma_where_it_holds": float(np.max(np.where(m["variance_condition_holds"] > 0.5, sig, 0.0))),
        "best_sigma_sup_norm_worst": {f"{d:g}": float(sigmas[np.argmin(_by_sigma(res, 'total_worst', delta=d)[1])]) for d in deltas},
        "best_sigma_start_random": {f"{d:g}": float(sigmas[np.argmin(_by_sigma(res, 'loss_start_random_mean', np.mean, delta=d)[1])]) for d in deltas},
        "mu_star_by_sigma": {f"{s:.3f}": first.metrics["mu_star"][i].tolist() for i, s in enumerate(first.axes["sigma"]) if i % 10 == 0},
        "printed_bound_examples": examples,
        "checks": checks,
    }
    title = (f"1-D cliff walk ({args.length} cells, actions in ±{args.max_step:g}, fall −{args.penalty:g}, goal +1), "
             f"$\\gamma$={args.gamma}: the σ bias-sensitivity tradeoff, exact DP on $M_\\sigma$")
    fig = plot(res, deltas, fracs, examples, title)
    wall = time.perf_counter() - t0
    out = save(res, args.name, config=config, root=args.out, figure=fig, overwrite=True,
               extra={"experiment": "sigma_tradeoff",
                      "mdp": {"name": "cliff_walk_1d", "length": args.length, "max_step": args.max_step,
                              "penalty": args.penalty, "gamma": args.gamma, "means": args.means,
                              "num_nodes": args.num_nodes, "breakpoints": list(cmdp.breakpoints[0])},
                      "summary": summary, "timing": {"compile_s": res.timing["compile_s"], "run_s": res.timing["run_s"],
                                                      "script_wall_s": wall},
                      "script_wall_s": wall})
    print(f"{len(res)} agents ({args.sigmas} σ × {len(deltas)} δ × {args.seeds} seeds) in one sweep call: "
          f"compile {res.timing['compile_s']:.1f}s, run {res.timing['run_s']:.1f}s, script {wall:.1f}s")
    print(f"v*(start) = {summary['v_star_start']:.4f}; quadrature change with 4x nodes: {quad_err:.1e}")
    print(f"bias / proved bound <= {summary['bias_over_proved_bound_max']:.4f}; printed-bound violations on the cliff: "
          f"bias {summary['printed_bias_bound_violations_on_cliff']}, sensitivity {summary['printed_sensitivity_bound_violations_on_cliff']}")
    b, e = examples["bias"], examples["sensitivity"]
    print(f"one-state 1-|a|: bias {b['bias']:.4f}, proved {b['bound_proved']:.4f}, printed {b['bound_printed']:.4f}")
    print(f"two-state threshold: gap {e['gap']:.4f}, exact-distance bound {e['bound_exact_distance']:.4f}, "
          f"proved {e['bound_proved']:.4f}, printed {e['bound_printed']:.4f}")
    print(f"improvement v^(σ' < σ) >= v*_σ in {100 * summary['improvement_nonnegative_fraction']:.0f}% of agents; "
          f"variance condition holds in {100 * summary['variance_condition_holds_fraction']:.0f}% (σ > 0)")
    print("best σ per δ, sup-norm error, worst perturbation found:", summary["best_sigma_sup_norm_worst"])
    print("best σ per δ, start-state loss, random perturbations:  ", summary["best_sigma_start_random"])
    print("checks:", checks)
    print(f"results written to {out}/ (table.parquet, metadata.json, figure.png)")
    if not all(checks.values()):
        sys.exit("a proved bound was violated, or an example did not behave as proved; see the table")
    return out


if __name__ == "__main__":
    host.use_all_cores()  # before any JAX operation: the sweep shards over every core
    main()

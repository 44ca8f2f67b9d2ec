"""The MuJoCo table's analogue at CPU scale: DDPG vs Expected vs Surrogate σ-DDPG on Brax physics.

For each env, one ``ecjax.sweep`` call runs 3 criteria × the σ grid × seeds.  On
InvertedPendulum the σ grid is 0 to 0.5 (the bias-sensitivity tradeoff; its σ = 0.2 rows are
the table's); on the other envs σ = 0.2 only (the paper's setting).  Every ``eval_every`` steps
each agent is tested on fresh episodes with the deterministic μ (the paper's "Test") and with
smaller noise σ' = σ/4, σ/2, 3σ/4 (the no-improvement proposition: lowering the noise need not help).

Settings: the paper's DDPG setup (64-64 actor and critic with layer norm, Adam 1e-4 / 1e-3, critic
L2 1e-2, batch 64, τ 0.01, γ 0.99, observations normalised and clipped to ±5, one update per env
step after 1,000 steps (``--schedule reference``: the reference code's 50 updates after every 100 env steps),
Gaussian noise, D1 = D2 = 10 for Expected), a 100,000-transition buffer
(the paper: 1e6), episodes cut at 1,000 steps and bootstrapped through the cut (the paper's code
treated the cut as a terminal).  Each env's default backend (``ecjax.envs.control.ENV_BACKENDS``; ``--backend``
for another).

The criterion is a split axis (``sweep(..., split_axes=("criterion",))``): DDPG and Surrogate agents
skip Expected's noise draws.  With ``--parallel`` (the default where there are 2+ CPUs) each env runs
in its own process pinned to its own core: these small networks run faster on one core each than
two processes' worth of work on two shared cores.

Writes ``results/mujoco_ddpg/<env>/`` (table, metadata, figure) and ``results/mujoco_ddpg/{summary.json,
figure.png, tradeoff_<env>.png}`` (one per env swept over σ).

    python experiments/mujoco_ddpg.py                    # about 45 minutes on 2 cores
    python experiments/mujoco_ddpg.py --envs inverted_pendulum --steps 8000 --sigmas 0 0.2 --seeds 2 --name mujoco_smoke
    python experiments/mujoco_ddpg.py --envs hopper --criteria ddpg --seeds 3 --steps 50000 --backend spring \
        --schedule reference --out results/mujoco_check --name spring   # a learning check: DDPG alone on one backend
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
import multiprocessing as mp

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ecjax import criterion as crit  # noqa: E402
from ecjax import host  # noqa: E402
from ecjax.envs import control  # noqa: E402
from ecjax.report import figures  # noqa: E402
from ecjax.sweeps.cli import add_output_arguments, check_output_arguments  # noqa: E402
from ecjax.sweeps.stats import band, ci90  # noqa: E402
from ecjax.sweeps.store import save_json  # noqa: E402

LABELS = {crit.STANDARD: "DDPG", crit.EXPECTED: "Expected σ-DDPG", crit.SURROGATE: "Surrogate σ-DDPG"}
COLORS = {c: figures.CRITERION_COLORS[n] for c, n in enumerate(crit.NAMES)}  # one colour per criterion
NAMED = {crit.NAMES[c]: v for c, v in LABELS.items()}  # legend texts by criterion name
PARTS = {"train_return": "train return", "test_return": "test return (deterministic μ)"}
# Per-env defaults sized to the CPU: (env steps per agent, eval_every, eval envs per noise level)
DEFAULTS = {"inverted_pendulum": (30_000, 3_000, 4), "halfcheetah": (150_000, 10_000, 2),
            "hopper": (100_000, 10_000, 2), "walker2d": (100_000, 10_000, 2), "ant": (100_000, 10_000, 2),
            "humanoid": (100_000, 10_000, 2)}
TEST_FRACTIONS = (0.25, 0.5, 0.75)  # σ' / σ
TABLE_SIGMA = 0.2
# Updates: ecjax's default (one gradient step per env step) or the reference code's (50 after every 100 env steps).
SCHEDULES = {"step": {"train_every": 1, "updates_per_train": 1},
             "reference": {"train_every": 100, "updates_per_train": 50}}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", nargs="+", default=["inverted_pendulum", "halfcheetah"])
    p.add_argument("--grid-envs", nargs="*", default=["inverted_pendulum"], help="envs swept over --sigmas")
    p.add_argument("--sigmas", type=float, nargs="+", default=[0.0, 0.1, 0.2, 0.3, 0.4, 0.5])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--criteria", nargs="+", default=list(crit.NAMES),
                   help=f"criteria swept, of {list(crit.NAMES)} or their aliases (ddpg = standard)")
    p.add_argument("--schedule", choices=list(SCHEDULES), default="step",
                   help="gradient steps: 'step' one per env step (ecjax's default), 'reference' 50 after every 100")
    p.add_argument("--steps", type=int, default=None, help="env steps per agent (default: per env, see DEFAULTS)")
    p.add_argument("--eval-every", type=int, default=None)
    p.add_argument("--backend", default=None, help=f"one of {list(control.BACKENDS)} (default: per env, "
                   f"{control.ENV_BACKENDS} and {control.DEFAULT_BACKEND} otherwise)")
    p.add_argument("--buffer-size", type=int, default=100_000)
    p.add_argument("--final-points", type=int, default=3, help="evaluations averaged for the final score")
    p.add_argument("--parallel", action=argparse.BooleanOptionalAction, default=(os.cpu_count() or 1) >= 2)
    p.add_argument("--devices", default=None, help="shard each sweep's agents over local devices ('all' or a count; "
                   "the script makes one CPU device per core of its affinity mask)")
    p.add_argument("--untrained-only", action="store_true",
                   help="only the untrained baseline: each env's initial actor tested, -> OUT/NAME/untrained.json")
    add_output_arguments(p, "mujoco_ddpg")
    a = p.parse_args(argv)
    for e in a.envs + a.grid_envs:
        if e not in control.BRAX:
            p.error(f"argument --envs/--grid-envs: {e!r} is not one of {list(control.BRAX)}")
    if a.backend is not None and a.backend not in control.BACKENDS:
        p.error(f"argument --backend must be one of {list(control.BACKENDS)}; got {a.backend!r}")
    if not all(0 <= s < float("inf") for s in a.sigmas):  # NaN fails too
        p.error(f"argument --sigmas must be finite and >= 0; got {a.sigmas}")
    if any(e in a.grid_envs for e in a.envs) and TABLE_SIGMA not in a.sigmas:
        p.error(f"argument --sigmas must include the table's σ = {TABLE_SIGMA}")
    try:
        a.criteria = sorted({crit.criterion_index(c) for c in a.criteria})
    except ValueError as e:
        p.error(f"argument --criteria: {e}")
    if a.seeds < 2:
        p.error(f"argument --seeds must be >= 2 (confidence intervals); got {a.seeds}")
    for e in a.envs:
        steps, every = env_schedule(a, e)
        if steps < 1 or every < 1 or steps % every:
            p.error(f"arguments --steps and --eval-every: --eval-every must divide --steps; got {steps}, {every} for {e}")
        if not 1 <= a.final_points <= steps // every:
            p.error(f"argument --final-points must lie in [1, steps / eval_every]; got {a.final_points} for {e}")
        if a.schedule == "reference" and every % SCHEDULES["reference"]["train_every"]:
            p.error(f"argument --eval-every must be a multiple of 100 under --schedule reference; got {every} for {e}")
        if a.buffer_size < 64:
            p.error(f"argument --buffer-size must be >= the batch (64); got {a.buffer_size}")
    if a.devices is not None and a.devices != "all":
        try:
            a.devices = int(a.devices)
        except ValueError:
            p.error(f"argument --devices must be 'all' or a count; got {a.devices!r}")
    check_output_arguments(p, a)
    return a


def env_schedule(a, env):
    steps, every, _ = DEFAULTS[env]
    steps = a.steps if a.steps is not None else steps
    every = a.eval_every if a.eval_every is not None else min(every, steps)
    return steps, every


def _pin(index: int) -> None:
    # Each worker gets its own core, before JAX starts its thread pool.
    cpus = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpus[index % len(cpus)]})


def study_config(a, env: str, steps: int, every: int, **kw):
    """The study's σ-DDPG config for ``env``: ``steps`` env steps tested every ``every``, fresh 1,000-step episodes."""
    from ecjax.deep import ddpg

    return ddpg.ddpg_config(env, backend=a.backend or control.default_backend(env), num_steps=steps, eval_every=every,
                            buffer_size=min(a.buffer_size, steps), eval_envs=DEFAULTS[env][2], eval_steps=1_000,
                            max_episode_steps=1_000, **SCHEDULES[a.schedule], **kw)


def run_env(a, env: str) -> dict:
    """One sweep call on one env; saves its folder and returns its summary (with the curves' bands)."""
    from ecjax.deep import ddpg
    from ecjax.sweeps import grid, save, sweep, zipped

    t0 = time.perf_counter()
    steps, every = env_schedule(a, env)
    sigmas = a.sigmas if env in a.grid_envs else [TABLE_SIGMA]
    backend = a.backend or control.default_backend(env)
    cfg = study_config(a, env, steps, every, sigma=sigmas[0], test_sigmas=[f * sigmas[0] for f in TEST_FRACTIONS])
    g = grid(zipped(sigma=sigmas, test_sigmas=[[f * s for f in TEST_FRACTIONS] for s in sigmas]), criterion=a.criteria)
    x = np.arange(every, steps + 1, every)
    curve_keys = ("train_return", "test_return", "test_return_sigma", "critic_loss", "actor_loss", "q_mean",
                  "episodes_terminated", "episodes_truncated", "test_episodes", "first_bad_step")
    resume = Path(a.out) / f".{a.name}.resume" / env  # a killed run is picked up where it stopped
    res = sweep(ddpg.train, cfg, g, seeds=a.seeds, name=f"{a.name}/{env}", split_axes=("criterion",),
                step_axes={k: x for k in curve_keys}, devices=a.devices, resume=resume)
    rate = len(res) * steps / res.timing["run_s"]
    print(f"{env} ({backend}): {len(res)} agents × {steps} steps: compile {res.timing['compile_s']:.0f}s, run "
          f"{res.timing['run_s']:.0f}s ({rate:.0f} agent-steps/s)", flush=True)
    final, bands = summarize(res.to_frame(), sigmas, a.criteria, a.final_points)
    fig = env_figure(env, res)
    wall = time.perf_counter() - t0
    save(res, env, config=cfg, root=Path(a.out) / a.name, figure=fig, overwrite=True,
         extra={"experiment": "mujoco_ddpg", "env": env, "backend": backend, "final": final, "env_wall_s": wall,
                "agent_steps_per_s": rate, "final_points": a.final_points, "schedule": a.schedule})
    shutil.rmtree(resume, ignore_errors=True)  # the folder is whole: its chunks are no longer needed
    if resume.parent.exists() and not any(resume.parent.iterdir()):
        resume.parent.rmdir()  # no other env's run left to pick up
    return {"env": env, "backend": backend, "steps": steps, "eval_every": every, "agents": len(res), "sigmas": sigmas,
            "criteria": a.criteria, "schedule": a.schedule,
            "final": final, "bands": bands, "x": x.tolist(), "timing": res.timing, "agent_steps_per_s": rate,
            "wall_s": wall}


def load_env(root: Path, env: str, final_points: int) -> dict:
    """The summary of an env run earlier (its saved table and metadata), for the combined figure and table."""
    from ecjax.sweeps import load_table

    table, meta = load_table(root / env)
    sigmas = sorted({float(np.float32(v)) for v in table["sigma"]})
    sigmas = [round(v, 6) for v in sigmas]
    criteria = sorted({int(c) for c in _criterion(table)})
    final, bands = summarize(table, sigmas, criteria, meta.get("final_points", final_points))
    x = np.asarray(meta["step_axes"]["test_return"])
    # (runs saved before the backend was recorded used the default, spring)
    return {"env": env, "backend": meta.get("backend", control.DEFAULT_BACKEND),
            "steps": int(x[-1]), "eval_every": int(x[0]), "agents": int(meta["rows"]), "sigmas": sigmas,
            "criteria": criteria, "schedule": meta.get("schedule", "step"),
            "final": final, "bands": bands, "x": x.tolist(), "timing": meta["timing"],
            "agent_steps_per_s": meta.get("agent_steps_per_s"), "git": meta.get("git"), "loaded_from_disk": True}


def _criterion(frame) -> np.ndarray:
    # tables saved since criteria are labelled by name keep the number beside the label
    return (frame["criterion.value"] if "criterion.value" in frame else frame["criterion"]).to_numpy()


def _rows(frame, key, sigma, c):
    m = (np.isclose(frame["sigma"].to_numpy(np.float64), sigma, atol=1e-6)) & (_criterion(frame) == c)
    # curves come back from parquet as (object) arrays of arrays: through lists to a float array
    return np.stack([np.asarray(v.tolist() if hasattr(v, "tolist") else v, np.float64) for v in frame[key][m]])


def summarize(frame, sigmas, criteria, k: int):
    """Final scores (mean ± 90% CI over seeds of the last ``k`` evaluations) and learning-curve bands, per σ and
    criterion index in ``criteria``."""
    final, bands = {}, {}
    for s in sigmas:
        for c in criteria:
            train, test, low = (_rows(frame, key, s, c) for key in ("train_return", "test_return", "test_return_sigma"))
            final[f"sigma={s:g}/{crit.NAMES[c]}"] = {
                "train": ci90(np.nanmean(train[:, -k:], 1)),
                "test": ci90(np.nanmean(test[:, -k:], 1)),
                **{f"test_sigma'={f:g}σ": ci90(np.nanmean(low[:, -k:, i], 1)) for i, f in enumerate(TEST_FRACTIONS)},
                # the no-improvement proposition, for learned agents: does acting greedily beat training?
                "test_beats_train": float(np.mean(np.nanmean(test[:, -k:], 1) >= np.nanmean(train[:, -k:], 1))),
                "episodes_terminated": int(_rows(frame, "episodes_terminated", s, c).sum()),
                "episodes_truncated": int(_rows(frame, "episodes_truncated", s, c).sum()),
                "diverged": int(np.sum(frame["diverged"].to_numpy()[
                    np.isclose(frame["sigma"].to_numpy(np.float64), s, atol=1e-6) & (_criterion(frame) == c)]))
                if "diverged" in frame else None,
            }
            bands[f"sigma={s:g}/{crit.NAMES[c]}"] = {key: [v.tolist() for v in band(arr)]
                                                      for key, arr in (("train_return", train), ("test_return", test))}
    return final, bands


def env_figure(env, res):
    """An env's own figure (:mod:`ecjax.report.figures`): train and test return at the table's σ per
    criterion, mean and 90% t-interval over seeds."""
    return figures.curves_figure(res.select(sigma=TABLE_SIGMA), ["train_return", "test_return"], hue="criterion",
                                 level=0.9, labels=NAMED, metric_labels=PARTS, xlabel="env steps",
                                 title=f"{env}, σ = {TABLE_SIGMA}", width=4.2, height=3.0)


def untrained(a, env: str) -> dict:
    """The untrained baseline: the initial actor's noiseless test return (mean ± 90% CI over ``--seeds``), from a run
    whose warm-up spans it, so that no gradient step is taken (observation statistics are gathered as in training)."""
    from ecjax.deep import ddpg
    from ecjax.sweeps import sweep

    _, every = env_schedule(a, env)
    cfg = study_config(a, env, every, every, sigma=0.0, learning_starts=every)
    res = sweep(ddpg.train, cfg, None, seeds=a.seeds, devices=a.devices)
    scores = np.asarray(res.metrics["test_return"])[:, -1]
    return {"test_return": ci90(scores), "runs": scores.tolist(), "warmup_steps": every}


def main(argv=None) -> Path:
    a = parse_args(argv)
    t0 = time.perf_counter()
    root = Path(a.out) / a.name
    if a.untrained_only:
        from ecjax.sweeps.store import provenance

        record = {e: {**untrained(a, e), "seeds": a.seeds, "backend": a.backend or control.default_backend(e),
                      "provenance": provenance()} for e in a.envs}
        path = root / "untrained.json"
        if path.exists():  # other envs' baselines, measured earlier into the same folder, are kept
            old = json.loads(path.read_text())
            # (files written before each env held its own seed count kept one for all, at the top)
            earlier = {e: {"seeds": old.get("seeds"), **r} for e, r in old["untrained"].items()}
            record = {**earlier, **record}
        save_json({"untrained": record, **provenance()}, path)
        print({e: r["test_return"] for e, r in record.items()})
        return root
    if a.parallel and len(a.envs) > 1:
        # Longest first, so the two cores finish together as nearly as the split allows.
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(len(a.envs), os.cpu_count() or 1), mp_context=ctx,
                                 initializer=_pin_next, initargs=(ctx.Value("i", 0),)) as pool:
            results = list(pool.map(run_env, [a] * len(a.envs), a.envs))
    else:
        results = [run_env(a, e) for e in a.envs]
    by_env = {r["env"]: r for r in results}
    # Envs run earlier into the same folder (e.g. a long run kept while another env is redone) join the table.
    for e in control.BRAX:
        if e not in by_env and (root / e / "table.parquet").exists():
            by_env[e] = load_env(root, e, a.final_points)
    summary = {"settings": vars(a), "envs": {e: {k: v for k, v in r.items() if k != "bands"} for e, r in by_env.items()},
               "script_wall_s": time.perf_counter() - t0}
    save_json(summary, root / "summary.json")
    figure(by_env, root)
    for e in a.envs:
        if e in a.grid_envs and len(by_env[e]["sigmas"]) > 1:
            tradeoff_figure(by_env[e], root / f"tradeoff_{e}.png")
    print_table(by_env)
    print(f"results written to {root}/ in {summary['script_wall_s']:.0f}s")
    return root



def _pin_next(counter) -> None:
    with counter.get_lock():
        i = counter.value
        counter.value += 1
    _pin(i)


def figure(by_env: dict, root: Path, path: Path | None = None) -> None:
    """The study figure, from the envs' saved folders (:mod:`ecjax.report.figures`): per env, train and test
    return at the table's σ per criterion, mean and 90% t-interval over seeds; -> ``root/figure.png``."""
    from ecjax.sweeps import load

    fig, axes = figures.subplots(2, len(by_env), width=4.5, height=3.0)
    for j, (env, r) in enumerate(by_env.items()):
        res = load(root / env).select(sigma=TABLE_SIGMA)
        for i, key in enumerate(("train_return", "test_return")):
            ax = axes[i, j]
            n = figures.draw_curves(ax, res, key, hue="criterion", level=0.9, labels=NAMED)
            ax.set_title(f"{env} ({r['backend']}), σ = {TABLE_SIGMA}: {'train' if i == 0 else 'test'} · "
                         f"n = {min(n)} seeds", fontsize=9)
            ax.set_xlabel("env steps", fontsize=9)
    axes[0, 0].set_ylabel("return", fontsize=9)
    axes[1, 0].set_ylabel("return", fontsize=9)
    figures.legend(fig)
    fig.suptitle("σ-DDPG: mean and 90% t-interval over seeds", fontsize=10)
    fig.savefig(path or root / "figure.png", dpi=120)


def tradeoff_figure(r: dict, path: Path) -> None:
    """Final train and test return against σ, per criterion; and test with σ' < σ."""
    sig = np.asarray(r["sigmas"])
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for c in r["criteria"]:
        f = [r["final"][f"sigma={s:g}/{crit.NAMES[c]}"] for s in sig]
        for ax, key, ls in ((axes[0], "train", "--"), (axes[0], "test", "-")):
            m, h = np.array([e[key][0] for e in f]), np.nan_to_num(np.array([e[key][1] for e in f]))
            ax.errorbar(sig, m, h, fmt=ls, marker="o", ms=3, capsize=2, color=COLORS[c], label=f"{LABELS[c]} {key}")
        for fi, frac in enumerate((0.0,) + TEST_FRACTIONS):
            key = "test" if frac == 0 else f"test_sigma'={frac:g}σ"
            m = np.array([e[key][0] for e in f])
            axes[1].plot(sig, m, marker="o", ms=3, color=COLORS[c], alpha=0.4 + 0.15 * fi,
                         label=LABELS[c] if fi == 0 else None)
    axes[0].set_title(f"{r['env']}: final return vs training σ (train dashed, test solid)", fontsize=9)
    axes[1].set_title("test with σ' = 0, σ/4, σ/2, 3σ/4 (darker: more noise)", fontsize=9)
    for ax in axes:
        ax.set_xlabel("σ")
    axes[0].legend(fontsize=6)
    axes[1].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def print_table(by_env: dict) -> None:
    for part in ("train", "test"):
        print(f"\n{part} return at σ = {TABLE_SIGMA} (mean ± 90% CI over seeds, last evaluations)")
        for env, r in by_env.items():
            cells = [f"{r['final'][f'sigma={TABLE_SIGMA:g}/{n}'][part][0]:8.1f} ± {r['final'][f'sigma={TABLE_SIGMA:g}/{n}'][part][1]:6.1f}"
                     for n in (crit.NAMES[c] for c in r["criteria"])]
            print(f"  {env:18s} " + " | ".join(cells))


if __name__ == "__main__":
    host.use_all_cores()  # before any JAX operation; with --devices all one sweep shards over every core
    main()

"""A three-criterion sweep, and reading its results: select, summary, and rliable's statistics.

Q-learning, Expected and Surrogate α-Q-learning on T-Cliff-Walking at two exploration rates, every
agent's curves computed exactly by the DP engine, in one ``sweep`` call. Then: a summary per grid
point, the rows of one setting, and the field's statistics (IQM with stratified bootstrap CIs and the
probability of improvement over Q-learning, Agarwal et al. 2021, via ``ecjax.report.stats``).

    python examples/criteria_sweep.py            # 300,000 steps, 32 seeds; saves results/criteria_sweep
    python examples/criteria_sweep.py --tiny     # the tiny preset's 50,000 steps, 10 seeds, nothing saved
"""

from __future__ import annotations

import argparse

import numpy as np

import ecjax.host
from ecjax import presets
from ecjax.report import stats
from ecjax.sweeps import grid, save, sweep
from ecjax.tabular import qlearning


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tiny", action="store_true", help="seconds: the tiny preset's size, 10 seeds")
    args = p.parse_args(argv)
    size = {} if args.tiny else dict(num_steps=300_000, eval_every=10_000)
    seeds = 10 if args.tiny else 32

    cfg = presets.tiny("qlearning", **size)
    # Criteria by name; the table labels them "standard" (Q-learning), "expected", "surrogate".
    # common_random_numbers: at a seed and α the three learners share their random numbers (paired).
    res = sweep(qlearning.train, cfg, grid(alpha=[0.1, 0.3], criterion=["standard", "expected", "surrogate"]),
                seeds=seeds, common_random_numbers=("criterion",))
    if not args.tiny:
        save(res, "criteria_sweep", config=cfg)      # results/criteria_sweep/, reloaded with load(...)

    # 1. Mean ± 90% t-interval over seeds, per grid point, of the curves' final points.
    print(f"{len(res)} agents, {cfg.num_steps:,} steps each; exact values at the start "
          "(v_mix: while exploring, v_greedy: the greedy policy)")
    summary = res.summary(["v_mix", "v_greedy"])
    print(summary.to_string(index=False))

    # 2. The rows of one setting, and one number per row.
    hi = res.select(alpha=0.3)
    per_row = hi.value("v_mix")                      # at="final"; "last:3" or an env step also work
    print(f"\nα = 0.3: {len(hi)} rows; v_mix per row of Expected: "
          f"{np.round(hi.select(criterion='expected').value('v_mix'), 3)}")

    # 3. rliable's statistics: the runs of each criterion at α = 0.3 ({method: [runs, tasks]}).
    scores = stats.score_matrix(res, "v_mix", where={"alpha": 0.3})
    iqm = stats.aggregate(scores)
    better = stats.improvement(scores, baseline="standard")
    print("\nIQM of v_mix at α = 0.3, 95% stratified bootstrap CIs:")
    for m, row in iqm.iterrows():
        print(f"  {m:>9}: {row.iqm:+.4f} [{row.iqm_lo:+.4f}, {row.iqm_hi:+.4f}]")
    print("P(criterion > Q-learning) on v_mix at α = 0.3:")
    for m, row in better.iterrows():
        print(f"  {m:>9}: {row.p:.2f} [{row.p_lo:.2f}, {row.p_hi:.2f}]")
    return {"summary": summary, "v_mix": per_row, "iqm": iqm, "improvement": better}


if __name__ == "__main__":
    ecjax.host.use_all_cores()  # before any JAX operation: one CPU device per core, which sweep shards over
    main()

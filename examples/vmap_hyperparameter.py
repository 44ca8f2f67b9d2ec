"""vmapping a learner yourself: ``jit(vmap(train))`` over a hyperparameter with ``cfg.replace``.

A config is a pytree whose numeric fields are leaves, so ``cfg.replace(lr=lr)`` inside ``jax.vmap``
gives one agent per value, all in one compiled call (as rejax does). Here: Expected α-Q-learning on
T-Cliff-Walking, over step sizes × α × seeds. ``ecjax.sweeps.sweep`` does the same with
labelled rows, keys per grid point, chunks, devices and saving (``examples/criteria_sweep.py``);
this is the bare version.

    python examples/vmap_hyperparameter.py           # 300,000 steps, 16 seeds
    python examples/vmap_hyperparameter.py --tiny    # the tiny preset's 50,000 steps, 4 seeds
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from ecjax import presets
from ecjax.tabular import qlearning


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tiny", action="store_true", help="seconds: the tiny preset's size, 4 seeds")
    args = p.parse_args(argv)
    size = {} if args.tiny else dict(num_steps=300_000, eval_every=30_000)
    n_seeds = 4 if args.tiny else 16

    cfg = presets.tiny("qlearning", criterion="expected", alpha=0.3, **size)
    keys = jax.random.split(jax.random.key(0), n_seeds)

    # Step sizes × α × seeds, nested vmaps in one compiled call: the innermost runs the seeds.
    # α is an [S] map in the tabular config (α(s)); a constant α is the map filled with it.
    lrs = jnp.asarray([0.05, 0.1, 0.3, 0.9], cfg.lr.dtype)
    alphas = jnp.asarray([0.1, 0.3], cfg.alpha.dtype)

    def one(lr, a, key):
        return qlearning.train(cfg.replace(lr=lr, alpha=jnp.full_like(cfg.alpha, a)), key)

    seeds_ = jax.vmap(one, in_axes=(None, None, 0))
    alphas_ = jax.vmap(seeds_, in_axes=(None, 0, None))
    lrs_ = jax.vmap(alphas_, in_axes=(0, None, None))
    out = jax.jit(lrs_)(lrs, alphas, keys)                    # every leaf [lr, α, seed, ...]
    v_mix = np.asarray(out["v_mix"][..., -1])                  # the exact value at the start, at the end
    print(f"Expected α-QL on T-Cliff-Walking, {cfg.num_steps:,} steps, {n_seeds} seeds; v_mix = exact value at "
          "the start of the exploring policy (mean over seeds):")
    print("  lr     " + "  ".join(f"α = {a:<6g}" for a in np.asarray(alphas)))
    for lr, row in zip(np.asarray(lrs), v_mix):
        print(f"  {lr:<6g} " + "  ".join(f"{v.mean():+.4f}  " for v in row))

    assert v_mix.shape == (len(lrs), len(alphas), n_seeds) and np.all(np.isfinite(v_mix))
    return {"lrs": np.asarray(lrs), "alphas": np.asarray(alphas), "v_mix": v_mix}


if __name__ == "__main__":
    main()

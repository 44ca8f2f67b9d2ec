"""Trained agents as outputs: keep them in a sweep, save them, load them later, and evaluate one.

``sweep(..., keep=("params",))`` returns each agent's final network parameters beside its curves
(``result.agents``, leaves ``[N, ...]`` aligned with the table's rows); ``save`` writes them as
``agents/params.msgpack`` (flax msgpack) inside the results folder and its manifest; ``load(folder,
agents=["params"])`` reads and checks them. A row's own config is rebuilt from the sweep's config and
grid (``ecjax.sweeps.fields.at``), and ``ecjax.play.evaluate`` plays fresh test episodes at any test
exploration. The command line does the same with ``ecjax sweep --keep params``, ``ecjax eval`` and
``ecjax render`` on folders written by ``ecjax sweep``.

    python examples/saved_agent.py                  # α-DDQN on CartPole, 50,000 env steps; results/saved_agent
    python examples/saved_agent.py --tiny           # 4,000 env steps, in a temporary folder (what the tests run)
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import jax
import numpy as np

from ecjax import play, presets
from ecjax.deep import ddqn
from ecjax.sweeps import fields, grid, load, save, sweep
from ecjax.sweeps.stats import ci90


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tiny", action="store_true", help="seconds: 4,000 env steps, in a temporary folder")
    p.add_argument("--out", default="results", help="where the results folder goes (default: results)")
    args = p.parse_args(argv)
    size = dict(num_steps=4_000, eval_every=2_000, eval_steps=100) if args.tiny else dict(num_steps=50_000,
                                                                                           eval_every=10_000)
    seeds, episodes = (2, 8) if args.tiny else (5, 100)

    cfg = presets.tiny("ddqn", alpha=0.1, **size)                 # α-DDQN on CartPole-v1
    g = grid(criterion=["ddqn", "expected", "surrogate"])
    res = sweep(ddqn.train, cfg, g, seeds=seeds, keep=("params",))

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) if args.tiny else Path(args.out)
        folder = save(res, "saved_agent", config=cfg, root=root, overwrite=True)

        # Later, in another session: the table, the metadata and the kept parts, each file verified.
        loaded = load(folder, agents=["params"])
        same = jax.tree.all(jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), res.agents, loaded.agents))
        print(f"{folder.name}: {len(loaded)} agents; kept parts {list(loaded.agents)}; "
              f"loaded parameters equal to the sweep's: {same}")

        # The best agent by its last test return; its config is its grid point's (rows: seeds innermost).
        test = loaded.value("test_return")
        row = int(np.nanargmax(test))
        row_cfg = fields.at(cfg, loaded.grid, row // seeds)
        agent = loaded.agent(row)                                 # {"params": flax params of that row}
        label = ", ".join(f"{k}={v[row]}" for k, v in loaded.id_columns().items())
        print(f"row {row} ({label}): last test return in training {test[row]:.1f}")

        scores = {}
        for eps in (0.0, 0.05, 0.1):                              # test explorations ε (ε-greedy towards π0)
            out = play.evaluate(row_cfg, agent, eps, episodes=episodes, seed=1)
            mean, half = ci90(out["score"])
            scores[eps] = out["score"]
            print(f"  ε = {eps:<4g} {mean:7.1f} ± {half:.1f} over {episodes} episodes")
        print(f"  scale: {out['scale']}")

        obs = np.zeros((1, 4), np.float32)                        # the q-values of a state, by hand
        print(f"  q(s = 0, ·) = {np.round(np.asarray(ddqn.q_values(row_cfg, agent['params'], obs))[0], 3)}")
    assert same, "the loaded parameters differ from the sweep's"
    return {"row": row, "scores": scores, "same": same}


if __name__ == "__main__":
    main()

"""The three learner families, each as one small sweep: shared by the reproducibility suite and the
subprocess scripts that run the same sweeps on forced host devices and in two processes.

The tabular sweep holds 12 agents, the deep ones 6 (2 seeds each).  ``run(fam, **kw)`` runs a family's sweep; on one device the deep families
use chunks of 2, which is each device's block when 2 devices run chunks of 4: the same program per
device, so the same bits (XLA CPU may round differently for other batch widths, see ``sweep``).
"""

import numpy as np

from ecjax.sweeps import axis, grid, sweep

FAMILIES = ("tabular", "ddqn", "ddpg")


def setup(fam: str):
    """``(run, config, grid, seeds, one-device chunk size)`` of a family's sweep."""
    if fam == "tabular":
        from ecjax.envs.cliff import t_cliff_walking
        from ecjax.tabular.qlearning import qlearning_config, train

        mdp, layout = t_cliff_walking(dtype=np.float32)
        cfg = qlearning_config(mdp, lr=0.1, q_init=1.0, num_steps=1_000, eval_every=500, max_episodes=3)
        maps = np.stack([np.full(mdp.num_states, 0.3), layout.prior_alpha()])  # α(s) maps
        return train, cfg, grid(axis("alpha", maps, labels=["0.3", "prior"]), criterion=[0, 1, 2]), 2, None
    if fam == "ddqn":
        from ecjax.deep import ddqn

        cfg = ddqn.ddqn_config("CartPole-v1", num_steps=400, eval_every=200, learning_starts=100, buffer_size=400,
                               eval_envs=1, eval_steps=20, target_period=100, lr=1e-3, alpha=0.2)
        return ddqn.train, cfg, grid(criterion=[0, 1, 2]), 2, 2
    if fam == "ddpg":
        from ecjax.deep import ddpg

        cfg = ddpg.ddpg_config("quadratic_bandit", num_steps=400, eval_every=200, learning_starts=64,
                               buffer_size=400, eval_steps=1, eval_envs=1, max_episode_steps=1, sigma=0.3)
        return ddpg.train, cfg, grid(criterion=[0, 1, 2]), 2, 2
    raise ValueError(fam)


def run(fam: str, devices=None, **kw):
    """The family's sweep: chunks of 2 on one device, of 2 per device on several."""
    train, cfg, g, seeds, chunk = setup(fam)
    if chunk is not None and "chunk_size" not in kw and "pad_to" not in kw:
        kw["chunk_size"] = chunk if devices is None else 2 * chunk
    return sweep(train, cfg, g, seeds=seeds, devices=devices, **kw)


def flat(res) -> dict[str, np.ndarray]:
    """The result's metrics as plain arrays, named for ``np.savez``."""
    return {k: np.asarray(v) for k, v in res.metrics.items()}

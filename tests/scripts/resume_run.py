"""Run by tests/test_resume.py: a chunked tabular sweep, resumable in DIR; writes DIR/final.npz at the end.

Usage: python tests/scripts/resume_run.py DIR [--no-resume]
"""

import sys

import numpy as np

from ecjax.envs.cliff import t_cliff_walking
from ecjax.sweeps import axis, grid, sweep
from ecjax.tabular.qlearning import qlearning_config, train

out_dir = sys.argv[1]
mdp, layout = t_cliff_walking(dtype=np.float32)
maps = np.stack([np.full(mdp.num_states, 0.3), layout.prior_alpha()])
cfg = qlearning_config(mdp, lr=0.1, q_init=1.0, num_steps=40_000, eval_every=10_000, max_episodes=3)
g = grid(axis("alpha", maps, labels=["0.3", "prior"]), criterion=[0, 1, 2])
res = sweep(train, cfg, g, seeds=40, chunk_size=16, resume=None if "--no-resume" in sys.argv else out_dir)
np.savez(f"{out_dir}/final.npz", chunks_run=res.timing["chunks_run"], chunks=res.timing["chunks"],
         **{k.replace(".", "_"): v for k, v in res.metrics.items()})

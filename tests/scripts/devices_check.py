"""Run by tests/test_devices.py in a fresh process: XLA_FLAGS must be set before JAX starts.

Usage: python tests/scripts/devices_check.py N_DEVICES.  Prints one JSON object: for each metric,
whether the sweep sharded over N forced host devices equals the one-device sweep bitwise.
"""

import json
import os
import sys

n_dev = int(sys.argv[1])
os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={n_dev}"

import jax  # noqa: E402
import numpy as np  # noqa: E402

from ecjax.envs.cliff import t_cliff_walking  # noqa: E402
from ecjax.sweeps import axis, grid, sweep  # noqa: E402
from ecjax.tabular.qlearning import qlearning_config, train  # noqa: E402

mdp, layout = t_cliff_walking(dtype=np.float32)
maps = np.stack([np.full(mdp.num_states, 0.3), layout.prior_alpha()])
cfg = qlearning_config(mdp, lr=0.1, q_init=1.0, num_steps=1_000, eval_every=500, max_episodes=3)
g = grid(axis("alpha", maps, labels=["0.3", "prior"]), criterion=[0, 1, 2])
one = sweep(train, cfg, g, seeds=37)                                    # 222 agents on one device
many = sweep(train, cfg, g, seeds=37, devices=n_dev)                     # sharded over n_dev devices
sliced = sweep(train, cfg, g, seeds=37, devices="all", batch_size=5)     # sharded, slices of 5 per device
alone = sweep(train, cfg, grid(axis("alpha", maps[1:], labels=["prior"]), criterion=[1]), seeds=[11], devices=n_dev)
row = one.select(alpha="prior", criterion=1, seed=11)
out = {"devices": len(jax.local_devices())}
for k in ("q", "q_alpha", "v_mix", "episode_returns"):
    out[k] = bool(np.array_equal(one.metrics[k], many.metrics[k]) and np.array_equal(one.metrics[k], sliced.metrics[k])
                  and np.array_equal(alone.metrics[k], row.metrics[k]))
print(json.dumps(out))

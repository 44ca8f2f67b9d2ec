"""Run by tests/test_agents.py in a fresh process: a toy sweep's kept agents on 2 forced host devices.

Usage: python tests/scripts/agents_devices.py OUT      (writes OUT/w.npz)
"""

import os
import sys
from pathlib import Path

os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)  # as tests/conftest.py
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from helpers import ToyConfig, toy_agent_run  # noqa: E402

from ecjax.sweeps import grid, sweep  # noqa: E402

res = sweep(toy_agent_run, ToyConfig(), grid(alpha=[0.1, 0.2, 0.3]), seeds=2, keep=("params", "opt"),
            devices=2, chunk_size=4)
np.savez(Path(sys.argv[1]) / "w.npz", w=res.agents["params"]["dense"]["w"])

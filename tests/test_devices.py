"""The sweep sharded over several devices: the same agents, bitwise, as on one device.

Forced host devices need ``XLA_FLAGS`` before JAX starts, so each check runs in a fresh process.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from ecjax.sweeps import sweep
ROOT = Path(__file__).resolve().parents[1]

SCRIPT = Path(__file__).with_name("scripts") / "devices_check.py"


@pytest.mark.parametrize("n_devices", [2, pytest.param(4, marks=pytest.mark.slow)])
def test_tabular_agents_are_bitwise_the_same_on_forced_host_devices(n_devices):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([sys.executable, str(SCRIPT), str(n_devices)], capture_output=True, text=True, env=env,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out.pop("devices") == n_devices
    assert all(out.values()), out


def test_bad_devices_are_refused_before_compiling():
    run = lambda c, k: jax.random.uniform(k)
    for bad, match in ((len(jax.local_devices()) + 1, "devices"), ("gpu", "devices"), ([0, 1], "devices")):
        with pytest.raises(ValueError, match=match):
            sweep(run, None, None, seeds=2, devices=bad)

"""Test configuration: the exact engine is checked in float64."""

import atexit
import os
import shutil
import sys
import tempfile
from pathlib import Path

import jax
import numpy as np
import pytest

from ecjax import host

jax.config.update("jax_enable_x64", True)
# The experiment scripts (and their shared _timing module) are imported by name, as they import each other.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
# Many tests compile the same program more than once (an agent alone at its sweep's width, a rerun of a row, a
# family's sweep in two files that xdist gives two workers): one compilation cache for the test session (a fresh
# folder that the session's first process makes and removes when it ends; its xdist workers inherit it through
# the environment) compiles each once.  A worker that reads an entry another is still writing gets JAX's warning
# and compiles the program itself.
_SHARED_CACHE = "ECJAX_TEST_XLA_CACHE"
_XLA_CACHE = os.environ.get(_SHARED_CACHE, "")
if not os.path.isdir(_XLA_CACHE):
    _XLA_CACHE = os.environ[_SHARED_CACHE] = tempfile.mkdtemp(prefix="ecjax-test-xla-cache-")
    atexit.register(shutil.rmtree, _XLA_CACHE, ignore_errors=True)
jax.config.update("jax_compilation_cache_dir", _XLA_CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
# The suite runs on one CPU device (tests that need several start their own processes): JAX's backend is
# started here, so that nothing run in-process (ecjax's CLI calls ecjax.host.use_all_cores) can change it.
jax.devices()


def pytest_xdist_auto_num_workers(config):
    """``-n auto``: one worker per core this process may use, at most 4 (``PYTEST_XDIST_AUTO_NUM_WORKERS`` still
    overrides).  Each worker is a JAX process with its own compiled programs, and beyond a few workers the suite is
    bound by its longest file, not by cores."""
    if os.environ.get("PYTEST_XDIST_AUTO_NUM_WORKERS"):
        return None  # xdist's own hook reads it
    return max(1, min(4, host.cpu_cores()))


# The files xdist hands out first (addopts: --dist loadfile --no-loadscope-reorder), longest first by their
# --durations on 2 cores, so that no worker is left with a long file while the other has finished; the rest follow
# in collection order.  A stale order costs only balance.
LONGEST_FIRST = ("test_ddpg.py", "test_reproducibility.py", "test_surrogate_data.py", "test_ddqn.py",
                 "test_sigma_appendix.py", "test_figures.py", "test_examples.py", "test_tabular.py", "test_cli.py",
                 "test_swept_leaves.py", "test_ddqn_levelled.py", "test_dp_core.py", "test_mujoco_kernels.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: a file's tests keep their order


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def random_policy(rng, S, A):
    p = rng.random((S, A)) + 0.05
    return p / p.sum(-1, keepdims=True)

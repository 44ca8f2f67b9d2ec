"""ecjax: a JAX engine for exploration-conscious reinforcement learning experiments.

Shani, Efroni & Mannor, "Exploration Conscious Reinforcement Learning Revisited", ICML 2019.

* :mod:`ecjax.dp`: the exact engine (finite MDPs, M_α, M_σ, the tradeoff bounds).
* :mod:`ecjax.envs`: T-Cliff-Walking and the paper's small MDPs.
* :mod:`ecjax.sweeps`: the one-call sweep over seeds × grids, and results on disk.
"""

from ecjax import dp, envs, sweeps
from ecjax.sweeps import SweepResult, grid, sweep, zipped

__version__ = "0.1.0"
__all__ = ["dp", "envs", "sweeps", "sweep", "grid", "zipped", "SweepResult"]

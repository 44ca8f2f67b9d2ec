"""Environments: exact tabular MDPs (T-Cliff-Walking, the paper's appendix examples)."""

from ecjax.envs.cliff import CliffLayout, t_cliff_walking
from ecjax.envs import paper_examples

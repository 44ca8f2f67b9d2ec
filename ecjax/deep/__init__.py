"""Deep exploration-conscious learners: α-DDQN (gymnax MinAtar, classic control, one-hot MDPs)."""

from ecjax.deep import ddqn, networks, replay
from ecjax.deep.ddqn import DDQNConfig, ddqn_config

__all__ = ["ddqn", "networks", "replay", "DDQNConfig", "ddqn_config"]

"""Deep exploration-conscious learners: α-DDQN (gymnax MinAtar, classic control, one-hot MDPs) and σ-DDPG (Brax)."""

from ecjax.deep import ddpg, ddqn, networks, replay
from ecjax.deep.ddpg import DDPGConfig, ddpg_config
from ecjax.deep.ddqn import DDQNConfig, ddqn_config

__all__ = ["ddpg", "ddqn", "networks", "replay", "DDPGConfig", "ddpg_config", "DDQNConfig", "ddqn_config"]

"""A :class:`~ecjax.dp.mdp.FiniteMDP` as a gymnax environment with one-hot observations.

It lets the deep learners (α-DDQN) run on the very MDP the exact engine solves,
so their greedy policies can be compared with π*_α.  Rewards are ``r(s, a)``,
next states are drawn from ``P(·|s, a)``, episodes terminate at terminal states
and are truncated after ``max_steps_in_episode`` steps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from ecjax import _checks
from ecjax.dp.mdp import FiniteMDP, check_mdp
from ecjax.envs.gym import import_gymnax

import_gymnax()
from gymnax.environments import environment, spaces  # noqa: E402  (after import_gymnax: see its doc)


@struct.dataclass
class EnvState(environment.EnvState):
    s: jax.Array
    time: int


@struct.dataclass
class EnvParams(environment.EnvParams):
    max_steps_in_episode: int = 200


class FiniteMDPEnv(environment.Environment[EnvState, EnvParams]):
    def __init__(self, mdp: FiniteMDP, name: str = "FiniteMDP", max_steps_in_episode: int = 200):
        check_mdp(mdp)
        _checks.check_positive_int("max_steps_in_episode", max_steps_in_episode)
        super().__init__()
        self.mdp = mdp
        self._name = name
        self._max_steps = max_steps_in_episode

    @property
    def default_params(self) -> EnvParams:
        return EnvParams(max_steps_in_episode=self._max_steps)

    def step_env(self, key, state, action, params):
        mdp = self.mdp
        s_next = jax.random.choice(key, mdp.num_states, p=mdp.P[state.s, action])
        reward = mdp.r[state.s, action].astype(jnp.float32)
        state = EnvState(s=s_next, time=state.time + 1)
        terminated = mdp.terminal[s_next]
        return self.get_obs(state), state, reward, terminated, {"discount": 1.0 - terminated.astype(jnp.float32)}

    def reset_env(self, key, params):
        state = EnvState(s=jax.random.choice(key, self.mdp.num_states, p=self.mdp.p0), time=0)
        return self.get_obs(state), state

    def get_obs(self, state, params=None, key=None):
        return jax.nn.one_hot(state.s, self.mdp.num_states, dtype=jnp.float32)

    def is_terminated(self, state, params):
        return self.mdp.terminal[state.s]

    @property
    def name(self) -> str:
        return self._name

    @property
    def num_actions(self) -> int:
        return self.mdp.num_actions

    def action_space(self, params=None):
        return spaces.Discrete(self.mdp.num_actions)

    def observation_space(self, params):
        return spaces.Box(0.0, 1.0, (self.mdp.num_states,), jnp.float32)

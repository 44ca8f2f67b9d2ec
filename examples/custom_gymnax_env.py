"""Your own gymnax environment with DDQN, Expected α-DDQN and Surrogate α-DDQN, in one sweep.

The env is a bridge: a 2 × N grid, start bottom-left, goal bottom-right (+1). The bottom row runs
along a cliff: "down" from it falls (−1, the episode ends). Walking the bottom row is the shortest
way, and the riskiest for an agent that keeps exploring; the top row is two steps longer and safe.
Any gymnax ``Environment`` works the same way: ``ddqn_config(env_instance, ...)`` takes it, with
its ``default_params`` (``max_steps_in_episode`` is the time limit, a truncation the learner
bootstraps through).

    python examples/custom_gymnax_env.py           # 60,000 env steps, 4 seeds per criterion (minutes)
    python examples/custom_gymnax_env.py --tiny    # 4,000 env steps, 1 seed (what the test suite runs)

At full size (commit aa51cdb, 2-core CPU) the training return, played at ε = α = 0.2 over each agent's last
block, was 0.49 ± 0.01 for DDQN, 0.85 ± 0.01 for Expected and 0.83 ± 0.02 for Surrogate α-DDQN (mean ± 90%
t-interval over 4 seeds): the exploration-conscious learners score higher while they explore. Tested at
ε = 0.001: DDQN 0.99 ± 0.01, Expected 1.00 ± 0, Surrogate 0.25 ± 0.59 (its greedy policy failed in some seeds).
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from gymnax.environments import environment, spaces

from ecjax import presets
from ecjax.deep import ddqn
from ecjax.sweeps import grid, sweep

RIGHT, LEFT, UP, DOWN = range(4)


@struct.dataclass
class State(environment.EnvState):
    row: jax.Array
    col: jax.Array
    time: int


@struct.dataclass
class Params(environment.EnvParams):
    max_steps_in_episode: int = 40


class Bridge(environment.Environment[State, Params]):
    """gymnax's explicit-state API: pure ``step_env`` and ``reset_env``; gymnax's ``step`` adds the
    time limit and the auto-reset (and keeps the last observation in ``info["final_observation"]``)."""

    def __init__(self, length: int = 6):
        super().__init__()
        self.length = length

    @property
    def default_params(self) -> Params:
        return Params()

    def step_env(self, key, state, action, params):
        col = jnp.clip(state.col + jnp.where(action == RIGHT, 1, 0) - jnp.where(action == LEFT, 1, 0),
                       0, self.length - 1)
        row = jnp.where(action == UP, 0, jnp.where(action == DOWN, 1, state.row))
        fell = (state.row == 1) & (action == DOWN)
        goal = (row == 1) & (col == self.length - 1) & ~fell
        reward = jnp.where(goal, 1.0, 0.0) - jnp.where(fell, 1.0, 0.0)
        state = State(row=row, col=jnp.where(fell, state.col, col), time=state.time + 1)
        terminated = goal | fell
        return self.get_obs(state), state, reward.astype(jnp.float32), terminated, {}

    def reset_env(self, key, params):
        state = State(row=jnp.int32(1), col=jnp.int32(0), time=0)
        return self.get_obs(state), state

    def get_obs(self, state, params=None, key=None):
        # One-hot row and column: an MLP learns this grid in a few thousand steps.
        return jnp.concatenate([jax.nn.one_hot(state.row, 2), jax.nn.one_hot(state.col, self.length)])

    @property
    def name(self) -> str:
        return "Bridge"

    @property
    def num_actions(self) -> int:
        return 4

    def action_space(self, params=None):
        return spaces.Discrete(4)

    def observation_space(self, params):
        return spaces.Box(0.0, 1.0, (2 + self.length,), jnp.float32)


def scripted_check(env: Bridge) -> float:
    """Walks the bottom row to the goal: the env's own dynamics, before any learning."""
    params = env.default_params
    obs, state = env.reset(jax.random.key(0), params)
    total = 0.0
    for _ in range(env.length - 1):
        obs, state, r, terminated, truncated, info = env.step(jax.random.key(1), state, RIGHT, params)
        total += float(r)
    assert bool(terminated) and total == 1.0, "walking right along the bottom row must reach the goal"
    return total


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tiny", action="store_true", help="seconds: 4,000 env steps, 1 seed")
    p.add_argument("--alpha", type=float, default=0.2)
    args = p.parse_args(argv)

    env = Bridge()
    print(f"scripted walk along the cliff: return {scripted_check(env):g}")
    # presets.tiny gives a small, checked α-DDQN config; env= swaps CartPole for ours, the rest overrides.
    size = dict(num_steps=4_000, eval_every=2_000, learning_starts=500) if args.tiny else \
        dict(num_steps=60_000, eval_every=10_000, learning_starts=1_000, eps_start=1.0, eps_anneal_steps=10_000)
    cfg = presets.tiny("ddqn", env=env, alpha=args.alpha, eval_steps=100, **size)
    seeds = 1 if args.tiny else 4
    # common_random_numbers: at a seed the three criteria start from the same network and env randomness.
    res = sweep(ddqn.train, cfg, grid(criterion=["ddqn", "expected", "surrogate"]), seeds=seeds,
                common_random_numbers=("criterion",))

    print(f"\n{cfg.num_steps:,} env steps per agent, α = ε = {args.alpha}; returns in [−1, 1]")
    summary = res.summary(["train_return", "test_return"], at="last:1")
    print(summary.to_string(index=False))
    test = res.value("test_return")                 # one number per row: the last test (ε = eval_eps)
    assert np.all(np.isfinite(test)) and np.all(np.abs(test) <= 1.0), test
    return {"criteria": list(summary["criterion"]), "test_return": test}


if __name__ == "__main__":
    main()

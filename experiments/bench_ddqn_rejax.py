"""rejax 0.1.3's DQN (double Q) on Breakout-MinAtar, vmapped over seeds: the baseline of ``bench_ddqn.py``.

Runs in its own virtual environment (rejax 0.1.3 needs gymnax < 1.0, ecjax pins gymnax 1.0.1):

    python3 -m venv .venv-rejax
    .venv-rejax/bin/pip install rejax==0.1.3 'gymnax<1.0' jax==0.10.2 jaxlib==0.10.2 six
    .venv-rejax/bin/python experiments/bench_ddqn_rejax.py --agents 1 8 --steps 5000

Prints one JSON object: agent-env-steps per second at each agent count.  The settings
mirror ``bench_ddqn.py``'s shared setting: MLP (64, 64) ReLU on the flattened frame, one
gradient step per env step, batch 32, buffer 10,000, 1,000 steps before learning, target
copied every 1,000 steps, Adam 1e-4, ε 1 -> 0.01 over the first 10%, gradient clip 10.
Its evaluation callback is replaced by a no-op, as ecjax's evaluation is cut to one step.
"""

from __future__ import annotations

import argparse
import json

import jax.numpy as jnp
from _timing import time_agents


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agents", type=int, nargs="+", default=[1, 8, 32, 128])
    p.add_argument("--steps", type=int, default=5_000)
    p.add_argument("--repeats", type=int, default=2, help="timed calls after an untimed one; the fastest counts")
    a = p.parse_args(argv)
    if a.repeats < 1:
        p.error(f"argument --repeats must be >= 1; got {a.repeats}")
    if a.steps < 1_001 or min(a.agents) < 1:
        p.error("--steps must exceed the 1,000 warm-up steps and --agents must be >= 1")
    from rejax import DQN

    algo = DQN.create(
        env="Breakout-MinAtar", agent_kwargs={"activation": "relu"}, total_timesteps=a.steps, eval_freq=a.steps,
        skip_initial_evaluation=True, num_envs=1, buffer_size=10_000, fill_buffer=1_000, batch_size=32,
        learning_rate=1e-4, target_update_freq=1_000, polyak=0.0, eps_start=1.0, eps_end=0.01,
        exploration_fraction=0.1, max_grad_norm=10.0, ddqn=True, gamma=0.99,
    )
    algo = algo.replace(eval_callback=lambda algo, ts, rng: jnp.zeros(()))
    out = {"library": "rejax 0.1.3", "steps": a.steps, "agent_steps_per_s": {}, "compile_s": {}}
    time_agents(algo, a.agents, a.steps, out, a.repeats)
    print(json.dumps(out))


if __name__ == "__main__":
    main()

"""rejax 0.1.3's TD3 set up as DDPG on a Brax env, vmapped over seeds: the baseline of ``bench_ddpg.py``.

Runs in its own virtual environment (rejax 0.1.3 needs gymnax < 1.0, ecjax pins gymnax 1.0.1):

    python3 -m venv .venv-rejax
    .venv-rejax/bin/pip install rejax==0.1.3 'gymnax<1.0' jax==0.10.2 jaxlib==0.10.2 six \
        brax==0.14.2 mujoco==4.0.1 mujoco-mjx==3.17.0
    .venv-rejax/bin/python experiments/bench_ddpg_rejax.py --env inverted_pendulum --agents 1 10 --steps 1000

Prints one JSON object: agent-env-steps per second (and compile seconds) at each agent count.
"DDPG" in rejax's TD3: ``policy_delay=1``, ``target_noise=0``, ``target_noise_clip=0``; its twin
critics are hard-coded (``num_critics=1`` fails), so it trains two critics where DDPG trains one.
The rest mirrors ``bench_ddpg.py``'s shared setting: 64-64 ReLU actor and critic without layer norm,
observation normalisation, one gradient step per env step, batch 64, the same buffer and warm-up,
Polyak τ 0.01 at every step, Gaussian noise 0.2, Adam (one rate for both nets in rejax: 1e-3).
Its evaluation callback is replaced by a no-op, as ecjax's evaluation is cut to one step.
"""

from __future__ import annotations

import argparse
import json

import jax.numpy as jnp
from _timing import time_agents


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="inverted_pendulum")
    p.add_argument("--backend", default="spring")
    p.add_argument("--agents", type=int, nargs="+", default=[1, 10, 100, 300])
    p.add_argument("--steps", type=int, default=1_000)
    p.add_argument("--learning-starts", type=int, default=250)
    p.add_argument("--buffer-size", type=int, default=10_000)
    p.add_argument("--repeats", type=int, default=2, help="timed calls after an untimed one; the fastest counts")
    a = p.parse_args(argv)
    if a.repeats < 1:
        p.error(f"argument --repeats must be >= 1; got {a.repeats}")
    if a.steps <= a.learning_starts or min(a.agents) < 1:
        p.error("--steps must exceed --learning-starts and --agents must be >= 1")
    from rejax import TD3

    algo = TD3.create(
        env=f"brax/{a.env}", env_params={"backend": a.backend}, total_timesteps=a.steps, eval_freq=a.steps,
        skip_initial_evaluation=True, num_envs=1, buffer_size=a.buffer_size, fill_buffer=a.learning_starts,
        batch_size=64, learning_rate=1e-3, polyak=0.99, target_update_freq=1, gamma=0.99,
        exploration_noise=0.2, target_noise=0.0, target_noise_clip=0.0, policy_delay=1, num_epochs=1,
        normalize_observations=True, actor_kwargs={"activation": "relu"}, critic_kwargs={"activation": "relu"},
    )
    algo = algo.replace(eval_callback=lambda algo, ts, rng: jnp.zeros(()))
    out = {"library": "rejax 0.1.3", "env": a.env, "backend": a.backend, "steps": a.steps,
           "agent_steps_per_s": {}, "compile_s": {}}
    time_agents(algo, a.agents, a.steps, out, a.repeats)
    print(json.dumps(out))


if __name__ == "__main__":
    main()

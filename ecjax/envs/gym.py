"""Pixel and classic-control environments for the deep learners, through ``gymnax``'s explicit-state API.

``make(name)`` returns ``(env, params)`` with gymnax's pure functions
``env.reset(key, params) -> (obs, state)`` and
``env.step(key, state, action, params) -> (obs, state, reward, terminated, truncated, info)``.
gymnax resets an episode inside ``step``; the observation that ended it is
``info["final_observation"]``, which is what a transition must store as s'.
``terminated`` (the game ended: no bootstrap) and ``truncated`` (the time limit
``params.max_steps_in_episode``: bootstrap) come apart, unlike the paper's code.

The MinAtar games are the paper's choice at CPU scale: games where a wrong move
ends a life (Section 6.2).  ``"T-Cliff-Walking"`` is the tabular MDP of Section 6.1
with one-hot observations (:class:`~ecjax.envs.finite_env.FiniteMDPEnv`), so a deep
learner can be checked against the exact DP engine.
"""

from __future__ import annotations

from typing import Any

MINATAR = ("Breakout-MinAtar", "Asterix-MinAtar", "Freeway-MinAtar", "SpaceInvaders-MinAtar")
CLASSIC = ("CartPole-v1", "Acrobot-v1", "MountainCar-v0")
TABULAR = ("T-Cliff-Walking",)
NAMES = MINATAR + CLASSIC + TABULAR


def check_name(name: Any) -> str:
    if not isinstance(name, str) or name not in NAMES:
        raise ValueError(f"argument 'env' must be one of {list(NAMES)}; got {name!r}")
    return name


# Env parameters that gymnax derives once from others and then reads instead of them: a sweep
# over one side alone would change nothing (CartPole's step never reads masscart) or half the physics.
_DERIVED = {
    "CartPole-v1": (("total_mass", ("masscart", "masspole"), lambda p: p.masscart + p.masspole),
                    ("polemass_length", ("masspole", "length"), lambda p: p.masspole * p.length)),
}


def check_params(name: str, params: Any) -> None:
    """Refuses env params whose derived fields disagree with their sources (see ``_DERIVED``)."""
    import numpy as np

    from ecjax import _checks

    if not _checks.is_concrete(params):
        return
    for field, sources, derive in _DERIVED.get(name, ()):
        have, want = np.asarray(getattr(params, field), np.float64), np.asarray(derive(params), np.float64)
        if not np.allclose(have, want, rtol=1e-6, atol=0.0):
            raise ValueError(
                f"argument 'env_params.{field}' is {have.tolist()}, but {name} derives it from "
                f"{' and '.join(sources)} ({want.tolist()}), and its step reads {field}, not them: set (or sweep, "
                f"with zipped(...)) {field} together with {', '.join(sources)}")


def make(name: str, **kwargs) -> tuple[Any, Any]:
    """``(env, params)`` for a supported game (see :data:`NAMES`); ``kwargs`` go to the env's constructor."""
    check_name(name)
    if name in TABULAR:
        from ecjax.envs.cliff import t_cliff_walking
        from ecjax.envs.finite_env import FiniteMDPEnv

        import numpy as np

        mdp, _ = t_cliff_walking(**{"dtype": np.float32, **kwargs})
        env = FiniteMDPEnv(mdp, name=name)
        return env, env.default_params
    import gymnax  # imported here: the tabular half of ecjax does not need it

    return gymnax.make(name, **kwargs)


def binary_observations(name: str) -> bool:
    """MinAtar and one-hot observations are 0/1: a replay buffer can hold them as ``uint8`` (4x less memory)."""
    return name in MINATAR or name in TABULAR

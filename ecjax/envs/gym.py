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

import importlib
import importlib.util
import sys
import types
from typing import Any

from ecjax import _keys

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


_MADE: dict[tuple, tuple[Any, Any]] = {}


def make(name: str, **kwargs) -> tuple[Any, Any]:
    """``(env, params)`` for a supported game (see :data:`NAMES`); ``kwargs`` go to the env's constructor.

    Made once per process for a name and kwargs of plain values (numbers, strings, tuples of them): configs of
    one game then hold the same env object, and ``jax.jit``, which compares a config's static fields with ``==``
    (gymnax envs compare by identity), reuses the program traced for the first instead of tracing it again.
    gymnax envs are stateless (their state and params are arguments), so sharing one changes no number.
    """
    check_name(name)
    kwargs_key = _keys.kwargs_key(kwargs)
    if kwargs_key is None:
        return _make(name, **kwargs)
    key = (name, kwargs_key)
    if key not in _MADE:
        _MADE[key] = _make(name, **kwargs)
    return _MADE[key]


def _make(name: str, **kwargs) -> tuple[Any, Any]:
    if name in TABULAR:
        from ecjax.envs.cliff import t_cliff_walking
        from ecjax.envs.finite_env import FiniteMDPEnv

        import numpy as np

        mdp, _ = t_cliff_walking(**{"dtype": np.float32, **kwargs})
        env = FiniteMDPEnv(mdp, name=name)
        return env, env.default_params
    return import_gymnax().make(name, **kwargs)


def binary_observations(name: str) -> bool:
    """MinAtar and one-hot observations are 0/1: a replay buffer can hold them as ``uint8`` (4x less memory)."""
    return name in MINATAR or name in TABULAR


# What gymnax imports only to draw frames (its ``render`` methods): seaborn and pyplot
# are 1.5 s of gymnax's 1.9 s import, paid by every process that makes a config.
_PLOTTING = ("seaborn", "matplotlib.pyplot")


def import_gymnax():
    """``import gymnax``, with the plotting modules it imports at its top deferred to their first use.

    gymnax's package imports every environment, and its Pong, Catch and Rooms modules
    import ``seaborn`` and ``matplotlib.pyplot`` for their ``render`` methods alone.
    Those two, unless already imported, are stood in for in ``sys.modules`` by stand-ins
    (:class:`DeferredModule`) that import the real module at their first attribute access,
    so rendering and a later ``import seaborn`` behave as before: only the import time
    changes.  The tabular half of ecjax never calls this.
    """
    if "gymnax" not in sys.modules:
        for name in _PLOTTING:
            if name not in sys.modules and importlib.util.find_spec(name) is not None:
                DeferredModule.install(name)
    import gymnax

    return gymnax


class DeferredModule(types.ModuleType):
    """Stands in ``sys.modules`` for a module not imported yet; its first attribute access imports it.

    (:class:`importlib.util.LazyLoader` does not do here: on Python 3.11 the ``import``
    statement reads the module's ``__spec__``, which loads a lazy module at once.)
    """

    @classmethod
    def install(cls, name: str) -> None:
        stand_in = cls(name)
        sys.modules[name] = stand_in
        parent, _, child = name.rpartition(".")
        if parent:
            setattr(sys.modules[parent], child, stand_in)

    def __getattr__(self, attr: str):
        return getattr(self._load(), attr)

    def __dir__(self):
        return dir(self._load())

    def _load(self) -> types.ModuleType:
        module = self.__dict__.get("_deferred_module")
        if module is None:
            if sys.modules.get(self.__name__) is self:
                del sys.modules[self.__name__]
            module = importlib.import_module(self.__name__)
            self.__dict__["_deferred_module"] = module
        return module

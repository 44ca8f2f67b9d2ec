"""A trained agent played again, whatever its learner: test episodes with a chosen exploration, one recorded episode.

The agent is ``{part: state dict}``, as ``sweep(keep=...)`` and ``load`` give it (``result.agent(row)``);
``config`` is its row's config (:func:`ecjax.sweeps.fields.at`).  Each family is tested with its own
test exploration, the paper's:

* α-DDQN: ε-greedy towards π0 with ε = ``explore`` (its training curves' ``test_return`` uses ``eval_eps``);
* σ-DDPG: μ + N(0, σ'²) with σ' = ``explore`` (0, noise-free, is its "Test");
* tabular α-Q-learning: the mixture π^β(π̂, π0) with β = ``explore`` (0 is the greedy policy π̂).

``ecjax eval`` and ``ecjax render`` are built on :func:`evaluate` and :func:`rollout`::

    res = load("results/b")
    out = play.evaluate(cfg, res.agent(3), explore=0.001, episodes=100)
    out["score"]        # [100] one score per episode; out["scale"] says what a score is
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import jax
import numpy as np

from ecjax import _checks


@dataclasses.dataclass(frozen=True)
class Family:
    """What playing a learner's agent needs."""

    name: str                  # the experiment family ("ddqn", "ddpg", "tabular")
    symbol: str                # its test exploration ("ε", "σ'", "β")
    needs: tuple[str, ...]     # the parts of the final state its policy reads
    upper: float               # the largest test exploration (ε, β <= 1; σ' unbounded)


def family(config: Any) -> Family:
    """The family of a learner's config; ``ValueError`` for a config of no learner here."""
    from ecjax.deep import ddpg, ddqn
    from ecjax.tabular import qlearning

    if isinstance(config, ddqn.DDQNConfig):
        return Family("ddqn", "ε", ("params",), 1.0)
    if isinstance(config, ddpg.DDPGConfig):
        return Family("ddpg", "σ'", ("actor", "obs_stats"), np.inf)
    if isinstance(config, qlearning.QLearningConfig):
        return Family("tabular", "β", ("q",), 1.0)
    raise ValueError(f"argument 'config': a {type(config).__name__} is not a config of ecjax's learners "
                     "(DDQNConfig, DDPGConfig, QLearningConfig)")


def default_explore(config: Any) -> float:
    """The test exploration a family's training curves use: ``eval_eps``, σ' = 0, β = 0."""
    return float(np.asarray(config.eval_eps)) if family(config).name == "ddqn" else 0.0


def check(config: Any, agent: Mapping[str, Any], explore: Any, name: str = "argument 'explore'") -> Family:
    """Refuses an agent without the parts its policy needs, or a test exploration out of range (``name``
    is how the message calls it: ``--beta`` for the command line)."""
    fam = family(config)
    missing = [p for p in fam.needs if p not in agent]
    if missing:
        raise ValueError(f"argument 'agent' lacks the part(s) {missing} a {fam.name} policy reads; sweep with "
                         f"keep={fam.needs} (ecjax sweep --keep {','.join(fam.needs)})")
    x = _number(explore)
    if not (np.isfinite(x) and 0.0 <= x <= fam.upper):  # σ' = inf would clip every action to a bound
        allowed = f"[0, {fam.upper:g}]" if np.isfinite(fam.upper) else "[0, inf)"
        raise ValueError(f"{name} ({fam.symbol}) must be a number in {allowed}; got {explore!r}")
    return fam


def _number(x: Any) -> float:
    """``x`` as a float; NaN where it is not one real number (a bool, a string, an array)."""
    if isinstance(x, (bool, np.bool_, str)) or np.ndim(x) != 0:
        return np.nan
    try:
        return float(x)
    except (TypeError, ValueError):
        return np.nan


def evaluate(config: Any, agent: Mapping[str, Any], explore: float, episodes: int = 100, seed: int = 0,
             max_steps: int | None = None) -> dict[str, Any]:
    """``episodes`` fresh test episodes of the agent at test exploration ``explore``.

    Returns ``score [episodes]`` and ``ended [episodes]`` (numpy; False where ``max_steps`` cut an
    episode), ``scale`` (one line: what a score is), and for tabular agents ``exact`` (the exact value
    of the test policy, on the score's scale) and ``optimal`` (v* at the start).
    """
    fam = check(config, agent, explore)
    _checks.check_seed(seed)
    _check_count("episodes", episodes)
    _check_count("max_steps", max_steps, optional=True)
    key = jax.random.key(seed)
    if fam.name == "ddqn":
        from ecjax.deep import ddqn

        cap = int(max_steps or config.env_params.max_steps_in_episode)
        out = _jit(ddqn.play, 3, 5)(config, agent["params"], key, episodes, explore, cap)
        scale = (f"undiscounted game score of {config.env_name} per episode (test_return's scale), each episode to "
                 f"the game's end or {cap} steps")
        return {**_numpy(out), "scale": scale}
    if fam.name == "ddpg":
        from ecjax.deep import ddpg

        cap = int(max_steps or config.max_episode_steps)
        out = _jit(ddpg.play, 4, 6)(config, agent["actor"], agent["obs_stats"], key, episodes,
                                                         explore, cap)
        return {**_numpy(out), "scale": f"undiscounted return per episode of at most {cap} steps (test_return's scale)"}
    return _tabular(config, agent, explore, episodes, key, max_steps)


def _tabular(config, agent, explore, episodes, key, max_steps) -> dict[str, Any]:
    from ecjax.tabular import play

    cap = int(max_steps or config.max_episode_steps or 1_000)
    pi, exact, optimal = _jit(play.test_policy)(config, _tables(agent), explore)
    exact, optimal = float(exact), float(optimal)
    out = _numpy(_jit(play.play, 3, 4)(config, pi, key, episodes, cap))
    scale = (f"discounted return from the start (γ = {float(config.mdp.gamma):g}; train_return's scale), "
             f"episodes of at most {cap} steps; exact value of this policy {exact:.6g}, v* = {optimal:.6g}")
    return {**out, "scale": scale, "exact": exact, "optimal": optimal}


_JITTED: dict = {}


def _jit(fn, *static: int):
    """One ``jax.jit`` per function (its compiled programs cached across calls)."""
    if (fn, static) not in _JITTED:
        _JITTED[fn, static] = jax.jit(fn, static_argnums=static)
    return _JITTED[fn, static]


def rollout(config: Any, agent: Mapping[str, Any], explore: float, seed: int = 0, steps: int | None = None
            ) -> dict[str, Any]:
    """One recorded episode, cut at its end (numpy arrays, or the task's states for Brax).

    ``obs [T + 1, ...]`` (α-DDQN), ``state`` (tabular: ``[T + 1]`` state indices; σ-DDPG: the task's
    states after each step, a pytree of ``[T, ...]``, and ``first``, the reset state), ``reward [T]``.
    """
    fam = check(config, agent, explore)
    _checks.check_seed(seed)
    _check_count("steps", steps, optional=True)
    key = jax.random.key(seed)
    if fam.name == "ddqn":
        from ecjax.deep import ddqn

        T = int(steps or config.env_params.max_steps_in_episode)
        out = _jit(ddqn.rollout, 4)(config, agent["params"], key, explore, T)
    elif fam.name == "ddpg":
        from ecjax.deep import ddpg

        T = int(steps or config.max_episode_steps)
        out = _jit(ddpg.rollout, 5)(config, agent["actor"], agent["obs_stats"], key, explore, T)
    else:
        from ecjax.tabular import play

        T = int(steps or config.max_episode_steps or 200)
        out = _jit(play.rollout, 3)(config, _jit(play.policy)(config, _tables(agent), explore), key, T)
    out = jax.device_get(out)
    done = np.asarray(out["done"])
    n = int(np.argmax(done)) + 1 if done.any() else done.size  # the steps of the first episode
    cut = {k: np.asarray(out[k])[:n] for k in ("reward", "done", "action") if k in out}
    if fam.name == "ddqn":
        cut["obs"] = np.asarray(out["obs"])[: n + 1]
    elif fam.name == "tabular":
        cut["state"] = np.asarray(out["state"])[: n + 1]
    else:
        cut["state"], cut["first"] = jax.tree.map(lambda x: x[:n], out["state"]), out["first"]
    return cut


def _tables(agent: Mapping[str, Any]) -> dict[str, Any]:
    """A tabular agent's ``q`` (and ``q_alpha``): all its policy reads."""
    return {k: agent[k] for k in ("q", "q_alpha") if k in agent}


def _numpy(out: Mapping[str, Any]) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in out.items()}


def _check_count(name: str, value: Any, optional: bool = False) -> None:
    if optional and value is None:
        return
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"argument '{name}' must be a positive integer{' or None' if optional else ''}; got {value!r}")

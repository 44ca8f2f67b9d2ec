"""Tiny presets: one small, checked config per learner family, ready for ``train(config, key)``.

    from ecjax import presets
    cfg = presets.tiny("ddqn", alpha=0.1, criterion="surrogate")
    curves = jax.jit(presets.train("ddqn"))(cfg, jax.random.key(0))

Each preset is sized to run end to end (build, compile, train) in well under a minute on a 2-core
CPU, so examples and tests can use the real learners without waiting: it is a smoke-size run, not a
study (its curves are short and noisy).  ``overrides`` are the family's builder arguments
(:func:`ecjax.tabular.qlearning.qlearning_config`, :func:`ecjax.deep.ddqn.ddqn_config`,
:func:`ecjax.deep.ddpg.ddpg_config`); they replace the preset's values.  ``tiny("ddpg",
env="inverted_pendulum")`` is a Brax task at a small size too (2,000 env steps, episodes of up to 100 steps;
about a minute here, almost all of it compiling Brax's physics).

=========  ================================================  ==========================================
family     task                                              size
=========  ================================================  ==========================================
qlearning  T-Cliff-Walking (default layout, γ = 0.99), exact  50,000 steps, an exact evaluation every
           evaluation with the DP engine                     5,000
ddqn       CartPole-v1 (an MLP 64-64)                        10,000 env steps on 4 envs, evaluated every
                                                             5,000
ddpg       quadratic_bandit (the optimum is the target)      3,000 env steps on 4 envs, evaluated every
                                                             1,000
=========  ================================================  ==========================================
"""

from __future__ import annotations

from typing import Any, Callable

FAMILIES = ("qlearning", "ddqn", "ddpg")

# The preset sizes: builder arguments of each family (what `tiny` passes unless overridden).
_TINY: dict[str, dict[str, Any]] = {
    "qlearning": dict(alpha=0.1, lr=0.5, num_steps=50_000, eval_every=5_000, max_episode_steps=200,
                      max_episodes=200),
    "ddqn": dict(env="CartPole-v1", alpha=0.1, lr=1e-3, num_steps=10_000, num_envs=4, eval_every=5_000,
                 learning_starts=500, buffer_size=5_000, batch_size=32, train_every=1, target_period=500,
                 eval_envs=4, eval_steps=200),
    "ddpg": dict(env="quadratic_bandit", sigma=0.2, num_steps=3_000, num_envs=4, eval_every=1_000,
                 learning_starts=200, buffer_size=3_000, batch_size=32, eval_envs=2, eval_steps=2),
}
# A Brax task in the ddpg preset (tiny("ddpg", env="inverted_pendulum")): episodes of up to 100 steps,
# tested over 100 steps each, so a test episode ends inside an evaluation (the bandit's 2 steps would not).
_TINY_BRAX = dict(num_steps=2_000, eval_every=1_000, learning_starts=200, buffer_size=2_000, max_episode_steps=100,
                  eval_steps=100)


def _check_family(family: Any) -> str:
    if not isinstance(family, str) or family not in FAMILIES:
        raise ValueError(f"argument 'family' must be one of {list(FAMILIES)}; got {family!r}")
    return family


def settings(family: str, **overrides: Any) -> dict[str, Any]:
    """The builder arguments ``tiny(family, **overrides)`` uses: the preset's (for a Brax task in the ddpg
    preset, its Brax sizes), then ``overrides``."""
    from ecjax.envs.control import BRAX

    brax = _TINY_BRAX if family == "ddpg" and overrides.get("env") in BRAX else {}
    return {**_TINY[_check_family(family)], **brax, **overrides}


def tiny(family: str, **overrides: Any):
    """A checked config of ``family`` (one of :data:`FAMILIES`) at the preset's small size; pass it to
    ``train(family)(config, key)``.

    ``overrides`` are the family's builder arguments (for ``"qlearning"`` also ``gamma`` and
    ``layout`` of T-Cliff-Walking); unknown ones are refused by the builder, naming the valid ones.
    """
    kw = settings(family, **overrides)
    if family == "qlearning":
        from ecjax.envs.cliff import DEFAULT_LAYOUT, t_cliff_walking
        from ecjax.tabular.qlearning import qlearning_config

        mdp, _ = t_cliff_walking(gamma=kw.pop("gamma", 0.99), layout=kw.pop("layout", DEFAULT_LAYOUT))
        return qlearning_config(mdp, **kw)
    if family == "ddqn":
        from ecjax.deep.ddqn import ddqn_config

        return ddqn_config(kw.pop("env"), **kw)
    from ecjax.deep.ddpg import ddpg_config

    return ddpg_config(kw.pop("env"), **kw)


def train(family: str) -> Callable:
    """The family's jittable ``train(config, key) -> curves``."""
    _check_family(family)
    if family == "qlearning":
        from ecjax.tabular import qlearning as module
    elif family == "ddqn":
        from ecjax.deep import ddqn as module
    else:
        from ecjax.deep import ddpg as module
    return module.train

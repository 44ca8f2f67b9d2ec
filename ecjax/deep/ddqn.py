"""DDQN, Expected α-DDQN and Surrogate α-DDQN (the appendix boxes), in one jittable ``train``.

Read top to bottom: the config, the exploration schedule, one acting step (the
boxes' first five lines), one update (their last five), the evaluation, and
``train``: one ``lax.scan`` over evaluation blocks, each a scan over units of
``train_every`` acting steps followed by one gradient step.

The three learners differ only where :mod:`ecjax.criterion` says:

* the action stored with a transition: ``a_env`` (DDQN, Expected) or ``a_chosen``
  (Surrogate: "the change is merely the gathered data");
* the next-state value: the double-Q value ``q(s', argmax_a q(s',a;θ); θ⁻)``, or,
  for Expected, ``(1-α)`` of it plus ``α v^{π0}(s';θ⁻) = α Σ_a π0(a) q(s',a;θ⁻)``.

The criterion is an integer leaf, like α, so one vmapped sweep holds all three.
While ε anneals from ``eps_start`` to α, ``target_alpha`` says which α Expected's
target uses: ``"final"`` (the constant α, as the paper's code does) or
``"current"`` (the ε the transition was collected with, stored with it).
The paper's theory is for a fixed α.  While ε_t > α, Surrogate's ``a_chosen`` is the
agent's own ε'_t-greedy behaviour (:func:`explore`), so that what it stores is always data of
M_α; ``surrogate_stores="greedy"`` stores argmax q instead, as the paper's code does.

Beyond the paper, ε may depend on the state (``alpha_rule="levelled"``): ε(s) = clip(c / L̂(s),
floor, α_max) with L̂(s) = max_a q(s, a; θ) - Σ_a π0(a) q(s, a; θ), the tabular learner's levelled
rule (:func:`ecjax.dp.state_alpha.level_alpha`) on the online network's gaps.  Its price c makes the
mean of α(s) over the states the agent visits equal ``alpha_budget``: set at the first update from the
batch's next states (:func:`first_price`), then moved at every visited state by stochastic
approximation, log c += η (budget - α(s_t)) / budget (:func:`reprice`; the spend grows with c, so
the price settles where the visits spend the budget, and follows L̂ as the network learns).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from ecjax import _checks, prng
from ecjax._numerics import pairwise_mean
from ecjax import criterion as crit
from ecjax.deep import health, replay
from ecjax.sweeps import agents, fields, metrics, progress
from ecjax.deep.networks import q_network
from ecjax.dp import state_alpha as sa
from ecjax.envs import gym


_F32, _I32 = "float32", "int32"
P = fields.param
ALPHA_RULES = ("fixed", "levelled")
RULE_LEAVES = ("alpha_budget", "alpha_floor", "alpha_max", "alpha_rate")


@fields.config
class DDQNConfig:
    """One α-DDQN agent.

    Leaves are vmappable sweep axes (``cfg.replace(lr=...)``, ``grid(lr=[...])``); static fields fix
    shapes and choices (one compiled program per value).  Build it with :func:`ddqn_config`, which
    sets the env fields and casts every leaf to its dtype.
    """

    env_params: Any = P(doc="the gymnax env's parameters (a pytree; its leaves are sweepable, e.g. "
                            "``env_params.masspole``)", internal=True)
    pi0: jax.Array = P(None, "the exploration policy π0 over the game's actions; None: uniform", dtype=_F32,
                       shape="[A]")
    alpha: jax.Array = P(0.01, "the exploration α of M_α: ε-greedy towards π0 with ε = α once annealed",
                         dtype=_F32, check=fields.within(0.0, 1.0))
    criterion: jax.Array = P(crit.STANDARD, "the learner: 0 DDQN, 1 Expected α-DDQN, 2 Surrogate α-DDQN",
                             dtype=_I32, encode=crit.criterion_index, names=crit.NAMES)
    lr: jax.Array = P(1e-4, "Adam's learning rate", dtype=_F32, check=fields.within(0.0, np.inf, lo_open=True))
    gamma: jax.Array = P(0.99, "the discount γ", dtype=_F32, check=fields.within(0.0, 1.0, hi_open=True))
    target_period: jax.Array = P(1000, "env steps between target syncs θ⁻ ← θ", dtype=_I32,
                                 check=fields.within(1, np.inf))
    max_grad_norm: jax.Array = P(10.0, "the global gradient-norm clip", dtype=_F32,
                                 check=fields.within(0.0, np.inf, lo_open=True))
    eps_start: jax.Array = P(1.0, "ε at step 0 of the linear schedule eps_start -> alpha", dtype=_F32,
                             check=fields.within(0.0, 1.0))
    eps_anneal_steps: jax.Array = P(0, "env steps of the ε schedule; 0: ε = α from the start", dtype=_F32,
                                    check=fields.within(0.0, np.inf))
    eval_eps: jax.Array = P(0.001, "the test ε", dtype=_F32, check=fields.within(0.0, 1.0))
    betas: jax.Array = P((), "smaller explorations ε = β also tested", dtype=_F32, shape="[B]",
                         check=fields.within(0.0, 1.0))
    env: Any = P(None, "the gymnax Environment", static=True, internal=True)
    env_name: str = P("", "the env's name", static=True, internal=True)
    network: str = P(None, "the Q-network: 'minatar' (MinAtar's conv net) or 'mlp'; None: 'minatar' for "
                     "MinAtar games, else 'mlp'", static=True, check=fields.one_of(("minatar", "mlp")))
    hidden: tuple = P(None, "hidden widths; None: (128,) on MinAtar games, else (64, 64)",
                      static=True)
    num_steps: int = P(100_000, "env steps per agent, over all its envs", static=True, check=fields.at_least(1))
    num_envs: int = P(1, "envs stepped together", static=True, check=fields.at_least(1))
    buffer_size: int = P(10_000, "replay capacity (transitions)", static=True, check=fields.at_least(1))
    batch_size: int = P(32, "transitions per gradient step", static=True, check=fields.at_least(1))
    learning_starts: int = P(1_000, "env steps before the first update", static=True, check=fields.at_least(0))
    train_every: int = P(4, "acting steps per update (each steps all num_envs envs)", static=True,
                         check=fields.at_least(1))
    eval_every: int = P(10_000, "env steps between evaluations (divides num_steps)", static=True,
                        check=fields.at_least(1))
    eval_envs: int = P(8, "envs per test ε at each evaluation", static=True, check=fields.at_least(1))
    eval_steps: int = P(1_000, "steps each evaluation env runs; its finished episodes are averaged", static=True,
                        check=fields.at_least(1))
    target_alpha: str = P("final", "the α of Expected's target while ε anneals: 'final' (the constant α, as the "
                          "paper's code) or 'current' (the ε stored with the transition)", static=True,
                          check=fields.one_of(("final", "current")))
    surrogate_stores: str = P("behaviour", "the action Surrogate stores: 'behaviour' (the agent's own ε'-greedy "
                              "action: data of M_α while ε anneals too) or 'greedy' (argmax q, as the paper's "
                              "code); see explore()", static=True, check=fields.one_of(("behaviour", "greedy")))
    obs_dtype: str = P(None, "how the buffer stores observations, 'float32' or 'uint8'; None: 'uint8' for 0/1 "
                       "observations (MinAtar, T-Cliff), else 'float32'", static=True,
                       check=fields.one_of(("float32", "uint8")))
    loss: str = P("huber", "the TD loss, 'huber' (δ = 1) or 'mse'", static=True, check=fields.one_of(("huber", "mse")))
    alpha_rule: str = P("fixed", "the exploration map: 'fixed' (ε = alpha in every state) or 'levelled' (ε(s) = "
                        "clip(c / L̂(s), alpha_floor, alpha_max), L̂(s) = max q - Σ π0 q of the online network, "
                        "c such that the visited states spend alpha_budget; alpha until the first update)",
                        static=True, check=fields.one_of(ALPHA_RULES))
    alpha_budget: jax.Array = P(0.1, "the levelled rule's budget: the mean of α(s) over the visited states",
                                dtype=_F32, check=fields.within(0.0, 1.0, lo_open=True))
    alpha_floor: jax.Array = P(0.01, "the levelled rule's floor: every state keeps ε(s) >= it", dtype=_F32,
                               check=fields.within(0.0, 1.0))
    alpha_max: jax.Array = P(1.0, "the levelled rule's ceiling", dtype=_F32, check=fields.within(0.0, 1.0))
    alpha_rate: jax.Array = P(0.01, "η: at each visited state the price moves as log c += η (alpha_budget - "
                              "α(s_t)) / alpha_budget", dtype=_F32, check=fields.within(0.0, 1.0, lo_open=True))

    @property
    def num_actions(self) -> int:
        return self.env.num_actions

    def unused(self) -> dict[str, str]:
        """Leaves that the other settings leave unused (a sweep refuses axes over them)."""
        out = {}
        if _checks.is_concrete(self.eps_anneal_steps) and np.all(np.asarray(self.eps_anneal_steps) == 0):
            out["eps_start"] = "eps_anneal_steps is 0 (ε = α from the start)"
        if self.alpha_rule == "fixed":
            out.update({k: "alpha_rule is 'fixed' (ε = alpha in every state)" for k in RULE_LEAVES})
        return out

    def check(self) -> None:
        """Refuses bad values before anything is compiled: each field's declared check, then the ones
        across fields (see :mod:`ecjax._checks`)."""
        if self.env is None or self.network is None or self.hidden is None or self.obs_dtype is None:
            raise ValueError("argument 'env' is missing (or the settings it chooses); build the config with "
                             "ddqn_config(env, ...)")
        fields.check_declared(self)
        gym.check_params(self.env_name, self.env_params)
        A = self.num_actions
        if np.shape(self.pi0) != (A,):
            raise ValueError(f"argument 'pi0' must be a distribution over the game's {A} actions, shape ({A},); "
                             f"got shape {np.shape(self.pi0)}")
        _checks.check_distribution("pi0", self.pi0)
        if _checks.is_concrete(self.alpha_floor, self.alpha_budget, self.alpha_max) and not (
                np.all(self.alpha_floor <= self.alpha_budget) and np.all(self.alpha_budget <= self.alpha_max)):
            raise ValueError("arguments 'alpha_floor' <= 'alpha_budget' <= 'alpha_max' must hold (the levelled rule "
                             f"spends the budget between them); got {self.alpha_floor}, {self.alpha_budget}, "
                             f"{self.alpha_max}")
        if self.alpha_rule == "levelled" and self.target_alpha != "final":
            raise ValueError("argument 'target_alpha' must be 'final' under alpha_rule='levelled' (Expected's "
                             "target uses ε(s') of the current map); got 'current'")
        replay.check_schedule(self)
        network(self)


@fields.builder(DDQNConfig, env=f"a game of ecjax.envs.gym.NAMES ({', '.join(gym.NAMES)}) or a gymnax "
                "Environment instance (its default_params are used)",
                env_kwargs="keyword arguments of the env's constructor (a named game only)")
def ddqn_config(env: str | gymnax.Environment, *, env_kwargs: dict | None = None, **kw) -> DDQNConfig:
    """A checked :class:`DDQNConfig`: every leaf cast to its dtype, the env's settings chosen.

    MinAtar games get MinAtar's network and a ``uint8`` buffer; everything else an MLP (64, 64) and a
    ``float32`` buffer (T-Cliff's one-hot observations a ``uint8`` one), unless given.
    """
    if isinstance(env, str):
        gym.check_name(env)
        e, params = gym.make(env, **(env_kwargs or {}))
    elif hasattr(env, "step") and hasattr(env, "reset") and hasattr(env, "default_params"):
        e, params, env = env, env.default_params, getattr(env, "name", type(env).__name__)
    else:
        raise ValueError(f"argument 'env' must be one of {list(gym.NAMES)} or a gymnax Environment; got {env!r}")
    A = e.num_actions
    if kw.get("pi0") is None:
        kw["pi0"] = jnp.full((A,), 1.0 / A, jnp.float32)
    minatar = env in gym.MINATAR
    if kw.get("network") is None:
        kw["network"] = "minatar" if minatar else "mlp"
    if kw.get("hidden") is None:
        kw["hidden"] = (128,) if minatar else (64, 64)
    if kw.get("obs_dtype") is None:
        kw["obs_dtype"] = "uint8" if gym.binary_observations(env) else "float32"
    return fields.build(DDQNConfig, env_params=params, env=e, env_name=env, **kw)


def network(cfg: DDQNConfig):
    """The config's Q-network (flax module)."""
    obs_ndim = len(cfg.env.observation_space(cfg.env_params).shape)
    return q_network(cfg.network, cfg.num_actions, cfg.hidden, obs_ndim)


@struct.dataclass
class TrainState:
    params: Any
    target_params: Any
    opt_state: Any
    buffer: replay.Replay
    env_state: Any            # [E] gymnax states
    obs: jax.Array            # [E, *obs]
    ep_return: jax.Array      # [E] undiscounted score of the episode in progress
    price: jax.Array          # [] the levelled rule's c (NaN until the first update, and under the fixed rule)


def epsilon(cfg: DDQNConfig, t, alpha=None) -> jax.Array:
    """ε after ``t`` env steps: linear from ``eps_start`` to α over ``eps_anneal_steps``, then α.

    ``alpha`` (default ``cfg.alpha``) may be the state map of :func:`state_alpha`, ``[...]``; ε has its shape."""
    alpha = cfg.alpha if alpha is None else alpha
    frac = jnp.clip(jnp.asarray(t, jnp.float32) / jnp.maximum(cfg.eps_anneal_steps, 1.0), 0.0, 1.0)
    return jnp.where(cfg.eps_anneal_steps > 0, cfg.eps_start + frac * (alpha - cfg.eps_start), alpha)


def gap(cfg: DDQNConfig, q) -> jax.Array:
    """``L̂(s) = max_a q(s, a) - Σ_a π0(a) q(s, a) >= 0``, ``q [..., A]`` -> ``[...]``: what an
    exploratory step is estimated to cost at s."""
    return jnp.maximum(jnp.max(q, axis=-1) - crit.policy_average(cfg.pi0, q), 0.0)


def state_alpha(cfg: DDQNConfig, q, price) -> jax.Array:
    """The exploration α(s) of M_α at the states of ``q [..., A]``: ``cfg.alpha`` under the fixed rule;
    under the levelled rule clip(price / L̂(s), alpha_floor, alpha_max) (``[...]``), ``cfg.alpha`` while
    the price is unset (NaN, before the first update)."""
    if cfg.alpha_rule == "fixed":
        return cfg.alpha
    price = jnp.full((), jnp.nan, jnp.float32) if price is None else price
    level = sa.level_alpha(gap(cfg, q), price, cfg.alpha_floor, cfg.alpha_max)
    return jnp.where(jnp.isnan(price), cfg.alpha, level)


def first_price(cfg: DDQNConfig, q) -> jax.Array:
    """The levelled rule's first price, ``[]``: the one at which the states of ``q [batch, A]`` (the first
    update's next states, the online network's values) spend ``alpha_budget``, each weighted alike
    (:func:`ecjax.dp.state_alpha.level_price`)."""
    L = gap(cfg, q)
    c = sa.level_price(L, jnp.full(L.shape, 1.0 / L.shape[0], L.dtype), cfg.alpha_budget, cfg.alpha_floor,
                       cfg.alpha_max, iterations=40)
    # 0 (the floor and states with L̂ = 0 alone overspend) would stay 0 under reprice's multiplicative steps
    return jnp.maximum(c, 1e-6 * jnp.mean(L) + 1e-30)


def reprice(cfg: DDQNConfig, price, alpha) -> jax.Array:
    """The price after visiting states that the map gave ``alpha [E]``: log c += η (budget - mean α) / budget
    (a Robbins-Monro step towards the c whose visits spend the budget); unchanged while unset."""
    step = cfg.alpha_rate * (cfg.alpha_budget - jnp.mean(alpha)) / cfg.alpha_budget
    return price * jnp.exp(step)


def explore(cfg: DDQNConfig, key, q, eps, alpha=None):
    """The two-stage exploration, ``q [..., A]``: returns ``(a_greedy, a_behave, a_env)``.

    ``a_greedy = argmax q``; ``a_env``, the executed action, is ε-greedy towards π0.  It is read as
    two independent coins: the agent's own behaviour ``a_behave`` is ε'-greedy, with
    ``ε' = (ε - α) / (1 - α)`` (0 once ε ≤ α), and the fixed exploration of M_α replaces it by a π0
    draw with probability α; ``(1 - ε')(1 - α) = 1 - ε``, so ``a_env`` has the ε-greedy law.  ``a_env``
    is drawn from one coin as plain ε-greedy would be, and ``a_behave`` from its law given ``a_env``
    (another key), so the executed actions do not depend on whether anything reads ``a_behave``.
    ``alpha`` is M_α's exploration (default ``cfg.alpha``; a state map ``[...]`` under the levelled rule).
    """
    k_x, k_pi0, k_behave = jax.random.split(key, 3)
    # a_chosen <- argmax_a q(s_t, a | θ)
    a_greedy = jnp.argmax(q, axis=-1)
    # X_t ~ Bernoulli(1 - ε);  a_env = a_chosen if X_t = 1, else a ~ π0
    X = jax.random.uniform(k_x, a_greedy.shape) < 1.0 - eps
    a_pi0 = jax.random.categorical(k_pi0, jnp.log(cfg.pi0), shape=a_greedy.shape)
    a_env = jnp.where(X, a_greedy, a_pi0)
    return a_greedy, behaviour(cfg, k_behave, a_greedy, a_env, X, eps, alpha), a_env


def behaviour(cfg: DDQNConfig, key, a_greedy, a_env, kept, eps, alpha=None):
    """The agent's own ε'-greedy action given the executed one (see :func:`explore`).

    Where the greedy action was kept, it is the behaviour too.  Where a π0 draw was executed, the
    fixed exploration drew it with probability ``α/ε`` (then the behaviour was greedy with
    probability ``1 - ε'`` and another π0 draw otherwise); else the behaviour itself drew it.
    """
    k_u, k_pi0 = jax.random.split(key)
    eps = jnp.asarray(eps, jnp.float32)
    alpha = jnp.minimum(cfg.alpha if alpha is None else alpha, eps)
    eps_b = jnp.where(alpha < 1.0, (eps - alpha) / jnp.maximum(1.0 - alpha, 1e-12), 0.0)
    p_self = jnp.where(eps > 0, (eps - alpha) / jnp.maximum(eps, 1e-12), 0.0)  # P(behaviour drew a_env | a π0 draw ran)
    u = jax.random.uniform(k_u, a_env.shape)
    other = jax.random.categorical(k_pi0, jnp.log(cfg.pi0), shape=a_env.shape)
    explored = jnp.where(u < p_self, a_env, jnp.where(u < p_self + (1.0 - p_self) * eps_b, other, a_greedy))
    return jnp.where(kept, a_greedy, explored)


def step_envs(cfg: DDQNConfig, key, env_state, action):
    """Steps every env as the learner does (gymnax resets an env whose episode ended).

    Args:
      key: one key, split into one per env.
      env_state: the envs' states, leaves ``[E, ...]``.
      action: ``[E]`` int32, the executed action ``a_env``.

    Returns:
      ``(obs [E, *obs_shape], env_state, reward [E], terminated [E], truncated [E], s_next [E, *obs_shape])``:
      ``obs`` is the next observation (a reset one where an episode ended), ``s_next`` the one that ended the step.
    """
    keys = jax.random.split(key, action.shape[0])
    obs, env_state, r, terminated, truncated, info = jax.vmap(cfg.env.step, (0, 0, 0, None))(
        keys, env_state, action, cfg.env_params)
    # s' of the transition is the observation that ended the step, not the reset one gymnax returns.
    return obs, env_state, r, terminated, truncated, info["final_observation"]


def act(cfg: DDQNConfig, net, ts: TrainState, key, t):
    """One acting step of all ``num_envs`` envs; stores the transitions. Returns ``(ts, episode stats)``."""
    k_explore, k_env = jax.random.split(key)
    q = net.apply(ts.params, ts.obs)
    alpha = state_alpha(cfg, q, ts.price)
    eps = epsilon(cfg, t, alpha)
    a_greedy, a_behave, a_env = explore(cfg, k_explore, q, eps, alpha)
    # Surrogate's a_chosen: the agent's own behaviour (the data of M_α at every ε_t), or the greedy action
    a_chosen = a_behave if cfg.surrogate_stores == "behaviour" else a_greedy
    # r_t, s_{t+1} <- ACT(a_env)
    obs, env_state, r, terminated, truncated, s_next = step_envs(cfg, k_env, ts.env_state, a_env)
    # Store (s_t, a, r_t, s_{t+1}): a = a_env (DDQN, Expected) or a_chosen (Surrogate)
    stored = crit.stored_action(cfg.criterion, a_chosen, a_env)
    transition = {
        "obs": ts.obs, "action": stored, "reward": r,
        "next_obs": s_next, "terminated": terminated, "eps": jnp.broadcast_to(eps, r.shape),
    }
    buffer = replay.add(ts.buffer, transition)
    done = terminated | truncated
    score = ts.ep_return + r
    stats = {
        "return_sum": jnp.sum(jnp.where(done, score, 0.0)), "episodes": jnp.sum(done),
        "terminated": jnp.sum(terminated), "truncated": jnp.sum(truncated & ~terminated),
        "stored_differs": jnp.sum(stored != a_env), "explore_sum": jnp.sum(jnp.broadcast_to(eps, r.shape)),
    }
    if cfg.alpha_rule == "levelled":
        ts = ts.replace(price=reprice(cfg, ts.price, alpha))
    ts = ts.replace(buffer=buffer, env_state=env_state, obs=obs, ep_return=jnp.where(done, 0.0, score))
    return ts, stats


def td_targets(cfg: DDQNConfig, net, params, target_params, batch, price=None) -> jax.Array:
    """``y_i = r_i + γ(1 - terminated_i) v_i``, ``v_i`` the criterion's next-state value. ``[batch]``.

    ``price``: the levelled rule's (Expected's α is then α(s'_i) of that map, :func:`state_alpha`)."""
    q_next_online = net.apply(params, batch["next_obs"])          # q(s'_i, · | θ)
    q_next_target = net.apply(target_params, batch["next_obs"])   # q(s'_i, · | θ⁻)
    # a_i <- argmax_a q(s'_i, a | θ)
    a_next = jnp.argmax(q_next_online, axis=-1)
    # double Q: q(s'_i, a_i | θ⁻)
    v_greedy = jnp.take_along_axis(q_next_target, a_next[:, None], axis=-1)[:, 0]
    # v^{π0}(s'_i | θ⁻) = Σ_a π0(a) q(s'_i, a | θ⁻)
    v_explore = crit.policy_average(cfg.pi0, q_next_target)
    if cfg.alpha_rule == "levelled":
        alpha = state_alpha(cfg, q_next_online, price)            # α(s'_i) of the current map
    else:
        alpha = cfg.alpha if cfg.target_alpha == "final" else batch["eps"]
    # v_i <- (1-α) q(s'_i, a_i | θ⁻) + α v^{π0}(s'_i | θ⁻)   (Expected);   q(s'_i, a_i | θ⁻)   (DDQN, Surrogate)
    v = crit.bootstrap(cfg.criterion, v_greedy, v_explore, alpha)
    # y_i <- r_i + γ v_i ; termination stops the bootstrap, a time limit does not
    return jax.lax.stop_gradient(crit.td_target(batch["reward"], cfg.gamma, batch["terminated"].astype(v.dtype), v))


def loss_fn(cfg: DDQNConfig, net, params, target_params, batch, y=None):
    """``L = mean_i ℓ(y_i - q(s_i, a_i | θ))``, ℓ Huber (δ = 1) or squared; returns ``(L, mean q(s_i, a_i))``.

    ``y`` (the targets, no gradient) is computed from ``params`` and ``target_params`` when not given.
    """
    if y is None:
        y = td_targets(cfg, net, params, target_params, batch)
    q = net.apply(params, batch["obs"])
    q_sa = jnp.take_along_axis(q, batch["action"][:, None].astype(jnp.int32), axis=-1)[:, 0]
    err = q_sa - y
    loss = optax.huber_loss(err, delta=1.0) if cfg.loss == "huber" else 0.5 * err**2
    # q_mean, a diagnostic, in a fixed order: a reduction kernel may be compiled in another order when
    # the program is partitioned over devices
    return jnp.mean(loss), pairwise_mean(q_sa)


def optimizer(cfg: DDQNConfig) -> optax.GradientTransformation:
    # Built inside train, so lr and max_grad_norm may be traced (swept) leaves.
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.lr))


def update(cfg: DDQNConfig, net, ts: TrainState, key, t):
    """Samples a batch, takes one gradient step, and syncs θ⁻ ← θ when ``t`` crosses a target period
    (and sets the levelled rule's first price, from the batch's next states)."""
    batch = replay.sample(ts.buffer, key, cfg.batch_size)
    unit = cfg.train_every * cfg.num_envs
    c = ts.price
    if cfg.alpha_rule == "levelled":
        # t is unbatched (see train_state), so this stays a real branch: the bisection runs at the first update only
        c = jax.lax.cond(t - unit < max(cfg.learning_starts, 1),  # the previous unit took no update
                         lambda: first_price(cfg, net.apply(ts.params, batch["next_obs"])), lambda: c)
    # The targets first, outside the gradient: nothing of them is differentiated or traced twice.
    y = td_targets(cfg, net, ts.params, ts.target_params, batch, c)
    (loss, q_mean), grads = jax.value_and_grad(lambda p: loss_fn(cfg, net, p, ts.target_params, batch, y),
                                               has_aux=True)(ts.params)
    updates, opt_state = optimizer(cfg).update(grads, ts.opt_state, ts.params)
    params = optax.apply_updates(ts.params, updates)
    sync = (t // cfg.target_period) != ((t - unit) // cfg.target_period)
    target = jax.tree.map(lambda p, q: jnp.where(sync, p, q), params, ts.target_params)
    return ts.replace(params=params, target_params=target, opt_state=opt_state, price=c), (loss, q_mean)


def evaluate(cfg: DDQNConfig, net, params, key) -> dict[str, jax.Array]:
    """Test scores: ``eval_envs`` fresh episodes per ε in ``[eval_eps, *betas]``, ``eval_steps`` steps.

    Returns ``mean [1+B]`` (mean score of the episodes finished; NaN if none) and ``episodes [1+B]``.
    """
    eps_levels = jnp.concatenate([jnp.reshape(cfg.eval_eps, (1,)), jnp.reshape(cfg.betas, (-1,))])
    L, E = eps_levels.shape[0], cfg.eval_envs
    k_reset, k_run = jax.random.split(key)
    obs, env_state = jax.vmap(cfg.env.reset, (0, None))(jax.random.split(k_reset, L * E), cfg.env_params)

    def step(carry, k):
        obs, env_state, score, total, count = carry
        k_explore, k_env = jax.random.split(k)
        eps = jnp.repeat(eps_levels, E)
        a = explore(cfg, k_explore, net.apply(params, obs), eps)[2]
        obs, env_state, r, terminated, truncated, _ = step_envs(cfg, k_env, env_state, a)
        done = terminated | truncated
        score = score + r
        total, count = total + jnp.where(done, score, 0.0), count + done
        return (obs, env_state, jnp.where(done, 0.0, score), total, count), None

    zeros = jnp.zeros(L * E, jnp.float32)
    carry = (obs, env_state, zeros, zeros, jnp.zeros(L * E, jnp.int32))
    (_, _, _, total, count), _ = jax.lax.scan(step, carry, jax.random.split(k_run, cfg.eval_steps))
    total, count = total.reshape(L, E).sum(-1), count.reshape(L, E).sum(-1)
    return {"mean": jnp.where(count > 0, total / jnp.maximum(count, 1), jnp.nan), "episodes": count}


def init(cfg: DDQNConfig, net, key) -> TrainState:
    k_net, k_env = jax.random.split(key)
    obs, env_state = jax.vmap(cfg.env.reset, (0, None))(jax.random.split(k_env, cfg.num_envs), cfg.env_params)
    params = net.init(k_net, obs)
    obs_store = obs[0].astype(jnp.uint8 if cfg.obs_dtype == "uint8" else jnp.float32)
    example = {"obs": obs_store, "action": jnp.zeros((), jnp.int32), "reward": jnp.zeros((), jnp.float32),
               "next_obs": obs_store, "terminated": jnp.zeros((), bool), "eps": jnp.zeros((), jnp.float32)}
    return TrainState(params=params, target_params=params, opt_state=optimizer(cfg).init(params),
                      buffer=replay.init(example, cfg.buffer_size), env_state=env_state, obs=obs,
                      ep_return=jnp.zeros(cfg.num_envs, jnp.float32), price=jnp.full((), jnp.nan, jnp.float32))


def train_state(cfg: DDQNConfig, key: jax.Array) -> tuple[TrainState, dict[str, jax.Array]]:
    """Trains one agent for ``num_steps`` env steps; curves come back per evaluation block ``[T/N]``.

    Returns ``(final TrainState, curves)``; :func:`train` returns the curves only.  The curves:
    ``train_return`` (mean score of the training episodes finished in the block, played
    with α-greedy exploration; NaN if none), ``test_return`` (ε = ``eval_eps``), ``test_return_beta
    [T/N, B]`` (ε = each β), ``td_loss`` and ``q_mean`` (means over the block's updates; NaN before
    learning starts), ``episodes_terminated`` and ``episodes_truncated`` (training episodes ended by
    the game and by the time limit), ``stored_differs`` (the fraction of the block's stored transitions
    whose executed action is not the stored one: 0 for DDQN and Expected, α(1 - π0(stored)) in
    expectation for Surrogate), ``explore_rate`` (the block's mean ε over its acting steps: the
    exploration spent), ``alpha_price`` (the levelled rule's c at the block's end; NaN under the fixed
    rule), ``test_episodes [T/N, 1+B]``, ``steps [T/N]`` and ``first_bad_step
    [T/N]`` (-1, or the first env step whose loss, or the block's final parameters, were non-finite);
    and two scalars, ``diverged`` and ``diverged_step`` (:mod:`ecjax.deep.health`).
    """
    net = network(cfg)
    k_init, k_run, k_eval = jax.random.split(prng.fast(key), 3)  # the same numbers, unrolled Threefry
    ts = init(cfg, net, k_init)
    unit = cfg.train_every * cfg.num_envs                 # env steps per gradient step
    units_per_block = cfg.eval_every // unit
    n_blocks = cfg.num_steps // cfg.eval_every

    def unit_step(ts, u):
        # u is the unit's index, an unbatched scan input: the warm-up test below stays a real
        # branch under the sweep's vmap (a batched predicate would run both sides).
        k_act, k_update = jax.random.split(jax.random.fold_in(k_run, u))
        t0 = u * unit

        def act_i(ts, i):
            return act(cfg, net, ts, jax.random.fold_in(k_act, i), t0 + i * cfg.num_envs)

        ts, stats = jax.lax.scan(act_i, ts, jnp.arange(cfg.train_every))
        stats = jax.tree.map(jnp.sum, stats)
        t = t0 + unit
        nan = jnp.full((), jnp.nan, jnp.float32)
        ts, (loss, q_mean) = jax.lax.cond(
            t >= cfg.learning_starts,
            lambda ts: update(cfg, net, ts, k_update, t),
            lambda ts: (ts, (nan, nan)),
            ts)
        ok = (t < cfg.learning_starts) | jnp.isfinite(loss)
        progress.tick(t, cfg.num_steps, unit)  # traces nothing unless a sweep shows progress
        return ts, {**stats, "loss": loss, "q_mean": q_mean, "ok": ok, "step": t}

    def block(ts, b):
        ts, s = jax.lax.scan(unit_step, ts, b * units_per_block + jnp.arange(units_per_block))
        ev = evaluate(cfg, net, ts.params, jax.random.fold_in(k_eval, b))
        n_up = jnp.sum(~jnp.isnan(s["loss"]))
        mean_up = lambda x: jnp.where(n_up > 0, jnp.nansum(x) / jnp.maximum(n_up, 1), jnp.nan)
        n_ep = jnp.sum(s["episodes"])
        out = {
            "train_return": jnp.where(n_ep > 0, jnp.sum(s["return_sum"]) / jnp.maximum(n_ep, 1), jnp.nan),
            "test_return": ev["mean"][0],
            "test_return_beta": ev["mean"][1:],
            "test_episodes": ev["episodes"],
            "td_loss": mean_up(s["loss"]),
            "q_mean": mean_up(s["q_mean"]),
            "episodes_terminated": jnp.sum(s["terminated"]),
            "episodes_truncated": jnp.sum(s["truncated"]),
            "stored_differs": jnp.sum(s["stored_differs"]) / cfg.eval_every,
            "explore_rate": jnp.sum(s["explore_sum"]) / cfg.eval_every,
            "alpha_price": ts.price,
            "steps": (b + 1) * cfg.eval_every,
            "first_bad_step": health.first_bad_step(jnp.append(s["ok"], health.all_finite(ts.params)),
                                                    jnp.append(s["step"], (b + 1) * cfg.eval_every)),
        }
        return ts, out

    ts, curves = jax.lax.scan(block, ts, jnp.arange(n_blocks))
    return ts, {**curves, **health.flags(curves["first_bad_step"])}


def train(cfg: DDQNConfig, key: jax.Array) -> dict[str, jax.Array]:
    """The curves of :func:`train_state`: the jittable ``train(config, key)`` the sweep runs."""
    return train_state(cfg, key)[1]


# sweep(..., keep=("params",)) keeps parts of the final TrainState (ecjax.sweeps.agents)
agents.declare(train, state=train_state)

metrics.declare(train, steps="steps",
                curves=("train_return", "test_return", "test_return_beta", "test_episodes", "td_loss", "q_mean",
                 "episodes_terminated", "episodes_truncated", "stored_differs", "explore_rate", "alpha_price",
                 "first_bad_step"))


def q_values(cfg: DDQNConfig, params, obs) -> jax.Array:
    """``q(obs, · | params)``, ``[..., A]``: e.g. the greedy actions of a trained agent."""
    return network(cfg).apply(params, obs)


# ----------------------------------------------------------------------------------- a trained agent
def play(cfg: DDQNConfig, params, key, episodes: int, eps, max_steps: int | None = None) -> dict[str, jax.Array]:
    """``episodes`` fresh episodes of the ε-greedy agent (``eps`` towards π0, as in training), one per env,
    each played to its end (the game's, or the time limit ``env_params.max_steps_in_episode``).

    Unlike :func:`evaluate` (a fixed budget of steps, every episode finished in it counted), every
    episode counts once, short or long.  Returns ``score [episodes]`` (undiscounted), ``length
    [episodes]`` and ``ended [episodes]`` (False only where ``max_steps`` cut an episode first).
    """
    net = network(cfg)
    cap = int(max_steps if max_steps is not None else cfg.env_params.max_steps_in_episode)
    k_reset, k_run = jax.random.split(key)
    obs, env_state = jax.vmap(cfg.env.reset, (0, None))(jax.random.split(k_reset, episodes), cfg.env_params)

    def running(carry):
        return (carry[0] < cap) & ~jnp.all(carry[-1])

    def step(carry):
        i, obs, env_state, score, length, ended = carry
        k_explore, k_env = jax.random.split(jax.random.fold_in(k_run, i))
        a = explore(cfg, k_explore, net.apply(params, obs), eps)[2]
        obs, env_state, r, terminated, truncated, _ = step_envs(cfg, k_env, env_state, a)
        # an ended episode's env goes on (gymnax resets it); its score and length are frozen
        return (i + 1, obs, env_state, score + jnp.where(ended, 0.0, r), length + (~ended).astype(jnp.int32),
                ended | terminated | truncated)

    carry = (jnp.zeros((), jnp.int32), obs, env_state, jnp.zeros(episodes, jnp.float32),
             jnp.zeros(episodes, jnp.int32), jnp.zeros(episodes, bool))
    _, _, _, score, length, ended = jax.lax.while_loop(running, step, carry)
    return {"score": score, "length": length, "ended": ended}


def rollout(cfg: DDQNConfig, params, key, eps, steps: int) -> dict[str, jax.Array]:
    """One episode of the ε-greedy agent, recorded: ``obs [steps + 1, *obs]`` (the first, then each step's
    s', the observation that ended it), ``reward [steps]``, ``done [steps]``; what follows the first
    ``done`` is another episode's (cut it on the host)."""
    net = network(cfg)
    k_reset, k_run = jax.random.split(key)
    obs, env_state = jax.vmap(cfg.env.reset, (0, None))(k_reset[None], cfg.env_params)

    def step(carry, i):
        obs, env_state = carry
        k_explore, k_env = jax.random.split(jax.random.fold_in(k_run, i))
        a = explore(cfg, k_explore, net.apply(params, obs), eps)[2]
        obs, env_state, r, terminated, truncated, s_next = step_envs(cfg, k_env, env_state, a)
        return (obs, env_state), {"obs": s_next[0], "reward": r[0], "done": (terminated | truncated)[0]}

    _, out = jax.lax.scan(step, (obs, env_state), jnp.arange(steps))
    return {**out, "obs": jnp.concatenate([obs, out["obs"]])}

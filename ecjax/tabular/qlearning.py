"""Q-learning, Expected α-Q-learning and Surrogate α-Q-learning (Section 5.1), in one jittable ``train``.

Read top to bottom: the config, the agent's state, one step (the paper's
algorithm boxes, line by line), the evaluation (exact, with the DP engine),
and ``train`` (one ``lax.scan`` over evaluation blocks of ``eval_every``
steps).  The criterion is an integer leaf (:mod:`ecjax.criterion`), so one
vmapped call can hold all three algorithms; it changes only which bootstrap
the update of ``q`` uses and whether ``q_α`` is learned and acted on.

The exploration map α(s) is either fixed (``alpha``) or learned (``alpha_rule="levelled"``, beyond
the paper): after every evaluation block it is recomputed from the agent's own estimate
L̂(s) = max_a q(s, a) − Σ_a π0(a|s) q(s, a) by the rule the exact oracle uses
(:func:`ecjax.dp.state_alpha.level_map`), at a fixed budget of exploration.

Episodes end at terminal states (the bootstrap stops) or at the optional step
cap ``max_episode_steps`` (a truncation: the bootstrap goes on), and restart
from ``mdp.p0``.  Rewards are the MDP's ``r(s, a_env)`` and next states are
sampled from ``P(·|s, a_env)``: the learners sample from the exact MDP the
engine solves.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ecjax import _checks, prng
from ecjax._numerics import ordered_cumsum, ordered_dot, ordered_sum
from ecjax.sweeps import fields, metrics, progress
from ecjax import criterion as crit
from ecjax.dp import alpha as al
from ecjax.dp import operators as bm
from ecjax.dp import state_alpha as sa
from ecjax.dp.mdp import FiniteMDP, check_mdp, check_mdp_values, check_policy


@struct.dataclass
class SamplingTables:
    """The MDP in the form a sampler wants: each distribution cut to its support.

    ``succ[S, A, B]`` and ``succ_cdf[S, A, B]`` hold the B-largest support of every
    ``P(·|s, a)`` (B = the config's static ``max_successors``, padded with zero mass), so a
    draw costs O(B) instead of O(S): B = 1 on deterministic MDPs such as T-Cliff-Walking.
    ``p0_succ, p0_cdf [B0]`` do the same for the start distribution, ``pi0_cdf [S, A]`` for π0.
    Sampling from them is exact whenever every support fits (``QLearningConfig.check``).
    """

    succ: jax.Array
    succ_cdf: jax.Array
    p0_succ: jax.Array
    p0_cdf: jax.Array
    pi0_cdf: jax.Array


def _support(p: jax.Array, size: int) -> tuple[jax.Array, jax.Array]:
    """The ``size`` largest entries of each distribution ``p[..., n]`` (ties by index) and their cumsum."""
    order = jnp.argsort(-p, axis=-1, stable=True)[..., :size]
    cdf = ordered_cumsum(jnp.take_along_axis(p, order, axis=-1))
    # Round-off: the last supported entry closes the distribution.
    cdf = cdf.at[..., -1].set(jnp.maximum(cdf[..., -1], 1.0))
    return order.astype(jnp.int32), cdf


def sampling_tables(cfg: "QLearningConfig") -> SamplingTables:
    """The sampler's view of ``cfg.mdp`` and ``cfg.pi0``: jittable, computed inside ``train``.

    Derived from the config's leaves where it runs, so a swept (or ``replace``-d) ``mdp.*`` or
    ``pi0`` is the one the agent samples from, as well as the one it is evaluated on.
    """
    mdp = cfg.mdp
    succ, succ_cdf = _support(mdp.P, cfg.max_successors)
    p0_succ, p0_cdf = _support(mdp.p0, cfg.max_starts)
    return SamplingTables(succ=succ, succ_cdf=succ_cdf, p0_succ=p0_succ, p0_cdf=p0_cdf,
                          pi0_cdf=ordered_cumsum(jnp.asarray(cfg.pi0, mdp.r.dtype)))


def support_sizes(mdp: FiniteMDP) -> tuple[int, int]:
    """Host-side: the largest support of any ``P(·|s, a)`` and the support of ``p0``."""
    P, p0 = np.asarray(mdp.P), np.asarray(mdp.p0)
    return int(max(1, (P > 0).sum(-1).max())), int(max(1, (p0 > 0).sum()))


@fields.config  # a flax struct whose replace coerces (cfg.replace(alpha=0.5) is the constant map)
class QLearningConfig:
    """One tabular agent.

    Attributes (leaves are vmappable sweep axes; static fields fix shapes):
      mdp: the finite MDP it learns on.
      pi0: ``[S, A]`` the exploration policy.
      alpha: ``[S]`` the exploration map α(s) (a constant α is a constant map).
      criterion: ``[]`` int, 0 Q-learning, 1 Expected α-QL, 2 Surrogate α-QL.
      lr: step-size scale c, > 0.
      lr_power: ω in η = c / (1 + n(s,a))^ω; 0 is a constant step size, ω ∈ (½, 1]
        satisfies Σ η = ∞ and Σ η² < ∞ per (s, a).  Used only with ``decaying_lr``.
      q_init: initial value of every entry of q and q_α.
      betas: ``[B]`` exploration levels at which the greedy policy is also evaluated.
      decaying_lr: keep visit counts and decay η with them (static; :func:`qlearning_config` sets it
        when ``lr_power != 0``).  Constant-η runs skip the counts, two scatters per step.
      num_steps: training steps (static).
      eval_every: K, steps between exact evaluations (static; divides num_steps).
      max_episode_steps: step cap per episode, 0 for none (static).
      max_episodes: how many episode returns are kept (static).
      max_successors: B, the largest support of any ``P(·|s, a)`` the sampler allows (static;
        :func:`qlearning_config` sets it from ``mdp``; a swept ``mdp.P`` must fit it).
      max_starts: the largest support of ``mdp.p0`` the sampler allows (static, likewise).
      alpha_rule: how α(s) moves (static): ``"fixed"``, ``alpha`` throughout; ``"levelled"``, learned
        (:func:`update_alpha`): after each block of ``eval_every`` steps,
        α ← (1-ρ) α + ρ clip(c / L̂(s), floor, α_max) with c such that Σ_s d̂(s) clip(...) = budget,
        d̂ the visit frequencies of the states (past blocks forgotten at the rate ρ), ρ = ``alpha_smoothing``;
        ``alpha`` is then the map of the first block.  Every α_t(s) >= floor (an average of maps that
        are), so each visit to s executes each action a with probability >= floor · π0(a|s).
      alpha_budget: the levelled rule's budget, the mean of α(s) over the visited states, in [floor, α_max].
      alpha_floor: the levelled rule's floor m, in [0, budget].
      alpha_max: the levelled rule's ceiling, in [budget, 1].
      alpha_smoothing: ρ in (0, 1]: the weight of the newest map and of the newest block's visits.
      alpha_prior_visits: n0 >= 0: L̂(s) is first pulled towards max_s L̂ with the weight of n0 visits,
        (n(s) L̂(s) + n0 max L̂) / (n(s) + n0), n(s) the forgetful visit count: a seldom-visited state is
        treated as costly until its visits show otherwise (0: L̂ as it is, and an unvisited state, L̂ = 0,
        gets α_max).
      learner_dtype: the dtype the learner samples and learns in (static): ``""`` the MDP's own, or
        ``"float32"`` for a float32 learner on a float64 MDP, whose exact solution and evaluations stay
        in float64 (the learner sees the MDP rounded to float32, as a float32 MDP would be).
    """

    mdp: FiniteMDP
    pi0: jax.Array
    alpha: jax.Array
    criterion: jax.Array = crit.field()
    lr: jax.Array = 0.5
    lr_power: jax.Array = 0.0
    q_init: jax.Array = 0.0
    betas: jax.Array = struct.field(default_factory=lambda: jnp.asarray([0.0]))
    decaying_lr: bool = struct.field(pytree_node=False, default=False)
    num_steps: int = struct.field(pytree_node=False, default=10_000)
    eval_every: int = struct.field(pytree_node=False, default=1_000)
    max_episode_steps: int = struct.field(pytree_node=False, default=0)
    max_episodes: int = struct.field(pytree_node=False, default=1_000)
    max_successors: int = struct.field(pytree_node=False, default=1)
    max_starts: int = struct.field(pytree_node=False, default=1)
    learner_dtype: str = struct.field(pytree_node=False, default="")
    alpha_rule: str = struct.field(pytree_node=False, default="fixed")
    alpha_budget: jax.Array = 0.3
    alpha_floor: jax.Array = 0.01
    alpha_max: jax.Array = 1.0
    alpha_smoothing: jax.Array = 0.5
    alpha_prior_visits: jax.Array = 0.0

    def unused(self) -> dict[str, str]:
        """Leaves that the static settings leave unused (a sweep refuses axes over them)."""
        out = {} if self.decaying_lr else {"lr_power": "decaying_lr is False (a constant step size)"}
        if self.alpha_rule == "fixed":
            out.update({k: "alpha_rule is 'fixed' (α(s) is the config's alpha throughout)" for k in RULE_LEAVES})
        return out

    def check(self) -> None:
        """Refuses bad values before any work (see :mod:`ecjax._checks`)."""
        _checks.check_scalars(self, ("criterion", "lr", "lr_power", "q_init", *RULE_LEAVES))
        check_mdp_values(self.mdp)
        S = self.mdp.num_states
        if np.shape(self.alpha) != (S,):
            raise ValueError(f"argument 'alpha' must be a state map α(s) of shape ({S},); got shape {np.shape(self.alpha)} "
                             "(use qlearning_config(..., alpha=0.3) for a constant)")
        _checks.check_range("alpha", self.alpha, 0.0, 1.0)
        check_policy("pi0", self.pi0, self.mdp)
        if _checks.is_concrete(self.criterion):
            crit.criterion_index(np.asarray(self.criterion).item())
        _checks.check_range("lr", self.lr, 0.0, np.inf, lo_open=True)
        _checks.check_range("lr_power", self.lr_power, 0.0, 1.0)
        _checks.check_bool("decaying_lr", self.decaying_lr)
        _checks.check_finite("q_init", self.q_init)  # a NaN or infinite start leaves every q NaN
        if not self.decaying_lr and _checks.is_concrete(self.lr_power) and np.any(np.asarray(self.lr_power) != 0):
            raise ValueError("argument 'lr_power' is non-zero but 'decaying_lr' is False; set decaying_lr=True "
                             "(it is static: the counts it needs are only kept when it is on)")
        _checks.check_range("betas", self.betas, 0.0, 1.0)
        _checks.check_positive_int("num_steps", self.num_steps)
        _checks.check_int32("num_steps", self.num_steps)
        _checks.check_positive_int("eval_every", self.eval_every)
        if self.eval_every > self.num_steps:
            raise ValueError(f"argument 'eval_every' (K={self.eval_every}) must not exceed 'num_steps' ({self.num_steps})")
        if self.num_steps % self.eval_every:
            raise ValueError(f"argument 'eval_every' (K={self.eval_every}) must divide 'num_steps' ({self.num_steps})")
        _checks.check_positive_int("max_episode_steps", self.max_episode_steps, minimum=0)
        _checks.check_positive_int("max_episodes", self.max_episodes)
        _checks.check_positive_int("max_successors", self.max_successors)
        _checks.check_positive_int("max_starts", self.max_starts)
        _checks.check_choice("learner_dtype", self.learner_dtype, ("", "float32", "float64"))
        _checks.check_choice("alpha_rule", self.alpha_rule, ALPHA_RULES)
        for name in RULE_LEAVES[:3]:
            _checks.check_range(name, getattr(self, name), 0.0, 1.0)
        if _checks.is_concrete(self.alpha_floor, self.alpha_budget, self.alpha_max) and not (
                np.all(self.alpha_floor <= self.alpha_budget) and np.all(self.alpha_budget <= self.alpha_max)):
            raise ValueError("arguments 'alpha_floor' <= 'alpha_budget' <= 'alpha_max' must hold (the levelled rule "
                             f"spends the budget between them); got {self.alpha_floor}, {self.alpha_budget}, {self.alpha_max}")
        _checks.check_range("alpha_smoothing", self.alpha_smoothing, 0.0, 1.0, lo_open=True)
        _checks.check_range("alpha_prior_visits", self.alpha_prior_visits, 0.0, np.inf)
        if self.learner_dtype == "float64" and not jax.config.jax_enable_x64:
            raise ValueError("argument 'learner_dtype' is 'float64', but JAX runs without 64-bit floats; call "
                             "jax.config.update('jax_enable_x64', True) first, or leave learner_dtype=''")
        for name in ("max_successors", "max_starts"):
            if getattr(self, name) > S:
                raise ValueError(f"argument '{name}' must lie in [1, S={S}]; got {getattr(self, name)}")
        if _checks.is_concrete(self.mdp.P, self.mdp.p0):
            B, B0 = support_sizes(self.mdp)
            for name, need, have in (("max_successors", B, self.max_successors), ("max_starts", B0, self.max_starts)):
                if need > have:
                    what = "P(.|s, a) has" if name == "max_successors" else "p0 has"
                    raise ValueError(f"argument '{name}' is {have}, but mdp.{what} {need} possible outcomes; build the "
                                     f"config with qlearning_config(..., {name}={need}) (a static field: it sizes "
                                     "the sampler)")


ALPHA_RULES = ("fixed", "levelled")
RULE_LEAVES = ("alpha_budget", "alpha_floor", "alpha_max", "alpha_smoothing", "alpha_prior_visits")


def qlearning_config(mdp: FiniteMDP, alpha=0.3, pi0=None, criterion="standard", **kw) -> QLearningConfig:
    """Builds a checked :class:`QLearningConfig`; ``alpha`` a scalar or an ``[S]`` map, ``pi0`` default uniform."""
    check_mdp(mdp)
    _checks.check_numbers(pi0=pi0, **{k: v for k, v in kw.items() if k in ("lr", "lr_power", "q_init", "betas", *RULE_LEAVES)})
    S, A = mdp.num_states, mdp.num_actions
    dtype = mdp.r.dtype
    pi0 = jnp.full((S, A), 1.0 / A, dtype) if pi0 is None else jnp.asarray(pi0, dtype)
    _checks.check_numbers(alpha=alpha)
    a = np.asarray(alpha, np.float64)
    if a.shape not in ((), (S,)):
        raise ValueError(f"argument 'alpha' must be a scalar or a state map of shape ({S},); got shape {a.shape}")
    check_policy("pi0", pi0, mdp)
    if "lr_power" in kw and "decaying_lr" not in kw:
        kw["decaying_lr"] = bool(np.any(np.asarray(kw["lr_power"]) != 0))
    B, B0 = support_sizes(mdp)
    kw.setdefault("max_successors", B)
    kw.setdefault("max_starts", B0)
    cfg = QLearningConfig(
        mdp=mdp, pi0=pi0, alpha=jnp.broadcast_to(jnp.asarray(a, dtype), (S,)),
        criterion=jnp.asarray(crit.criterion_index(criterion), jnp.int32), **kw,
    )
    cfg = cfg.replace(**{k: jnp.asarray(getattr(cfg, k), dtype) for k in ("lr", "lr_power", "q_init", "betas", *RULE_LEAVES)})
    cfg.check()
    return cfg


@struct.dataclass
class AgentState:
    """``q, q_alpha [S, A]``; visit counts ``n_sa [S, A]``, ``n_s [S]``; the exploration map ``alpha [S]``
    and the levelled rule's forgetful visit counts ``visits [S]``; the episode in progress."""

    q: jax.Array
    q_alpha: jax.Array
    n_sa: jax.Array
    n_s: jax.Array
    alpha: jax.Array
    visits: jax.Array
    s: jax.Array
    t_episode: jax.Array
    ep_return: jax.Array
    ep_discount: jax.Array
    episodes: jax.Array
    returns: jax.Array          # [max_episodes] discounted return of each finished episode (NaN: not yet)


def _sample(cdf: jax.Array, u: jax.Array) -> jax.Array:
    """Inverse-CDF draw from a distribution given by its cumulative sums (one uniform, no extra key)."""
    return jnp.minimum(jnp.sum(cdf < u), cdf.shape[-1] - 1)


def _sample_and_rest(cdf: jax.Array, u: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Inverse-CDF draw, and the uniform's position inside the drawn cell, rescaled to [0, 1).

    Given the draw, that position is again uniform and independent of it, so one uniform
    can serve a second, later draw exactly (it halves the random numbers a step needs).
    """
    k = _sample(cdf, u)
    lo = jnp.where(k > 0, cdf[jnp.maximum(k - 1, 0)], 0.0)
    width = cdf[k] - lo
    return k, jnp.clip((u - lo) / jnp.where(width > 0, width, 1.0), 0.0, 1.0 - jnp.finfo(u.dtype).epsneg)


def step(cfg: QLearningConfig, state: AgentState, u: jax.Array, tables: SamplingTables | None = None):
    """One step of the paper's two-stage exploration and the three updates.

    Args:
      u: ``[2]`` uniforms: one for the coin X_t and π0's draw, one for the transition and the restart
        (each second draw reuses its uniform's rescaled remainder, see :func:`_sample_and_rest`).
      tables: ``sampling_tables(cfg)``, if already computed (``train`` computes them once).
    Returns:
      ``(state, (finished, return, s_t, α(s_t)))``.
    """
    mdp, alpha, pi0 = cfg.mdp, state.alpha, cfg.pi0
    tab = sampling_tables(cfg) if tables is None else tables
    s, q, q_alpha = state.s, state.q, state.q_alpha
    is_sur = cfg.criterion == crit.SURROGATE

    # a_chosen <- argmax_a q(s_t, a)        (Q-learning, Expected and Surrogate alike: Surrogate acts on q)
    a_chosen = jnp.argmax(q[s])
    # X_t ~ Bernoulli(1 - α(s_t)); a_env = a_chosen if X_t = 1, else a ~ π0(·|s_t)
    X = (u[0] < 1.0 - alpha[s]).astype(q.dtype)
    u_pi0 = (u[0] - (1.0 - alpha[s])) / jnp.maximum(alpha[s], jnp.finfo(q.dtype).tiny)  # uniform given X_t = 0
    a_env = jnp.where(X > 0, a_chosen, _sample(tab.pi0_cdf[s], u_pi0))
    # r_t, s_{t+1} <- ACT(a_env)
    r = mdp.r[s, a_env]
    j, u_restart = _sample_and_rest(tab.succ_cdf[s, a_env], u[1])
    s_next = tab.succ[s, a_env, j]
    terminated = mdp.terminal[s_next].astype(q.dtype)

    # Step sizes η = c / (1 + n)^ω: per (s, a_env) for q, per s for q_α (all its entries move at each visit).
    if cfg.decaying_lr:
        eta = cfg.lr / (1.0 + state.n_sa[s, a_env]) ** cfg.lr_power
        eta_alpha = cfg.lr / (1.0 + state.n_s[s]) ** cfg.lr_power
    else:
        eta = eta_alpha = cfg.lr

    # y_t <- r_t + γ(1-α) v(s_{t+1}) + γα v^{π0}(s_{t+1})   (Expected and Surrogate);  r_t + γ v(s_{t+1})  (Q-learning)
    # Surrogate's q is "updated exactly as in Expected α-QL"; its own criterion applies to q_α below.
    q_criterion = jnp.where(cfg.criterion == crit.STANDARD, crit.STANDARD, crit.EXPECTED)
    v_next = crit.bootstrap(q_criterion, jnp.max(q[s_next]), crit.policy_average(pi0[s_next], q[s_next]), alpha[s_next])
    y = crit.td_target(r, mdp.gamma, terminated, v_next)
    # q(s_t, a_env) <- (1 - η) q(s_t, a_env) + η y_t      (q always learns the executed action)
    q_new = q.at[s, a_env].set((1.0 - eta) * q[s, a_env] + eta * y)

    # Surrogate only: for every ā, y^ā = r + γ v_α(s')  if ā = a_chosen,
    #                                  X q(s, ā) + (1-X)(r + γ v_α(s'))  otherwise.
    # When π0 played (X = 0) the sample speaks for every chosen action; when it did not,
    # the other entries bootstrap on q, the Expected estimate of their own value.
    y_alpha_chosen = crit.td_target(r, mdp.gamma, terminated, jnp.max(q_alpha[s_next]))  # v_α(s') = max_a q_α(s', a)
    y_alpha = jnp.where(jnp.arange(q.shape[-1]) == a_chosen, y_alpha_chosen, X * q[s] + (1.0 - X) * y_alpha_chosen)
    q_alpha_row = (1.0 - eta_alpha) * q_alpha[s] + eta_alpha * y_alpha
    q_alpha_new = q_alpha.at[s].set(jnp.where(is_sur, q_alpha_row, q_alpha[s]))

    # Episode bookkeeping: the discounted training return from the start state.
    ep_return = state.ep_return + state.ep_discount * r
    t_ep = state.t_episode + 1
    truncated = (cfg.max_episode_steps > 0) & (t_ep >= cfg.max_episode_steps)
    finished = (terminated > 0) | truncated
    s_restart = tab.p0_succ[_sample(tab.p0_cdf, u_restart)]

    new = AgentState(
        q=q_new,
        q_alpha=q_alpha_new,
        n_sa=state.n_sa.at[s, a_env].add(1.0) if cfg.decaying_lr else state.n_sa,
        n_s=state.n_s.at[s].add(1.0) if cfg.decaying_lr else state.n_s,
        alpha=state.alpha,
        visits=state.visits,  # counted once per block by train, from the steps' outputs
        s=jnp.where(finished, s_restart, s_next),
        t_episode=jnp.where(finished, 0, t_ep),
        ep_return=jnp.where(finished, 0.0, ep_return),
        ep_discount=jnp.where(finished, 1.0, state.ep_discount * mdp.gamma),
        episodes=state.episodes + finished.astype(state.episodes.dtype),
        returns=state.returns,  # written once per block by train, from the steps' outputs
    )
    return new, (finished, ep_return, s, alpha[s])


def estimated_gap(q: jax.Array, pi0: jax.Array) -> jax.Array:
    """``[S]`` L̂(s) = max_a q(s, a) − Σ_a π0(a|s) q(s, a) >= 0: what an exploratory step costs by q's reckoning."""
    return jnp.maximum(jnp.max(q, -1) - crit.policy_average(pi0, q), 0.0)


def update_alpha(cfg: QLearningConfig, state: AgentState, block_states: jax.Array) -> AgentState:
    """The levelled rule after a block: visit counts, then the map from L̂ (see ``alpha_rule``).

    Args:
      block_states: ``[K]`` the states the block's steps were taken in.
    """
    S = cfg.mdp.num_states
    rho = cfg.alpha_smoothing
    visits = (1.0 - rho) * state.visits + jnp.zeros(S, state.visits.dtype).at[block_states].add(1.0)
    d = visits / jnp.sum(visits)
    L = estimated_gap(state.q, cfg.pi0)
    # A state seldom visited has an L̂ that says little: it is pulled towards the largest L̂ seen (a costly
    # state until shown otherwise), so that ignorance does not read as "free to explore".
    n0 = cfg.alpha_prior_visits
    L = (visits * L + n0 * jnp.max(L)) / jnp.maximum(visits + n0, jnp.finfo(L.dtype).tiny)
    new = sa.level_map(L, d, cfg.alpha_budget, cfg.alpha_floor, cfg.alpha_max)
    return state.replace(alpha=(1.0 - rho) * state.alpha + rho * new, visits=visits)


@struct.dataclass
class Exact:
    """The exact fixed points a run is measured against (computed once per agent)."""

    q_star: jax.Array      # q*, Q-learning's fixed point
    q_mix: jax.Array       # q^{π^α(π*_α, π0)}, Expected's (and Surrogate's q) fixed point
    q_alpha: jax.Array     # q*_α, Surrogate's q_α fixed point
    v_star: jax.Array      # v*


def learner_config(cfg: QLearningConfig) -> QLearningConfig:
    """``cfg`` with every float leaf in ``learner_dtype``: what the learner samples from and learns with
    (the exact solution and the evaluations read ``cfg`` itself)."""
    if not cfg.learner_dtype:
        return cfg
    dt = jnp.dtype(cfg.learner_dtype)
    return jax.tree.map(lambda x: x.astype(dt) if jnp.issubdtype(x.dtype, jnp.floating) else x, cfg)


def exact_solution(cfg: QLearningConfig) -> Exact:
    """M and its surrogate M_α (:func:`ecjax.dp.alpha.alpha_surrogate`), solved in one program
    (:func:`ecjax.dp.operators.solve_many`)."""
    sol = bm.solve_many(cfg.mdp, al.alpha_surrogate(cfg.mdp, cfg.alpha, cfg.pi0))
    # q_mix = r + γ P v*_α, the ordinary q of the α-optimal mixture (as al.alpha_optimal returns it).
    return Exact(q_star=sol.q[0], q_mix=bm.q_backup(cfg.mdp, sol.v[1]), q_alpha=sol.q[1], v_star=sol.v[0])


def learned_policy(cfg: QLearningConfig, state: AgentState) -> jax.Array:
    """π̂ = argmax q (Q-learning, Expected) or argmax q_α (Surrogate returns the policy greedy w.r.t. q_α)."""
    q = jnp.where(cfg.criterion == crit.SURROGATE, state.q_alpha, state.q)
    return bm.greedy_policy(q)


def evaluate(cfg: QLearningConfig, exact: Exact, state: AgentState) -> dict[str, jax.Array]:
    """Exact values at the start distribution of π̂, π^α(π̂, π0) (α the agent's map now) and π^β(π̂, π0);
    errors of q and q_α (NaN under the levelled rule: their fixed points move with the map)."""
    pi_hat = learned_policy(cfg, state).astype(cfg.mdp.r.dtype)
    fixed = cfg.alpha_rule == "fixed"
    alpha = cfg.alpha if fixed else state.alpha.astype(cfg.mdp.r.dtype)
    p0, live = cfg.mdp.p0, ~cfg.mdp.terminal
    value = lambda pi: ordered_dot(p0, bm.policy_evaluation(cfg.mdp, pi))
    q_fix = jnp.where(cfg.criterion == crit.STANDARD, exact.q_star, exact.q_mix)
    sup = lambda d: jnp.max(jnp.where(live[:, None], jnp.abs(d), 0.0))
    # The 2 + B policies are evaluated in one vmapped solve (one copy of it to compile; the bits are those
    # of separate solves, the engine's reductions being batch-independent).
    mixes = jax.vmap(lambda b: al.mixture(pi_hat, cfg.pi0, b))(cfg.betas)
    values = jax.vmap(value)(jnp.concatenate([pi_hat[None], al.mixture(pi_hat, cfg.pi0, alpha)[None], mixes]))
    return {
        "v_greedy": values[0],
        "v_mix": values[1],
        "v_beta": values[2:],
        "q_err": sup(state.q - q_fix) if fixed else jnp.full((), jnp.nan, alpha.dtype),
        "q_alpha_err": jnp.where((cfg.criterion == crit.SURROGATE) & fixed, sup(state.q_alpha - exact.q_alpha), jnp.nan),
    }


def init_state(cfg: QLearningConfig, s0: jax.Array) -> AgentState:
    S, A = cfg.mdp.num_states, cfg.mdp.num_actions
    dtype = cfg.mdp.r.dtype
    q0 = jnp.full((S, A), cfg.q_init, dtype)
    # Terminal entries are never updated; keeping them at 0 makes v(terminal) = 0 whatever q_init is.
    q0 = jnp.where(cfg.mdp.terminal[:, None], 0.0, q0)
    zero = jnp.zeros((), dtype)
    return AgentState(
        q=q0, q_alpha=q0, n_sa=jnp.zeros((S, A), dtype), n_s=jnp.zeros(S, dtype),
        alpha=jnp.asarray(cfg.alpha, dtype), visits=jnp.zeros(S, dtype), s=s0,
        t_episode=jnp.zeros((), jnp.int32), ep_return=zero, ep_discount=jnp.ones((), dtype),
        episodes=jnp.zeros((), jnp.int32), returns=jnp.full(cfg.max_episodes, jnp.nan, dtype),
    )


def train(cfg: QLearningConfig, key: jax.Array) -> dict[str, jax.Array]:
    """Trains one agent; returns curves sampled every K steps (index 0 is before training).

    Returns:
      ``v_greedy, v_mix [T/K + 1]``, ``v_beta [T/K + 1, B]``, ``q_err, q_alpha_err [T/K + 1]``
      (exact, at ``mdp.p0``), ``train_return [T/K + 1]`` (mean discounted return of the
      episodes finished in each block; NaN if none), ``explore_rate [T/K + 1]`` (each block's mean
      of α(s_t) over its steps: how often π0 is due to act; NaN at 0), ``alpha_final [S]`` (the map
      at the end: ``alpha`` itself under the fixed rule), ``steps [T/K + 1]`` (the env steps of each
      point: 0, K, 2K, ...), ``episode_returns [max_episodes]``, ``episodes`` (count), the final
      ``q`` and ``q_alpha``, and the exact ``v_star_start``.
    """
    ecfg, cfg = cfg, learner_config(cfg)
    mdp, tab = cfg.mdp, sampling_tables(cfg)
    exact = exact_solution(ecfg)
    k_start, k_run = jax.random.split(prng.fast(key))  # the same numbers, drawn by an unrolled Threefry
    state = init_state(cfg, tab.p0_succ[_sample(tab.p0_cdf, jax.random.uniform(k_start, dtype=mdp.r.dtype))])
    K, n_blocks = cfg.eval_every, cfg.num_steps // cfg.eval_every

    # Randomness is drawn per chunk of C steps ([C, 2] uniforms from the chunk's own key): one
    # RNG call per chunk, and a chunk small enough to stay in cache when vmapped over agents.
    C = max(c for c in range(1, min(K, 64) + 1) if K % c == 0)

    def chunk(state, c):
        u = jax.random.uniform(jax.random.fold_in(k_run, c), (C, 2), dtype=mdp.r.dtype)
        progress.tick((c + 1) * C, cfg.num_steps, C)  # traces nothing unless a sweep shows progress
        return jax.lax.scan(lambda st, ui: step(cfg, st, ui, tab), state, u)

    def block(state, b):
        episodes_before = state.episodes
        state, (finished, ret, visited, alpha_s) = jax.lax.scan(chunk, state, b * (K // C) + jnp.arange(K // C))
        finished, ret = finished.reshape(-1), ret.reshape(-1)
        if cfg.alpha_rule == "levelled":
            state = update_alpha(cfg, state, visited.reshape(-1))
        # The block's finished episodes, in order, go to the next free slots (those past max_episodes are dropped).
        slot = episodes_before + jnp.cumsum(finished) - 1
        slot = jnp.where(finished & (slot < cfg.max_episodes), slot, cfg.max_episodes)
        state = state.replace(returns=state.returns.at[slot].set(ret, mode="drop"))
        n_fin = jnp.sum(finished)
        mean_ret = jnp.where(n_fin > 0, ordered_sum(jnp.where(finished, ret, 0.0)) / jnp.maximum(n_fin, 1), jnp.nan)
        return state, (evaluate(ecfg, exact, state), mean_ret, ordered_sum(alpha_s.reshape(-1)) / K)

    state, (curves, train_ret, rate) = jax.lax.scan(block, state, jnp.arange(n_blocks))
    first = evaluate(ecfg, exact, init_state(cfg, state.s))
    curves = jax.tree.map(lambda f, c: jnp.concatenate([f[None], c]), first, curves)
    return {
        **curves,
        "train_return": jnp.concatenate([jnp.full((1,), jnp.nan, train_ret.dtype), train_ret]),
        "explore_rate": jnp.concatenate([jnp.full((1,), jnp.nan, rate.dtype), rate]),
        "alpha_final": state.alpha,
        "episode_returns": state.returns,
        "episodes": state.episodes,
        "q": state.q,
        "q_alpha": state.q_alpha,
        "v_star_start": ordered_dot(ecfg.mdp.p0, exact.v_star),
        "steps": jnp.arange(n_blocks + 1, dtype=jnp.int32) * K,
    }


metrics.declare(train, steps="steps", curves=("v_greedy", "v_mix", "v_beta", "q_err", "q_alpha_err", "train_return",
                                                       "explore_rate"))

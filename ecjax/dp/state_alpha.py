"""State-wise exploration α(s) chosen from L(s), at a fixed exploration budget (beyond the paper).

The α tradeoff theorem, for a state map (:mod:`ecjax.dp.bounds`), bounds the loss of the
α-optimal agent by

    max_s α(s) L(s) / (1-γ)   +   2 (1 - min_s α(s)) γ δ / (1-γ),      L(s) = v*(s) - T^{π0} v*(s):
            bias                          sensitivity

a wrong exploratory action costs L(s) at s.  The paper sets α(s) by hand, low where it knows
L(s) is high.  Here the map is chosen from L: at a fixed *budget* (the mean of α(s) over the
agent's own states, :func:`occupancy`), the bias term is smallest when α(s) L(s) is levelled,

    α(s) = clip(c / L(s), m, α_max),    c such that Σ_s d(s) α(s) = budget           (:func:`level_map`)

(:func:`level_price` finds c, :func:`level_alpha` applies it: a learner that sees its states one at a
time, α-DDQN's ε(s), prices a sample and maps each new state).

(explore freely where mistakes are cheap, little where they are costly), and the floor m trades
the sensitivity term (which wants min α large) against the bias.  :func:`oracle_map` picks the
floor that minimises the bound and makes the budget hold under the state distribution of the
agent that explores with the map it returns (a fixed point, solved by iteration).

Everything is jittable and vmappable (plain ``lax``; bisection for c).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ecjax import _checks
from ecjax.dp import alpha as al
from ecjax.dp import bounds
from ecjax.dp import operators as bm
from ecjax.dp.mdp import FiniteMDP, check_policy


def occupancy(mdp: FiniteMDP, pi: jax.Array) -> jax.Array:
    """``[S]`` the agent's state distribution: the discounted occupancy of the live states under π
    from p0, normalised, ``d ∝ p0ᵀ Σ_t γᵗ (P^π_live)ᵗ``, 0 on terminal states.

    ``P^π_live`` is P^π with the terminal rows zeroed (an episode ends there), so the weights count
    what the agent sees while it plays, not the absorbing tail.
    """
    check_policy("pi", pi, mdp)
    live = ~mdp.terminal
    P = jnp.where(live[:, None], bm.P_pi(mdp, pi), 0.0)
    # (I - γ Pᵀ) x = p0: Iᵀ - γ Pᵀ is diagonally dominant by columns, so elimination without pivoting
    # stays stable (the engine's solver; no LAPACK call).
    x = bm.solve_discounted(mdp.gamma * P.T, mdp.p0.astype(P.dtype))
    x = jnp.where(live, jnp.maximum(x, 0.0), 0.0)
    return x / jnp.sum(x)


def level_alpha(L: jax.Array, c, floor, alpha_max) -> jax.Array:
    """``[...]`` α = clip(c / L, floor, alpha_max) for gaps ``L [...] >= 0`` at the price ``c``;
    α_max where L = 0 (exploring there costs nothing)."""
    return jnp.clip(jnp.where(L > 0, c / jnp.where(L > 0, L, 1.0), jnp.inf), floor, alpha_max)


def level_price(L: jax.Array, d: jax.Array, budget, floor, alpha_max, iterations: int = 60) -> jax.Array:
    """``[]`` the price c of :func:`level_alpha` with ``Σ d α = budget`` (the largest c that does not
    overspend, by bisection; 0 if the floor and the free states, L = 0, alone overspend).

    ``L [S] >= 0``, ``d [S]`` weights summing to 1; needs ``floor <= budget <= alpha_max``.
    """
    _check_level(L, d, budget, floor, alpha_max, iterations)
    c_hi = alpha_max * jnp.max(L) + 1.0

    def step(_, lo_hi):
        lo, hi = lo_hi
        mid = 0.5 * (lo + hi)
        over = jnp.sum(d * level_alpha(L, mid, floor, alpha_max)) > budget
        return jnp.where(over, lo, mid), jnp.where(over, mid, hi)

    return jax.lax.fori_loop(0, iterations, step, (jnp.zeros_like(c_hi), c_hi))[0]


def level_map(L: jax.Array, d: jax.Array, budget, floor, alpha_max, iterations: int = 60) -> jax.Array:
    """``[S]`` α(s) = clip(c / L(s), floor, alpha_max) with ``Σ d α = budget`` (c by bisection).

    ``L [S] >= 0``, ``d [S]`` weights summing to 1; needs ``floor <= budget <= alpha_max``.  States
    with L(s) = 0 cost nothing to explore and get ``alpha_max``, unless that alone spends more than
    the budget; then they share what the floor leaves of it.
    """
    a = level_alpha(L, level_price(L, d, budget, floor, alpha_max, iterations), floor, alpha_max)
    spent0 = jnp.sum(d * a)
    # the free states (L = 0) alone overspend: give them what the budget leaves above the floor
    w_free = jnp.sum(jnp.where(L > 0, 0.0, d))
    free = floor + jnp.where(w_free > 0, (budget - floor) / jnp.where(w_free > 0, w_free, 1.0), 0.0)
    return jnp.where((spent0 > budget) & (L <= 0), jnp.minimum(free, alpha_max), a)


def bound_of_map(L: jax.Array, alpha: jax.Array, gamma, delta) -> jax.Array:
    """The tradeoff theorem's bound for a map (bias + sensitivity), ``[]``."""
    return bounds.alpha_bias_bound(L, alpha, gamma) + bounds.alpha_sensitivity_bound(alpha, gamma, delta)


def level_family(L: jax.Array, d: jax.Array, budget, alpha_min, alpha_max, floors: int = 33) -> jax.Array:
    """``[F, S]`` :func:`level_map` at ``floors`` floors from ``alpha_min`` to the budget (the last is
    the constant map α = budget)."""
    check_budget(budget, alpha_min, alpha_max)
    _checks.check_positive_int("floors", floors, minimum=2)  # the last is the budget, the first alpha_min
    fl = jnp.linspace(0.0, 1.0, floors, dtype=L.dtype) * (budget - alpha_min) + alpha_min
    return jax.vmap(lambda f: level_map(L, d, budget, f, alpha_max))(fl)


@struct.dataclass
class OracleMap:
    """The bound-minimising map at a budget.

    Attributes:
      alpha: ``[S]`` α(s).
      floor: ``[]`` its floor m = min over live states.
      bound: ``[]`` the tradeoff bound it attains (bias + sensitivity at δ).
      spent: ``[]`` Σ d α under the state distribution of the agent exploring with it (the budget, or
        just below it where the spend jumps).
    """

    alpha: jax.Array
    floor: jax.Array
    bound: jax.Array
    spent: jax.Array


def check_budget(budget, alpha_min, alpha_max, low: str = "alpha_min") -> None:
    """``0 <= alpha_min <= budget <= alpha_max <= 1``, when concrete (``low``: how the lowest is called)."""
    for name, v in (("budget", budget), (low, alpha_min), ("alpha_max", alpha_max)):
        _checks.check_range(name, v, 0.0, 1.0)
    if all(_checks.is_concrete(v) for v in (budget, alpha_min, alpha_max)) and not alpha_min <= budget <= alpha_max:
        raise ValueError(f"arguments '{low}' <= 'budget' <= 'alpha_max' must hold; got {alpha_min}, {budget}, "
                         f"{alpha_max}")


def _check_level(L, d, budget, floor, alpha_max, iterations) -> None:
    """A levelled map's inputs, when concrete: finite gaps ``L [S]`` (those <= 0, rounding's too, cost nothing),
    weights ``d [S]`` summing to 1, and ``0 <= floor <= budget <= alpha_max <= 1`` (a floor above the budget
    made α negative)."""
    if d is not None and np.shape(d) != np.shape(L):
        raise ValueError(f"arguments 'L' and 'd' must be [S] of one shape; got {np.shape(L)} and {np.shape(d)}")
    _checks.check_finite("L", L)
    if d is not None:
        _checks.check_distribution("d", d)
    check_budget(budget, floor, alpha_max, low="floor")
    _checks.check_positive_int("iterations", iterations)


def agent_occupancy(mdp: FiniteMDP, pi0: jax.Array, alpha: jax.Array) -> jax.Array:
    """``[S]`` :func:`occupancy` of π^α(π*_α, π0), the agent that explores with ``alpha``."""
    sol = al.alpha_optimal(mdp, alpha, pi0)
    return occupancy(mdp, al.mixture(sol.pi, pi0, alpha))


def own_level_map(mdp: FiniteMDP, pi0: jax.Array, L: jax.Array, budget, floor, alpha_max,
                  iterations: int = 40) -> jax.Array:
    """``[S]`` clip(c / L(s), floor, alpha_max) with the budget spent under the state distribution of
    the agent that explores with this very map, ``Σ agent_occupancy(α) α = budget`` (c by bisection).

    The spend moves with c in jumps where π*_α switches; bisection then returns the map just below
    the jump (its spend, at most the budget, is reported by :func:`oracle_map`).
    """
    _check_level(L, None, budget, floor, alpha_max, iterations)
    c_hi = alpha_max * jnp.max(L) + 1.0

    def alpha_at(c):
        return jnp.clip(jnp.where(L > 0, c / jnp.where(L > 0, L, 1.0), alpha_max), floor, alpha_max)

    def step(_, lo_hi):
        lo, hi = lo_hi
        mid = 0.5 * (lo + hi)
        a = alpha_at(mid)
        over = jnp.sum(agent_occupancy(mdp, pi0, a) * a) > budget
        return jnp.where(over, lo, mid), jnp.where(over, mid, hi)

    lo, _ = jax.lax.fori_loop(0, iterations, step, (jnp.zeros_like(c_hi), c_hi))
    return alpha_at(lo)


def own_level_family(mdp: FiniteMDP, pi0: jax.Array, budget, *, alpha_min=0.0, alpha_max=1.0,
                     floors: int = 17) -> jax.Array:
    """``[F, S]`` :func:`own_level_map` at ``floors`` floors from ``alpha_min`` to the budget."""
    check_budget(budget, alpha_min, alpha_max)
    _checks.check_positive_int("floors", floors, minimum=2)
    L = bounds.lipschitz(mdp, pi0)
    fl = jnp.linspace(0.0, 1.0, floors, dtype=L.dtype) * (budget - alpha_min) + alpha_min
    return jax.vmap(lambda f: own_level_map(mdp, pi0, L, budget, f, alpha_max))(fl)


def oracle_map(mdp: FiniteMDP, pi0: jax.Array, budget, delta, *, alpha_min=0.0, alpha_max=1.0,
               floors: int = 17) -> OracleMap:
    """The map of :func:`own_level_family` that minimises the tradeoff bound at δ: a rule that needs L
    (from the exact v*), the budget and δ only."""
    check_budget(budget, alpha_min, alpha_max)
    _checks.check_range("delta", delta, 0.0, float("inf"))
    L = bounds.lipschitz(mdp, pi0)
    fam = own_level_family(mdp, pi0, budget, alpha_min=alpha_min, alpha_max=alpha_max, floors=floors)
    b = jax.vmap(lambda a: bound_of_map(L, a, mdp.gamma, delta))(fam)
    alpha = fam[jnp.argmin(b)]
    live = ~mdp.terminal
    return OracleMap(alpha=alpha, floor=jnp.min(jnp.where(live, alpha, jnp.inf)), bound=jnp.min(b),
                     spent=jnp.sum(agent_occupancy(mdp, pi0, alpha) * alpha))

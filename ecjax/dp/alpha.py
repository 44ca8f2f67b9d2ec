"""The α-optimal criterion (Section 3) and its q-functions (Section 5.1).

An agent that plays ``π'`` w.p. ``1-α`` and ``π0`` w.p. ``α`` plays the
mixture ``π^α(π', π0) = (1-α) π' + α π0``.  The α-optimal policy ``π*_α``
maximises the value of that mixture; it is the optimal policy of the
surrogate MDP ``M_α`` (Lemma "equivalence", Proposition "surrogate Bellman"):

    r_α(s,a)    = (1-α) r(s,a)    + α r^{π0}(s)
    P_α(s'|s,a) = (1-α) P(s'|s,a) + α P^{π0}(s'|s)

``alpha`` is a scalar or a state map ``α(s)`` of shape ``[S]`` (the mixture
at state s uses α(s)).  Everything is jittable and vmappable over α.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from ecjax import _checks
from ecjax.criterion import exploring_value, policy_average
from ecjax.dp import operators as bm
from ecjax.dp.mdp import FiniteMDP, assert_mdp_shapes, check_policy


def check_alpha_inputs(mdp: FiniteMDP, alpha, pi0) -> None:
    """Validates the MDP's shapes, α (scalar or ``[S]`` in [0, 1]) and π0 (a policy of ``mdp``) when concrete."""
    assert_mdp_shapes(mdp)
    _checks.check_alpha("alpha", alpha, mdp.num_states)
    check_policy("pi0", pi0, mdp)


def _per_state(alpha: jax.Array, like: jax.Array) -> jax.Array:
    """α as ``[S, 1]`` for broadcasting against ``[S, A]`` arrays."""
    alpha = jnp.asarray(alpha, like.dtype)
    return jnp.broadcast_to(alpha, like.shape[:1])[:, None]


def mixture(pi1: jax.Array, pi2: jax.Array, alpha: jax.Array) -> jax.Array:
    """``π^α(π1, π2) = (1-α) π1 + α π2``, ``[S, A]`` (α scalar or ``[S]`` in [0, 1])."""
    if jnp.ndim(pi1) != 2 or jnp.shape(pi1) != jnp.shape(pi2):
        raise ValueError(f"arguments 'pi1' and 'pi2' must be policies [S, A] of one shape; got {jnp.shape(pi1)} "
                         f"and {jnp.shape(pi2)}")
    _checks.check_alpha("alpha", alpha, jnp.shape(pi1)[0])  # outside [0, 1] the mixture is no policy
    a = _per_state(alpha, pi1)
    return (1.0 - a) * pi1 + a * pi2


def alpha_surrogate(mdp: FiniteMDP, alpha: jax.Array, pi0: jax.Array) -> FiniteMDP:
    """The surrogate MDP ``M_α``: exploration folded into the environment.

    Its value of a policy π is the original value of the mixture π^α(π, π0)
    (the equivalence lemma), so its optimal policy is the α-optimal policy.
    """
    check_alpha_inputs(mdp, alpha, pi0)
    a = _per_state(alpha, mdp.r)
    r0 = bm.r_pi(mdp, pi0)[:, None]                 # r^{π0}(s)
    P0 = bm.P_pi(mdp, pi0)[:, None, :]              # P^{π0}(s'|s)
    return mdp.replace(
        r=(1.0 - a) * mdp.r + a * r0,
        P=(1.0 - a)[..., None] * mdp.P + a[..., None] * P0,
    )


def bellman_alpha_pi(mdp: FiniteMDP, alpha: jax.Array, pi0: jax.Array, pi: jax.Array, v: jax.Array) -> jax.Array:
    """``T^π_α v = (1-α) T^π v + α T^{π0} v`` (Proposition, claim 1), ``[S]``."""
    a = jnp.broadcast_to(jnp.asarray(alpha, v.dtype), v.shape)
    return (1.0 - a) * bm.bellman_pi(mdp, pi, v) + a * bm.bellman_pi(mdp, pi0, v)


def bellman_alpha(mdp: FiniteMDP, alpha: jax.Array, pi0: jax.Array, v: jax.Array) -> jax.Array:
    """``T_α v = (1-α) T v + α T^{π0} v`` (Proposition, claim 2), ``[S]``."""
    a = jnp.broadcast_to(jnp.asarray(alpha, v.dtype), v.shape)
    return (1.0 - a) * bm.bellman(mdp, v) + a * bm.bellman_pi(mdp, pi0, v)


def explore_value(q: jax.Array, alpha: jax.Array, pi0: jax.Array) -> jax.Array:
    """``[S]`` value of exploring from each state with ``q``: (1-α) max_a q + α Σ_a π0 q.

    This is the one quantity the Expected criterion bootstraps on (T^Eq_α below,
    the target of Expected α-Q-learning, α-DDQN's Expected target).
    """
    if jnp.shape(q)[-1:] != jnp.shape(pi0)[-1:] or jnp.ndim(q) != jnp.ndim(pi0):
        raise ValueError(f"arguments 'q' and 'pi0' must have one shape ([S, A], or [A] for one state); got "
                         f"{jnp.shape(q)} and {jnp.shape(pi0)}")
    a = jnp.broadcast_to(jnp.asarray(alpha, q.dtype), q.shape[:1])
    return exploring_value(jnp.max(q, axis=-1), policy_average(pi0, q), a)


def bellman_expected_q(mdp: FiniteMDP, alpha: jax.Array, pi0: jax.Array, q: jax.Array) -> jax.Array:
    """``T^Eq_α q(s,a) = r(s,a) + γ Σ_s' P(s'|s,a) [(1-α(s')) max q(s') + α(s') Σ π0 q(s')]``.

    The operator behind Expected α-Q-learning; a γ-contraction whose fixed point
    is ``q^{π^α(π*_α, π0)}`` (Appendix, Lemma "T^Eq fixed point").  ``[S, A]``.
    """
    return bm.q_backup(mdp, explore_value(q, alpha, pi0))


@struct.dataclass
class AlphaSolution:
    """The exact α-optimal solution.

    Attributes:
      v: ``[S]`` v*_α, the α-optimal value (= value of π^α(π*_α, π0) on M).
      q_alpha: ``[S, A]`` q*_α, the optimal q of the surrogate M_α (Surrogate approach).
      q_mix: ``[S, A]`` q^{π^α(π*_α, π0)} = r + γ P v*_α, the ordinary q of the
        mixture (Expected approach; fixed point of T^Eq_α).
      pi: ``[S, A]`` a deterministic α-optimal policy π*_α (greedy w.r.t. both q's).
      residual: ``[]`` ‖T_α v - v‖∞ of the returned value.
    """

    v: jax.Array
    q_alpha: jax.Array
    q_mix: jax.Array
    pi: jax.Array
    residual: jax.Array


def alpha_optimal(mdp: FiniteMDP, alpha: jax.Array, pi0: jax.Array) -> AlphaSolution:
    """Solves the α-optimal criterion exactly (policy iteration on ``M_α``)."""
    check_alpha_inputs(mdp, alpha, pi0)
    sol = bm.solve(alpha_surrogate(mdp, alpha, pi0))
    return AlphaSolution(
        v=sol.v,
        q_alpha=sol.q,
        q_mix=bm.q_backup(mdp, sol.v),
        pi=sol.pi,
        residual=jnp.max(jnp.abs(bellman_alpha(mdp, alpha, pi0, sol.v) - sol.v)),
    )


def mixture_value(mdp: FiniteMDP, pi: jax.Array, alpha: jax.Array, pi0: jax.Array) -> jax.Array:
    """``[S]`` exact value of acting with π^α(π, π0) on M (= v^π_α on M_α)."""
    return bm.policy_evaluation(mdp, mixture(pi, pi0, alpha))

"""Finite MDPs as pytrees.

A :class:`FiniteMDP` holds ``P[S, A, S']``, ``r[S, A]``, the discount ``gamma``,
a ``terminal[S]`` mask and a start distribution ``p0[S]``.  Every field is an
array leaf, so MDPs stack and ``vmap`` like any other pytree (a batch of MDPs
is a ``FiniteMDP`` whose leaves have a leading batch axis).

Terminal states are absorbing with zero reward: :func:`finite_mdp` rewrites
their rows, so every operator of the engine is the plain discounted one and
the value of a terminal state is exactly 0.  Learners use ``terminal`` to end
an episode and ``p0`` to start the next.
"""

from __future__ import annotations

from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ecjax import _checks


@struct.dataclass
class FiniteMDP:
    """A finite discounted MDP.

    Attributes:
      P: ``[S, A, S']`` transition probabilities, rows sum to one.
      r: ``[S, A]`` expected immediate reward of taking ``a`` in ``s``.
      gamma: ``[]`` discount factor in [0, 1).
      terminal: ``[S]`` bool, states where an episode ends (absorbing, reward 0).
      p0: ``[S]`` start-state distribution.
    """

    P: jax.Array
    r: jax.Array
    gamma: jax.Array
    terminal: jax.Array
    p0: jax.Array

    @property
    def num_states(self) -> int:
        return self.r.shape[-2]

    @property
    def num_actions(self) -> int:
        return self.r.shape[-1]


def finite_mdp(
    P: Any,
    r: Any,
    gamma: Any,
    terminal: Any | None = None,
    p0: Any | None = None,
    *,
    dtype: Any = None,
) -> FiniteMDP:
    """Builds and validates a :class:`FiniteMDP`.

    Args:
      P: ``[S, A, S']`` transition probabilities.
      r: ``[S, A]`` rewards.
      gamma: discount in [0, 1).
      terminal: optional ``[S]`` bool mask; those rows become absorbing with zero reward.
      p0: optional ``[S]`` start distribution (default: uniform over non-terminal states).
      dtype: float dtype of the arrays (default: that of ``r`` as JAX holds it: float64 needs
        ``jax_enable_x64``, otherwise float32; a non-float ``r`` gives JAX's default float).

    Raises:
      ValueError: naming the argument, for wrong shapes, rows of ``P`` that do not
        sum to one, ``gamma`` outside [0, 1), or a ``p0`` that is not a distribution.
    """
    P_np = np.asarray(P)
    r_np = np.asarray(r)
    if P_np.ndim != 3 or P_np.shape[0] != P_np.shape[2]:
        raise ValueError(f"argument 'P' must have shape (S, A, S); got {P_np.shape}")
    S, A, _ = P_np.shape
    _checks.check_shape("r", r_np, (S, A))
    _checks.check_finite("r", r_np)
    _checks.check_range("gamma", gamma, 0.0, 1.0, hi_open=True)
    _checks.check_shape("gamma", np.asarray(gamma), ())
    if terminal is None:
        term_np = np.zeros(S, dtype=bool)
    else:
        term_np = np.asarray(terminal, dtype=bool)
        _checks.check_shape("terminal", term_np, (S,))
    # Terminal rows are rewritten below, so only the others must be distributions.
    _checks.check_distribution("P", P_np[~term_np], axis=-1)
    if p0 is None:
        if term_np.all():
            raise ValueError("argument 'terminal' marks every state terminal; give 'p0' or leave a state open")
        p0_np = (~term_np).astype(np.float64) / (~term_np).sum()
    else:
        p0_np = np.asarray(p0, dtype=np.float64)
        _checks.check_shape("p0", p0_np, (S,))
        _checks.check_distribution("p0", p0_np)
    if dtype is None:  # r's float dtype, as JAX holds it (float64 only with jax_enable_x64): no truncation warning
        dtype = jax.dtypes.canonicalize_dtype(r_np.dtype if np.issubdtype(r_np.dtype, np.floating) else np.float64)
    # Terminal states: absorbing self-loop with zero reward, so v(terminal) = 0 exactly.
    P_np = np.where(term_np[:, None, None], np.eye(S)[:, None, :], P_np)
    r_np = np.where(term_np[:, None], 0.0, r_np)
    return FiniteMDP(
        P=jnp.asarray(P_np, dtype=dtype),
        r=jnp.asarray(r_np, dtype=dtype),
        gamma=jnp.asarray(gamma, dtype=dtype),
        terminal=jnp.asarray(term_np),
        p0=jnp.asarray(p0_np, dtype=dtype),
    )


def random_mdp(
    key: jax.Array,
    num_states: int,
    num_actions: int,
    gamma: float = 0.9,
    *,
    branching: int | None = None,
    dtype: Any = jnp.float32,
) -> FiniteMDP:
    """A random MDP (Dirichlet transitions, uniform rewards in [0, 1]); jittable in ``key``.

    Args:
      key: PRNG key.
      num_states, num_actions: sizes (static).
      gamma: discount.
      branching: if given, each (s, a) reaches only this many random next states.
    """
    _checks.check_positive_int("num_states", num_states)
    _checks.check_positive_int("num_actions", num_actions)
    _checks.check_range("gamma", gamma, 0.0, 1.0, hi_open=True)
    if branching is not None:
        _checks.check_positive_int("branching", branching)
        if branching > num_states:
            raise ValueError(f"argument 'branching' must lie in [1, num_states={num_states}]; got {branching}")
    k_p, k_r, k_m = jax.random.split(key, 3)
    P = jax.random.dirichlet(k_p, jnp.ones(num_states, dtype), (num_states, num_actions))
    if branching is not None and branching < num_states:
        scores = jax.random.uniform(k_m, (num_states, num_actions, num_states))
        thresh = jnp.sort(scores, axis=-1)[..., -branching][..., None]
        P = jnp.where(scores >= thresh, P, 0.0)
        P = P / P.sum(-1, keepdims=True)
    r = jax.random.uniform(k_r, (num_states, num_actions), dtype)
    return FiniteMDP(
        P=P.astype(dtype),
        r=r,
        gamma=jnp.asarray(gamma, dtype),
        terminal=jnp.zeros(num_states, bool),
        p0=jnp.full(num_states, 1.0 / num_states, dtype),
    )


def uniform_policy(num_states: int, num_actions: int, dtype: Any = None) -> jax.Array:
    """``[S, A]`` uniform policy (the paper's usual π0)."""
    _checks.check_positive_int("num_states", num_states)
    _checks.check_positive_int("num_actions", num_actions)
    return jnp.full((num_states, num_actions), 1.0 / num_actions, dtype=dtype)


def deterministic_policy(actions: Any, num_actions: int, dtype: Any = None) -> jax.Array:
    """``[S, A]`` one-hot policy from ``actions[S]`` (integer action per state)."""
    _checks.check_positive_int("num_actions", num_actions)
    if _checks.is_concrete(actions):
        a = np.asarray(actions)
        if a.dtype.kind not in "iu" or a.ndim != 1 or (a < 0).any() or (a >= num_actions).any():
            raise ValueError(f"argument 'actions' must be a [S] integer array in [0, {num_actions}); got {a.tolist()!r:.80}")
    return jax.nn.one_hot(jnp.asarray(actions), num_actions, dtype=dtype)


def check_policy(name: str, pi: Any, mdp: FiniteMDP) -> None:
    """Validates a policy ``pi[S, A]`` against ``mdp`` (shape and distribution)."""
    check_mdp(mdp)
    if tuple(np.shape(pi)) != (mdp.num_states, mdp.num_actions):
        raise ValueError(
            f"argument '{name}' must be a policy of shape ({mdp.num_states}, {mdp.num_actions}); got {tuple(np.shape(pi))}"
        )
    _checks.check_distribution(name, pi, axis=-1)


def check_mdp(mdp: Any, name: str = "mdp") -> None:
    _checks.check_type(name, mdp, FiniteMDP, "a FiniteMDP (build one with ecjax.dp.finite_mdp)")


def assert_mdp_shapes(mdp: FiniteMDP) -> None:
    """Static shape consistency of an MDP built by hand (``FiniteMDP(...)`` skips :func:`finite_mdp`'s checks).

    Raises ``ValueError`` naming the field; works on batched MDPs too (leading axes must agree).
    """
    check_mdp(mdp)
    S, A = mdp.r.shape[-2:]
    lead = mdp.r.shape[:-2]
    for name, want in (("P", (*lead, S, A, S)), ("terminal", (*lead, S)), ("p0", (*lead, S))):
        try:
            chex.assert_shape(getattr(mdp, name), want)
        except AssertionError:
            raise ValueError(f"argument 'mdp.{name}' must have shape {want}; got {np.shape(getattr(mdp, name))}") from None


def check_mdp_values(mdp: FiniteMDP, name: str = "mdp") -> None:
    """The checks :func:`finite_mdp` applies, on an MDP built by hand or taken from a sweep's grid.

    Shapes (:func:`assert_mdp_shapes`), then, where the values are concrete: finite rewards, a
    discount in [0, 1), a bool ``terminal``, rows of ``P`` and ``p0`` that are distributions, and
    terminal states absorbing with zero reward (the engine's invariant).  Batched MDPs are
    checked member by member.  Raises ``ValueError`` naming the field (``mdp.P`` ...).
    """
    assert_mdp_shapes(mdp)
    if not _checks.is_concrete(mdp):
        return
    lead = np.shape(mdp.r)[:-2]
    if lead:
        arrs = {f: np.asarray(getattr(mdp, f)) for f in ("P", "r", "gamma", "terminal", "p0")}
        if arrs["gamma"].shape not in ((), lead):
            raise ValueError(f"argument '{name}.gamma' must have shape () or {lead}; got {arrs['gamma'].shape}")
        for i in np.ndindex(*lead):
            g = arrs["gamma"] if arrs["gamma"].ndim == 0 else arrs["gamma"][i]
            check_mdp_values(FiniteMDP(P=arrs["P"][i], r=arrs["r"][i], gamma=g, terminal=arrs["terminal"][i],
                                       p0=arrs["p0"][i]), name)
        return
    _checks.check_shape(f"{name}.gamma", np.asarray(mdp.gamma), ())
    _checks.check_finite(f"{name}.r", mdp.r)
    _checks.check_range(f"{name}.gamma", mdp.gamma, 0.0, 1.0, hi_open=True)
    term = np.asarray(mdp.terminal)
    if term.dtype != bool:
        raise ValueError(f"argument '{name}.terminal' must be a bool mask; got dtype {term.dtype}")
    P, r = np.asarray(mdp.P, np.float64), np.asarray(mdp.r, np.float64)
    _checks.check_distribution(f"{name}.P", P[~term], axis=-1)
    _checks.check_distribution(f"{name}.p0", mdp.p0)
    S = P.shape[0]
    eye = np.eye(S)
    bad = [int(s) for s in np.flatnonzero(term) if not (np.all(P[s] == eye[s]) and np.all(r[s] == 0))]
    if bad:
        raise ValueError(f"argument '{name}.terminal' marks state(s) {bad[:5]} terminal, but their rows are not "
                         "absorbing with zero reward; build the MDP with ecjax.dp.finite_mdp, which makes them so")

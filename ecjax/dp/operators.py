"""Exact dynamic programming on a :class:`FiniteMDP` (Section 2 of the paper).

Notation follows the paper: ``T^π v = r^π + γ P^π v``, ``T v = max_π T^π v``,
the greedy set ``G(v) = {π : T^π v = T v}``.  Policies are ``π[S, A]`` arrays.
All functions are pure, jittable and vmappable (over MDPs, policies, values).
Contractions add in a fixed order (:mod:`ecjax._numerics`), so an exact value is
the same to the bit whatever batch it is computed in.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ecjax import _checks
from ecjax._numerics import ordered_dot
from ecjax.dp.mdp import FiniteMDP, check_mdp, check_policy


def _check_v(mdp: FiniteMDP, v, name: str = "v") -> None:
    check_mdp(mdp)
    if tuple(jnp.shape(v))[-1:] != (mdp.r.shape[-2],):
        raise ValueError(f"argument '{name}' must be a value function of shape (S,) = ({mdp.r.shape[-2]},); "
                         f"got shape {tuple(jnp.shape(v))}")
    _checks.check_finite(name, v)  # a NaN v0 stopped value iteration at once (NaN > tol is False)


def r_pi(mdp: FiniteMDP, pi: jax.Array) -> jax.Array:
    """``[S]`` reward of policy ``pi[S, A]``: r^π(s) = Σ_a π(a|s) r(s,a)."""
    return ordered_dot(pi, mdp.r)


def P_pi(mdp: FiniteMDP, pi: jax.Array) -> jax.Array:
    """``[S, S']`` dynamics of policy ``pi``: P^π(s'|s) = Σ_a π(a|s) P(s'|s,a)."""
    return ordered_dot(pi[:, :, None], mdp.P, axis=1)


def q_backup(mdp: FiniteMDP, v: jax.Array) -> jax.Array:
    """``[S, A]`` one-step look-ahead q(s,a) = r(s,a) + γ Σ_s' P(s'|s,a) v(s')."""
    _check_v(mdp, v)
    return mdp.r + mdp.gamma * ordered_dot(mdp.P, v)


def bellman_pi(mdp: FiniteMDP, pi: jax.Array, v: jax.Array) -> jax.Array:
    """T^π v, ``[S]``."""
    check_policy("pi", pi, mdp)
    return ordered_dot(pi, q_backup(mdp, v))


def bellman(mdp: FiniteMDP, v: jax.Array) -> jax.Array:
    """T v = max_a (r + γ P v), ``[S]``."""
    return jnp.max(q_backup(mdp, v), axis=-1)


def bellman_q(mdp: FiniteMDP, q: jax.Array) -> jax.Array:
    """The q-optimal operator T^q q(s,a) = r + γ Σ P max_a' q(s',a'), ``[S, A]``."""
    return q_backup(mdp, jnp.max(q, axis=-1))


def greedy_set(q: jax.Array, tol: float = 0.0) -> jax.Array:
    """``[S, A]`` bool mask of G: the actions within ``tol`` of ``max_a q(s, a)``.

    Ties are kept, not broken: with ``tol=0`` exact ties all belong to the set,
    and a positive ``tol`` absorbs floating-point noise (values computed two
    ways rarely tie bit for bit).  Use :func:`greedy_policy` to pick from the set.
    """
    return q >= jnp.max(q, axis=-1, keepdims=True) - tol


def greedy_policy(q: jax.Array, tol: float = 0.0, tie: str = "first") -> jax.Array:
    """A policy ``π[S, A]`` in the greedy set of ``q`` (see :func:`greedy_set`).

    Args:
      q: ``[..., S, A]`` action values.
      tol: actions within ``tol`` of the maximum count as tied.
      tie: how to choose among tied actions: ``"first"`` (lowest index, the
        deterministic ``argmax`` convention), ``"last"`` (highest index) or
        ``"uniform"`` (the uniform distribution over the greedy set; a
        member of the convex hull of G, so optimal whenever G's members are).
    """
    _checks.check_range("tol", tol, 0.0, float("inf"))
    if _checks.is_concrete(q) and np.isnan(np.asarray(q)).any():  # argmax picks a NaN (-inf masks are fine)
        raise ValueError("argument 'q' has NaN entries; a greedy action among them is not defined")
    mask = greedy_set(q, tol)
    A = q.shape[-1]
    if tie == "uniform":
        m = mask.astype(q.dtype)
        return m / jnp.sum(m, axis=-1, keepdims=True)
    if tie == "first":
        idx = jnp.argmax(mask, axis=-1)
    elif tie == "last":
        idx = A - 1 - jnp.argmax(mask[..., ::-1], axis=-1)
    else:
        raise ValueError(f"argument 'tie' must be one of ('first', 'last', 'uniform'); got {tie!r}")
    return jax.nn.one_hot(idx, A, dtype=q.dtype)


def solve_discounted(M: jax.Array, b: jax.Array) -> jax.Array:
    """Solves ``(I - M) x = b`` for a substochastic-times-γ matrix ``M`` (``M >= 0``, rows sum <= γ < 1).

    Gauss-Jordan elimination without pivoting, in plain ``lax`` ops: ``I - M`` is
    strictly diagonally dominant by rows, every Schur complement stays so, and
    elimination without pivoting is then stable.  It avoids LAPACK custom calls
    (``jnp.linalg.solve``), which with jaxlib 0.10.2 on CPU deadlocked the XLA
    runtime inside large vmapped graphs (README, "Known issues").
    ``[S, S], [S] -> [S]``; O(S³) flops, exact to floating-point round-off.
    """
    S = b.shape[-1]
    A = jnp.eye(S, dtype=b.dtype) - M
    Ab = jnp.concatenate([A, b[:, None]], axis=1)  # [S, S+1]

    def eliminate(k, Ab):
        row = Ab[k] / Ab[k, k]
        col = Ab[:, k].at[k].set(0.0)
        return (Ab - col[:, None] * row[None, :]).at[k].set(row)

    Ab = jax.lax.fori_loop(0, S, eliminate, Ab)
    return Ab[:, S]


def policy_evaluation(mdp: FiniteMDP, pi: jax.Array) -> jax.Array:
    """Exact ``v^π = (I - γ P^π)^{-1} r^π`` by a linear solve, ``[S]``."""
    check_policy("pi", pi, mdp)
    return solve_discounted(mdp.gamma * P_pi(mdp, pi), r_pi(mdp, pi))


def q_policy(mdp: FiniteMDP, pi: jax.Array) -> jax.Array:
    """Exact ``q^π(s,a) = r(s,a) + γ Σ P(s'|s,a) v^π(s')``, ``[S, A]``."""
    return q_backup(mdp, policy_evaluation(mdp, pi))


@struct.dataclass
class Solution:
    """An exact solution of an MDP: optimal value, q-function and a greedy policy.

    Attributes:
      v: ``[S]`` optimal value v*.
      q: ``[S, A]`` optimal q-function q*.
      pi: ``[S, A]`` a deterministic optimal policy (lowest-index tie-break).
      iterations: ``[]`` policy-iteration steps taken.
      residual: ``[]`` final Bellman residual ‖T v - v‖∞ (certifies optimality).
    """

    v: jax.Array
    q: jax.Array
    pi: jax.Array
    iterations: jax.Array
    residual: jax.Array


def solve(mdp: FiniteMDP, max_iterations: int = 1000) -> Solution:
    """Solves ``mdp`` exactly by policy iteration (Howard).

    Each step evaluates the current policy with a linear solve and improves it
    greedily; the current action is kept when it is still greedy (so exact
    ties cannot make the iteration cycle).  It stops when the policy is stable,
    which for a finite MDP happens after finitely many steps, and returns the
    exact v* (to the precision of the linear solve) with its residual.  Stopped by
    ``max_iterations`` instead, it returns the last policy evaluated, its value and
    q, and the residual shows how far they are from optimal.
    """
    check_mdp(mdp)
    _checks.check_positive_int("max_iterations", max_iterations)
    S, A = mdp.num_states, mdp.num_actions
    dtype = mdp.r.dtype
    # Relative tolerance on "still greedy": enough to ignore round-off, far below any real gap.
    eps = jnp.finfo(dtype).eps * 64

    def improve(pi_idx, q):
        best = jnp.max(q, axis=-1)
        tol = eps * (1.0 + jnp.abs(best))
        cur = jnp.take_along_axis(q, pi_idx[:, None], axis=-1)[:, 0]
        keep = cur >= best - tol
        return jnp.where(keep, pi_idx, jnp.argmax(q, axis=-1).astype(pi_idx.dtype))

    def evaluate(pi_idx):
        return policy_evaluation(mdp, jax.nn.one_hot(pi_idx, A, dtype=dtype))

    # The loop body is the one evaluate-and-improve step of the program (none before or after it, which
    # would each be a copy of the linear solve to compile).  Carried: the policy last evaluated, its
    # value v and its q = r + γ P v, and its improvement, which is evaluated next unless it is the same policy.
    def cond(c):
        evaluated, _, _, improved, it = c
        return jnp.logical_and(jnp.any(evaluated != improved), it < max_iterations)

    def body(c):
        _, _, _, pi_idx, it = c
        v = evaluate(pi_idx)
        q = q_backup(mdp, v)
        return pi_idx, v, q, improve(pi_idx, q), it + 1

    none = jnp.full(S, -1, jnp.int32)  # no policy evaluated yet: the first step always runs
    init = (none, jnp.zeros(S, dtype), jnp.zeros((S, A), dtype), jnp.zeros(S, jnp.int32), jnp.asarray(0))
    pi_idx, v, q, _, iters = jax.lax.while_loop(cond, body, init)
    return Solution(
        v=v,
        q=q,
        pi=jax.nn.one_hot(pi_idx, A, dtype=dtype),
        iterations=iters,
        residual=jnp.max(jnp.abs(jnp.max(q, axis=-1) - v)),
    )


def solve_many(*mdps: FiniteMDP, max_iterations: int = 1000) -> Solution:
    """Solves MDPs of one shape (e.g. M and its surrogate) in one vmapped :func:`solve`: each field of the
    result gains a leading axis, one entry per MDP in the order given.

    One copy of policy iteration to compile instead of one per MDP; each entry holds the bits of solving
    that MDP alone (the engine's reductions add in a fixed order whatever the batch), and the loop runs
    until the last of them is stable (the others' results are kept as they stopped).
    """
    if not mdps:
        raise ValueError("argument 'mdps': solve_many needs at least one MDP; got none")
    for mdp in mdps:
        check_mdp(mdp)
    stacked = jax.tree.map(lambda *leaves: jnp.stack(leaves), *mdps)
    return jax.vmap(lambda m: solve(m, max_iterations))(stacked)


def value_iteration(
    mdp: FiniteMDP,
    v0: jax.Array | None = None,
    tol: float = 1e-10,
    max_iterations: int = 100_000,
    operator=None,
) -> tuple[jax.Array, jax.Array]:
    """Iterates ``v <- operator(mdp, v)`` (default: :func:`bellman`) to its fixed point.

    Stops when ``‖T v - v‖∞ <= tol``; the error of the result is then at most
    ``tol * γ / (1 - γ)``.  Returns ``(v, iterations)``.  Any γ-contraction on
    ``[S]`` with signature ``operator(mdp, v)`` works (e.g. a surrogate operator).
    """
    check_mdp(mdp)
    _checks.check_range("tol", tol, 0.0, float("inf"), lo_open=True)
    _checks.check_positive_int("max_iterations", max_iterations)
    op = bellman if operator is None else operator
    v0 = jnp.zeros(mdp.num_states, mdp.r.dtype) if v0 is None else v0
    _check_v(mdp, v0, "v0")

    def cond(c):
        _, res, it = c
        return jnp.logical_and(res > tol, it < max_iterations)

    def body(c):
        v, _, it = c
        v_new = op(mdp, v)
        return v_new, jnp.max(jnp.abs(v_new - v)), it + 1

    v, _, it = jax.lax.while_loop(cond, body, (v0, jnp.asarray(jnp.inf, v0.dtype), jnp.asarray(0)))
    return v, it

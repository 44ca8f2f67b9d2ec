"""The σ-optimal criterion for continuous actions (Section 4, Appendix "bounded action space").

A continuous-action MDP has finitely many states, an action box
``[low, high]^d`` and reward / transition functions continuous in the action.
The agent plays ``a_env = P_box(a_chosen + n)``, ``n ~ N(0, diag(σ²))``, where
``P_box`` projects onto the box (the out-of-box mass lands on the boundary,
as the appendix defines the extended MDP).  The surrogate ``M_σ`` has

    r_σ(s,a)    = E_n[ r(s, P_box(a+n)) ]
    P_σ(s'|s,a) = E_n[ P(s'|s, P_box(a+n)) ]

computed here by quadrature, per dimension: Gauss-Legendre nodes on the part
of ``[a-kσ, a+kσ]`` inside the box weighted by the Gaussian density, plus two
atoms on the box faces carrying the exact out-of-box mass Φ((low-a)/σ) and
1-Φ((high-a)/σ).  Where r or P has a kink or a jump in the action (a cliff's
edge, a tent interpolation, |a|), Gauss-Legendre converges only polynomially
across it; ``breakpoints`` names those action values and the quadrature splits
its interval there, so that each piece is smooth.  Restricting the means to a grid of actions makes ``M_σ`` a
:class:`FiniteMDP` that the exact engine solves; its optimal policy is the mean
σ-optimal policy μ*_σ on that grid.  σ is a traced leaf (vmappable); σ=0 gives
back the plain MDP on the grid.
"""

from __future__ import annotations

import itertools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ecjax import _checks
from ecjax.dp import operators as bm
from ecjax.dp.mdp import FiniteMDP


@struct.dataclass
class ContinuousActionMDP:
    """A finite-state MDP with a continuous action box.

    Attributes:
      reward: ``reward(s, a) -> []``, ``s`` an int state index, ``a`` a ``[d]`` action (pure JAX).
      transition: ``transition(s, a) -> [S]`` next-state distribution (pure JAX).
      low, high: ``[d]`` bounds of the action box.
      gamma: discount in [0, 1).
      terminal: ``[S]`` bool mask of absorbing zero-reward states.
      p0: ``[S]`` start distribution.
      breakpoints: per dimension, a sorted tuple of action values where r or P may be
        non-smooth in that coordinate (for every state); ``()`` where there are none.
    """

    reward: Callable = struct.field(pytree_node=False)
    transition: Callable = struct.field(pytree_node=False)
    num_states: int = struct.field(pytree_node=False)
    low: jax.Array = None
    high: jax.Array = None
    gamma: jax.Array = None
    terminal: jax.Array = None
    p0: jax.Array = None
    breakpoints: tuple = struct.field(pytree_node=False, default=())

    @property
    def action_dim(self) -> int:
        return self.low.shape[-1]


def continuous_action_mdp(
    reward: Callable,
    transition: Callable,
    num_states: int,
    low: Any,
    high: Any,
    gamma: Any,
    terminal: Any | None = None,
    p0: Any | None = None,
    dtype: Any = None,
    breakpoints: Any = None,
) -> ContinuousActionMDP:
    """Builds and validates a :class:`ContinuousActionMDP` (see its attributes).

    ``breakpoints``: one sequence of action values for every dimension, or one per dimension.
    """
    low_np = np.atleast_1d(np.asarray(low, dtype=np.float64))
    high_np = np.atleast_1d(np.asarray(high, dtype=np.float64))
    if low_np.shape != high_np.shape or low_np.ndim != 1:
        raise ValueError(f"arguments 'low' and 'high' must be vectors of one shape (d,); got {low_np.shape} and {high_np.shape}")
    if not (high_np > low_np).all():
        raise ValueError("argument 'high' must exceed 'low' in every dimension")
    _checks.check_range("gamma", gamma, 0.0, 1.0, hi_open=True)
    term = np.zeros(num_states, bool) if terminal is None else np.asarray(terminal, bool)
    _checks.check_shape("terminal", term, (num_states,))
    p0_np = np.full(num_states, 1.0 / num_states) if p0 is None else np.asarray(p0, np.float64)
    _checks.check_shape("p0", p0_np, (num_states,))
    _checks.check_distribution("p0", p0_np)
    dtype = dtype or jnp.zeros(()).dtype
    bps = _breakpoints(breakpoints, low_np.shape[0])
    return ContinuousActionMDP(
        reward=reward,
        transition=transition,
        num_states=num_states,
        low=jnp.asarray(low_np, dtype),
        high=jnp.asarray(high_np, dtype),
        gamma=jnp.asarray(gamma, dtype),
        terminal=jnp.asarray(term),
        p0=jnp.asarray(p0_np, dtype),
        breakpoints=bps,
    )


def _breakpoints(breakpoints: Any, d: int) -> tuple:
    """``()`` or ``d`` sorted tuples of finite floats (one sequence given for all dimensions is repeated)."""
    if breakpoints is None:
        return ()
    items = list(breakpoints)
    if len(items) == 0:
        return ()
    nested = all(np.ndim(b) == 1 or isinstance(b, (list, tuple)) for b in items)
    per_dim = items if nested else [items] * d
    if len(per_dim) != d:
        raise ValueError(f"argument 'breakpoints' must be one sequence, or one per action dimension ({d}); got {len(per_dim)}")
    out = []
    for b in per_dim:
        arr = np.asarray(b, np.float64).ravel()
        if not np.isfinite(arr).all():
            raise ValueError("argument 'breakpoints' must hold finite action values")
        out.append(tuple(float(x) for x in np.unique(arr)))
    return tuple(out)


def action_grid(low: Any, high: Any, num: int | tuple[int, ...]) -> np.ndarray:
    """``[A, d]`` tensor grid of ``num`` points per dimension over the box (ends included)."""
    low = np.atleast_1d(np.asarray(low, np.float64))
    high = np.atleast_1d(np.asarray(high, np.float64))
    nums = (num,) * low.shape[0] if isinstance(num, (int, np.integer)) else tuple(num)
    if len(nums) != low.shape[0] or any(isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1
                                        for n in nums):
        raise ValueError(f"argument 'num' must be an integer >= 1, or one per action dimension; got {num!r}")
    if low.shape != high.shape or not (np.isfinite(low).all() and np.isfinite(high).all()) or (low > high).any():
        raise ValueError(f"arguments 'low' and 'high' must be finite, of one shape, with low <= high; got {low}, "
                         f"{high}")
    axes = [np.linspace(l, h, n) for l, h, n in zip(low, high, nums)]
    return np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=-1)


def _norm_cdf(x):
    return 0.5 * (1.0 + jax.scipy.special.erf(x / jnp.sqrt(2.0).astype(x.dtype)))


def gaussian_box_quadrature_1d(
    a: jax.Array, sigma: jax.Array, low: jax.Array, high: jax.Array, num_nodes: int = 48, width: float = 8.0,
    breakpoints: tuple = (),
) -> tuple[jax.Array, jax.Array]:
    """Nodes and weights for ``E[f(clip(a + n, low, high))]``, ``n ~ N(0, σ²)``, 1-D.

    Returns ``(nodes [K], weights [K])``, ``K = (len(breakpoints) + 1) num_nodes + 3``: Legendre
    nodes on each piece of ``[max(low, a-width·σ), min(high, a+width·σ)]`` cut at the
    ``breakpoints`` (a static tuple; an empty piece gets zero weight), with Gaussian-density weights,
    the atom at ``low`` (mass Φ((low-a)/σ)), the atom at ``high``
    (mass 1-Φ((high-a)/σ)) and the point ``a`` itself (weight 1 iff σ = 0).
    The weights sum to one (normalised to absorb the truncation beyond ``width``·σ).
    """
    _checks.check_positive_int("num_nodes", num_nodes)
    _checks.check_range("sigma", sigma, 0.0, np.inf)
    _checks.check_range("width", width, 0.0, np.inf, lo_open=True)
    x, w = np.polynomial.legendre.leggauss(num_nodes)
    dtype = a.dtype
    x, w = jnp.asarray(x, dtype), jnp.asarray(w, dtype)
    pos = sigma > 0
    s = jnp.where(pos, sigma, 1.0)
    lo = jnp.clip(a - width * s, low, high)
    hi = jnp.clip(a + width * s, low, high)
    cuts = [jnp.clip(jnp.asarray(b, dtype), lo, hi) for b in breakpoints]
    edges = jnp.stack([lo, *cuts, hi])
    half = 0.5 * (edges[1:] - edges[:-1])                                   # [pieces]
    nodes = (edges[:-1, None] + half[:, None] * (x[None, :] + 1.0)).ravel()
    dens = jnp.exp(-0.5 * ((nodes - a) / s) ** 2) / (s * jnp.sqrt(2.0 * jnp.pi).astype(dtype))
    w_in = (w[None, :] * half[:, None]).ravel() * dens
    m_low = _norm_cdf((low - a) / s)
    m_high = 1.0 - _norm_cdf((high - a) / s)
    weights = jnp.concatenate([w_in, m_low[None], m_high[None], jnp.zeros((1,), dtype)])
    weights = weights / jnp.sum(weights)
    delta = jnp.zeros(nodes.shape[0] + 3, dtype).at[-1].set(1.0)
    weights = jnp.where(pos, weights, delta)
    nodes = jnp.concatenate([nodes, low[None], high[None], jnp.clip(a, low, high)[None]])
    return nodes, weights


def gaussian_box_quadrature(
    a: jax.Array, sigma: jax.Array, low: jax.Array, high: jax.Array, num_nodes: int = 48, width: float = 8.0,
    breakpoints: tuple = (),
) -> tuple[jax.Array, jax.Array]:
    """Tensor-product quadrature for ``d`` independent dimensions.

    Args:
      a: ``[d]`` mean action; sigma: ``[d]`` (or scalar) noise std; low, high: ``[d]``.
      breakpoints: ``()`` or one static tuple per dimension (see :func:`gaussian_box_quadrature_1d`).
    Returns:
      ``(nodes [K, d], weights [K])`` with ``K`` the product of the per-dimension counts
      (``(num_nodes + 3) ** d`` without breakpoints).
    """
    d = a.shape[-1]
    sigma = jnp.broadcast_to(jnp.asarray(sigma, a.dtype), (d,))
    bps = breakpoints if breakpoints else ((),) * d
    per_dim = [gaussian_box_quadrature_1d(a[i], sigma[i], low[i], high[i], num_nodes, width, bps[i]) for i in range(d)]
    sizes = [p[0].shape[0] for p in per_dim]
    idx = np.array(list(itertools.product(*[range(n) for n in sizes])))  # [K, d], static
    nodes = jnp.stack([per_dim[i][0][idx[:, i]] for i in range(d)], axis=-1)
    weights = jnp.prod(jnp.stack([per_dim[i][1][idx[:, i]] for i in range(d)], axis=-1), axis=-1)
    return nodes, weights


def _expect(cmdp: ContinuousActionMDP, s: jax.Array, a: jax.Array, sigma: jax.Array, num_nodes: int):
    """(r_σ(s,a), P_σ(·|s,a)) for one state and one mean action."""
    nodes, weights = gaussian_box_quadrature(a, sigma, cmdp.low, cmdp.high, num_nodes, breakpoints=cmdp.breakpoints)
    r = jax.vmap(lambda u: cmdp.reward(s, u))(nodes)
    p = jax.vmap(lambda u: cmdp.transition(s, u))(nodes)
    return weights @ r, weights @ p


def sigma_surrogate(
    cmdp: ContinuousActionMDP, actions: jax.Array, sigma: jax.Array, num_nodes: int = 48
) -> FiniteMDP:
    """The surrogate ``M_σ`` restricted to mean actions on a grid, as a :class:`FiniteMDP`.

    Args:
      cmdp: the continuous-action MDP.
      actions: ``[A, d]`` candidate means (e.g. :func:`action_grid`).
      sigma: noise std, scalar or ``[d]``; ``0`` gives the plain MDP on the grid.
      num_nodes: Legendre nodes per dimension.
    Returns:
      ``FiniteMDP`` with ``r[S, A] = r_σ`` and ``P[S, A, S'] = P_σ``.
    """
    check_grid(cmdp, actions)
    check_sigma("sigma", sigma, cmdp.action_dim)
    actions = jnp.asarray(actions, cmdp.low.dtype)
    S = cmdp.num_states
    states = jnp.arange(S)
    f = lambda s, a: _expect(cmdp, s, a, sigma, num_nodes)
    r, P = jax.vmap(lambda s: jax.vmap(lambda a: f(s, a))(actions))(states)
    term = cmdp.terminal
    P = jnp.where(term[:, None, None], jnp.eye(S, dtype=P.dtype)[:, None, :], P)
    r = jnp.where(term[:, None], 0.0, r)
    return FiniteMDP(P=P, r=r, gamma=cmdp.gamma, terminal=term, p0=cmdp.p0)


def gaussian_policy_evaluation(
    cmdp: ContinuousActionMDP, mu: jax.Array, sigma: jax.Array, num_nodes: int = 48
) -> jax.Array:
    """``[S]`` exact value of the Gaussian policy π_{μ,σ} (any means ``mu[S, d]``, not only grid points)."""
    check_sigma("sigma", sigma, cmdp.action_dim)
    if np.shape(mu) != (cmdp.num_states, cmdp.action_dim):
        raise ValueError(f"argument 'mu' must have shape ({cmdp.num_states}, {cmdp.action_dim}); got {np.shape(mu)}")
    S = cmdp.num_states
    r, P = jax.vmap(lambda s, a: _expect(cmdp, s, a, sigma, num_nodes))(jnp.arange(S), mu)
    term = cmdp.terminal
    P = jnp.where(term[:, None], jnp.eye(S, dtype=P.dtype), P)
    r = jnp.where(term, 0.0, r)
    return bm.solve_discounted(cmdp.gamma * P, r)


@struct.dataclass
class SigmaSolution:
    """Exact σ-optimal solution on a grid of means.

    Attributes:
      v: ``[S]`` v*_σ (restricted to grid means).
      q: ``[S, A]`` q of the surrogate M_σ.
      mu: ``[S, d]`` the mean σ-optimal policy μ*_σ.
      mu_index: ``[S]`` its grid index.
    """

    v: jax.Array
    q: jax.Array
    mu: jax.Array
    mu_index: jax.Array


def bellman_sigma(msigma: FiniteMDP, v: jax.Array) -> jax.Array:
    """``T_σ v = max_μ E_{π~π_{μ,σ}} T^π v`` over the grid: the optimal operator of ``M_σ``."""
    return bm.bellman(msigma, v)


def sigma_optimal(cmdp: ContinuousActionMDP, actions: jax.Array, sigma: jax.Array, num_nodes: int = 48) -> SigmaSolution:
    """Solves ``M_σ`` exactly on the grid ``actions[A, d]``; returns v*_σ and μ*_σ."""
    _checks.check_positive_int("num_nodes", num_nodes)
    actions = jnp.asarray(actions, cmdp.low.dtype)
    sol = bm.solve(sigma_surrogate(cmdp, actions, sigma, num_nodes))
    idx = jnp.argmax(sol.pi, axis=-1)
    return SigmaSolution(v=sol.v, q=sol.q, mu=actions[idx], mu_index=idx)


def check_grid(cmdp: ContinuousActionMDP, actions) -> None:
    """``actions [A, action_dim]``, A >= 1, a grid in the MDP's action box (refused with one line otherwise)."""
    shp = np.shape(actions)
    if len(shp) != 2 or shp[1] != cmdp.action_dim or shp[0] < 1:
        raise ValueError(f"argument 'actions' must be a grid of shape (A, {cmdp.action_dim}) with A >= 1; got {shp}")
    if _checks.is_concrete(actions, cmdp.low, cmdp.high):
        a = np.asarray(actions)
        if (a < np.asarray(cmdp.low) - 1e-12).any() or (a > np.asarray(cmdp.high) + 1e-12).any():
            raise ValueError("argument 'actions' must lie inside the action box [low, high]")


def check_sigma(name: str, sigma: Any, action_dim: int) -> None:
    """σ is a scalar or a ``[d]`` vector with entries >= 0."""
    shp = np.shape(sigma)
    if shp not in ((), (action_dim,)):
        raise ValueError(f"argument '{name}' must be a scalar or of shape ({action_dim},); got shape {shp}")
    _checks.check_range(name, sigma, 0.0, np.inf)

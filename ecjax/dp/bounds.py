"""The bias-sensitivity tradeoff quantities (Sections 3.2 and 4, their appendix propositions).

α case (Theorem "performance model free"):

    ‖v* - v^{π^α(π̂*_α, π0)}‖ <= α L / (1-γ)  +  2 (1-α) γ δ / (1-γ)
                                   bias          sensitivity

with ``L(s) = v*(s) - T^{π0} v*(s)`` (Definition "Lipschitz constant") and, for
a state map α(s), the bias ``B(α) / (1-γ)``, ``B(α) = max_s α(s) L(s)``.

σ case (Theorem "gaussian tradeoff", with the constant of its proof, Proposition
"gaussian bias": E|n| = σ √(2/π), so the bias is √(2/π) 𝓛 ‖σ‖₁ / (1-γ)², where
the theorem's statement prints 1/2 in place of √(2/π); we keep the proved one):

    ‖v* - v*_σ‖ <= √(2/π) ((1-γ) L_r + γ L_p R_max) ‖σ‖₁ / (1-γ)²
    ‖v*_σ - v^{π_{μ̂,σ}}‖ <= γ δ min{‖μ* - μ̂‖_{σ⁻²}, 2} / (1-γ)

The sensitivity term is the generalised Bertsekas bound γ δ ‖π* - π̂‖₁ / (1-γ)
(Appendix, "Generalization of Proposition 6.1") with Pinsker's inequality for two
Gaussians of one variance, ‖N(μ*,σ²) - N(μ̂,σ²)‖₁ <= ‖μ* - μ̂‖_{σ⁻²}.  The paper prints
½ in front of the norm, which Pinsker does not give (the exact 1-D distance is about
0.8 ‖Δ‖/σ for small Δ); ``as_printed=True`` returns the printed form.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ecjax import _checks

from ecjax.dp import operators as bm
from ecjax.dp.mdp import FiniteMDP, check_policy


def lipschitz(mdp: FiniteMDP, pi0: jax.Array, v_star: jax.Array | None = None) -> jax.Array:
    """``[S]`` L(s) = v*(s) - T^{π0} v*(s) >= 0 (Definition "Lipschitz constant"); L = max_s L(s)."""
    check_policy("pi0", pi0, mdp)
    v_star = bm.solve(mdp).v if v_star is None else v_star
    return v_star - bm.bellman_pi(mdp, pi0, v_star)


def _check(alpha=None, gamma=None, delta=None, sigma=None) -> None:
    """The bounds' arguments, when concrete (the bounds are also evaluated inside jit and vmap)."""
    if alpha is not None:
        _checks.check_range("alpha", alpha, 0.0, 1.0)
    if gamma is not None:
        _checks.check_range("gamma", gamma, 0.0, 1.0, hi_open=True)
    if delta is not None:
        _checks.check_range("delta", delta, 0.0, np.inf)
    if sigma is not None:
        _checks.check_range("sigma", sigma, 0.0, np.inf)


def alpha_bias_bound(L: jax.Array, alpha: jax.Array, gamma: jax.Array) -> jax.Array:
    """Bias term ``max_s α(s) L(s) / (1-γ)`` (= α L / (1-γ) for a constant α)."""
    _check(alpha=alpha, gamma=gamma)
    return jnp.max(jnp.broadcast_to(alpha, jnp.shape(L)) * L) / (1.0 - gamma)


def alpha_sensitivity_bound(alpha: jax.Array, gamma: jax.Array, delta: jax.Array) -> jax.Array:
    """Sensitivity term ``2 (1-α) γ δ / (1-γ)``.

    For a state map α(s) the mixtures' total variation is at most 2 (1 - min_s α(s)),
    so the same proof gives the bound with ``min_s α(s)``.
    """
    _check(alpha=alpha, gamma=gamma, delta=delta)
    return 2.0 * (1.0 - jnp.min(alpha)) * gamma * delta / (1.0 - gamma)


def alpha_tradeoff_bound(L, alpha, gamma, delta):
    """The whole bound of the α tradeoff theorem: bias + sensitivity."""
    return alpha_bias_bound(L, alpha, gamma) + alpha_sensitivity_bound(alpha, gamma, delta)


def sigma_lipschitz_constant(L_r, L_p, r_max, gamma):
    """𝓛 = (1-γ) L_r + γ L_p R_max (Definition "Lipschitz continuous")."""
    return (1.0 - gamma) * L_r + gamma * L_p * r_max


def sigma_bias_bound(L_r, L_p, r_max, gamma, sigma, as_printed: bool = False):
    """``√(2/π) 𝓛 ‖σ‖₁ / (1-γ)²`` (Proposition "gaussian bias", the constant of its proof).

    ``as_printed=True`` gives the theorem's printed ``𝓛 ‖σ‖₁ / (2 (1-γ)²)``, which one
    state with r(a) = 1 - |a| violates (its bias is the proved bound exactly).
    """
    _check(gamma=gamma, sigma=sigma)
    calL = sigma_lipschitz_constant(L_r, L_p, r_max, gamma)
    c = 0.5 if as_printed else jnp.sqrt(2.0 / jnp.pi)
    return c * calL * jnp.sum(jnp.abs(jnp.atleast_1d(sigma))) / (1.0 - gamma) ** 2


def _weighted_distance(mu_star, mu_hat, sigma):
    """``[S]`` ‖μ* - μ̂‖_{σ⁻²} per state; a dimension with σ = 0 counts ∞ where the means differ, 0 where not."""
    diff = jnp.abs(mu_star - mu_hat)
    sig = jnp.broadcast_to(jnp.asarray(sigma, diff.dtype), diff.shape)
    ratio = jnp.where(diff == 0, 0.0, diff / jnp.where(sig > 0, sig, 1.0))
    ratio = jnp.where((sig > 0) | (diff == 0), ratio, jnp.inf)
    return jnp.sqrt(jnp.sum(ratio ** 2, axis=-1))


def sigma_sensitivity_bound(gamma, delta, mu_star, mu_hat, sigma, as_printed: bool = False):
    """``γ δ min{‖μ* - μ̂‖_{σ⁻²}, 2} / (1-γ)`` with the worst state's weighted distance.

    Args:
      mu_star, mu_hat: ``[S, d]`` means; sigma: scalar or ``[d]`` (>= 0; σ = 0 gives
        Bertsekas' ``2 γ δ / (1-γ)`` wherever the means differ, and 0 where they agree).
      as_printed: use the theorem's printed ``min{½ ‖μ* - μ̂‖_{σ⁻²}, 2}`` (see module doc).
    """
    _check(gamma=gamma, delta=delta, sigma=sigma)
    w = _weighted_distance(mu_star, mu_hat, sigma)
    scale = 0.5 if as_printed else 1.0
    return gamma * delta * jnp.minimum(scale * jnp.max(w), 2.0) / (1.0 - gamma)


def gaussian_l1_distance(mu_star, mu_hat, sigma):
    """``[S]`` exact ‖N(μ*(s), diag σ²) - N(μ̂(s), diag σ²)‖₁ = 2 (2 Φ(D/2) - 1), D = ‖μ* - μ̂‖_{σ⁻²}.

    Two Gaussians of one covariance differ only along μ* - μ̂, so the distance is the 1-D
    one at Mahalanobis distance D.  Projecting both onto the action box can only shrink it.
    """
    D = _weighted_distance(mu_star, mu_hat, sigma)
    return 2.0 * jax.scipy.special.erf(D / (2.0 * jnp.sqrt(2.0)))


def sigma_sensitivity_bound_tv(gamma, delta, mu_star, mu_hat, sigma):
    """``γ δ max_s ‖π_{μ*,σ} - π_{μ̂,σ}‖₁ / (1-γ)``: the generalised Bertsekas bound itself.

    The step the proof takes before Pinsker's inequality, with the exact distance of
    :func:`gaussian_l1_distance`; at most :func:`sigma_sensitivity_bound`, and attained
    by the two-state example with threshold actions.
    """
    _check(gamma=gamma, delta=delta, sigma=sigma)
    return gamma * delta * jnp.max(gaussian_l1_distance(mu_star, mu_hat, sigma)) / (1.0 - gamma)


def empirical_action_lipschitz(cmdp, actions: np.ndarray) -> tuple[float, float]:
    """Estimates (L_r, L_p) of a continuous-action MDP from a grid of actions.

    The largest ``|Δr| / ‖Δa‖₁`` and ``Σ_s' |ΔP| / ‖Δa‖₁`` over all pairs of grid
    actions and all states: a lower estimate of the true constants that converges
    to them as the grid is refined (the constants are suprema).
    """
    acts = jnp.asarray(actions, cmdp.low.dtype)
    S = cmdp.num_states
    r = jax.vmap(lambda s: jax.vmap(lambda a: cmdp.reward(s, a))(acts))(jnp.arange(S))          # [S, A]
    P = jax.vmap(lambda s: jax.vmap(lambda a: cmdp.transition(s, a))(acts))(jnp.arange(S))      # [S, A, S']
    da = jnp.sum(jnp.abs(acts[:, None, :] - acts[None, :, :]), axis=-1)                          # [A, A]
    off = da > 0
    safe = jnp.where(off, da, 1.0)
    lr = jnp.where(off, jnp.abs(r[:, :, None] - r[:, None, :]) / safe, 0.0)
    lp = jnp.where(off, jnp.sum(jnp.abs(P[:, :, None, :] - P[:, None, :, :]), -1) / safe, 0.0)
    return float(jnp.max(lr)), float(jnp.max(lp))

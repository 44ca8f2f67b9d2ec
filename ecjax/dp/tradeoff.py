"""Measuring the α bias-sensitivity tradeoff exactly, on any finite MDP.

For one (α, δ) and one PRNG key, :func:`measure_tradeoff` computes, exactly:

* the bias ``‖v* - v*_α‖`` against the bound ``α L / (1-γ)``;
* the sensitivity ``‖v*_α - v^{π^α(π̂, π0)}‖`` where π̂ is greedy w.r.t. an
  estimate ``v̂`` with ``‖v̂ - v*_α‖ = δ``, against ``2 (1-α) γ δ / (1-γ)``:
  - *random*: ``v̂ = v*_α + δ u``, ``u`` uniform random signs (mean and max over draws);
  - *worst*: the worst estimate an adversarial search finds: the threshold
    family "raise every state whose value is below c, lower the rest" over all c,
    the random draws, then greedy single-state sign flips from the best one.
    It is a lower bound on the true worst case (a search, not a proof);
* the total ``‖v* - v^{π^α(π̂, π0)}‖`` for both, against the theorem's sum, and the
  loss at the start state ``v*(s0) - v^{π^α(π̂, π0)}(s0)`` (what a return would show);
* the improvement curve ``v^{π^β(π*_α, π0)}`` for β = α·k/(K-1), k = 0..K-1.

π̂ is the worst member of the greedy set G(v̂) (ties up to round-off broken
against the agent, :func:`worst_greedy`): the theorem bounds every member.
Estimates are perturbed on non-terminal states only: a learner knows that a
terminal state is worth 0 (it bootstraps on 0 at an episode's end).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ecjax import _checks
from ecjax.dp import alpha as al
from ecjax.dp import operators as bm
from ecjax.dp import bounds
from ecjax.dp.mdp import FiniteMDP


@struct.dataclass
class TradeoffConfig:
    """One agent of the tradeoff study.

    Attributes:
      mdp: the MDP (a broadcast leaf).
      pi0: ``[S, A]`` the exploration policy.
      alpha: α in [0, 1], a scalar or a state map ``[S]`` (grid axis).
      delta: perturbation size δ >= 0 (grid axis).
      num_random: random perturbations per agent (static).
      num_beta: points on the β grid of the improvement curve (static).
      flip_passes: passes of single-state sign flips in the adversarial search (static).
    """

    mdp: FiniteMDP
    pi0: jax.Array
    alpha: jax.Array = 0.3
    delta: jax.Array = 0.01
    num_random: int = struct.field(pytree_node=False, default=64)
    num_beta: int = struct.field(pytree_node=False, default=11)
    flip_passes: int = struct.field(pytree_node=False, default=2)

    def check(self) -> None:
        al.check_alpha_inputs(self.mdp, self.alpha, self.pi0)
        _checks.check_range("delta", self.delta, 0.0, np.inf)
        _checks.check_positive_int("num_random", self.num_random)
        _checks.check_positive_int("num_beta", self.num_beta, minimum=2)
        _checks.check_positive_int("flip_passes", self.flip_passes, minimum=0)


def worst_greedy(q_hat: jax.Array, q_true: jax.Array) -> jax.Array:
    """The worst member of the greedy set G(q̂), judged by the true ``q_true``, ``[S, A]``.

    The theorem bounds every greedy policy, so the adversary breaks ties its own
    way; "tied" means equal up to round-off (64 ulps of the values' scale), so
    that ties of exact arithmetic (the tight examples live on them) stay ties.
    """
    tol = 64 * jnp.finfo(q_hat.dtype).eps * (1.0 + jnp.max(jnp.abs(q_hat), axis=-1, keepdims=True))
    mask = bm.greedy_set(q_hat, tol)
    idx = jnp.argmin(jnp.where(mask, q_true, jnp.inf), axis=-1)
    return jax.nn.one_hot(idx, q_hat.shape[-1], dtype=q_hat.dtype)


def _gap(cfg: TradeoffConfig, v_alpha: jax.Array, u: jax.Array) -> jax.Array:
    """‖v*_α - v^{π^α(π̂, π0)}‖∞ and the mixture's value, for v̂ = v*_α + δ u."""
    v_hat = v_alpha + cfg.delta * u
    pi_hat = worst_greedy(bm.q_backup(cfg.mdp, v_hat), bm.q_backup(cfg.mdp, v_alpha))
    v_mix = al.mixture_value(cfg.mdp, pi_hat, cfg.alpha, cfg.pi0)
    return jnp.max(jnp.abs(v_alpha - v_mix)), v_mix


def measure_tradeoff(cfg: TradeoffConfig, key: jax.Array) -> dict[str, jax.Array]:
    """All tradeoff quantities for one (α, δ) and one key (see the module doc)."""
    mdp, alpha = cfg.mdp, cfg.alpha
    S = mdp.num_states
    start = jnp.argmax(mdp.p0)
    live = (~mdp.terminal).astype(mdp.r.dtype)

    sols = bm.solve_many(mdp, al.alpha_surrogate(mdp, alpha, cfg.pi0))  # M and M_α in one program
    v_star, v_alpha, pi_alpha = sols.v[0], sols.v[1], sols.pi[1]
    L = bounds.lipschitz(mdp, cfg.pi0, v_star)

    # Random perturbations of size δ.
    signs = jax.random.rademacher(key, (cfg.num_random, S), dtype=mdp.r.dtype) * live
    gaps_rand, v_mix_rand = jax.vmap(lambda u: _gap(cfg, v_alpha, u))(signs)
    total_rand = jnp.max(jnp.abs(v_star - v_mix_rand), axis=-1)

    # Adversarial search: the threshold family, then single-state sign flips from the best.
    thresholds = jnp.concatenate([jnp.sort(v_alpha), jnp.array([jnp.inf], v_alpha.dtype)])
    family = jnp.where(v_alpha[None, :] < thresholds[:, None], 1.0, -1.0).astype(mdp.r.dtype) * live
    candidates = jnp.concatenate([family, signs], axis=0)
    gaps_c, v_mix_c = jax.vmap(lambda u: _gap(cfg, v_alpha, u))(candidates)
    i_best = jnp.argmax(gaps_c)

    def flip(carry, s):
        u, g, v = carry
        u_try = u.at[s].multiply(-1.0)
        g_try, v_try = _gap(cfg, v_alpha, u_try)
        pick = lambda new, old: jnp.where(g_try > g, new, old)
        return (pick(u_try, u), pick(g_try, g), pick(v_try, v)), None

    order = jnp.tile(jnp.arange(S), cfg.flip_passes)
    (_, gap_worst, v_mix_worst), _ = jax.lax.scan(flip, (candidates[i_best], gaps_c[i_best], v_mix_c[i_best]), order)

    # Improvement: acting with π^β(π*_α, π0) for β in [0, α] (β(s) = k α(s) / (K-1) for a map).
    fractions = jnp.linspace(0.0, 1.0, cfg.num_beta, dtype=mdp.r.dtype)
    betas = alpha * fractions if jnp.ndim(alpha) == 0 else fractions[:, None] * alpha[None, :]
    v_beta = jax.vmap(lambda b: al.mixture_value(mdp, pi_alpha, b, cfg.pi0))(betas)

    return {
        "L": jnp.max(L),
        "bias": jnp.max(jnp.abs(v_star - v_alpha)),
        "bias_bound": bounds.alpha_bias_bound(L, alpha, mdp.gamma),
        "sens_random_mean": jnp.mean(gaps_rand),
        "sens_random_max": jnp.max(gaps_rand),
        "sens_worst": gap_worst,
        "sens_bound": bounds.alpha_sensitivity_bound(alpha, mdp.gamma, cfg.delta),
        "total_random_mean": jnp.mean(total_rand),
        "total_worst": jnp.max(jnp.abs(v_star - v_mix_worst)),
        # The same losses at the start state: what the agent's return loses.
        "loss_start_random_mean": jnp.mean(v_star[start] - v_mix_rand[:, start]),
        "loss_start_worst": v_star[start] - v_mix_worst[start],
        "tradeoff_bound": bounds.alpha_tradeoff_bound(L, alpha, mdp.gamma, cfg.delta),
        "v_star_start": v_star[start],
        "v_alpha_start": v_alpha[start],
        "v_greedy_start": v_beta[0, start],
        "v_beta_start": v_beta[:, start],
        "improvement_min": jnp.min(v_beta - v_alpha[None, :], axis=-1),
    }

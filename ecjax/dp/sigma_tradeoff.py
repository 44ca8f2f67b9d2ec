"""Measuring the σ bias-sensitivity tradeoff exactly, on a continuous-action MDP.

The σ counterpart of :mod:`ecjax.dp.tradeoff`.  For one (σ, δ) and one PRNG key,
:func:`measure_sigma_tradeoff` solves the surrogate ``M_σ`` (and ``M_0``) on a grid
of means and computes:

* the bias ``‖v* - v*_σ‖`` against the proved ``√(2/π) 𝓛 σ / (1-γ)²`` and the
  printed ``𝓛 σ / (2 (1-γ)²)``;
* the sensitivity ``‖v*_σ - v^{π_{μ̂,σ}}‖``, μ̂ the worst greedy mean of an estimate
  ``v̂`` with ``‖v̂ - v*_σ‖ = δ`` (random signs; the adversarial search of
  :mod:`ecjax.dp.tradeoff`), against three bounds evaluated at that μ̂: the exact
  generalised Bertsekas form ``γ δ ‖π_{μ*,σ} - π_{μ̂,σ}‖₁ / (1-γ)``, the proved
  Pinsker form ``γ δ min{‖μ* - μ̂‖_{σ⁻²}, 2} / (1-γ)`` and the printed one with ½;
  the largest excess ``gap - bound`` over every perturbation tried is kept for each;
* the total ``‖v* - v^{π_{μ̂,σ}}‖`` against the sum of the bounds, and the start-state losses;
* the improvement from acting with ``σ' = σ k / (K-1) < σ`` around μ*_σ
  (``v^{π_{μ*_σ,σ'}} - v*_σ``, not guaranteed: Proposition "no improvement"), and the
  appendix's sufficient variance condition, in its sign-safe form
  ``∂/∂σ̃ (T^{π_{μ*_σ,σ̃}} v*_σ)(s) <= 0`` for σ̃ in (0, σ]
  (``σ̃³ ∂_σ̃ E[q] = E[(a-μ)² q] - σ̃² E[q]``: the printed ratio form divides by
  ``E[q]``, which flips the inequality where q < 0, as near a cliff).

All values are of Gaussian policies whose means lie on the grid, projected on the
action box as the appendix's extended MDP does; v* is the optimum over the same
grid (σ = 0), for which the bias proof holds as written.  Estimates are perturbed
on non-terminal states only.

:func:`cliff_walk_1d` builds the study's MDP: noise there is dangerous.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ecjax import _checks
from ecjax.dp import bounds
from ecjax.dp import operators as bm
from ecjax.dp import sigma as sg
from ecjax.dp.tradeoff import worst_greedy


def cliff_walk_1d(
    length: int = 8, max_step: float = 1.5, penalty: float = 1.0, gamma: float = 0.95, dtype=None
) -> tuple[sg.ContinuousActionMDP, dict[str, float]]:
    """A ledge of ``length`` cells ending in a goal cell at the cliff's edge.

    States ``0 .. length-1`` are the cells (start 0, goal ``length-1``) and state
    ``length`` is the fall; goal and fall are terminal.  The action ``a ∈ [-max_step,
    max_step]`` is an intended displacement; the executed one is projected on the box,
    the position ``y = max(x + a, 0)`` (a wall on the left) is split between the two
    nearest cells (``P(j) = max(0, 1 - |y - j|)``), and every bit of mass beyond the
    goal falls.  Reaching the goal pays 1, falling pays ``-penalty``; no other reward.
    Landing on the goal takes a step that, overshot, falls: a Gaussian policy must
    undershoot.

    Returns:
      ``(cmdp, constants)`` with the Lipschitz constants of the extended MDP in the
      action (``L_r = 1 + penalty``, ``L_p = 2``, Σ_s' |ΔP| per unit of displacement)
      and ``r_max = max(1, penalty)``.
    """
    _checks.check_positive_int("length", length, minimum=2)
    _checks.check_range("max_step", max_step, 0.0, np.inf, lo_open=True)
    _checks.check_range("penalty", penalty, 0.0, np.inf)
    n = length
    cells = jnp.arange(n)

    def transition(s, a):
        y = jnp.maximum(s + a[0], 0.0)
        p_cells = jnp.maximum(0.0, 1.0 - jnp.abs(y - cells.astype(y.dtype)))
        p_fall = jnp.clip(y - (n - 1), 0.0, 1.0)
        return jnp.concatenate([p_cells, p_fall[None]])

    def reward(s, a):
        p = transition(s, a)
        return p[n - 1] - penalty * p[n]

    terminal = np.zeros(n + 1, bool)
    terminal[n - 1] = terminal[n] = True
    # From an integer cell, y crosses a cell centre (a kink of the tents, of the wall, of the fall)
    # exactly where the displacement is an integer.
    kinks = np.arange(-np.floor(max_step), np.floor(max_step) + 1)
    cmdp = sg.continuous_action_mdp(reward, transition, n + 1, [-max_step], [max_step], gamma,
                                    terminal=terminal, p0=np.eye(n + 1)[0], dtype=dtype, breakpoints=kinks)
    return cmdp, {"L_r": 1.0 + penalty, "L_p": 2.0, "r_max": max(1.0, penalty)}


@struct.dataclass
class SigmaTradeoffConfig:
    """One agent of the σ tradeoff study.

    Attributes:
      cmdp: the continuous-action MDP (a broadcast leaf; 1-D or d-D actions).
      actions: ``[A, d]`` the grid of means (include the box's faces and centre).
      L_r, L_p, r_max: the MDP's Lipschitz constants and reward bound (for the bias bounds).
      sigma: scalar noise std σ >= 0, the same in every dimension (grid axis).
      delta: perturbation size δ >= 0 (grid axis).
      num_random: random perturbations per agent (static).
      num_sigma_prime: points on the σ' grid of the improvement curve (static).
      flip_passes: passes of single-state sign flips in the adversarial search (static).
      num_nodes: Legendre nodes per dimension of the quadrature (static).
    """

    cmdp: sg.ContinuousActionMDP
    actions: jax.Array
    L_r: jax.Array = 1.0
    L_p: jax.Array = 0.0
    r_max: jax.Array = 1.0
    sigma: jax.Array = 0.1
    delta: jax.Array = 0.01
    num_random: int = struct.field(pytree_node=False, default=32)
    num_sigma_prime: int = struct.field(pytree_node=False, default=11)
    flip_passes: int = struct.field(pytree_node=False, default=2)
    num_nodes: int = struct.field(pytree_node=False, default=48)

    def check(self) -> None:
        sg.check_grid(self.cmdp, self.actions)
        if np.shape(self.sigma) != ():
            raise ValueError(f"argument 'sigma' of the tradeoff study must be a scalar; got shape {np.shape(self.sigma)}")
        sg.check_sigma("sigma", self.sigma, self.cmdp.action_dim)
        _checks.check_range("delta", self.delta, 0.0, np.inf)
        for name in ("L_r", "L_p", "r_max"):
            _checks.check_range(name, getattr(self, name), 0.0, np.inf)
        _checks.check_positive_int("num_random", self.num_random)
        _checks.check_positive_int("num_sigma_prime", self.num_sigma_prime, minimum=2)
        _checks.check_positive_int("flip_passes", self.flip_passes, minimum=0)
        _checks.check_positive_int("num_nodes", self.num_nodes)


def noisy_backup(cmdp: sg.ContinuousActionMDP, mu: jax.Array, sigma: jax.Array, v: jax.Array,
                 num_nodes: int = 48) -> jax.Array:
    """``[S]`` (T^{π_{μ,σ}} v)(s) = E_n[q_v(s, P_box(μ(s) + n))], ``mu[S, d]``; 0 on terminal states."""
    def one(s, a):
        nodes, w = sg.gaussian_box_quadrature(a, sigma, cmdp.low, cmdp.high, num_nodes, breakpoints=cmdp.breakpoints)
        q = jax.vmap(lambda u: cmdp.reward(s, u) + cmdp.gamma * cmdp.transition(s, u) @ v)(nodes)
        return w @ q

    out = jax.vmap(one)(jnp.arange(cmdp.num_states), mu)
    return jnp.where(cmdp.terminal, 0.0, out)


def variance_condition(cmdp: sg.ContinuousActionMDP, mu: jax.Array, v: jax.Array, sigmas: jax.Array,
                       num_nodes: int = 48) -> jax.Array:
    """``[K, S]`` ∂/∂σ̃ (T^{π_{μ,σ̃}} v)(s) at each σ̃ > 0 of ``sigmas[K]``, by autodiff through the quadrature.

    ``σ̃³`` times it is ``E[(a-μ)² q_v] - σ̃² E[q_v]``: the appendix's condition for
    improvement holds at σ̃ where it is <= 0 (with ``v = v*_σ``, for every σ̃ < σ).
    """
    f = lambda s_: noisy_backup(cmdp, mu, s_, v, num_nodes)
    return jax.vmap(lambda s_: jax.jvp(f, (s_,), (jnp.ones_like(s_),))[1])(sigmas)


def _gap(cfg: SigmaTradeoffConfig, msig, q_sigma, v_sigma, mu_star, u):
    """For v̂ = v*_σ + δ u: (‖v*_σ - v^{π_{μ̂,σ}}‖∞, v^{π_{μ̂,σ}}, the three bounds at μ̂)."""
    v_hat = v_sigma + cfg.delta * u
    pi_hat = worst_greedy(bm.q_backup(msig, v_hat), q_sigma)
    v_hat_pi = bm.policy_evaluation(msig, pi_hat)
    mu_hat = cfg.actions[jnp.argmax(pi_hat, axis=-1)]
    gamma = cfg.cmdp.gamma
    b = jnp.stack([
        bounds.sigma_sensitivity_bound_tv(gamma, cfg.delta, mu_star, mu_hat, cfg.sigma),
        bounds.sigma_sensitivity_bound(gamma, cfg.delta, mu_star, mu_hat, cfg.sigma),
        bounds.sigma_sensitivity_bound(gamma, cfg.delta, mu_star, mu_hat, cfg.sigma, as_printed=True),
    ])
    return jnp.max(jnp.abs(v_sigma - v_hat_pi)), v_hat_pi, b


def measure_sigma_tradeoff(cfg: SigmaTradeoffConfig, key: jax.Array) -> dict[str, jax.Array]:
    """All σ tradeoff quantities for one (σ, δ) and one key (see the module doc)."""
    cmdp, sigma = cfg.cmdp, cfg.sigma
    actions = jnp.asarray(cfg.actions, cmdp.low.dtype)
    S = cmdp.num_states
    dtype = cmdp.low.dtype
    start = jnp.argmax(cmdp.p0)
    live = (~cmdp.terminal).astype(dtype)
    gamma = cmdp.gamma

    msig = sg.sigma_surrogate(cmdp, actions, sigma, cfg.num_nodes)
    sols = bm.solve_many(sg.sigma_surrogate(cmdp, actions, 0.0, cfg.num_nodes), msig)  # M_0 and M_σ, one program
    v_star, v_sigma, q_sigma, pi_sigma = sols.v[0], sols.v[1], sols.q[1], sols.pi[1]
    mu_star = actions[jnp.argmax(pi_sigma, axis=-1)]
    gap = lambda u: _gap(cfg, msig, q_sigma, v_sigma, mu_star, u)

    # Random perturbations of size δ.
    signs = jax.random.rademacher(key, (cfg.num_random, S), dtype=dtype) * live
    gaps_rand, v_rand, _ = jax.vmap(gap)(signs)

    # Adversarial search: the threshold family and the random draws, then single-state flips.
    thresholds = jnp.concatenate([jnp.sort(v_sigma), jnp.array([jnp.inf], dtype)])
    family = jnp.where(v_sigma[None, :] < thresholds[:, None], 1.0, -1.0).astype(dtype) * live
    candidates = jnp.concatenate([family, signs], axis=0)
    gaps_c, v_c, b_c = jax.vmap(gap)(candidates)
    excess = jnp.max(gaps_c[:, None] - b_c, axis=0)
    i_best = jnp.argmax(gaps_c)

    def flip(carry, s):
        u, g, v, b, ex = carry
        u_try = u.at[s].multiply(-1.0)
        g_try, v_try, b_try = gap(u_try)
        pick = lambda new, old: jnp.where(g_try > g, new, old)
        return (pick(u_try, u), pick(g_try, g), pick(v_try, v), pick(b_try, b), jnp.maximum(ex, g_try - b_try)), None

    order = jnp.tile(jnp.arange(S), cfg.flip_passes)
    start_search = (candidates[i_best], gaps_c[i_best], v_c[i_best], b_c[i_best], excess)
    (_, gap_worst, v_worst, b_worst, excess), _ = jax.lax.scan(flip, start_search, order)

    bias_proved = bounds.sigma_bias_bound(cfg.L_r, cfg.L_p, cfg.r_max, gamma, sigma)
    bias_printed = bounds.sigma_bias_bound(cfg.L_r, cfg.L_p, cfg.r_max, gamma, sigma, as_printed=True)

    # Improvement: acting around μ*_σ with σ' in [0, σ]; the variance condition on σ̃ in (0, σ].
    fracs = jnp.linspace(0.0, 1.0, cfg.num_sigma_prime, dtype=dtype)
    v_prime = jax.vmap(lambda sp: sg.gaussian_policy_evaluation(cmdp, mu_star, sp, cfg.num_nodes))(sigma * fracs)
    slopes = variance_condition(cmdp, mu_star, v_sigma, sigma * fracs[1:], cfg.num_nodes)
    slopes = jnp.where(cmdp.terminal[None, :], -jnp.inf, slopes)

    return {
        "bias": jnp.max(jnp.abs(v_star - v_sigma)),
        "bias_bound": bias_proved,
        "bias_bound_printed": bias_printed,
        "sens_random_mean": jnp.mean(gaps_rand),
        "sens_random_max": jnp.max(gaps_rand),
        "sens_worst": gap_worst,
        # The bounds at the worst perturbation's μ̂ (each perturbation has its own μ̂).
        "sens_bound_tv": b_worst[0],
        "sens_bound": b_worst[1],
        "sens_bound_printed": b_worst[2],
        "sens_bound_bertsekas": 2.0 * gamma * cfg.delta / (1.0 - gamma),
        # max over every perturbation tried of gap - bound: > 0 is a violation.
        "sens_excess_tv": excess[0],
        "sens_excess": excess[1],
        "sens_excess_printed": excess[2],
        "total_random_mean": jnp.mean(jnp.max(jnp.abs(v_star - v_rand), axis=-1)),
        "total_worst": jnp.max(jnp.abs(v_star - v_worst)),
        "tradeoff_bound": bias_proved + b_worst[1],
        "tradeoff_bound_printed": bias_printed + b_worst[2],
        "loss_start_random_mean": jnp.mean(v_star[start] - v_rand[:, start]),
        "loss_start_worst": v_star[start] - v_worst[start],
        "v_star_start": v_star[start],
        "v_sigma_start": v_sigma[start],
        "mu_star_start": mu_star[start, 0],
        "mu_star": mu_star[:, 0],
        "v_sigma_prime_start": v_prime[:, start],
        "improvement_min": jnp.min(jnp.where(cmdp.terminal, jnp.inf, v_prime - v_sigma[None, :]), axis=-1),
        "variance_slope_max": jnp.max(slopes),
        "variance_condition_holds": jnp.all(slopes <= 1e-9).astype(dtype),
    }


def abs_reward_one_state(gamma: float = 0.9, dtype=None) -> tuple[sg.ContinuousActionMDP, dict[str, float]]:
    """One looping state, r(a) = 1 - |a| on [-1, 1]: the bias of the theorem's proof is attained.

    μ*_σ = 0 and, up to the box's tails, v* - v*_σ = E|n| / (1-γ) = √(2/π) σ / (1-γ), which is
    the proved bound with 𝓛 = (1-γ) L_r = 1-γ; the printed constant ½ is below it.
    """
    cmdp = sg.continuous_action_mdp(lambda s, a: 1.0 - jnp.abs(a[0]), lambda s, a: jnp.ones((1,), a.dtype),
                                    1, [-1.0], [1.0], gamma, dtype=dtype, breakpoints=[0.0])
    return cmdp, {"L_r": 1.0, "L_p": 0.0, "r_max": 1.0}


def threshold_two_state_surrogate(gamma: float, delta: float, half_width: float, sigma: float,
                                  num_means: int = 21, dtype=None):
    """``M_σ`` in closed form for the two-state sensitivity example lifted to means in ``[-m, m]``.

    The appendix's tight two-state MDP with action ``a1`` for ``a > 0`` and ``a0`` otherwise:
    either action pays ``±γδ`` and ``a1`` leads to s1, ``a0`` to s0, from either state.  Under
    ``N(μ, σ²)`` (projection on the box keeps the sign) ``a1`` has probability ``p = Φ(μ/σ)``,
    so ``r_σ = γδ (2p - 1)`` and ``P_σ(s1) = p`` exactly, without quadrature (the integrand
    jumps at 0).  μ*_σ = m in both states; for ``v̂ = v*_σ + δ(1+ε)(+1, -1)`` the greedy mean
    is -m and the gap is ``γδ ‖N(m,σ²) - N(-m,σ²)‖₁ / (1-γ)``: the exact-distance bound at
    ``δ`` (``ε -> 0``) is attained.

    Returns:
      ``(FiniteMDP [2 states, num_means means], means [num_means, 1])``.
    """
    from ecjax.dp.mdp import finite_mdp
    _checks.check_range("half_width", half_width, 0.0, np.inf, lo_open=True)
    _checks.check_range("sigma", sigma, 0.0, np.inf)
    _checks.check_positive_int("num_means", num_means, minimum=2)
    means = np.linspace(-half_width, half_width, num_means)
    if sigma > 0:
        from scipy.stats import norm
        p = norm.cdf(means / sigma)
    else:
        p = (means > 0).astype(np.float64)
    gd = gamma * delta
    r = np.tile(gd * (2.0 * p - 1.0), (2, 1))
    P = np.tile(np.stack([1.0 - p, p], axis=-1), (2, 1, 1))
    return finite_mdp(P, r, gamma, p0=np.array([1.0, 0.0]), dtype=dtype), means[:, None]


def threshold_gap(gamma: float, delta: float, half_width: float, sigma: float, eps: float = 1e-6):
    """The two-state example's sensitivity gap: ``v̂ = v*_σ + δ(1+ε)(+1, -1)``, ``μ̂`` greedy on it.

    Returns ``(solution of M_σ, μ* [2, 1], μ̂ [2, 1], gap ‖v*_σ - v^{π_{μ̂,σ}}‖)``; the gap is what the
    printed sensitivity constant must bound (and does not, for ``half_width / sigma`` small).
    """
    msig, means = threshold_two_state_surrogate(gamma, delta, half_width, sigma)
    sol = bm.solve(msig)
    mu_star = means[np.asarray(jnp.argmax(sol.pi, -1))]
    v_hat = sol.v + delta * (1 + eps) * jnp.array([1.0, -1.0], sol.v.dtype)
    pi_hat = bm.greedy_policy(bm.q_backup(msig, v_hat))
    mu_hat = means[np.asarray(jnp.argmax(pi_hat, -1))]
    gap = float(jnp.max(jnp.abs(sol.v - bm.policy_evaluation(msig, pi_hat))))
    return sol, mu_star, mu_hat, gap


"""The exact exploration-conscious DP engine (tabular theory of Sections 2-4)."""

from ecjax.dp.alpha import (
    AlphaSolution,
    alpha_optimal,
    alpha_surrogate,
    bellman_alpha,
    bellman_alpha_pi,
    bellman_expected_q,
    explore_value,
    mixture,
    mixture_value,
)
from ecjax.dp.operators import (
    P_pi,
    Solution,
    bellman,
    bellman_pi,
    bellman_q,
    greedy_policy,
    greedy_set,
    policy_evaluation,
    q_backup,
    q_policy,
    r_pi,
    solve,
    solve_many,
    value_iteration,
)
from ecjax.dp.bounds import (
    alpha_bias_bound,
    alpha_sensitivity_bound,
    alpha_tradeoff_bound,
    empirical_action_lipschitz,
    lipschitz,
    sigma_bias_bound,
    sigma_lipschitz_constant,
    sigma_sensitivity_bound,
)
from ecjax.dp.mdp import FiniteMDP, deterministic_policy, finite_mdp, random_mdp, uniform_policy
from ecjax.dp.sigma import (
    ContinuousActionMDP,
    SigmaSolution,
    action_grid,
    bellman_sigma,
    continuous_action_mdp,
    gaussian_box_quadrature,
    gaussian_policy_evaluation,
    sigma_optimal,
    sigma_surrogate,
)

"""The exact engine's core: policy evaluation, value iteration, policy iteration, greedy sets.

Cross-checked against an independent, established solver (pymdptoolbox).
"""

import jax
import jax.numpy as jnp
import mdptoolbox.mdp
import numpy as np
import pytest

from ecjax.dp import operators as bm
from ecjax.dp.mdp import finite_mdp, random_mdp, uniform_policy
from helpers import random_mdps, random_policy


def _toolbox(mdp):
    P = np.transpose(np.asarray(mdp.P), (1, 0, 2))  # [A, S, S]
    return P, np.asarray(mdp.r)


@pytest.mark.parametrize("seed", range(5))
def test_solve_matches_pymdptoolbox_policy_iteration(seed):
    mdp = random_mdps(1, S=12, A=4, gamma=0.95, seed=seed, branching=4)[0]
    P, R = _toolbox(mdp)
    ref = mdptoolbox.mdp.PolicyIteration(P, R, 0.95, eval_type=0)
    ref.run()
    sol = bm.solve(mdp)
    np.testing.assert_allclose(sol.v, np.asarray(ref.V), rtol=0, atol=1e-9)
    # Same greedy actions (random MDPs have no ties).
    np.testing.assert_array_equal(np.argmax(sol.pi, -1), np.asarray(ref.policy))
    assert float(sol.residual) < 1e-10


@pytest.mark.parametrize("seed", range(3))
def test_policy_evaluation_matches_pymdptoolbox(seed, rng):
    mdp = random_mdps(1, S=10, A=3, gamma=0.9, seed=seed)[0]
    pi_idx = rng.integers(0, 3, 10)
    P, R = _toolbox(mdp)
    ref = mdptoolbox.mdp.PolicyIteration(P, R, 0.9, policy0=pi_idx, eval_type=0)
    ref._evalPolicyMatrix()  # exact linear solve of the toolbox
    v = bm.policy_evaluation(mdp, jax.nn.one_hot(pi_idx, 3, dtype=jnp.float64))
    np.testing.assert_allclose(v, np.asarray(ref.V), atol=1e-10)


def test_value_iteration_converges_to_policy_iteration():
    for mdp in random_mdps(4, S=8, A=3, gamma=0.9):
        v_vi, it = bm.value_iteration(mdp, tol=1e-12)
        np.testing.assert_allclose(v_vi, bm.solve(mdp).v, atol=1e-10)
        assert int(it) > 10


def test_policy_evaluation_is_fixed_point_of_T_pi(rng):
    mdp = random_mdps(1, S=7, A=3)[0]
    pi = random_policy(rng, 7, 3)
    v = bm.policy_evaluation(mdp, pi)
    np.testing.assert_allclose(bm.bellman_pi(mdp, pi, v), v, atol=1e-12)
    q = bm.q_policy(mdp, pi)
    np.testing.assert_allclose(jnp.sum(pi * q, -1), v, atol=1e-12)


def test_optimal_q_is_fixed_point_of_Tq_and_optimal_dominates(rng):
    mdp = random_mdps(1, S=7, A=3, seed=3)[0]
    sol = bm.solve(mdp)
    np.testing.assert_allclose(bm.bellman_q(mdp, sol.q), sol.q, atol=1e-10)
    for _ in range(20):
        v_pi = bm.policy_evaluation(mdp, random_policy(rng, 7, 3))
        assert np.all(np.asarray(v_pi) <= np.asarray(sol.v) + 1e-12)


def test_greedy_set_keeps_ties_and_tie_rules():
    q = jnp.array([[1.0, 3.0, 3.0], [2.0, 1.0, 0.0], [5.0, 5.0 - 1e-9, 4.0]])
    mask = bm.greedy_set(q)
    np.testing.assert_array_equal(mask, [[0, 1, 1], [1, 0, 0], [1, 0, 0]])
    np.testing.assert_array_equal(bm.greedy_set(q, tol=1e-6)[2], [1, 1, 0])
    np.testing.assert_array_equal(np.argmax(bm.greedy_policy(q, tie="first"), -1), [1, 0, 0])
    np.testing.assert_array_equal(np.argmax(bm.greedy_policy(q, tie="last"), -1), [2, 0, 0])
    np.testing.assert_allclose(bm.greedy_policy(q, tie="uniform")[0], [0, 0.5, 0.5])
    with pytest.raises(ValueError, match="'tie'"):
        bm.greedy_policy(q, tie="random")


def test_solve_with_exact_ties_terminates_and_is_optimal():
    # Two identical actions everywhere: every policy ties; PI must stop at once.
    P = np.zeros((3, 2, 3)); P[:, :, :] = np.array([0.2, 0.3, 0.5])
    r = np.ones((3, 2))
    mdp = finite_mdp(P, r, 0.9)
    sol = bm.solve(mdp)
    np.testing.assert_allclose(sol.v, 10.0, atol=1e-10)
    assert int(sol.iterations) <= 2


def test_solve_many_gives_each_mdp_the_bits_of_solving_it_alone():
    # MDPs whose policy iterations take different numbers of steps: the loop runs until the last is stable and
    # keeps each result as it stopped; the engine's fixed-order reductions make every entry bitwise the lone solve.
    mdps = [random_mdps(1, S=20, A=4, gamma=g, seed=seed)[0] for g, seed in ((0.3, 0), (0.9, 1), (0.3, 2))]
    many = bm.solve_many(*mdps)
    alone = [bm.solve(m) for m in mdps]
    assert len({int(a.iterations) for a in alone}) > 1, [int(a.iterations) for a in alone]
    for i, a in enumerate(alone):
        for field in ("v", "q", "pi", "iterations", "residual"):
            np.testing.assert_array_equal(getattr(many, field)[i], getattr(a, field), err_msg=f"{field} of MDP {i}")


def test_solve_stopped_by_max_iterations_returns_a_policy_with_its_own_value():
    mdp = random_mdps(1, S=20, A=4, gamma=0.9, seed=1)[0]
    assert int(bm.solve(mdp).iterations) == 3
    sol = bm.solve(mdp, max_iterations=2)
    assert int(sol.iterations) == 2 and float(sol.residual) > 0  # not yet optimal, and the residual says so
    np.testing.assert_allclose(sol.v, bm.policy_evaluation(mdp, sol.pi), rtol=0, atol=1e-12)
    np.testing.assert_allclose(sol.q, bm.q_backup(mdp, sol.v), rtol=0, atol=1e-12)


def test_terminal_states_are_absorbing_with_zero_value():
    P = np.zeros((3, 1, 3)); P[0, 0, 1] = 1; P[1, 0, 2] = 1; P[2, 0, 0] = 1
    r = np.array([[1.0], [2.0], [5.0]])
    mdp = finite_mdp(P, r, 0.5, terminal=[False, False, True], p0=[1, 0, 0])
    v = bm.solve(mdp).v
    np.testing.assert_allclose(v, [1 + 0.5 * 2, 2.0, 0.0], atol=1e-12)
    assert float(mdp.r[2, 0]) == 0.0 and float(mdp.P[2, 0, 2]) == 1.0


@pytest.mark.slow  # vmapped-equals-loop stays covered by test_vmap_over_gamma and test_alpha
def test_vmap_over_a_batch_of_mdps_equals_one_at_a_time():
    keys = jax.random.split(jax.random.key(7), 16)
    batch = jax.vmap(lambda k: random_mdp(k, 6, 3, 0.9, dtype=jnp.float64))(keys)
    v_batch = jax.jit(jax.vmap(lambda m: bm.solve(m).v))(batch)
    for i in range(16):
        one = jax.tree.map(lambda x: x[i], batch)
        np.testing.assert_allclose(v_batch[i], bm.solve(one).v, atol=1e-10)


def test_vmap_over_gamma():
    mdp = random_mdps(1)[0]
    gammas = jnp.linspace(0.0, 0.95, 7)
    one = lambda g: bm.solve(mdp.replace(gamma=g)).v
    vs = jax.vmap(one)(gammas)
    one = jax.jit(one)  # each γ alone (one compiled program: eager, the solver dispatches op by op)
    for g, v in zip(gammas, vs):
        np.testing.assert_allclose(v, one(g), atol=1e-10)
    # γ = 0: the value is the best immediate reward.
    np.testing.assert_allclose(vs[0], mdp.r.max(-1), atol=1e-12)


class TestBadInput:
    P = np.full((2, 2, 2), 0.5)
    r = np.zeros((2, 2))

    def test_rows_not_summing_to_one(self):
        P = self.P.copy(); P[1, 0] = [0.5, 0.6]
        with pytest.raises(ValueError, match="'P'.*sum to 1"):
            finite_mdp(P, self.r, 0.9)

    def test_negative_probability(self):
        P = self.P.copy(); P[0, 1] = [1.5, -0.5]
        with pytest.raises(ValueError, match="'P'.*negative"):
            finite_mdp(P, self.r, 0.9)

    @pytest.mark.parametrize("gamma", [1.0, -0.1, 1.5, float("nan")])
    def test_gamma_outside_unit_interval(self, gamma):
        with pytest.raises(ValueError, match=r"'gamma' must lie in \[0.0, 1.0\)"):
            finite_mdp(self.P, self.r, gamma)

    def test_wrong_shapes(self):
        with pytest.raises(ValueError, match="'P' must have shape"):
            finite_mdp(np.full((2, 2, 3), 1 / 3), self.r, 0.9)
        with pytest.raises(ValueError, match="'r' must have shape"):
            finite_mdp(self.P, np.zeros((2, 3)), 0.9)

    def test_hand_built_mdp_with_inconsistent_shapes(self):
        from ecjax.dp import alpha as al
        from ecjax.dp.mdp import FiniteMDP
        good = finite_mdp(self.P, self.r, 0.9)
        bad = FiniteMDP(P=good.P[:, :, :1], r=good.r, gamma=good.gamma, terminal=good.terminal, p0=good.p0)
        with pytest.raises(ValueError, match=r"'mdp.P' must have shape \(2, 2, 2\)"):
            al.alpha_optimal(bad, 0.1, uniform_policy(2, 2))

    def test_p0_not_a_distribution(self):
        with pytest.raises(ValueError, match="'p0'"):
            finite_mdp(self.P, self.r, 0.9, p0=[0.7, 0.7])

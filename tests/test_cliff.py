"""T-Cliff-Walking: the reconstructed layout does what the paper reports, by exact DP."""

import jax.numpy as jnp
import numpy as np
import pytest

from ecjax.dp import alpha as al
from ecjax.dp import operators as bm
from ecjax.dp.mdp import uniform_policy
from ecjax.envs.cliff import DOWN, RIGHT, UP, t_cliff_walking


@pytest.fixture(scope="module")
def cliff():
    return t_cliff_walking(gamma=0.99)


def greedy_path(mdp, layout, pi, max_steps=60):
    P, s = np.asarray(mdp.P), layout.start
    path = [s]
    for _ in range(max_steps):
        s = int(np.argmax(P[s, int(np.argmax(pi[s]))]))
        path.append(s)
        if bool(mdp.terminal[s]):
            break
    return path


def test_layout(cliff):
    mdp, lay = cliff
    assert mdp.num_states == 48 - 2 * 5 and mdp.num_actions == 4
    assert lay.cells[lay.start] == (3, 0) and lay.cells[lay.goal] == (3, 11)
    term = np.asarray(mdp.terminal)
    assert term.sum() == 11  # ten cliff cells and the goal
    assert term[lay.goal] and not term[lay.start]
    np.testing.assert_allclose(mdp.P.sum(-1), 1.0)
    # Entering the cliff pays -1, the goal +1, a green cell 0.01(1-γ).
    i = lay.index
    assert float(mdp.r[i(2, 5), DOWN]) == -1.0
    assert float(mdp.r[i(2, 11), DOWN]) == 1.0
    np.testing.assert_allclose(mdp.r[i(1, 2), DOWN], 0.01 * (1 - 0.99))
    # The barrier: moving up from the corridor leaves the agent in place.
    assert float(mdp.P[i(2, 6), UP, i(2, 6)]) == 1.0
    assert float(mdp.P[i(2, 3), RIGHT, i(2, 4)]) == 1.0
    assert lay.side(i(1, 2)) == "left" and lay.side(i(2, 6)) == "corridor" and lay.side(i(0, 10)) == "right"


def test_prior_alpha_map(cliff):
    mdp, lay = cliff
    a = lay.prior_alpha()
    low = {lay.cells[s] for s in np.flatnonzero(a == 0.1)}
    assert low == {(2, c) for c in range(3, 10)}  # corridor 4-8 plus one cell each side
    assert np.all(a[a != 0.1] == 0.3)


def test_optimal_policy_crosses_to_the_goal(cliff):
    mdp, lay = cliff
    sol = bm.solve(mdp)
    path = greedy_path(mdp, lay, np.asarray(sol.pi))
    assert path[-1] == lay.goal
    assert float(sol.v[lay.start]) > 0.85


def test_alpha_optimal_policy_stays_on_the_left(cliff):
    mdp, lay = cliff
    pi0 = uniform_policy(mdp.num_states, 4, jnp.float64)
    sol = al.alpha_optimal(mdp, 0.3, pi0)
    path = greedy_path(mdp, lay, np.asarray(sol.pi))
    assert all(lay.side(s) == "left" for s in path)
    assert not bool(mdp.terminal[path[-1]])
    # Crossing is worse under the 0.3-mixture: the exact values say so from the corridor's mouth.
    np.testing.assert_array_less(sol.v[lay.start], 0.0)


def test_prior_knowledge_alpha_map_crosses_again(cliff):
    mdp, lay = cliff
    pi0 = uniform_policy(mdp.num_states, 4, jnp.float64)
    sol = al.alpha_optimal(mdp, jnp.asarray(lay.prior_alpha()), pi0)
    path = greedy_path(mdp, lay, np.asarray(sol.pi))
    assert path[-1] == lay.goal
    v03 = al.alpha_optimal(mdp, 0.3, pi0).v
    assert float(sol.v[lay.start]) > float(v03[lay.start]) + 0.3
    # The bias against v* drops with the map.
    v_star = bm.solve(mdp).v
    assert float(jnp.max(v_star - sol.v)) < float(jnp.max(v_star - v03))


def test_bad_corridor():
    with pytest.raises(ValueError, match="'corridor'"):
        t_cliff_walking(corridor=(0, 5))

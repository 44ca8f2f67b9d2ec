"""T-Cliff-Walking: the layouts, their passages, and what exact DP says of each against the paper's text."""

import jax.numpy as jnp
import numpy as np
import pytest

from ecjax.dp import alpha as al
from ecjax.dp import operators as bm
from ecjax.dp.mdp import uniform_policy
from ecjax.envs import cliff
from ecjax.envs.cliff import DOWN, RIGHT, UP, t_cliff_walking


@pytest.fixture(scope="module", params=sorted(cliff.LAYOUTS))
def named(request):
    return t_cliff_walking(gamma=0.99, layout=request.param)


@pytest.fixture(scope="module")
def default():
    return t_cliff_walking(gamma=0.99)


def greedy_path(mdp, layout, pi, max_steps=60):
    P, s = np.asarray(mdp.P), layout.start
    path = [s]
    for _ in range(max_steps):
        s = int(np.argmax(P[s, int(np.argmax(pi[s]))]))
        if s in path:
            break
        path.append(s)
        if bool(mdp.terminal[s]):
            break
    return path


def solve_all(mdp, lay):
    pi0 = uniform_policy(mdp.num_states, 4, jnp.float64)
    return bm.solve(mdp), al.alpha_optimal(mdp, 0.3, pi0), al.alpha_optimal(mdp, jnp.asarray(lay.prior_alpha()), pi0)


def test_every_named_layout_is_the_papers_grid(named):
    mdp, lay = named
    assert mdp.num_states == 48 - len(lay.barrier) and mdp.num_actions == 4
    assert lay.cells[lay.start] == (3, 0) and lay.cells[lay.goal] == (3, 11)
    term = np.asarray(mdp.terminal)
    assert term.sum() == 11 and term[lay.goal] and not term[lay.start]  # ten cliff cells and the goal
    np.testing.assert_allclose(mdp.P.sum(-1), 1.0)
    i = lay.index
    assert float(mdp.r[i(2, 5), DOWN]) == -1.0 and float(mdp.r[i(2, 11), DOWN]) == 1.0
    np.testing.assert_allclose(mdp.r[i(1, 2), DOWN], 0.01 * (1 - 0.99))
    # A move into the barrier stays put; the passage is one horizontal run with the barrier beside it.
    r, c = lay.passage[0]
    below_barrier = (r - 1, c) in lay.barrier
    assert float(mdp.P[i(r, c), UP if below_barrier else DOWN, i(r, c)]) == 1.0
    assert len({row for row, _ in lay.passage}) == 1
    assert {lay.side(s) for s in range(mdp.num_states)} == {"left", "passage", "right", "terminal"}


def test_passages_of_the_named_layouts():
    assert cliff.find_passage(cliff.LAYOUTS["wall"]) == ((2, 6),)
    assert cliff.find_passage(cliff.LAYOUTS["corridor"]) == tuple((2, c) for c in range(4, 9))
    assert cliff.find_passage(set()) is None                                   # no barrier, no bottleneck
    assert cliff.find_passage({(r, 6) for r in range(3)}) is None              # the goal cut off
    assert cliff.find_passage({(0, 6), (1, 6), (0, 8), (1, 8)}) is None        # two bottlenecks


def test_prior_alpha_is_the_passage_and_the_state_each_side(named):
    mdp, lay = named
    a = lay.prior_alpha()
    (r, c0), (_, c1) = lay.passage[0], lay.passage[-1]
    assert {lay.cells[s] for s in np.flatnonzero(a == 0.1)} == {(r, c) for c in range(c0 - 1, c1 + 2)}
    assert np.all(a[a != 0.1] == 0.3)


def test_barrier_states_keep_every_value():
    mdp, lay = t_cliff_walking()
    big, big_lay = t_cliff_walking(barrier_states=True)
    assert big.num_states == 48 and big_lay.cells[big_lay.start] == (3, 0)
    v, v_big = bm.solve(mdp).v, bm.solve(big).v
    for s, cell in enumerate(lay.cells):
        assert float(v[s]) == pytest.approx(float(v_big[big_lay.index(*cell)]), abs=1e-12)


def test_default_layout_the_three_exact_facts(default):
    """π* crosses, π*_0.3 stays on the left, the prior map α(s) crosses again (what Section 6.1 reports)."""
    mdp, lay = default
    opt, a03, amap = solve_all(mdp, lay)
    assert greedy_path(mdp, lay, np.asarray(opt.pi))[-1] == lay.goal
    stay = greedy_path(mdp, lay, np.asarray(a03.pi))
    assert {lay.side(s) for s in stay} == {"left"}
    assert greedy_path(mdp, lay, np.asarray(amap.pi))[-1] == lay.goal
    assert float(amap.v[lay.start]) > float(a03.v[lay.start]) + 0.3
    v_star = opt.v
    assert float(jnp.max(v_star - amap.v)) < float(jnp.max(v_star - a03.v))  # the map lowers the bias


def test_the_green_reward_does_not_decide_where_the_03_optimal_policy_stays(default):
    """The text adds the greens "to create some small bias": here π*_0.3 stays left without them too."""
    mdp, lay = t_cliff_walking(green_reward=0.0)
    pi0 = uniform_policy(mdp.num_states, 4, jnp.float64)
    stay = greedy_path(mdp, lay, np.asarray(al.alpha_optimal(mdp, 0.3, pi0).pi))
    assert {lay.side(s) for s in stay} == {"left"}


def test_a_one_state_bottleneck_lets_the_03_optimal_policy_cross():
    """The 'wall' layout (the text's "bottleneck state"): π*_0.3 crosses, against the text."""
    mdp, lay = t_cliff_walking(layout="wall")
    opt, a03, amap = solve_all(mdp, lay)
    assert greedy_path(mdp, lay, np.asarray(a03.pi))[-1] == lay.goal
    assert greedy_path(mdp, lay, np.asarray(amap.pi))[-1] == lay.goal
    assert float(bm.policy_evaluation(mdp, a03.pi)[lay.start]) > 0.8


def test_the_corridor_keeps_its_exact_facts():
    mdp, lay = t_cliff_walking(layout="corridor")
    opt, a03, amap = solve_all(mdp, lay)
    assert float(opt.v[lay.start]) > 0.85 and greedy_path(mdp, lay, np.asarray(opt.pi))[-1] == lay.goal
    assert {lay.side(s) for s in greedy_path(mdp, lay, np.asarray(a03.pi))} == {"left"}
    assert greedy_path(mdp, lay, np.asarray(amap.pi))[-1] == lay.goal


@pytest.mark.parametrize("layout, word", [("nope", "one of"), ([(3, 4)], "rows 0-2"), ([(2, 0)], "above the start"),
                                          ([(0, 6), (1, 6), (2, 6)], "one passage"), (5, "layout name")])
def test_bad_layout(layout, word):
    with pytest.raises(ValueError, match=f"argument 'layout'.*{word}"):
        t_cliff_walking(layout=layout)

"""Divergence flags: an agent whose losses or parameters go non-finite is flagged; the others are untouched."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecjax.deep import ddpg, ddqn, health
from ecjax.sweeps import grid, sweep

from helpers import small_ddqn as small


def _check(res, lr_name, bad_lr, good_lr, eval_every):
    bad, good = res.select(**{lr_name: bad_lr}), res.select(**{lr_name: good_lr})
    assert bad.metrics["diverged"].all() and not good.metrics["diverged"].any()
    assert (good.metrics["diverged_step"] == -1).all()
    step = bad.metrics["diverged_step"]
    assert (step > 0).all() and (step <= res.metrics["steps"][0, -1]).all()
    # the block holding the first bad step is the first block flagged
    first_block = np.argmax(bad.metrics["first_bad_step"] >= 0, axis=1)
    np.testing.assert_array_equal((step - 1) // eval_every, first_block)


@pytest.mark.slow
def test_ddpg_agent_with_an_absurd_learning_rate_is_flagged_and_the_others_are_not_touched():
    cfg = ddpg.ddpg_config("quadratic_bandit", num_steps=600, eval_every=200, learning_starts=100, buffer_size=600,
                           eval_steps=1, eval_envs=1, max_episode_steps=1)
    res = sweep(ddpg.train, cfg, grid(critic_lr=[1e-3, 1e38]), seeds=2)
    _check(res, "critic_lr", np.float32(1e38), np.float32(1e-3), 200)
    # the healthy agents are bitwise the agents of a sweep (of the same width) with no diverging neighbour
    calm = sweep(ddpg.train, cfg, grid(critic_lr=[1e-3, 2e-3]), seeds=2)
    for k in ("test_return", "critic_loss", "actor_loss"):
        np.testing.assert_array_equal(res.select(critic_lr=np.float32(1e-3)).metrics[k],
                                      calm.select(critic_lr=np.float32(1e-3)).metrics[k])


def test_ddqn_agent_with_an_absurd_learning_rate_is_flagged():
    cfg = small(num_steps=800, eval_every=400, learning_starts=200)
    res = sweep(ddqn.train, cfg, grid(lr=[1e-3, 1e38]), seeds=2)
    _check(res, "lr", np.float32(1e38), np.float32(1e-3), 400)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_all_finite_finds_one_bad_entry_in_any_leaf_of_any_tree_and_under_vmap(bad):
    trees = ({"w": jnp.ones((3, 2), jnp.float32), "b": jnp.zeros(2, jnp.float32)},
             [jnp.full((4,), 3e38, jnp.float32), jnp.arange(3)])   # large but finite; an int leaf
    assert bool(health.all_finite(*trees)) and bool(health.all_finite()) and bool(health.all_finite({}))
    floats = trees[:1] + (trees[1][:1],)
    leaves, treedef = jax.tree.flatten(floats)
    for i, leaf in enumerate(leaves):  # one bad entry in leaf i
        spoilt = leaves[:i] + [leaf.at[(0,) * leaf.ndim].set(bad)] + leaves[i + 1:]
        assert not bool(health.all_finite(*jax.tree.unflatten(treedef, spoilt))), i
    # vmapped over agents: each agent's own answer
    stacked = jnp.stack([jnp.ones(5), jnp.ones(5).at[2].set(bad), jnp.ones(5)])
    np.testing.assert_array_equal(jax.vmap(lambda x: health.all_finite({"x": x}, [x[:2]]))(stacked), [1, 0, 1])

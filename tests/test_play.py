"""Playing a trained agent (ecjax.play) and drawing its episode (ecjax.render), family by family."""

import io

import jax
import numpy as np
import pytest
from flax import serialization

from ecjax import play, render
from helpers import small_ddqn


@pytest.fixture(scope="module")
def cartpole():
    from ecjax.deep import ddqn

    cfg = small_ddqn("CartPole-v1")
    obs = np.zeros((1, 4), np.float32)
    return cfg, {"params": ddqn.network(cfg).init(jax.random.key(0), obs)}


def test_ddqn_episodes_are_played_whole_and_recorded_to_their_end(cartpole):
    cfg, agent = cartpole
    out = play.evaluate(cfg, agent, explore=1.0, episodes=8, seed=3)
    assert out["score"].shape == (8,) and out["ended"].all()
    assert np.array_equal(out["score"], out["length"].astype(out["score"].dtype))  # CartPole pays 1 per step
    assert len(set(out["score"].tolist())) > 1 and "CartPole-v1" in out["scale"]  # random play, various lengths
    again = play.evaluate(cfg, agent, explore=1.0, episodes=8, seed=3)
    assert np.array_equal(again["score"], out["score"])  # a seed gives the same episodes
    ro = play.rollout(cfg, agent, explore=1.0, seed=3)
    T = len(ro["reward"])
    assert ro["obs"].shape == (T + 1, 4) and ro["done"][-1] and not ro["done"][:-1].any()


def test_a_tabular_agent_greedy_on_q_star_scores_v_star_and_its_mixture_its_exact_value():
    from ecjax.dp import operators as bm
    from ecjax.envs.cliff import t_cliff_walking
    from ecjax.tabular.qlearning import qlearning_config

    mdp, _ = t_cliff_walking()
    cfg = qlearning_config(mdp, max_episode_steps=300)
    agent = {"q": np.asarray(jax.jit(bm.solve)(mdp).q)}
    greedy = play.evaluate(cfg, agent, explore=0.0, episodes=4)
    # deterministic moves: every greedy episode is the optimal path, its return v*(start)
    np.testing.assert_allclose(greedy["score"], greedy["optimal"], rtol=1e-9)
    np.testing.assert_allclose(greedy["exact"], greedy["optimal"], rtol=1e-9)
    mixed = play.evaluate(cfg, agent, explore=0.3, episodes=400, seed=1)
    se = mixed["score"].std(ddof=1) / np.sqrt(400)
    assert mixed["exact"] < greedy["exact"] and abs(mixed["score"].mean() - mixed["exact"]) < 4 * se
    ro = play.rollout(cfg, agent, explore=0.0)
    assert ro["state"][0] == np.argmax(np.asarray(mdp.p0)) and np.asarray(mdp.terminal)[ro["state"][-1]]


def test_a_ddpg_agent_on_the_bandit_scores_its_mean_action_without_noise():
    from ecjax.deep import ddpg

    cfg = ddpg.ddpg_config("quadratic_bandit", num_steps=200, eval_every=100, learning_starts=64, buffer_size=200,
                           eval_steps=1, eval_envs=1, max_episode_steps=1)
    ts = ddpg.init(cfg, jax.random.key(0))
    agent = {"actor": ts.actor, "obs_stats": serialization.to_state_dict(ts.obs_stats)}  # as kept and loaded
    out = play.evaluate(cfg, agent, explore=0.0, episodes=3)
    mu = np.asarray(ddpg.policy(cfg, ts, np.ones((1, 1), np.float32)))[0]
    want = -np.sum((mu - np.asarray(cfg.env.target)) ** 2)
    np.testing.assert_allclose(out["score"], np.full(3, want), rtol=1e-5)
    noisy = play.evaluate(cfg, agent, explore=0.5, episodes=3)
    assert (noisy["score"] != out["score"]).all()
    for bad in (np.inf, True, "0.1", [0.1]):  # σ' = inf played every action at a bound and scored it
        with pytest.raises(ValueError, match=r"'explore' \(σ'\) must be a number in \[0, inf\)"):
            play.evaluate(cfg, agent, explore=bad, episodes=3)
    for bad in (-1, 2**32, 1.5, True):
        with pytest.raises(ValueError, match=r"argument 'seed' must be an integer in \[0, 2\*\*32\)"):
            play.rollout(cfg, agent, explore=0.0, seed=bad)


def test_bad_agents_and_explorations_are_refused(cartpole):
    cfg, agent = cartpole
    for kw, match in (({"agent": {}}, r"lacks the part\(s\) \['params'\].*keep"),
                      ({"explore": 1.5}, r"'explore' \(ε\) must be a number in \[0, 1\]"),
                      ({"episodes": 0}, "'episodes' must be a positive integer")):
        args = {"agent": agent, "explore": 0.0, "episodes": 2, **kw}
        with pytest.raises(ValueError, match=match):
            play.evaluate(cfg, args.pop("agent"), **args)
    with pytest.raises(ValueError, match="not a config of ecjax's learners"):
        play.family(object())


def test_minatar_frames_colour_each_cell_by_its_last_channel():
    obs = np.zeros((2, 10, 10, 4))
    obs[0, 1, 2, 0] = obs[0, 1, 2, 3] = 1  # two channels at one cell: the last one shows
    obs[1, 5, 5, 1] = 1
    f = render.minatar_frames(obs)
    assert f.shape == (2, 200, 200, 3) and f.dtype == np.uint8
    inside = lambda t, r, c: f[t, r * 20 + 10, c * 20 + 10]
    assert (inside(0, 0, 0) == 0).all() and inside(0, 1, 2).any() and inside(1, 5, 5).any()
    assert not np.array_equal(inside(0, 1, 2), inside(1, 5, 5))


def test_grid_frames_and_images_show_the_agent_where_it_is():
    from PIL import Image

    from ecjax.envs.cliff import t_cliff_walking

    mdp, layout = t_cliff_walking()
    states = [layout.start, layout.start - 12 if layout.start >= 12 else layout.start, layout.goal]
    f = render.grid_frames(layout, states, np.asarray(mdp.terminal), goal=layout.goal, start=layout.start)
    assert f.shape == (3, 80, 240, 3)
    r, c = layout.cells[layout.goal]
    amber = (255, 191, 0)
    assert tuple(f[2, r * 20 + 10, c * 20 + 10]) == amber and tuple(f[0, r * 20 + 10, c * 20 + 10]) != amber
    gif = Image.open(io.BytesIO(render.image_bytes(f, ".gif")))
    assert gif.n_frames == 3 and gif.size == (240, 80)
    strip = Image.open(io.BytesIO(render.image_bytes(f, ".png", max_frames=2)))
    assert strip.size == (2 * 240 + 4, 80)
    for kw, match in (({"fps": 0}, r"'fps' must be .* in \(0, 50\]"), ({"fps": np.inf}, r"in \(0, 50\]"),
                      ({"max_frames": 0}, "'max_frames' must be a positive integer")):
        with pytest.raises(ValueError, match=match):
            render.image_bytes(f, ".png", **kw)
    with pytest.raises(ValueError, match=r"'frames' must be \[T, h, w, 3\] RGB frames, T >= 1; got shape \(0,"):
        render.image_bytes(f[:0], ".gif")  # was an IndexError from Pillow's first frame
    with pytest.raises(ValueError, match="argument 'layout' places"):
        render.grid_frames(layout, states, np.zeros(3, bool))

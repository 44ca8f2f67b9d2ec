"""Sweeps that do not fit one call: the memory estimate, the chunk plan, and results that do not depend on it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecjax.deep import ddpg
from ecjax.envs.cliff import t_cliff_walking
from ecjax.sweeps import axis, grid, memory, sweep
from ecjax.sweeps.runner import _chunk_width
from ecjax.tabular.qlearning import qlearning_config, train

from helpers import ToyConfig, toy_run


def test_estimate_counts_the_replay_buffer_and_300_big_agents_are_chunked_on_24_gib():
    # 300 σ-DDPG HalfCheetah agents with the paper's 1e6-transition buffers: ~190 MB of buffer each.
    cfg = ddpg.ddpg_config("halfcheetah", num_steps=1_000_000, eval_every=100_000, buffer_size=1_000_000)
    est = memory.agent_bytes(ddpg.train, cfg, jax.random.key(0))
    row = (2 * cfg.obs_size + 2 * cfg.action_size + 1) * 4 + 1  # obs, next_obs, action, noise, reward; terminated
    buffer = row * cfg.buffer_size
    assert buffer <= est <= 4 * buffer, (est, buffer)
    budget = 12 * 2**30  # half of this machine's 24 GiB
    width, _ = _chunk_width(300, 1, None, None, est, budget)
    assert 2 <= width < 300 and width * est <= budget
    assert -(-300 // width) >= 2  # two or more chunks, one after the other


def test_one_agent_over_the_budget_is_refused_with_the_estimate():
    with pytest.raises(ValueError, match=r"argument 'memory_budget': one agent needs about .*B"):
        sweep(big_run, ToyConfig(), grid(alpha=[0.1, 0.2]), seeds=2, memory_budget=200_000 * 8)
    with pytest.raises(ValueError, match=r"argument 'memory_budget': the sweep's rows .* need about .*B"):
        sweep(toy_run, ToyConfig(), grid(alpha=[0.1, 0.2]), seeds=2, memory_budget=64)
    for bad in ("lots", "-3GB", 0, -1, True, "GiB"):
        with pytest.raises(ValueError, match="memory_budget"):
            sweep(toy_run, ToyConfig(), grid(alpha=[0.1, 0.2]), seeds=2, memory_budget=bad)
    for bad in (1, 0, 2.5, True):
        with pytest.raises(ValueError, match="chunk_size"):
            sweep(toy_run, ToyConfig(), grid(alpha=[0.1, 0.2]), seeds=2, chunk_size=bad)
    assert memory.parse_budget("1.5GiB") == int(1.5 * 2**30) and memory.parse_budget("500MB") == 500 * 10**6
    assert memory.parse_budget("8000000000") == 8 * 10**9  # a byte count on the command line (was refused)


def big_run(cfg, key):
    # 200,000 float64 numbers carried through a loop: per-agent memory dominates XLA's fixed costs.
    x0 = jax.random.normal(key, (200_000,)) * cfg.lr
    x = jax.lax.fori_loop(0, 5, lambda i, x: jnp.sin(x) + cfg.alpha, x0)
    return {"final": x.sum(), "head": x[:3]}


def test_a_small_budget_chunks_the_sweep_and_changes_nothing():
    cfg, g = ToyConfig(), grid(alpha=[0.1, 0.2, 0.3], lr=[1.0, 2.0])
    whole = sweep(big_run, cfg, g, seeds=5)
    assert whole.timing["chunks"] == 1
    est = whole.timing["calls"][0]["agent_bytes_estimate"]
    assert est >= 200_000 * 8
    small = sweep(big_run, cfg, g, seeds=5, memory_budget=10 * est)
    width = small.timing["calls"][0]["chunk_width"]
    assert 2 <= width <= 10 and small.timing["chunks"] == -(-30 // width)
    for k in whole.metrics:
        np.testing.assert_array_equal(small.metrics[k], whole.metrics[k])


def _xla_bytes(fn, *args) -> int:
    m = jax.jit(fn).lower(*args).compile().memory_analysis()
    return m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes


def test_estimate_is_within_a_small_factor_of_what_xla_allocates():
    key = jax.random.key(0)
    deep = ddpg.ddpg_config("quadratic_bandit", num_steps=2_000, eval_every=1_000, learning_starts=100,
                            buffer_size=500_000, eval_steps=1, eval_envs=1, max_episode_steps=1)
    mdp, _ = t_cliff_walking()
    tab = qlearning_config(mdp, alpha=0.1, lr=0.1, num_steps=2_000, eval_every=500, max_episodes=1_000)
    for run, cfg in ((ddpg.train, deep), (train, tab)):
        est, xla = memory.agent_bytes(run, cfg, key), _xla_bytes(run, cfg, key)
        assert xla / 3 <= est <= 3 * xla, (run.__module__, est, xla)


def test_a_chunk_xla_would_overfill_is_replanned_from_xla_figures(monkeypatch):
    # An estimate ten times too low: the first compiled chunk overfills the budget by XLA's own
    # figures, so the sweep shrinks the chunk, compiles once more, and gives the same rows.
    cfg, g = ToyConfig(), grid(alpha=[0.1, 0.2, 0.3], lr=[1.0, 2.0])
    whole = sweep(big_run, cfg, g, seeds=5)
    est = whole.timing["calls"][0]["agent_bytes_estimate"]
    budget = 12 * est
    real = memory.trace
    monkeypatch.setattr(memory, "trace", lambda *a: (real(*a)[0] // 10, real(*a)[1]))
    tight = sweep(big_run, cfg, g, seeds=5, memory_budget=budget)
    call = tight.timing["calls"][0]
    assert call["chunk_width"] < 30 and call["chunk_width"] * call["xla_agent_bytes"] <= budget
    for k in whole.metrics:
        np.testing.assert_array_equal(tight.metrics[k], whole.metrics[k])

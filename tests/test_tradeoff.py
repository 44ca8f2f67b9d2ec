"""The tradeoff study: exact measurements against the paper's bounds, and the main job's CLI."""

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecjax.dp.mdp import uniform_policy
from ecjax.dp.tradeoff import TradeoffConfig, measure_tradeoff
from ecjax.envs import paper_examples as ex
from ecjax.envs.cliff import t_cliff_walking
from ecjax.sweeps import grid, sweep, verify

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import cliff_tradeoff  # noqa: E402


@pytest.fixture(scope="module")
def cliff_sweep():
    mdp, _ = t_cliff_walking()
    cfg = TradeoffConfig(mdp=mdp, pi0=uniform_policy(mdp.num_states, 4, jnp.float64), num_random=8, flip_passes=1)
    return sweep(measure_tradeoff, cfg, grid(alpha=[0.0, 0.1, 0.3, 0.6, 1.0], delta=[0.0, 0.01, 0.1]), seeds=2)


def test_bounds_hold_and_orderings(cliff_sweep):
    m = cliff_sweep.metrics
    assert np.all(m["bias"] <= m["bias_bound"] + 1e-10)
    assert np.all(m["sens_worst"] <= m["sens_bound"] + 1e-10)
    assert np.all(m["total_worst"] <= m["tradeoff_bound"] + 1e-10)
    assert np.all(m["sens_worst"] >= m["sens_random_max"] - 1e-12)  # the search starts from the random draws
    assert np.all(m["sens_random_max"] >= m["sens_random_mean"] - 1e-12)
    a = cliff_sweep.axes["alpha"]
    assert np.all(m["improvement_min"][a < 1] >= -1e-10)
    # The bias grows with α (delta and seed do not matter for it).
    bias = [m["bias"][np.isclose(a, x)][0] for x in [0.0, 0.1, 0.3, 0.6, 1.0]]
    assert bias[0] == pytest.approx(0.0, abs=1e-12) and np.all(np.diff(bias) > 0)


def test_exact_estimate_loses_nothing(cliff_sweep):
    """δ = 0: the greedy policy of v*_α is α-optimal, so the mixture's value is v*_α exactly."""
    r = cliff_sweep.select(delta=0.0)
    np.testing.assert_allclose(r.metrics["sens_worst"], 0.0, atol=1e-9)
    np.testing.assert_allclose(r.metrics["v_beta_start"][:, -1], r.metrics["v_alpha_start"], atol=1e-10)


def test_sensitivity_grows_with_delta_and_is_zero_at_alpha_one(cliff_sweep):
    for a in [0.0, 0.1, 0.3]:
        s = [cliff_sweep.metric("sens_worst", alpha=a, delta=d).max() for d in [0.0, 0.01, 0.1]]
        assert s[0] < s[1] <= s[2]
    np.testing.assert_allclose(cliff_sweep.metric("sens_worst", alpha=1.0), 0.0, atol=1e-10)


def test_adversarial_search_attains_the_tight_sensitivity_bound():
    gamma, delta = 0.9, 0.1
    mdp = ex.tight_sensitivity(gamma, delta)
    cfg = TradeoffConfig(mdp=mdp, pi0=uniform_policy(2, 2, jnp.float64), delta=delta, num_random=4)
    res = sweep(measure_tradeoff, cfg, grid(alpha=[0.0, 0.25, 0.5]), seeds=1)
    np.testing.assert_allclose(res.metrics["sens_worst"], res.metrics["sens_bound"], atol=1e-12)


def test_bad_config_refused():
    mdp, _ = t_cliff_walking()
    cfg = TradeoffConfig(mdp=mdp, pi0=uniform_policy(mdp.num_states, 4, jnp.float64))
    with pytest.raises(ValueError, match="'delta' must lie in"):
        sweep(measure_tradeoff, cfg, grid(delta=[-0.1]))
    with pytest.raises(ValueError, match="'alpha' must lie in"):
        sweep(measure_tradeoff, cfg, grid(alpha=[0.5, 2.0]))


@pytest.mark.parametrize(
    "argv, word",
    [
        (["--alphas", "1"], "--alphas"),
        (["--deltas", "0.1", "-0.5"], "--deltas"),
        (["--gamma", "1.0"], "--gamma"),
        (["--seeds", "0"], "--seeds"),
        (["--name", "../elsewhere"], "--name"),
    ],
)
def test_main_job_refuses_bad_input_and_writes_nothing(tmp_path, capsys, argv, word):
    with pytest.raises(SystemExit) as e:
        cliff_tradeoff.main(argv + ["--out", str(tmp_path)])
    assert e.value.code == 2
    assert word in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_main_job_writes_table_metadata_and_figure(tmp_path):
    out = cliff_tradeoff.main(["--alphas", "3", "--deltas", "0", "0.01", "--seeds", "1", "--num-random", "4",
                               "--out", str(tmp_path)])
    assert {p.name for p in out.iterdir()} == {"table.parquet", "metadata.json", "figure.png", "manifest.json"}
    verify(out)  # the folder is whole: every file matches its manifest
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["rows"] == 6 and all(meta["summary"]["checks"].values())
    from ecjax.envs.cliff import DEFAULT_LAYOUT, find_passage, LAYOUTS
    assert meta["config"]["num_random"] == 4 and meta["layout"]["name"] == DEFAULT_LAYOUT
    assert [tuple(c) for c in meta["layout"]["passage"]] == list(find_passage(LAYOUTS[DEFAULT_LAYOUT]))
    assert meta["versions"]["jax"] and "commit" in meta["git"] and meta["script_wall_s"] > 0

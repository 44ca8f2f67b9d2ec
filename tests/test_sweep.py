"""The one-call sweep: product order, keys from (seed, grid point), static axes, errors, results on disk."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

import ecjax
from ecjax.sweeps import grid, load, load_table, save, sweep, zipped

from helpers import TRACED, ToyConfig, toy_run


def test_table_rows_in_product_order_with_seeds_innermost():
    res = sweep(toy_run, ToyConfig(), grid(alpha=[0.1, 0.2, 0.3], lr=[1.0, 2.0]), seeds=4)
    assert len(res) == 3 * 2 * 4
    frame = res.to_frame()
    assert list(frame.columns[:3]) == ["alpha", "lr", "seed"]
    np.testing.assert_allclose(frame["alpha"][:8], [0.1] * 8)
    np.testing.assert_allclose(frame["lr"][:8], [1.0] * 4 + [2.0] * 4)
    np.testing.assert_array_equal(frame["seed"][:8], [0, 1, 2, 3] * 2)
    assert res.metrics["curve"].shape == (24, 4) and res.metrics["nested.u"].shape == (24,)
    # Curves follow their config: with lr → 0 they would be alpha * t; check the slope part exactly.
    noise = (res.metrics["curve"] - res.axes["alpha"][:, None] * np.arange(4)) / res.axes["lr"][:, None]
    r0 = sweep(toy_run, ToyConfig(), grid(alpha=[0.1], lr=[1.0]), seeds=[0]).metrics["curve"][0]
    np.testing.assert_allclose(noise[0], r0 - 0.1 * np.arange(4), atol=1e-6)


def test_agent_result_does_not_depend_on_batch_composition():
    big = sweep(toy_run, ToyConfig(), grid(alpha=np.linspace(0, 1, 50), lr=[0.5, 1.0]), seeds=10)
    row = big.select(alpha=np.linspace(0, 1, 50)[17], lr=1.0, seed=7)
    alone = sweep(toy_run, ToyConfig(), grid(alpha=[np.linspace(0, 1, 50)[17]], lr=[1.0]), seeds=[7])
    np.testing.assert_array_equal(row.metrics["curve"], alone.metrics["curve"])
    np.testing.assert_array_equal(row.metrics["nested.u"], alone.metrics["nested.u"])
    # And reordering the grid does not change it either.
    rev = sweep(toy_run, ToyConfig(), grid(lr=[1.0, 0.5], alpha=np.linspace(0, 1, 50)[::-1]), seeds=[9, 7])
    np.testing.assert_array_equal(rev.select(alpha=np.linspace(0, 1, 50)[17], lr=1.0, seed=7).metrics["curve"], alone.metrics["curve"])


def test_same_seed_identical_different_seeds_differ():
    a = sweep(toy_run, ToyConfig(), grid(alpha=[0.3]), seeds=50)
    b = sweep(toy_run, ToyConfig(), grid(alpha=[0.3]), seeds=50)
    np.testing.assert_array_equal(a.metrics["curve"], b.metrics["curve"])
    u = a.metrics["nested.u"]
    assert len(np.unique(u)) == 50
    # Distinct grid points with the same seed get distinct keys too...
    c = sweep(toy_run, ToyConfig(), grid(alpha=[0.3, 0.4]), seeds=[0])
    assert c.key_hash[0] != c.key_hash[1] and c.metrics["nested.u"][0] != c.metrics["nested.u"][1]
    # ...unless that axis is declared common random numbers.
    d = sweep(toy_run, ToyConfig(), grid(alpha=[0.3, 0.4]), seeds=[0], common_random_numbers=["alpha"])
    assert d.key_hash[0] == d.key_hash[1] and d.metrics["nested.u"][0] == d.metrics["nested.u"][1]


def test_static_axes_compile_once_per_value_and_keep_row_order():
    TRACED.clear()
    res = sweep(toy_run, ToyConfig(), grid(horizon=[3, 5], alpha=[0.1, 0.2], mode=["a", "b"]), seeds=2)
    # traced twice per static combination: the memory estimate, then the one compiled call
    assert sorted(set(TRACED)) == [3, 5] and len(TRACED) == 2 * 4
    frame = res.to_frame()
    assert list(frame["mode"][:4]) == ["a", "a", "b", "b"]
    assert np.all(frame["final"][frame["mode"] == "b"] > 50)
    # The curve length follows the static horizon: one array per row.
    lengths = [len(c) for c in res.metrics["curve"]]
    assert lengths == [3] * 8 + [5] * 8 and "curve" in res.curve_metrics


def test_array_valued_and_zipped_axes():
    maps = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]])
    g = grid(zipped(ecjax.sweeps.axis("alpha_map", maps, labels=["zero", "ramp"]), alpha=[0.1, 0.5]), lr=[1.0])
    res = sweep(toy_run, ToyConfig(), g, seeds=1)
    frame = res.to_frame()
    assert list(frame["alpha_map"]) == ["zero", "ramp"]
    # Selections compose, and labelled axes select by label.
    one = res.select(alpha_map="ramp").select(alpha=0.5)
    assert len(one) == 1 and list(one.to_frame()["alpha_map"]) == ["ramp"]
    np.testing.assert_allclose(frame["alpha"], [0.1, 0.5])
    assert res.axes["alpha_map"].shape == (2, 3)


class TestBadInput:
    def _no_trace(self, **kw):
        TRACED.clear()
        with pytest.raises(ValueError) as e:
            sweep(toy_run, ToyConfig(), **kw)
        assert TRACED == []  # refused before anything was traced or compiled
        return str(e.value)

    def test_unknown_axis(self):
        assert "unknown grid axis 'beta'" in self._no_trace(grid={"beta": [0.1]})

    def test_empty_axis(self):
        assert "grid axis 'alpha' is empty" in self._no_trace(grid={"alpha": []})

    def test_mismatched_zip(self):
        with pytest.raises(ValueError, match="must have equal lengths"):
            zipped(alpha=[0.1, 0.2], lr=[1.0])

    def test_value_out_of_range(self):
        assert "'alpha' must lie in [0.0, 1.0]" in self._no_trace(grid={"alpha": [0.2, 1.5]})
        assert "'lr' must lie in (0.0, inf)" in self._no_trace(grid={"lr": [0.0]})

    def test_wrong_shape_for_field(self):
        assert "shape (4,) but config field 'alpha_map' has shape (3,)" in self._no_trace(grid={"alpha_map": np.zeros((2, 4))})

    def test_bad_seeds(self):
        assert "'seeds'" in self._no_trace(grid={"alpha": [0.1]}, seeds=0)
        assert "'seeds' has repeated" in self._no_trace(grid={"alpha": [0.1]}, seeds=[1, 1])
        assert "'seeds' must hold integers" in self._no_trace(grid={"alpha": [0.1]}, seeds=[-1])

    def test_common_random_numbers_must_name_axes(self):
        assert "'common_random_numbers'" in self._no_trace(grid={"alpha": [0.1]}, common_random_numbers=["lr"])

    def test_duplicate_names(self):
        with pytest.raises(ValueError, match="distinct names"):
            grid(ecjax.sweeps.axis("alpha", [0.1]), alpha=[0.2])


def test_save_and_load_round_trip(tmp_path):
    res = sweep(toy_run, ToyConfig(), grid(alpha=[0.1, 0.2]), seeds=3, step_axes={"curve": np.arange(4) * 10})
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots()
    ax.plot([0, 1])
    out = save(res, "toy", config=ToyConfig(), root=tmp_path, figure=fig, extra={"note": "hi"})
    table, meta = load_table(out)
    assert len(table) == 6 and set(["alpha", "seed", "final", "curve"]) <= set(table.columns)
    np.testing.assert_allclose(np.stack(table["curve"].to_numpy()), res.metrics["curve"])
    assert meta["grid"]["axes"]["alpha"]["values"] == [0.1, 0.2]
    assert meta["versions"]["jax"] == jax.__version__
    assert meta["device"]["platform"] == "cpu"
    assert meta["config"]["horizon"] == 4 and meta["note"] == "hi"
    assert meta["step_axes"]["curve"] == [0, 10, 20, 30]
    assert "commit" in meta["git"] and meta["timing"]["wall_s"] > 0
    assert (out / "figure.png").stat().st_size > 1000
    assert not list(out.glob("*.tmp"))  # no temporary left behind
    with pytest.raises(ValueError, match="'name'"):
        save(res, "../escape", root=tmp_path)


def test_summary_gives_mean_and_confidence_interval():
    res = sweep(toy_run, ToyConfig(), grid(alpha=[0.1, 0.9]), seeds=30)
    s = res.summary(["final"])
    assert list(s["n"]) == [30, 30]
    x = res.metric("final", alpha=0.9)
    np.testing.assert_allclose(s["final"][1], x.mean())
    assert 0 < s["final_ci"][1] < 3 * x.std()
    for level in (0.5, 0.9, 0.99):  # scipy's own t interval (the summary asks scipy.special for the quantile)
        want = scipy.stats.t.ppf(0.5 + level / 2, x.size - 1) * scipy.stats.sem(x)
        np.testing.assert_allclose(res.summary(["final"], level=level)["final_ci"][1], want, rtol=1e-13)
    for level in (1.0, 0.0, float("nan"), True, "0.9"):  # inf, NaN or no interval before, shown as one
        with pytest.raises(ValueError, match="argument 'level' must lie strictly between 0 and 1"):
            res.summary(["final"], level=level)


def test_batch_size_is_checked_and_never_changes_results():
    cfg = ToyConfig()
    with pytest.raises(ValueError, match="batch_size"):
        sweep(toy_run, cfg, grid(alpha=[0.1, 0.2]), seeds=3, batch_size=1)
    with pytest.raises(ValueError, match="batch_size"):
        sweep(toy_run, cfg, grid(alpha=[0.1, 0.2]), seeds=3, batch_size=2.5)
    whole = sweep(toy_run, cfg, grid(alpha=[0.1, 0.2, 0.3]), seeds=5)
    for bs in (2, 4, 15, 100):
        part = sweep(toy_run, cfg, grid(alpha=[0.1, 0.2, 0.3]), seeds=5, batch_size=bs)
        assert len(part) == 15
        for k in whole.metrics:
            np.testing.assert_array_equal(part.metrics[k], whole.metrics[k])


def test_split_axes_compile_once_per_value_and_agree_to_rounding():
    cfg = ToyConfig()
    g = grid(alpha=[0.1, 0.2, 0.3], lr=[1.0, 2.0])
    TRACED.clear()
    whole = sweep(toy_run, cfg, g, seeds=3)
    assert len(TRACED) == 2  # the memory estimate, then the one compiled call
    TRACED.clear()
    split = sweep(toy_run, cfg, g, seeds=3, split_axes=("alpha",))
    assert len(TRACED) == 1 + 3  # one trace serves the three estimates (same shapes), one compiled call per alpha
    assert len(split.timing["calls"]) == 3
    for k in whole.metrics:
        # an unbatched alpha may compile to fused multiply-adds: an ulp, not more
        np.testing.assert_allclose(split.metrics[k], whole.metrics[k], rtol=1e-14, atol=1e-14)
    assert np.abs(split.metrics["final"] - whole.metrics["final"]).max() < 1e-14
    np.testing.assert_array_equal(split.key_hash, whole.key_hash)
    with pytest.raises(ValueError, match="split_axes"):
        sweep(toy_run, cfg, g, seeds=3, split_axes=("gamma",))


def test_a_saved_sweep_loads_back_as_a_sweep_result(tmp_path):
    from ecjax.sweeps import metrics

    def run(cfg, key):
        curve = cfg.alpha * jnp.arange(4.0) + jax.random.normal(key, (4,))
        return {"final": curve[-1], "curve": curve, "beta_curve": jnp.stack([curve, -curve], -1),
                "table": jnp.ones((2, 3)) * cfg.lr, "steps": jnp.arange(4) * 10}

    metrics.declare(run, steps="steps", curves=("curve", "beta_curve"))
    res = sweep(run, ToyConfig(), grid(alpha=[0.1, 0.1234561, 0.1234564], lr=[1.0, 2.0]), seeds=3)
    back = load(save(res, "r", root=tmp_path))
    assert back.grid.names == res.grid.names and back.curves == res.curves == {"curve": "steps", "beta_curve": "steps"}
    np.testing.assert_array_equal(back.seeds, res.seeds)
    np.testing.assert_array_equal(back.key_hash, res.key_hash)
    for k, v in res.metrics.items():
        np.testing.assert_array_equal(back.metrics[k], v, err_msg=k)
    pd_equal = lambda a, b: np.testing.assert_array_equal(a.to_numpy(), b.to_numpy())
    pd_equal(back.summary(), res.summary())
    assert len(back.summary()) == 6  # the three alphas stay apart (exact labels)
    assert sorted(back.curve_metrics) == ["beta_curve", "curve"]  # "table" and "steps" are not curves
    np.testing.assert_array_equal(back.value("curve", at=30), res.metrics["curve"][:, 3])
    np.testing.assert_allclose(back.value("curve", at="last:2"), res.metrics["curve"][:, 2:].mean(1))
    np.testing.assert_allclose(back.value("curve", at="last:4"), res.metrics["curve"].mean(1))
    with pytest.raises(ValueError, match="'last:5' averages 5 points; metric 'curve' has 4"):  # was the mean of 4
        back.value("curve", at="last:5")
    with pytest.raises(ValueError, match="'table' is a table"):
        back.value("table")
    with pytest.raises(ValueError, match="no point at step 5"):
        back.value("curve", at=5)
    long = back.to_long()
    assert len(long) == len(res) * 4 * (1 + 2) and set(long["step"]) == {0.0, 10.0, 20.0, 30.0}
    with pytest.raises(ValueError, match=r"argument 'metrics' names \['curve'\] twice"):  # each row twice before
        back.to_long(["curve", "curve"])
    # one name is that metric (it was read letter by letter: "unknown metric 'c'"); none is refused, not a
    # table of nothing (to_long) or of every metric (summary); a list in select() names no single row
    assert back.to_long("curve").equals(back.to_long(["curve"]))
    assert back.summary("final").equals(back.summary(["final"]))
    for call in (lambda: back.to_long([]), lambda: back.summary([]), lambda: back.summary(["final", "final"])):
        with pytest.raises(ValueError, match="argument 'metrics'"):
            call()
    with pytest.raises(ValueError, match=r"select\(\): lr takes one value; got \[1.0, 2.0\]"):
        back.select(lr=[1.0, 2.0])  # was numpy's broadcasting error
    sel = back.select(alpha=0.1234564, lr=2.0, seed=1)
    assert len(sel) == 1 and sel.metrics["final"][0] == res.select(alpha=0.1234564, lr=2.0, seed=1).metrics["final"][0]
    assert back.metadata["name"] == "r" and back.metadata["versions"]["jax"]


def test_progress_says_which_group_compiles_and_restarts_the_bar(capsys):
    g = grid(alpha=[0.1, 0.2], lr=[1.0, 2.0])
    res = sweep(toy_run, ToyConfig(), g, seeds=2, split_axes=("alpha",), progress=True, name="toy")
    err = capsys.readouterr().err
    assert "toy: compiling group 1/2 (alpha=0.1) ..." in err and "toy: compiling group 2/2 (alpha=0.2) ..." in err
    assert err.count("compiled in") == 2 and "toy [2/2]" in err  # a fresh bar for the second group
    assert len(res.timing["calls"]) == 2


@pytest.mark.parametrize("kind", ["constant", "varying"])
def test_a_big_map_axis_stored_by_shape_loads_back_without_invented_values(tmp_path, kind):
    # 2 x 3000 values: over the 4096 a grid description stores in full, so the axis is kept by shape.
    maps = (np.stack([np.full(3000, 0.1), np.full(3000, 0.5)]) if kind == "constant"
            else np.stack([np.zeros(3000), np.linspace(0, 1, 3000)]))
    g = grid(ecjax.sweeps.axis("alpha_map", maps, labels=["a", "b"]))
    res = sweep(toy_run, ToyConfig(alpha_map=jnp.zeros(3000)), g, seeds=2)
    save(res, "maps", root=tmp_path)
    assert "shape" in json.loads((tmp_path / "maps" / "metadata.json").read_text())["grid"]["axes"]["alpha_map"]["values"]
    back = load(tmp_path / "maps").to_frame()
    front = res.to_frame()
    assert list(back["alpha_map"]) == ["a", "a", "b", "b"]
    np.testing.assert_array_equal(back["final"], front["final"])
    if kind == "constant":  # the exact number beside each label survives the round trip
        np.testing.assert_array_equal(back["alpha_map.value"], [0.1, 0.1, 0.5, 0.5])
    else:  # no number is made up for a map that was not stored
        assert "alpha_map.value" not in back.columns and "alpha_map.value" not in front.columns


def test_extra_metadata_may_not_take_the_keys_load_reads_back(tmp_path):
    # An 'agents' key in extra was written, and load then refused the folder as damaged.
    res = sweep(toy_run, ToyConfig(), grid(alpha=[0.1]), seeds=1)
    for key in ("agents", "grid", "git"):
        with pytest.raises(ValueError, match=rf"argument 'extra': keys \['{key}'\] are ecjax's own metadata"):
            save(res, "x", root=tmp_path, extra={key: 1})
    assert not (tmp_path / "x").exists()  # refused before anything was written
    save(res, "x", root=tmp_path, extra={"sweep_agents": 1})
    assert load(tmp_path / "x").metadata["sweep_agents"] == 1


def test_select_takes_criterion_aliases_and_refuses_a_value_it_does_not_hold():
    # select(criterion="ddqn") and select(criterion="bogus") both returned zero rows without a word.
    res = sweep(toy_run, ToyConfig(), grid(alpha=[0.1, 0.2]), seeds=2)
    with pytest.raises(ValueError, match=r"alpha=0\.7 matches no row; its values are \[0\.1, 0\.2\]"):
        res.select(alpha=0.7)
    with pytest.raises(ValueError, match=r"seed=5 matches no row"):
        res.select(seed=5)
    with pytest.raises(ValueError, match="axis 'alpha' holds numbers"):
        res.select(alpha="0.1")
    assert len(res.select(alpha=0.2, seed=1)) == 1


@pytest.mark.parametrize("names, match", [
    (("seed",), r"metric\(s\) \['seed'\] are named like the table's own columns"),  # came back as the rows' seeds
    (("key_hash",), r"\['key_hash'\]"),                                             # replaced the rows' hashes
    (("n",), r"\['n'\] .* the summary's count 'n'"),                                 # the count held its mean
    (("alpha",), r"\['alpha'\]"),                                                    # refused only at load
    (("x", "x_ci"), r"\['x_ci'\] are named like the summary's columns of another metric"),  # x's interval
])
def test_metric_names_that_the_table_or_summary_use_are_refused_before_any_run(names, match):
    ran = []

    def run(c, k):
        jax.debug.callback(lambda: ran.append(1))
        return {m: c.lr + jax.random.uniform(k) for m in names}

    with pytest.raises(ValueError, match=match):
        sweep(run, ToyConfig(), grid(alpha=[0.1, 0.2]), seeds=2)
    assert not ran


def test_an_axis_named_like_the_seed_column_is_refused():
    from flax import struct

    @struct.dataclass
    class Seeded:
        seed: jax.Array = 0.0  # a config field named "seed": the table held the rows' seeds under its name

    with pytest.raises(ValueError, match=r"grid axis \['seed'\] is named like the table's own columns"):
        sweep(lambda c, k: {"x": c.seed + jax.random.uniform(k)}, Seeded(), grid(seed=[10.0, 20.0]), seeds=2)


@pytest.mark.parametrize("out, match", [
    (lambda c, k: {"a.b": c.lr, "a": {"b": c.alpha}}, r"give the name\(s\) \['a.b'\] twice"),  # one was dropped
    (lambda c, k: {"z": c.lr + 1j * jax.random.uniform(k)}, "'z' is of dtype complex"),  # failed only at save
    (lambda c, k: {"x": c.lr, "y": None}, "'y' is NoneType"),                              # an AttributeError
])
def test_metrics_the_table_cannot_hold_are_refused_before_any_run(out, match):
    with pytest.raises(ValueError, match=match):
        sweep(out, ToyConfig(), grid(alpha=[0.1, 0.2]), seeds=2)

"""ecjax compare and ecjax.report.stats: rliable's estimates on sweeps, with known score distributions.

The toy learner's test return is noise + a shift: the Expected criterion is 3 σ above Standard,
Surrogate has Standard's distribution (other noise).  Two tasks differ in offset and scale (x10).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats
from flax import struct

from ecjax import criterion
from ecjax.cli import main
from ecjax.report import stats
from ecjax.sweeps import grid, load, metrics, save, sweep

SEEDS = 8


@struct.dataclass
class Cfg:
    criterion: jax.Array = criterion.field()
    alpha: jax.Array = 0.1
    offset: jax.Array = 0.0
    scale: jax.Array = 1.0


@struct.dataclass
class OldCfg:  # a criterion as a plain int leaf: the table holds 0/1/2, as older results do
    criterion: jax.Array = 0
    alpha: jax.Array = 0.1


def run(cfg, key):
    shift = jnp.where(cfg.criterion == criterion.EXPECTED, 3.0, 0.0)
    curve = cfg.offset + cfg.scale * (jax.random.normal(key, (4,)) + shift)
    return {"test_return": curve, "steps": (jnp.arange(4) + 1) * 10, "final_loss": -curve[-1],
            "table": jnp.ones((2, 2)), "beta": jnp.stack([curve, 2 * curve], -1)}


metrics.declare(run, steps="steps", curves=("test_return", "beta"))


def old_run(cfg, key):  # no test_return / v_greedy; a NaN score for the surrogate criterion
    x = jax.random.normal(key) + cfg.alpha
    return {"score": jnp.where(cfg.criterion == 2, jnp.nan, x), "other": x}


def _save(tmp_path, name, cfg=Cfg(), seeds=SEEDS, runner=run, **axes):
    axes = axes or {"criterion": ["standard", "expected", "surrogate"], "alpha": [0.1, 0.3]}
    return str(save(sweep(runner, cfg, grid(**axes), seeds=seeds), name, root=tmp_path))


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("compare")
    return {"small": _save(root, "small"), "big": _save(root, "big", Cfg(offset=100.0, scale=10.0)),
            "few_seeds": _save(root, "few_seeds", seeds=5),
            "old": _save(root, "old", OldCfg(), runner=old_run, criterion=[0, 1, 2], alpha=[0.1])}


def _cli(capsys, *argv):
    code = main(["compare", *argv])
    out = capsys.readouterr()
    return code, out.out, out.err


# ------------------------------------------------------------------------------------------ matrices
def test_score_matrices_one_column_per_task_one_row_per_seed(folders):
    small, big = load(folders["small"]), load(folders["big"])
    s = stats.score_matrices({"small": small, "big": big}, at="final")
    assert s.metric == "test_return" and s.tasks == ["small", "big"] and s.scale == "raw test_return"
    assert list(s.settings) == ["alpha=0.1", "alpha=0.3"] and s.methods == ["standard", "expected", "surrogate"]
    x = s.settings["alpha=0.3"]["expected"]
    assert x.shape == (SEEDS, 2)
    for t, r in enumerate((small, big)):  # column t, run i: that task's row with seed i
        rows = r.select(criterion="expected", alpha=0.3)
        np.testing.assert_array_equal(x[:, t], rows.value("test_return")[np.argsort(rows.seeds)])
    # last:K and an env step read the curve there; NAME[j] an index of a trailing axis; a scalar as it is
    np.testing.assert_allclose(stats.score_matrix(small, at="last:2", where={"alpha": 0.1})["standard"][:, 0],
                               small.select(criterion=0, alpha=0.1).metrics["test_return"][:, 2:].mean(1))
    np.testing.assert_array_equal(stats.score_matrix(small, at=30, where={"alpha": 0.1})["standard"][:, 0],
                                  small.select(criterion=0, alpha=0.1).metrics["test_return"][:, 2])
    np.testing.assert_array_equal(stats.score_matrix(small, "beta[1]", where={"alpha": 0.1})["standard"],
                                  2 * stats.score_matrix(small, where={"alpha": 0.1})["standard"])
    np.testing.assert_array_equal(stats.score_matrix(small, "final_loss", where={"alpha": 0.1})["expected"],
                                  -stats.score_matrix(small, where={"alpha": 0.1})["expected"])
    pooled = stats.score_matrices([small], split=False)
    assert list(pooled.settings) == ["all (pooled over alpha)"] and pooled.only()["standard"].shape == (2 * SEEDS, 1)
    with pytest.raises(ValueError, match="argument 'where': 2 settings"):
        stats.score_matrix(small)


def test_score_matrices_refuse_what_rliable_cannot_use(folders):
    small, few, old = load(folders["small"]), load(folders["few_seeds"]), load(folders["old"])
    with pytest.raises(ValueError, match=r"argument 'results': unequal runs .*'small': 8, 'few': 5"):
        stats.score_matrices({"small": small, "few": few})
    with pytest.raises(ValueError, match="argument 'metric': small has no metric 'nope'"):
        stats.score_matrices(small, "nope")
    with pytest.raises(ValueError, match="argument 'metric': 'table' is a table"):
        stats.score_matrices(small, "table")
    with pytest.raises(ValueError, match=r"argument 'metric': 'beta' has 2 values per row .* 'beta\[j\]'"):
        stats.score_matrices(small, "beta")
    with pytest.raises(ValueError, match="argument 'by': no axis 'sigma'"):
        stats.score_matrices(small, by="sigma")
    with pytest.raises(ValueError, match="argument 'at'"):
        stats.score_matrices(small, at="middle")
    with pytest.raises(ValueError, match=r"argument 'metric': none of \['test_return', 'v_greedy'\].*'other', 'score'"):
        stats.score_matrices(old)
    # NaN scores: which rows, and which agents they are
    with pytest.raises(ValueError, match=r"not finite in 8 row\(s\) of old: rows \[16, 17, .*criterion=2, alpha=0.1, "
                                         r"seed=0"):
        stats.score_matrices({"old": old}, "score")
    with pytest.raises(ValueError, match="argument 'results': several results are named"):
        stats.score_matrices([small, small])
    with pytest.raises(ValueError, match="argument 'where'"):
        stats.score_matrices(small, where={"alpha": 0.7})
    with pytest.raises(ValueError, match="argument 'n' must be an integer >= 1; got 0"):  # was no thresholds
        stats.default_taus(stats.score_matrix(small, where={"alpha": 0.1}), 0)


def test_old_results_with_integer_criteria_are_named(folders):
    old = load(folders["old"])
    assert old.grid.axes[0].labels is None  # the table holds 0, 1, 2
    s = stats.score_matrix(old, "other")
    assert list(s) == ["standard", "expected", "surrogate"]
    assert stats.resolve_method(s, "criterion", "ddqn") == stats.resolve_method(s, "criterion", "0") == "standard"


# ---------------------------------------------------------------------------------------- estimates
def test_iqm_is_rliables_trimmed_mean_and_a_shifted_method_is_above(folders):
    s = stats.score_matrix(load(folders["small"]), where={"alpha": 0.1})
    agg = stats.aggregate(s, reps=500, gap=1.0)
    for m, x in s.items():
        assert agg.at[m, "iqm"] == pytest.approx(scipy.stats.trim_mean(x, 0.25, axis=None), abs=1e-12)
        assert agg.at[m, "mean"] == pytest.approx(x.mean(0).mean())
        assert agg.at[m, "median"] == pytest.approx(np.median(x.mean(0)))
        assert agg.at[m, "optimality_gap"] == pytest.approx(1.0 - np.minimum(x, 1.0).mean())
        assert agg.at[m, "iqm_lo"] <= agg.at[m, "iqm"] <= agg.at[m, "iqm_hi"]
        assert (agg.at[m, "runs"], agg.at[m, "tasks"]) == (SEEDS, 1)
    assert agg.at["expected", "iqm_lo"] > agg.at["standard", "iqm_hi"]  # 3 σ apart: the intervals separate
    assert agg.at["expected", "iqm"] - agg.at["standard", "iqm"] == pytest.approx(3.0, abs=1.2)
    for gap in (float("nan"), float("inf"), "1", True):  # NaN gaps, or a string read as a number, before
        with pytest.raises(ValueError, match="argument 'gap' must be a finite number"):
            stats.aggregate(s, reps=10, gap=gap)


def test_improvement_of_a_shifted_method_is_above_one_half(folders):
    s = stats.score_matrices([load(folders["small"]), load(folders["big"])]).settings["alpha=0.1"]
    imp = stats.improvement(s, "standard", reps=500)
    assert list(imp.index) == ["expected", "surrogate"]
    assert imp.at["expected", "p_lo"] > 0.5 and imp.at["expected", "p"] > 0.9
    assert imp.at["surrogate", "p_lo"] < 0.5 < imp.at["surrogate", "p_hi"]  # the same distribution
    assert (imp.at["expected", "runs"], imp.at["expected", "tasks"]) == (SEEDS, 2)
    with pytest.raises(ValueError, match="argument 'baseline': no method 'ddqn'"):
        stats.improvement(s, "ddqn")


def test_probability_of_improvement_is_rliables(folders):
    lib, rl_metrics = stats._rliable()
    rng = np.random.default_rng(3)
    x, y = rng.integers(0, 4, (7, 3)).astype(float), rng.integers(0, 4, (5, 3)).astype(float)  # ties included
    assert stats.probability_of_improvement(x, y) == pytest.approx(rl_metrics.probability_of_improvement(x, y))
    for _ in range(20):  # other run counts on either side, many ties, one run
        a = rng.integers(0, 3, (rng.integers(1, 9), 2)).astype(float)
        b = rng.integers(0, 3, (rng.integers(1, 9), 2)).astype(float)
        assert stats.probability_of_improvement(a, b) == pytest.approx(rl_metrics.probability_of_improvement(a, b))
    assert stats.probability_of_improvement(x, x) == 0.5
    # bootstrapped by rliable with the same seed, both give the same interval
    cis = []
    for f in (stats.probability_of_improvement, rl_metrics.probability_of_improvement):
        with stats._global_seed(5):
            cis.append(lib.get_interval_estimates({"k": (x, y)}, f, reps=200)[1]["k"])
    np.testing.assert_allclose(cis[0], cis[1])


def test_iqm_is_rliables_bit_for_bit_and_so_are_the_bootstrapped_intervals():
    lib, rl_metrics = stats._rliable()
    rng = np.random.default_rng(4)
    for runs in (1, 2, 3, 4, 7, 10, 33):  # every remainder of the 25% cut, ties, one run, several tasks
        for tasks in (1, 3):
            x = rng.normal(size=(runs, tasks)) * 10.0 ** rng.uniform(-3, 3, (1, tasks))
            for y in (x, np.round(x)):
                assert stats.iqm(y) == rl_metrics.aggregate_iqm(y)
    x = rng.normal(size=(20, 2))
    cis = []
    for f in (stats.iqm, rl_metrics.aggregate_iqm):
        with stats._global_seed(6):
            cis.append(lib.get_interval_estimates({"k": x}, f, reps=200))
    assert cis[0][0]["k"] == cis[1][0]["k"]
    np.testing.assert_array_equal(cis[0][1]["k"], cis[1][1]["k"])


def test_bootstrap_is_reproducible_and_leaves_the_global_rng_alone(folders):
    s = stats.score_matrix(load(folders["small"]), where={"alpha": 0.3})
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    a = stats.aggregate(s, reps=300, seed=7)
    assert np.array_equal(np.random.get_state()[1], before)
    b = stats.aggregate(s, reps=300, seed=7)
    c = stats.aggregate(s, reps=300, seed=8)
    assert a.equals(b) and not a.equals(c)
    # a method's interval depends on its own scores and the seed, not on the other methods passed
    alone = stats.aggregate({"expected": s["expected"]}, reps=300, seed=7)
    assert alone.loc["expected"].equals(a.loc["expected"])
    i1, i2 = stats.improvement(s, "standard", reps=300, seed=7), stats.improvement(s, "standard", reps=300, seed=7)
    assert i1.equals(i2)
    t1, p1, c1 = stats.profiles(s, reps=300, seed=7)
    t2, p2, c2 = stats.profiles(s, reps=300, seed=7)
    assert all(np.array_equal(c1[m], c2[m]) for m in s)
    with pytest.raises(ValueError, match="argument 'reps'"):
        stats.aggregate(s, reps=0)
    with pytest.raises(ValueError, match="argument 'level'"):
        stats.aggregate(s, level=95)


def test_profiles_are_fractions_of_runs_above_tau(folders):
    s = stats.score_matrix(load(folders["small"]), where={"alpha": 0.1})
    taus, prof, cis = stats.profiles(s, [-10.0, 0.0, 1.5, 10.0], reps=300)
    for m, x in s.items():
        np.testing.assert_allclose(prof[m], [(x > t).mean() for t in taus])
        assert cis[m].shape == (2, 4) and (cis[m][0] <= prof[m] + 1e-12).all() and (prof[m] <= cis[m][1] + 1e-12).all()
    assert prof["expected"][2] > prof["standard"][2]
    taus, prof, _ = stats.profiles(s, reps=50)
    assert taus.size == 51 and taus[0] == min(x.min() for x in s.values())


def test_normalisation_puts_tasks_on_one_scale(folders):
    raw = stats.score_matrices({"small": load(folders["small"]), "big": load(folders["big"])})
    mm = stats.normalize(raw, "minmax")
    allx = np.concatenate([x for st in mm.settings.values() for x in st.values()])
    np.testing.assert_allclose(allx.min(0), 0.0) and np.testing.assert_allclose(allx.max(0), 1.0)
    assert "min-max per task" in mm.scale
    # "big" is small x 10 + 100 in distribution: after normalising, its column is on small's scale
    assert np.ptp(raw.settings["alpha=0.1"]["standard"][:, 1]) > 5 * np.ptp(raw.settings["alpha=0.1"]["standard"][:, 0])
    big_raw = stats.score_matrices({"big": load(folders["big"])})
    bl = stats.normalize(big_raw, "baseline", "standard")  # returns ~100
    for k, st in bl.settings.items():
        ref = scipy.stats.trim_mean(big_raw.settings[k]["standard"][:, 0], 0.25)
        assert scipy.stats.trim_mean(st["standard"][:, 0], 0.25) == pytest.approx(1.0)
        # every score divided by the baseline's raw IQM, nothing else
        np.testing.assert_allclose(st["expected"], big_raw.settings[k]["expected"] / ref, rtol=1e-12)
        assert scipy.stats.trim_mean(st["expected"][:, 0], 0.25) > 1.0  # Expected is shifted up
    assert bl.scale == "test_return / standard's IQM per task and setting (standard = 1)"
    # P(X > Y) does not depend on the scale
    a, b = (stats.improvement(v.settings["alpha=0.1"], "standard", reps=200) for v in (raw, mm))
    assert a.equals(b)
    with pytest.raises(ValueError, match=r"argument 'normalize': 'baseline' divides by standard's IQM, which is .* <= 0"):
        stats.normalize(stats.score_matrices(load(folders["big"]), "final_loss"), "baseline", "standard")  # ~ -100
    with pytest.raises(ValueError, match="argument 'normalize' must be one of"):
        stats.normalize(raw, "zscore")


# --------------------------------------------------------------------------------------------- CLI
def test_compare_command_over_two_folders(folders, capsys, tmp_path):
    fig = tmp_path / "fig" / "c.png"
    code, out, err = _cli(capsys, folders["small"], folders["big"], "--reps", "300", "--figure", str(fig))
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0] == "test_return (final value) by criterion; baseline standard; 2 task(s): small, big"
    assert "min-max per task" in lines[1] and "300 resamples, seed 0" in lines[2]
    assert "[alpha=0.1]  8 runs x 2 task(s) per method" in out and "[alpha=0.3]" in out
    assert "IQM (min-max normalised) [95% CI]" in out and "P(X > standard) [95% CI]" in out
    # the printed numbers are ecjax.report.stats' on the normalised scores
    s = stats.normalize(stats.score_matrices({"small": load(folders["small"]), "big": load(folders["big"])}),
                        "minmax").settings["alpha=0.1"]
    agg, imp = stats.aggregate(s, reps=300), stats.improvement(s, "standard", reps=300)
    row = next(l for l in lines[lines.index("[alpha=0.1]  8 runs x 2 task(s) per method"):] if l.startswith("expected"))
    from ecjax.report.compare import _ci

    assert _ci(agg.at["expected", "iqm"], agg.at["expected", "iqm_lo"], agg.at["expected", "iqm_hi"]) in row
    assert _ci(imp.at["expected", "p"], imp.at["expected", "p_lo"], imp.at["expected", "p_hi"]) in row
    assert row.endswith("8 x 2")
    assert fig.stat().st_size > 10_000 and fig.read_bytes()[:4] == b"\x89PNG"


def test_compare_baseline_by_alias_index_or_name_and_one_folder_is_raw(folders, capsys):
    outs = []
    for b in ("criterion=ddqn", "criterion=0", "criterion=standard", "criterion=qlearning"):
        code, out, err = _cli(capsys, folders["small"], "--baseline", b, "--reps", "100", "--at", "last:2")
        assert code == 0, err
        outs.append(out)
    assert len(set(outs)) == 1 and "scale of IQM and mean: raw test_return at last:2" in outs[0]
    code, out, _ = _cli(capsys, folders["big"], "--baseline", "criterion=expected", "--reps", "100",
                        "--where", "alpha=0.3", "--normalize", "baseline")
    assert code == 0 and "P(X > expected)" in out and "[alpha=0.3]" in out and "[alpha=0.1]" not in out
    assert "test_return / expected's IQM" in out
    code, out, _ = _cli(capsys, folders["small"], "--pool", "--reps", "100", "--metric", "beta[0]", "--at", "40")
    assert code == 0 and "[all (pooled over alpha)]  16 runs x 1 task(s) per method" in out


@pytest.mark.parametrize("argv, message", [
    (["{small}", "--metric", "nope"], "argument 'metric': small has no metric 'nope'"),
    (["{small}", "--metric", "table"], "argument 'metric': 'table' is a table"),
    (["{small}", "--by", "sigma"], "argument --baseline: give sigma=VALUE"),
    (["{small}", "--by", "sigma", "--baseline", "sigma=1"], "argument 'by': no axis 'sigma'"),
    (["{small}", "--baseline", "criterion=bogus"], "argument 'baseline': must be one of"),
    (["{small}", "--baseline", "alpha=0.1"], "argument --baseline: 'alpha' is not the --by axis 'criterion'"),
    (["{small}", "{few_seeds}"], "argument 'results': unequal runs"),
    (["{old}", "--metric", "score"], "not finite in 8 row(s) of old"),
    (["{old}"], "argument 'metric': none of ['test_return', 'v_greedy'] is in every result; give one of ['other', 'score']"),
    (["{small}", "--reps", "0"], "argument --reps must be an integer >= 1"),
    (["{small}", "--at", "end"], "argument --at must be 'final', 'last:K' or an env step"),
    (["{small}", "--at", "35"], "argument 'at': metric 'test_return' has no point at step 35"),
    (["{small}", "--normalize", "zscore"], "argument --normalize must be one of"),
    (["{small}", "--level", "95"], "argument --level must lie in (0, 1)"),
    (["/nonexistent/folder"], "argument RESULTS_DIR: /nonexistent/folder is not a folder"),
    (["{small}", "--figure", "out.pdf"], "argument --figure: write a .png file"),
    # the first value was dropped: compared the second's rows alone
    (["{small}", "--where", "alpha=0.1", "--where", "alpha=0.3"], "argument --where: 'alpha' is given twice"),
])
def test_compare_bad_input_is_one_line_and_exit_2(folders, capsys, argv, message):
    code, out, err = _cli(capsys, *[a.format(**folders) for a in argv], "--reps" if "--reps" not in argv else "--seed",
                          "50" if "--reps" not in argv else "0")
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("ecjax compare: error: ") and message in err, err

"""``ecjax plot`` / ``ecjax report`` and :mod:`ecjax.report.figures` on each learner's default outputs
and on the exact job's folder: what the figure shows (panels, x = env steps, one line per criterion in
its colour, honest intervals, the legend outside), not just that a file was written."""

import base64
import html.parser
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ecjax import cli
from ecjax.report import figures
from ecjax.sweeps import load, save
from ecjax.sweeps import stats as sweep_stats

sys.path.insert(0, str(Path(__file__).parent))
from families import run  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """Each family's tiny sweep, saved (the learners' own default outputs), and a copy of the exact job."""
    out = tmp_path_factory.mktemp("figures")
    for fam in ("tabular", "ddqn", "ddpg"):
        save(run(fam, progress=False), fam, config=None, root=out)
    shutil.copytree(ROOT / "results" / "cliff_tradeoff", out / "cliff_tradeoff")
    return out


def _scale_lines(ax):
    """The line collections of ``ax`` that hold lines (a colour scale's, drawn as one artist; a colour bar's
    dividers are an empty one)."""
    from matplotlib.collections import LineCollection

    return [c for c in ax.collections if isinstance(c, LineCollection) and len(c.get_segments())]


def _drawn(fig):
    fig.draw_without_rendering()
    return [ax for ax in fig.axes if ax.get_visible() and (ax.lines or _scale_lines(ax))]


def _legend_outside(fig):
    fig.draw_without_rendering()  # the constrained layout places the legend beside the panels
    leg = fig.legends[0]
    box = leg.get_window_extent()
    return all(not box.overlaps(ax.get_window_extent()) for ax in fig.axes if ax.get_visible())


@pytest.mark.parametrize("fam, curves, panels", [
    ("tabular", ["v_greedy", "v_mix", "v_beta", "q_err", "q_alpha_err", "train_return", "explore_rate"], ["α = 0.3", "α = prior"]),
    ("ddqn", ["train_return", "test_return", "test_episodes", "td_loss", "q_mean", "episodes_terminated",
              "episodes_truncated", "stored_differs", "explore_rate", "first_bad_step"], [""]),
    ("ddpg", ["train_return", "test_return", "test_episodes", "critic_loss", "actor_loss", "q_mean",
              "episodes_terminated", "episodes_truncated", "first_bad_step"], [""]),
])
def test_plot_on_each_learners_default_outputs(folders, fam, curves, panels, capsys):
    d = folders / fam
    assert cli.main(["plot", str(d)]) == 0
    assert (d / "plot.png").read_bytes()[:8] == PNG
    out = capsys.readouterr().out
    res = load(d)
    fig = figures.curves_figure(res)
    lay = fig.ecjax
    # the learner's curves in its declared order; tables (q, q_alpha, episode returns) and empty β/σ' grids left out
    assert lay["rows"] == curves
    skipped = " ".join(lay["skipped"])
    if fam == "tabular":
        assert all(t in skipped for t in ("q ", "q_alpha ", "episode_returns")) and "q_alpha" in out
    else:
        assert ("test_return_beta" if fam == "ddqn" else "test_return_sigma") in skipped
    if fam == "ddqn":  # the fixed rule's price is NaN throughout: nothing to draw
        assert "alpha_price (no finite value)" in skipped
    axes = _drawn(fig)
    assert len(axes) == len(curves) * len(panels)
    assert sorted(set(lay["panel_titles"])) == sorted(panels)
    steps = res.metrics["steps"]
    for ax in axes:
        lines = ax.get_lines()
        assert len(lines) == 3  # one per criterion
        assert [l.get_color() for l in lines] == [figures.CRITERION_COLORS[n] for n in ("standard", "expected", "surrogate")]
        for l in lines:  # x = the rows' env steps
            assert np.array_equal(l.get_xdata(), steps[0])
        assert ax.get_xlabel() in ("env steps", "")
    assert any(ax.get_xlabel() == "env steps" for ax in axes)
    assert [t.get_text() for t in fig.legends[0].get_texts()] == ["standard", "expected", "surrogate"]
    assert _legend_outside(fig)
    assert all("n = 2 seeds" in ax.get_title() for ax in axes) or "n = 2 seeds per line" in fig.get_suptitle()
    assert "90% t-interval over seeds" in fig.get_suptitle()


def test_a_band_is_each_steps_t_interval_over_its_finite_values():
    from scipy.stats import t

    curves = np.random.default_rng(0).normal(size=(6, 5))
    curves[:2, 1] = curves[:5, 3] = np.nan  # steps with 4 and 1 finite values
    for level in (0.9, 0.95, 0.5):
        m, h = figures.interval(curves, level)
        for j in range(5):
            x = curves[np.isfinite(curves[:, j]), j]
            assert m[j] == pytest.approx(x.mean(), rel=1e-12)
            if x.size < 2:
                assert np.isnan(h[j])
            else:
                want = t.ppf(0.5 + level / 2, x.size - 1) * x.std(ddof=1) / np.sqrt(x.size)
                assert h[j] == pytest.approx(want, rel=1e-12)


def test_lines_are_the_seed_mean_and_bands_the_t_interval(folders):
    res = load(folders / "tabular")
    fig = figures.curves_figure(res, ["v_mix"], panels="alpha", level=0.9)
    ax = fig.ecjax["axes"][1]  # α = prior
    sub = res.select(alpha="prior", criterion="expected")
    line = ax.get_lines()[1]
    assert line.get_label() == "expected"
    np.testing.assert_allclose(line.get_ydata(), sub.metrics["v_mix"].mean(0), rtol=1e-6)
    m, h = sweep_stats.band(sub.metrics["v_mix"].astype(float))
    from matplotlib.colors import to_rgb

    band = [c for c in ax.collections if np.allclose(c.get_facecolor()[0][:3], to_rgb(line.get_color()))][0]
    ys = band.get_paths()[0].vertices[:, 1]
    np.testing.assert_allclose([ys.min(), ys.max()], [np.min(m - h), np.max(m + h)], rtol=1e-5)
    # another level: the half-width scales with the t quantile (n = 2: 1 degree of freedom)
    from scipy.stats import t

    _, h95 = figures.interval(sub.metrics["v_mix"].astype(float), 0.95)
    np.testing.assert_allclose(h95, h * t.ppf(0.975, 1) / t.ppf(0.95, 1), rtol=1e-6)
    assert "95% t-interval" in figures.curves_figure(res, ["v_mix"], level=0.95).get_suptitle()


def test_tables_only_when_asked_and_bad_arguments_name_themselves(folders, capsys):
    res = load(folders / "tabular")
    fig = figures.curves_figure(res, ["q"])  # a table by name: against its first axis (states), one row per action
    assert fig.ecjax["rows"] == ["q[0]", "q[1]", "q[2]", "q[3]"]
    ax = _drawn(fig)[0]
    assert np.array_equal(ax.get_lines()[0].get_xdata(), np.arange(res.metrics["q"].shape[1]))
    for argv, match in [(["--metrics", "episodes"], "--metrics"), (["--metrics", "nope"], "--metrics"),
                        (["--panels", "none"], "--panels"), (["--panels", "nope"], "--panels"),
                        (["--hue", "nope"], "--hue"), (["--level", "1.5"], "--level"),
                        (["--out", "/no/such/dir/p.png"], "--out")]:
        assert cli.main(["plot", str(folders / "tabular")] + argv) == 2
        err = capsys.readouterr().err
        assert match in err and err.count("\n") == 1, (argv, err)
    assert cli.main(["plot", str(folders / "ddqn"), "--metrics", "test_return_beta"]) == 2
    assert "empty trailing axis" in capsys.readouterr().err
    assert cli.main(["plot", str(folders / "nowhere")]) == 2
    assert "RESULTS_DIR" in capsys.readouterr().err


def test_hue_palette_fixed_for_criteria_colour_blind_safe_otherwise_and_never_cycles(folders):
    res = load(folders / "cliff_tradeoff")
    h = figures.hue_colors(res, "delta")  # 7 values: Okabe-Ito, all distinct
    assert h.colors == list(figures.OKABE_ITO[:7]) and h.scale is None
    h = figures.hue_colors(res, "alpha")  # 101 numbers: a colour scale, not a cycling palette
    assert h.scale is not None and len({tuple(c) for c in h.colors}) == 101
    from ecjax.sweeps import axis, grid
    from ecjax.sweeps.result import SweepResult

    g = grid(axis("env", np.arange(9), labels=[f"env{i}" for i in range(9)]))
    n = 9
    fake = SweepResult(grid=g, axes={"env": np.arange(n)}, seeds=np.zeros(n, int), key_hash=np.zeros(n, int),
                       metrics={"r": np.ones((n, 3))}, step_axes={"r": np.arange(3)}, timing={},
                       axis_index={"env": np.arange(n)})
    with pytest.raises(ValueError, match="argument 'hue'.*9 values"):
        figures.curves_figure(fake)
    assert len(_drawn(figures.curves_figure(fake, hue=None))) == 9  # one panel per env instead


def test_plot_on_the_exact_job_whose_curves_run_over_a_beta_grid(folders):
    d = folders / "cliff_tradeoff"
    assert cli.main(["plot", str(d)]) == 0
    res = load(d)
    fig = figures.curves_figure(res)
    lay = fig.ecjax
    assert lay["hue"] == "alpha" and lay["panels"] == ["delta"] and lay["rows"] == ["v_beta_start", "improvement_min"]
    axes = _drawn(fig)
    assert len(axes) == 2 * 7
    betas = res.step_axes["v_beta_start"]
    hue = figures.hue_colors(res, "alpha")
    for ax in axes:
        (lines,) = _scale_lines(ax)  # 101 lines as one artist, and their bands as another
        assert not ax.get_lines() and len(lines.get_segments()) == 101
        assert np.allclose(lines.get_segments()[0][:, 0], betas)
        assert ax.get_xlabel() in ("", "step axis (given to the sweep)")
    # a line is its α's seed mean, in its α's colour, over the band of its t-interval
    ax, delta = axes[1], float(res.grid.axes[1].values[1])
    cells = [figures.interval(res.select(alpha=float(a), delta=delta).metrics["v_beta_start"].astype(float))
             for a in res.grid.axes[0].values]
    k = int(np.argmax([np.nanmax(h) > 0 for _, h in cells]))  # an α whose seeds spread (by rounding, here)
    m, h = cells[k]
    assert np.nanmax(h) > 0
    (lines,) = _scale_lines(ax)
    np.testing.assert_allclose(lines.get_colors()[k], hue.colors[k])
    np.testing.assert_allclose(lines.get_segments()[k], np.column_stack([betas, m]), rtol=1e-12)
    (bands,) = [c for c in ax.collections if c is not lines]
    mine = [p for p, c in zip(bands.get_paths(), bands.get_facecolors()) if np.allclose(c[:3], hue.colors[k][:3])]
    ys = np.concatenate([p.vertices[:, 1] for p in mine])  # (lines without spread have no band)
    np.testing.assert_allclose([ys.min(), ys.max()], [np.min(m - h), np.max(m + h)], rtol=1e-12)
    assert any(cb for cb in fig.axes if cb.get_ylabel() == "α")  # the colour bar
    # any axis the user names: criteria-free panels per α are too many, refused by name
    with pytest.raises(ValueError, match="argument 'panels'"):
        figures.curves_figure(res, hue="delta")
    fig = figures.curves_figure(res.select(alpha=0.5), hue="delta")  # one α: δ as lines in the Okabe-Ito colours
    assert [t.get_text() for t in fig.legends[0].get_texts()] == ["0", "0.001", "0.003", "0.01", "0.03", "0.1", "0.3"]
    assert _legend_outside(fig)


def test_axes_not_drawn_are_never_averaged_together(folders):
    res = load(folders / "tabular")
    with pytest.raises(ValueError, match=r"argument 'panels'.*\['alpha'\]"):
        figures.curves_figure(res, panels=[])
    with pytest.raises(ValueError, match="alpha"):
        figures.draw_curves(figures.subplots(1, 1)[1][0, 0], res, "v_mix", hue="criterion")
    # a metric named twice drew its rows twice, and no metric at all said the result had no curves
    with pytest.raises(ValueError, match=r"argument 'metrics' names \['v_mix'\] twice"):
        figures.curves_figure(res, metrics=["v_mix", "v_greedy", "v_mix"])
    with pytest.raises(ValueError, match="argument 'metrics' is empty"):
        figures.curves_figure(res, metrics=[])


def test_the_cliff_study_figure_comes_from_the_shared_module(folders):
    sys.path.insert(0, str(ROOT / "experiments"))
    import cliff_learning

    res = load(folders / "tabular")
    ref = {lab: {"v_alpha": 0.1, "v_greedy": 0.2} for lab in ("0.3", "prior")}
    untrained = {lab: {"v_mix": -0.1, "v_greedy": 0.0} for lab in ("0.3", "prior")}
    fig = cliff_learning.learning_figure(res, ref, 0.9, untrained, "corridor_5_9")
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    assert texts[:6] == ["Q-learning, mixture", "Expected (E), mixture", "Surrogate (S), mixture",
                         "Q-learning, greedy", "Expected (E), greedy", "Surrogate (S), greedy"]
    assert texts[-2:] == ["untrained: mixture", "untrained: greedy"]
    assert len(texts) == 11 and _legend_outside(fig)
    ax = fig.ecjax["axes"][0]
    assert [l.get_linestyle() for l in ax.get_lines()[:6]] == ["-"] * 3 + ["--"] * 3
    assert ax.get_lines()[0].get_color() == figures.CRITERION_COLORS["standard"]


class _Page(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.tables, self.imgs, self.links, self._cell, self._row = {}, [], [], None, None
        self._table = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table":
            self._table = a.get("class", "")
            self.tables[self._table] = []
        elif tag == "tr" and self._table is not None:
            self._row = []
        elif tag in ("td", "th") and self._row is not None:
            self._cell = ""
        elif tag == "img":
            self.imgs.append(a["src"])
        if tag in ("script", "link", "iframe") or (tag != "img" and "src" in a) or "href" in a:
            self.links.append((tag, a))

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self._row.append(self._cell)
            self._cell = None
        elif tag == "tr" and self._row is not None:
            self.tables[self._table].append(self._row)
            self._row = None
        elif tag == "table":
            self._table = None


def _browser():
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome", "headless_shell"):
        if shutil.which(name):
            return shutil.which(name)
    return None


@pytest.mark.parametrize("fam", ["tabular", "ddqn", "ddpg", "cliff_tradeoff"])
def test_report_is_one_self_contained_page_with_the_summary_and_the_figures(folders, fam, tmp_path):
    d = folders / fam
    assert cli.main(["report", str(d)]) == 0
    text = (d / "report.html").read_text(encoding="utf-8")
    page = _Page()
    page.feed(text)
    res = load(d)
    assert not page.links, page.links  # no scripts, stylesheets or links: nothing outside the file
    header, *rows = page.tables["summary"]
    assert len(rows) == res.grid.size
    assert header[: len(res.grid.names)] == list(res.grid.names) and "n" in header
    if "criterion" in res.grid.names:
        assert [r[header.index("criterion")] for r in rows][:3] == ["standard", "expected", "surrogate"]
    assert any("±" in c for r in rows for c in r)
    grid_rows = page.tables["grid"][1:]
    assert [r[0] for r in grid_rows] == list(res.grid.names)
    prov = dict((r[0], r[1]) for r in page.tables["provenance"][1:])
    assert prov["git commit"].split()[0] == res.metadata["git"]["commit"]
    assert "jax" in prov["versions"] and "s" in prov["wall time"]
    assert page.imgs and all(src.startswith("data:image/png;base64,") for src in page.imgs)
    assert all(base64.b64decode(src.split(",", 1)[1])[:8] == PNG for src in page.imgs)
    assert len(page.imgs) == (2 if fam == "cliff_tradeoff" else 1)  # the study's own figure.png too
    browser = _browser()
    if browser is None:  # no headless Chromium here: the parse above is the check
        return
    shot = tmp_path / "shot.png"
    subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                    "--window-size=1300,1800", f"--screenshot={shot}", (d / "report.html").as_uri()],
                   capture_output=True, timeout=60, check=False)
    import matplotlib.image

    img = matplotlib.image.imread(shot)
    assert img.shape[:2] == (1800, 1300)
    # the page drew something: the table's and figure's ink, not a blank page
    dark = (img[..., :3].mean(-1) < 0.5).mean()
    assert 0.005 < dark < 0.5


def test_select_names_a_criterion_by_alias_and_refuses_one_the_sweep_lacks(folders):
    res = load(folders / "tabular")
    assert len(res.select(criterion="qlearning")) == len(res.select(criterion="standard")) == len(res) // 3
    with pytest.raises(ValueError, match="must be one of"):
        res.select(criterion="bogus")
    with pytest.raises(ValueError, match="alpha='0.5' matches no row"):
        res.select(alpha="0.5")  # a label the axis does not have

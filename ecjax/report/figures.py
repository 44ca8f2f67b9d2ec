"""The one plotting module: learning curves of a sweep, for ``ecjax plot``, ``ecjax report`` and the studies.

    fig = curves_figure(result)                                  # every curve, defaults below
    fig = curves_figure(result, ["test_return"], panels="sigma", hue="criterion", level=0.95)
    ecjax plot results/my_sweep --metrics v_mix v_greedy --panels alpha --out fig.png

What a figure shows, always the same way:

* one row per curve metric (a curve with a trailing axis, ``v_beta [T, B]``, is B rows ``v_beta[j]``),
  one column per value of the panel axes (default: every grid axis but the hue's, so no two grid
  points are ever averaged together; a zipped block counts as one axis);
* x: the curve's env steps (:meth:`~ecjax.sweeps.result.SweepResult.steps`), or the step axis given
  to the sweep (e.g. a β grid), or the evaluation index where there is neither;
* one line per hue group (default: the ``criterion`` axis): the mean over seeds, with a band of the
  ``level`` (default 90%) t-interval over seeds (:mod:`ecjax.sweeps.stats`, per step, NaNs left out);
  the number of seeds is in each panel's title, the interval in the figure's title;
* criteria keep one colour everywhere (:data:`CRITERION_COLORS`: standard grey, expected blue,
  surrogate orange); other hue axes take the colour-blind-safe Okabe-Ito palette (8 colours) and,
  beyond 8 values, a numeric axis a viridis scale with a colour bar; more than 8 categories is refused
  rather than cycled;
* the legend sits outside the panels, at the right.

Tables that are not curves (``q [S, A]``, episode returns) are left out unless asked for by name;
then they are drawn against the index of their first axis.  Errors are ``ValueError`` naming the
argument.  matplotlib is imported on first use; figures are plain :class:`matplotlib.figure.Figure`
objects (no pyplot state), rendered with Agg when saved.
"""

from __future__ import annotations

import dataclasses
import io
import os
import tempfile
import warnings
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ecjax import _checks

#: The fixed colour of each criterion, by name, in every figure (the studies' colours).
CRITERION_COLORS = {"standard": "#7f7f7f", "expected": "#1f77b4", "surrogate": "#ff7f0e"}
#: Colour-blind-safe categorical palette (Okabe & Ito), for hue axes other than the criterion.
OKABE_ITO = ("#0072B2", "#E69F00", "#009E73", "#CC79A7", "#56B4E9", "#D55E00", "#000000", "#F0E442")
LINESTYLES = ("-", "--", ":", "-.")
MAX_PANELS = 24
MAX_COLUMNS = 4  # panels per line; more wrap onto the next line
_GREEK = {"alpha": "α", "sigma": "σ", "beta": "β", "delta": "δ", "gamma": "γ", "epsilon": "ε", "lr": "lr"}


# ------------------------------------------------------------------------------------------- labels
def axis_display(name: str) -> str:
    """An axis name as a figure shows it (``alpha`` -> ``α``)."""
    return _GREEK.get(name, name)


def value_labels(result, name: str) -> list[str]:
    """Each value of axis ``name`` as text: its label, a criterion's name, or the number (shortest exact)."""
    from ecjax import criterion_names as crit

    ax = _axis(result, name)
    if ax.labels is not None:
        return list(ax.labels)
    vals = ax.values
    if name == "criterion" and vals.ndim == 1 and vals.dtype.kind in "iu" and set(vals.tolist()) <= {0, 1, 2}:
        return [crit.NAMES[int(v)] for v in vals]  # results saved before criteria were labelled by name
    if not ax.is_scalar:
        return [f"#{i}" for i in range(len(ax))]
    if vals.dtype.kind in "fc":
        short = [f"{float(v):.6g}" for v in vals]
        return short if len(set(short)) == len(short) else [repr(float(v)) for v in vals]
    return [str(v) for v in vals.tolist()]


def criterion_name(label: str) -> str | None:
    """The canonical criterion a label names (``standard`` / ``expected`` / ``surrogate``), else None."""
    from ecjax import criterion_names as crit

    low = str(label).strip().lower()
    if low in CRITERION_COLORS:
        return low
    if low in crit.ALIASES:
        return crit.NAMES[crit.ALIASES[low]]
    return None


def _axis(result, name: str):
    for a in result.grid.axes:
        if a.name == name:
            return a
    raise ValueError(f"unknown axis '{name}'; axes are {list(result.grid.names)}")


def _block_of(result, name: str) -> int:
    for i, b in enumerate(result.grid.blocks):
        if name in (a.name for a in b):
            return i
    raise ValueError(f"unknown axis '{name}'; axes are {list(result.grid.names)}")


# ------------------------------------------------------------------------------------------- colours
@dataclasses.dataclass
class Hue:
    """How one hue axis is coloured: ``colors[i]`` for its i-th value; ``scale`` set for a colour bar."""

    name: str | None
    labels: list[str]
    colors: list[Any]
    scale: tuple[Any, Any] | None = None  # (colormap, norm) when the values are many numbers


def hue_colors(result, hue: str | None) -> Hue:
    """The colours of axis ``hue``'s values: fixed per criterion name, Okabe-Ito up to 8 values, a
    viridis scale for more numeric values; more than 8 categories is a ``ValueError``."""
    if hue is None:
        return Hue(None, [""], ["#000000"])
    labels = value_labels(result, hue)
    ax = _axis(result, hue)
    fixed = label_colors(labels, strict=False)
    if fixed is not None:
        return Hue(hue, labels, fixed)
    if ax.is_scalar and ax.values.dtype.kind in "fiu" and (ax.labels is None or _numeric(ax.labels)):
        from matplotlib import colormaps
        from matplotlib.colors import Normalize

        v = ax.values.astype(float)
        norm, cmap = Normalize(float(v.min()), float(v.max())), colormaps["viridis"]
        return Hue(hue, labels, [cmap(norm(x)) for x in v], scale=(cmap, norm))
    raise ValueError(f"argument 'hue': axis '{hue}' has {len(labels)} values, more than the {len(OKABE_ITO)} "
                     "colours that stay distinguishable (and it is not numeric, for a colour scale); choose "
                     "another hue axis, or fewer values")


def label_colors(labels: Sequence[str], strict: bool = True) -> list[Any] | None:
    """Colours for categories: fixed per criterion name, else Okabe-Ito for up to 8 labels.  More
    labels: a ``ValueError`` (``strict``) or None (the caller may use a scale); colours never cycle."""
    names = [criterion_name(l) for l in labels]
    if labels and all(n is not None for n in names):
        return [CRITERION_COLORS[n] for n in names]
    if len(labels) <= len(OKABE_ITO):
        return list(OKABE_ITO[: len(labels)])
    if strict:
        raise ValueError(f"{len(labels)} methods are more than the {len(OKABE_ITO)} colours that stay "
                         "distinguishable; compare fewer at a time")
    return None


def aggregate_figure(scores, tables, baseline: str, tag: str, *, reps: int, seed: int, level: float):
    """``ecjax compare``'s figure: per setting (a row), the IQM and mean intervals of each method and its
    performance profile with CI bands, in the module's style (criteria in their colours, legend outside).

    ``tables``: ``{setting: (scores {method: [runs, tasks]}, aggregate frame, improvement frame)}`` as
    :func:`ecjax.report.compare.cmd_compare` builds them.
    """
    from ecjax.report import stats

    methods = list(dict.fromkeys(m for s in scores.settings.values() for m in s))
    colours = dict(zip(methods, label_colors(methods)))
    n = len(tables)
    fig, axes = subplots(n, 3, width=3.9, height=1.5 + 0.3 * len(methods), gridspec_kw={"width_ratios": [1, 1, 1.4]})
    pct = f"{level * 100:g}%"
    for row, (setting, (s, agg, _)) in enumerate(tables.items()):
        runs, tasks = next(iter(s.values())).shape
        for col, stat in enumerate(("iqm", "mean")):
            ax = axes[row, col]
            for y, m in enumerate(agg.index):
                a = agg.loc[m]
                ax.hlines(y, a[f"{stat}_lo"], a[f"{stat}_hi"], color=colours[m], lw=6, alpha=0.6)
                ax.plot(a[stat], y, "|", color="black", ms=14, mew=2)
            ax.set_yticks(range(len(agg.index)), list(agg.index))
            ax.set_ylim(-0.7, len(agg.index) - 0.3)
            ax.invert_yaxis()
            ax.set_title(f"{'IQM' if stat == 'iqm' else 'mean'} [{pct} CI]: {setting}", fontsize=8)
        taus, prof, cis = stats.profiles(s, reps=reps, seed=seed, level=level)
        ax = axes[row, 2]
        for m in s:
            ax.plot(taus, prof[m], color=colours[m], label=m, lw=1.6)
            ax.fill_between(taus, cis[m][0], cis[m][1], color=colours[m], alpha=0.2, lw=0)
        ax.set_ylim(-0.02, 1.02)
        ax.set_ylabel("fraction of runs > τ", fontsize=8)
        ax.set_title(f"performance profile: {setting} ({runs} runs x {tasks} task(s) per method)", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel(tag if ax is not axes[-1, 2] else f"τ ({tag})", fontsize=8)
    legend(fig, title=f"{scores.by} (baseline {baseline})", title_fontsize=8)
    fig.suptitle(f"{scores.metric} at {scores.at}, {len(scores.tasks)} task(s): {', '.join(scores.tasks)}\n"
                 f"scale: {scores.scale}; {pct} CIs, stratified bootstrap, {reps} resamples", fontsize=9)
    return fig


def _numeric(labels) -> bool:
    """Whether labels are numbers written out (a command-line α = 0.3): an ordered axis, not categories."""
    try:
        [float(l) for l in labels]
    except ValueError:
        return False
    return True


# ------------------------------------------------------------------------------------------ intervals
def interval(curves: np.ndarray, level: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
    """Per step of ``curves [seeds, T]``: the mean and the half-width of the ``level`` t-interval over
    the finite values (:func:`ecjax.sweeps.stats.band`; NaN where fewer than 2)."""
    from ecjax.sweeps import stats

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        m, h = stats.band(curves, level=level)
        h = np.where(np.sum(np.isfinite(curves), 0) >= 2, h, np.nan)
    return np.asarray(m, float), np.asarray(h, float)


# -------------------------------------------------------------------------------------------- metrics
@dataclasses.dataclass(frozen=True)
class Row:
    """One plotted quantity: ``metric``'s values (at trailing index ``index``), shown as ``label``."""

    metric: str
    index: int | None
    label: str
    is_curve: bool


def default_metrics(result) -> list[str]:
    """The curves, in the learner's declared order (then the sweep's step axes, then the rest)."""
    curves = result.curve_metrics
    order = list(result.curves) + list(result.step_axes) + list(result.metrics)
    return [m for m in dict.fromkeys(order) if m in curves]


def _trailing(result, metric: str) -> tuple[int, ...]:
    v = result.metrics[metric]
    first = np.asarray(v[0]) if len(v) else np.zeros((0,))
    return tuple(first.shape[1:])


def plot_rows(result, metrics: Sequence[str] | None = None) -> tuple[list[Row], list[str]]:
    """``(rows, skipped)``: what ``metrics`` (default :func:`default_metrics`) plot as, and what was left
    out (tables, curves with an empty trailing axis, by default curves with no finite value, such as α-DDQN's
    ``alpha_price`` under the fixed rule) with why."""
    explicit = metrics is not None
    if explicit and (isinstance(metrics, str) or not all(isinstance(m, str) for m in metrics)):
        raise ValueError(f"argument 'metrics' must be a list of metric names; got {metrics!r}")
    if explicit and not metrics:
        raise ValueError("argument 'metrics' is empty; give at least one metric (None: every curve)")
    if explicit and _checks.repeated(metrics):
        raise ValueError(f"argument 'metrics' names {_checks.repeated(metrics)} twice; give each metric once")
    names = list(metrics) if explicit else default_metrics(result)
    rows, skipped = [], []
    if not explicit:
        tables = [m for m in result.array_metrics if m not in result.curve_metrics and m not in result.curves.values()]
        skipped += [f"{m} (a table, not a curve)" for m in tables]
    for m in names:
        if m not in result.metrics:
            raise ValueError(f"argument 'metrics': unknown metric '{m}'; curves are {default_metrics(result)}")
        is_curve = m in result.curve_metrics
        if not is_curve and m not in result.array_metrics:
            raise ValueError(f"argument 'metrics': '{m}' is a scalar (one value per agent), not a curve; see "
                             "'ecjax show' for its mean and interval")
        trail = _trailing(result, m)
        width = int(np.prod(trail)) if trail else 1
        if width == 0:
            if explicit:
                raise ValueError(f"argument 'metrics': '{m}' has an empty trailing axis (shape [T, "
                                 f"{', '.join(map(str, trail))}]): nothing to plot")
            skipped.append(f"{m} (empty trailing axis {list(trail)})")
            continue
        values = np.asarray(result.metrics[m])
        if not explicit and values.dtype.kind == "f" and not np.isfinite(values).any():
            skipped.append(f"{m} (no finite value)")
            continue
        if width == 1:
            rows.append(Row(m, None if not trail else 0, m, is_curve))
        else:
            rows += [Row(m, j, f"{m}[{j}]", is_curve) for j in range(width)]
    return rows, skipped


def xlabel_of(result, metric: str) -> str:
    """What a curve's x axis is: env steps (declared by the learner), the sweep's step axis, or an index."""
    if metric in result.step_axes:
        x = np.asarray(result.step_axes[metric])
        whole = x.dtype.kind in "iu" or (x.dtype.kind == "f" and np.all(np.isfinite(x)) and np.all(x == np.round(x)))
        return "steps" if whole and x.size > 1 and np.all(np.diff(x) > 0) and x.max() > 1 else "step axis (given to the sweep)"
    if metric in result.curves and result.steps(metric) is not None:
        return "env steps"
    if metric in result.curve_metrics:
        return "evaluation"
    return f"index into {metric}'s first axis"


# --------------------------------------------------------------------------------------------- groups
def _keys(result, blocks: Sequence[int]) -> np.ndarray:
    """``[N, len(blocks)]`` each row's index into each block (a zipped block has one index)."""
    cols = [result.axis_index[result.grid.blocks[b][0].name] for b in blocks]
    return np.stack(cols, 1) if cols else np.zeros((len(result), 0), np.int64)


def _unique_rows(keys: np.ndarray) -> list[tuple[int, ...]]:
    return list(dict.fromkeys(map(tuple, keys.tolist())))


def _varying(result, exclude: set[int]) -> list[int]:
    """The blocks (outside ``exclude``) whose value differs between the rows present."""
    return [b for b in range(len(result.grid.blocks)) if b not in exclude
            and len(np.unique(result.axis_index[result.grid.blocks[b][0].name])) > 1]


def default_hue(result) -> str | None:
    """``criterion`` where it is an axis, else the axis with the most values (a colour scale), else None."""
    names = result.grid.names
    if "criterion" in names:
        return "criterion"
    varying = _varying(result, set())
    if not varying:
        return None
    return max((result.grid.blocks[b][0] for b in varying), key=len).name


def _cell_values(result, rows: np.ndarray, row: Row) -> tuple[np.ndarray, np.ndarray]:
    """``(x [T], y [n, T])`` of ``row`` over the result's rows ``rows`` (one grid point's seeds)."""
    vals = result.metrics[row.metric]
    ys = []
    for i in rows:
        a = np.asarray(vals[i], float)
        a = a.reshape(a.shape[0], -1) if a.ndim > 1 else a[:, None]
        ys.append(a[:, row.index or 0])
    lengths = {y.shape[0] for y in ys}
    if len(lengths) > 1:
        raise ValueError(f"metric '{row.metric}': the rows of one grid point have curves of different lengths "
                         f"{sorted(lengths)}; they cannot be averaged")
    y = np.stack(ys)
    steps = result.steps(row.metric) if row.is_curve else None
    if steps is None:
        x = np.arange(y.shape[1])
    elif np.ndim(steps) == 1 and steps.dtype != object:
        x = np.asarray(steps, float)
    else:
        xs = [np.asarray(steps[i], float).reshape(-1) for i in rows]
        if any(xi.shape != xs[0].shape or not np.array_equal(xi, xs[0], equal_nan=True) for xi in xs):
            raise ValueError(f"metric '{row.metric}': the seeds of one grid point were evaluated at different env "
                             "steps; they cannot be averaged step by step")
        x = xs[0]
    if x.shape[0] != y.shape[1]:
        raise ValueError(f"metric '{row.metric}' has {y.shape[1]} points but its step axis has {x.shape[0]}")
    return x, y


# ------------------------------------------------------------------------------------------- drawing
def draw_curves(ax, result, row: Row | str, *, hue: str | None = "auto", level: float = 0.9,
                linestyle: str = "-", labels: Mapping[str, str] | None = None, suffix: str = "",
                hue_info: Hue | None = None) -> list[int]:
    """Draws ``row`` (a :class:`Row` or a metric name) of ``result``'s rows on ``ax``: per hue group, the
    mean over seeds and its ``level`` t-interval band.  Returns the seed count of each line.

    Every grid axis but ``hue`` must take one value among the rows (select a panel first, e.g.
    ``result.select(alpha=0.3)``); rows of several grid points are never averaged.  ``labels`` maps a hue
    value's text (``"expected"``) to the legend's (``"Expected α-DDQN"``); ``suffix`` is appended to it.
    """
    from ecjax.sweeps.stats import check_level

    level = check_level(level)
    if isinstance(row, str):
        rows, _ = plot_rows(result, [row])
        if len(rows) != 1:
            raise ValueError(f"argument 'row': '{row}' has a trailing axis; pass one of {[r.label for r in rows]}")
        row = rows[0]
    hue = default_hue(result) if hue == "auto" else hue
    info = hue_info or hue_colors(result, hue)
    hb = {_block_of(result, hue)} if hue is not None else set()
    mixed = _varying(result, hb)
    if mixed:
        raise ValueError(f"argument 'result': axes {[result.grid.blocks[b][0].name for b in mixed]} take several "
                         "values among these rows; their grid points would be averaged together (select one, or "
                         "draw them as panels)")
    hkeys = _keys(result, sorted(hb))[:, 0] if hb else np.zeros(len(result), np.int64)
    many = info.scale is not None
    counts, drawn = [], []
    for h in dict.fromkeys(hkeys.tolist()):
        idx = np.flatnonzero(hkeys == h)
        x, y = _cell_values(result, idx, row)
        m, half = interval(y, level)
        banded = bool(np.isfinite(half).any() and np.nanmax(half) > 0)
        drawn.append((x, m, half if banded else None, info.colors[h]))
        counts.append(len(idx))
        if many:
            continue
        text = info.labels[h] if hue is not None else ""
        text = (labels or {}).get(text, text)
        ax.plot(x, m, linestyle, color=info.colors[h], lw=1.6,
                label=f"{text}{suffix}" if text else (suffix.lstrip(", ") or row.label))
        if banded:
            ax.fill_between(x, m - half, m + half, color=info.colors[h], alpha=0.2, lw=0)
    if many:
        _draw_scale(ax, drawn, linestyle)
    return counts


def _draw_scale(ax, drawn: list[tuple[np.ndarray, np.ndarray, np.ndarray | None, Any]], linestyle: str) -> None:
    """The lines ``(x, mean, half-width or None, colour)`` of a colour scale, unlabelled (the colour bar says
    their values), as one line collection and one band collection: two artists for the layout and the renderer
    to visit instead of two per line.  Each band is filled where its mean and half-width are finite, as
    ``fill_between`` fills."""
    from matplotlib.cbook import contiguous_regions
    from matplotlib.collections import LineCollection, PolyCollection

    ax.add_collection(LineCollection([np.column_stack([x, m]) for x, m, _, _ in drawn], linestyles=linestyle,
                                     colors=[c for *_, c in drawn], linewidths=1.0, zorder=2))
    polygons, colors = [], []
    for x, m, half, color in drawn:
        if half is None:
            continue
        for a, b in contiguous_regions(np.isfinite(x) & np.isfinite(m) & np.isfinite(half)):
            xs, lo, hi = x[a:b], (m - half)[a:b], (m + half)[a:b]
            polygons.append(np.concatenate([np.column_stack([xs, lo]), np.column_stack([xs[::-1], hi[::-1]])]))
            colors.append(color)
    if polygons:
        ax.add_collection(PolyCollection(polygons, facecolors=colors, alpha=0.08, linewidths=0, zorder=1))
    ax.autoscale_view()


def legend(fig, **kwargs):
    """(Re)builds the figure's one legend, outside the panels at the right, from every labelled line."""
    for old in list(fig.legends):
        old.remove()
    seen: dict[str, Any] = {}
    for ax in fig.axes:
        for h, l in zip(*ax.get_legend_handles_labels()):
            if l and not l.startswith("_") and l not in seen:
                seen[l] = h
    if not seen:
        return None
    opts = {"loc": "outside right upper", "fontsize": 8, "frameon": False, **kwargs}
    return fig.legend(list(seen.values()), list(seen), **opts)


def subplots(nrows: int, ncols: int, width: float = 4.2, height: float = 2.9, **kwargs):
    """``(fig, axes [nrows, ncols])``: a blank panel grid in the module's style (constrained layout, room for
    the outside legend), for figures that combine several results (one column per game, ...)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * ncols + 2.4, height * nrows + 0.7), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False, **kwargs)
    for ax in axes.flat:
        style(ax)
    return fig, axes


def style(ax) -> None:
    """The module's look for one panel: small ticks, a light grid."""
    ax.tick_params(labelsize=8)
    ax.grid(True, lw=0.3, alpha=0.5)


def _seeds_text(counts: list[int]) -> str:
    lo, hi = min(counts), max(counts)
    return f"n = {lo} seed{'s' if hi != 1 else ''}" if lo == hi else f"n = {lo}–{hi} seeds"


def panel_title(result, keys: tuple[int, ...], blocks: Sequence[int]) -> str:
    parts = []
    for b, k in zip(blocks, keys):
        name = result.grid.blocks[b][0].name
        text = value_labels(result, name)[k]
        parts.append(text if name in text else f"{axis_display(name)} = {text}")
    return ", ".join(parts)


def _panel_blocks(result, panels: str | Sequence[str] | None, hue: str | None) -> list[int]:
    """The grid blocks that make the panels: ``panels``' (checked), or every varying block but the hue's.
    Refuses a varying axis that is neither a panel nor the hue (its grid points would be averaged)."""
    hb = _block_of(result, hue) if hue is not None else None
    if panels is None:
        return _varying(result, {hb} if hb is not None else set())
    names = [panels] if isinstance(panels, str) else list(panels)
    for n in names:
        if n not in result.grid.names:
            raise ValueError(f"argument 'panels': unknown axis '{n}'; axes are {list(result.grid.names)}")
    pblocks = list(dict.fromkeys(_block_of(result, n) for n in names))
    if hb in pblocks:
        raise ValueError(f"argument 'panels': axis '{hue}' is the hue already; give panels another axis")
    left = _varying(result, set(pblocks) | ({hb} if hb is not None else set()))
    if left:
        raise ValueError(f"argument 'panels': axes {[result.grid.blocks[b][0].name for b in left]} vary but "
                         "are neither panels nor hue, so their grid points would be averaged together; add "
                         "them to the panels (or select one value)")
    return pblocks


def curves_figure(result, metrics: Sequence[str] | None = None, panels: str | Sequence[str] | None = None,
                  hue: str | None = "auto", level: float = 0.9, *, overlay: bool = False,
                  labels: Mapping[str, str] | None = None, metric_labels: Mapping[str, str] | None = None,
                  xlabel: str | None = None, ylabel: str | None = None, title: str | None = None,
                  sharey: Any = "row", width: float = 4.2, height: float = 2.9):
    """A figure of ``result``'s curves (see the module's docstring); returns a matplotlib ``Figure``.

    Arguments:
      metrics: curve metrics (default every curve, in the learner's order); a table only when named.
      panels: axes whose values (or combinations) make the columns; default every grid axis but
        ``hue`` that varies, ``[]`` for one column.  Axes left out must take one value.
      hue: the axis coloured by value (``"auto"``: ``criterion``, else the largest axis); None: one line.
      level: the t-interval's level (0.9: 90%).
      overlay: all metrics in the same panel, by line style (solid, dashed, ...) instead of one row each.
      labels / metric_labels: legend texts for hue values (``{"standard": "DDQN"}``) and metrics.

    With one column and several metrics (not overlaid), metrics wrap into up to 3 columns.  The panels
    are ``fig.axes[:rows * cols]`` in row-major order; ``fig.ecjax`` records the layout (rows, panel
    titles, hue, level, seed counts, what was skipped).
    """
    from ecjax.sweeps.stats import check_level

    level = check_level(level)
    hue = default_hue(result) if hue == "auto" else hue
    if hue is not None and hue not in result.grid.names:
        raise ValueError(f"argument 'hue': unknown axis '{hue}'; axes are {list(result.grid.names)}")
    info = hue_colors(result, hue)
    rows, skipped = plot_rows(result, metrics)
    if not rows:
        raise ValueError(f"argument 'metrics': nothing to plot: this result has no curves "
                         f"(scalars {result.scalar_metrics}{'; skipped ' + ', '.join(skipped) if skipped else ''})")
    pblocks = _panel_blocks(result, panels, hue)
    pkeys = _keys(result, pblocks)
    cells = _unique_rows(pkeys)
    if len(cells) > MAX_PANELS:
        raise ValueError(f"argument 'panels': {len(cells)} panels (axes "
                         f"{[result.grid.blocks[b][0].name for b in pblocks]}) is more than {MAX_PANELS}; make an "
                         "axis the hue, or select fewer values")
    items = [rows] if overlay else [[r] for r in rows]
    if overlay and len(rows) > len(LINESTYLES):
        raise ValueError(f"argument 'metrics': {len(rows)} overlaid curves but only {len(LINESTYLES)} line styles")
    wrap = len(cells) == 1 and len(items) > 1
    if wrap:  # one panel: the metrics wrap into up to 3 columns
        ncols = min(3, len(items))
        nrows = -(-len(items) // ncols)
        place = [((i // ncols, i % ncols), items[i], cells[0], i) for i in range(len(items))]
    else:  # a metric's panels wrap onto several lines past MAX_COLUMNS
        ncols = min(len(cells), MAX_COLUMNS)
        lines = -(-len(cells) // ncols)
        nrows = len(items) * lines
        place = [((i * lines + j // ncols, j % ncols), items[i], cells[j], i)
                 for i in range(len(items)) for j in range(len(cells))]
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * ncols + 2.4, height * nrows + 0.7), layout="constrained")
    spec = fig.add_gridspec(nrows, ncols)
    mlabels = dict(metric_labels or {})
    all_counts, titles, panels_of = [], [], []
    first_of: dict[int, Any] = {}
    for (r, c), group, cell, i in place:
        share = first_of.get(i) if (sharey == "row" or sharey is True) and not wrap else None
        ax = fig.add_subplot(spec[r, c], sharey=share)
        first_of.setdefault(i, ax)
        if share is not None:
            ax.tick_params(labelleft=c == 0)
        sub = _rows_where(result, pkeys, cell) if pblocks else result
        counts = []
        for s, row in enumerate(group):
            suffix = f", {mlabels.get(row.label, row.label)}" if overlay else ""
            counts += draw_curves(ax, sub, row, hue=hue, level=level, linestyle=LINESTYLES[s] if overlay else "-",
                                  labels=labels, suffix=suffix, hue_info=info)
        all_counts += counts
        ptitle = panel_title(result, cell, pblocks)
        name = ", ".join(mlabels.get(x.label, x.label) for x in group)
        if wrap:
            ax.set_title(name, fontsize=9)
            if ylabel:
                ax.set_ylabel(ylabel, fontsize=9)
        else:
            ax.set_title(f"{ptitle + ' · ' if ptitle else ''}{_seeds_text(counts)}", fontsize=9)
            if c == 0:
                ax.set_ylabel(ylabel or name, fontsize=9)
        xl = xlabel or xlabel_of(result, group[0].metric)
        below = [p for p in place if p[0] == (r + 1, c)]  # the panel underneath says it, if it is the same
        if not below or (xlabel or xlabel_of(result, below[0][1][0].metric)) != xl:
            ax.set_xlabel(xl, fontsize=9)
        style(ax)
        titles.append(ptitle)
        panels_of.append(ax)
    head = title if title is not None else (result.name or "sweep")
    interval_text = f"mean and {level:.0%} t-interval over seeds"
    where = f" · {titles[0]}" if wrap and titles[0] else ""
    seeds = f", {_seeds_text(all_counts)} per line" if wrap else ""
    fig.suptitle(f"{head}{where}: {interval_text}{seeds}", fontsize=10)
    if info.scale is not None:
        from matplotlib.cm import ScalarMappable

        cmap, norm = info.scale
        fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=panels_of, label=axis_display(hue),
                     location="right", shrink=0.8, fraction=min(0.15, 0.4 / ncols), aspect=30)
    if overlay and (info.scale is not None or hue is None):  # line styles still need a key
        for s, row in enumerate(rows):
            panels_of[0].plot([], [], LINESTYLES[s], color="k", label=mlabels.get(row.label, row.label))
    legend(fig, title=None if info.scale is not None or hue is None else axis_display(hue))
    fig.ecjax = {"rows": [r.label for r in rows], "overlay": overlay, "panels": [
        result.grid.blocks[b][0].name for b in pblocks], "panel_titles": titles, "hue": hue, "level": level,
        "seeds": all_counts, "skipped": skipped, "shape": (nrows, ncols), "axes": panels_of}
    return fig


def _rows_where(result, keys: np.ndarray, cell: tuple[int, ...]):
    """The sub-result of the rows whose panel key is ``cell`` (index-based: exact, any axis kind)."""
    mask = (keys == np.asarray(cell)[None, :]).all(1)
    return dataclasses.replace(
        result,
        axes={k: v[mask] for k, v in result.axes.items()},
        axis_index={k: v[mask] for k, v in result.axis_index.items()},
        seeds=result.seeds[mask], key_hash=result.key_hash[mask],
        metrics={k: v[mask] for k, v in result.metrics.items()},
    )


# ------------------------------------------------------------------------------------------- writing
def png_bytes(fig, dpi: int = 130) -> bytes:
    """The figure as PNG bytes (Agg)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    return buf.getvalue()


def write_bytes(data: bytes, path: str | os.PathLike) -> Path:
    """Writes ``data`` to ``path`` whole or not at all (a temporary sibling renamed into place)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _umask() -> int:
    old = os.umask(0)
    os.umask(old)
    return old


def load_dir(path: str | os.PathLike):
    """The verified :class:`~ecjax.sweeps.result.SweepResult` of a results folder; errors name RESULTS_DIR."""
    from ecjax.sweeps import load

    p = Path(path)
    if not p.is_dir():
        raise ValueError(f"argument RESULTS_DIR: {p} is not a folder")
    try:
        result = load(p)
    except ValueError as e:
        msg = str(e).removeprefix("argument 'path': ")
        raise ValueError(f"argument RESULTS_DIR: {msg}") from None
    if len(result) == 0:
        raise ValueError(f"argument RESULTS_DIR: {p}/table.parquet has no rows")
    return result


def out_path(out: str | None, folder: str, default: str, what: str = "--out") -> Path:
    """Where a command writes: ``out``, or ``folder/default``; refuses a parent folder that does not exist, and
    a file type other than ``default``'s (the bytes written are of that type whatever the name says)."""
    path = Path(out) if out else Path(folder) / default
    suffix = Path(default).suffix
    if path.suffix.lower() != suffix:
        raise ValueError(f"argument {what}: write a {suffix} file; got {str(path)!r}")
    if not path.parent.is_dir():
        raise ValueError(f"argument {what}: folder {path.parent} does not exist")
    return path


# ------------------------------------------------------------------------------------------- command
def add_parser(sub) -> None:
    """Adds ``ecjax plot`` to the ``ecjax`` command's subparsers."""
    p = sub.add_parser("plot", help="curves against env steps, mean and t-interval over seeds -> RESULTS_DIR/plot.png",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("results", metavar="RESULTS_DIR")
    p.add_argument("--metrics", nargs="+", default=None, help="curves to plot (default: every curve); a table by name")
    p.add_argument("--panels", nargs="+", default=None, metavar="AXIS",
                   help="axes that make the columns (default: every axis but the hue); 'none' for one column")
    p.add_argument("--hue", default="auto", metavar="AXIS",
                   help="axis coloured by value (default: criterion, else the largest axis); 'none' for one line")
    p.add_argument("--level", type=float, default=0.9, help="t-interval level over seeds (default 0.9)")
    p.add_argument("--overlay", action="store_true", help="all metrics in one panel, by line style")
    p.add_argument("--out", default=None, help="output PNG (default: RESULTS_DIR/plot.png)")
    p.set_defaults(fn=cmd_plot)


def cmd_plot(args) -> int:
    result = load_dir(args.results)
    out = out_path(args.out, args.results, "plot.png")
    panels = None if args.panels is None else ([] if args.panels == ["none"] else args.panels)
    hue = None if args.hue == "none" else args.hue
    try:
        fig = curves_figure(result, metrics=args.metrics, panels=panels, hue=hue, level=args.level,
                            overlay=args.overlay)
    except ValueError as e:  # name the command-line flag, not the keyword
        msg = str(e)
        for kw in ("metrics", "panels", "hue", "level"):
            msg = msg.replace(f"argument '{kw}'", f"argument --{kw}")
        raise ValueError(msg) from None
    write_bytes(png_bytes(fig), out)
    lay = fig.ecjax
    print(f"{len(lay['rows'])} curve(s) in {len(set(lay['panel_titles']))} panel(s) each, hue {lay['hue']}, "
          f"{lay['level']:.0%} t-intervals over seeds -> {out}")
    if lay["skipped"]:
        print(f"skipped (name them with --metrics to plot): {', '.join(lay['skipped'])}")
    return 0

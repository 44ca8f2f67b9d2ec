"""The field's statistics for comparing agents (Agarwal et al., NeurIPS 2021), via ``rliable``.

From saved sweeps to rliable's score matrices, and rliable's estimates on them::

    from ecjax.sweeps import load
    from ecjax.report import stats

    results = {g: load(f"results/minatar_tradeoff/{g}/main") for g in ("Breakout-MinAtar", "SpaceInvaders-MinAtar")}
    s = stats.normalize(stats.score_matrices(results, "test_return", at="last:3"), "minmax")
    for setting, scores in s.settings.items():         # one comparison per value of the other axes
        print(setting, s.scale)
        print(stats.aggregate(scores))                   # IQM, mean, median with 95% CIs
        print(stats.improvement(scores, "standard"))     # P(method > standard) with 95% CIs

A score matrix is ``[runs, tasks]``: column ``t`` holds one value per run (a seed, or a seed and a
pooled axis value) of one task (a game, an env: one SweepResult).  Every CI here is a stratified
bootstrap over runs within each task (rliable's ``StratifiedBootstrap``; percentile intervals).
rliable draws its resamples from NumPy's global RNG; each function here seeds it from ``seed`` and the
method's label, and restores it afterwards, so a method's interval depends on ``seed`` and its own
scores only (not on the other methods passed, nor on what ran before).
"""

from __future__ import annotations

import contextlib
import dataclasses
import inspect
import re
import sys
import zlib
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
import pandas as pd

from ecjax import _checks
from ecjax.sweeps.result import SweepResult

#: The learners' main return, in order of preference: the deep learners' test return, the tabular
#: learner's greedy value.
MAIN_METRICS = ("test_return", "v_greedy")
NORMALIZE = ("none", "minmax", "baseline")


# ------------------------------------------------------------------------------------------ rliable
def _rliable():
    """``(rliable.library, rliable.metrics)``.

    rliable 1.2.0 needs ``arch<8``; arch 7.2.0 (the newest such) calls pandas' private
    ``deprecate_kwarg(old, new)`` with pandas 2's signature, which pandas 3 changed to
    ``(klass, old, new)``: importing it fails.  While arch is imported, that decorator takes the old
    call too (a FutureWarning class is put in front); nothing else in arch or pandas is touched."""
    if "arch.bootstrap" not in sys.modules:
        import pandas.util._decorators as dec

        orig = dec.deprecate_kwarg
        takes_klass = next(iter(inspect.signature(orig).parameters), None) == "klass"

        def compat(*args, **kwargs):
            if takes_klass and args and isinstance(args[0], str):
                args = (FutureWarning, *args)
            return orig(*args, **kwargs)

        dec.deprecate_kwarg = compat
        try:
            import arch.bootstrap  # noqa: F401
        finally:
            dec.deprecate_kwarg = orig
    from rliable import library, metrics

    return library, metrics


@contextlib.contextmanager
def _global_seed(seed: int) -> Iterator[None]:
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _seed_for(seed: int, key: str) -> int:
    """A 32-bit seed from ``seed`` and a label: reproducible, and different per method."""
    return int(np.random.SeedSequence([seed, zlib.crc32(key.encode())]).generate_state(1)[0])


def _check_options(reps: Any, seed: Any, level: Any) -> None:
    if isinstance(reps, bool) or not isinstance(reps, (int, np.integer)) or reps < 1:
        raise ValueError(f"argument 'reps' must be a positive integer; got {reps!r}")
    _checks.check_seed(seed)
    if isinstance(level, bool) or not isinstance(level, (int, float)) or not 0 < level < 1:
        raise ValueError(f"argument 'level' must lie in (0, 1), e.g. 0.95; got {level!r}")


def _check_scores(scores: Any, name: str = "scores") -> dict[str, np.ndarray]:
    if not isinstance(scores, Mapping) or not scores:
        raise ValueError(f"argument '{name}' must be a non-empty {{method: [runs, tasks] array}} mapping")
    out, tasks = {}, None
    for k, x in scores.items():
        x = np.asarray(x, float)
        if x.ndim != 2 or x.shape[0] < 1 or x.shape[1] < 1:
            raise ValueError(f"argument '{name}': '{k}' must be a [runs, tasks] matrix; got shape {x.shape}")
        if not np.isfinite(x).all():
            raise ValueError(f"argument '{name}': '{k}' has non-finite scores at [run, task] "
                             f"{np.argwhere(~np.isfinite(x))[:5].tolist()}")
        if tasks is not None and x.shape[1] != tasks:
            raise ValueError(f"argument '{name}': '{k}' has {x.shape[1]} tasks, the others {tasks}")
        tasks = x.shape[1]
        out[str(k)] = x
    return out


# ------------------------------------------------------------------------------------ score matrices
@dataclasses.dataclass
class Scores:
    """Score matrices, one comparison per setting.

    Attributes:
      settings: ``{setting: {method: [runs, tasks]}}``; a setting is one combination of the values of
        the axes other than ``by`` (``"alpha=0.01, betas=[0, 0.005]"``), or ``"all"``; within a
        setting every matrix has the same shape, and run ``i`` of task ``t`` is the same (seed, pooled
        axis values) for every method.
      tasks: ``[tasks]`` the column names (one per SweepResult).
      metric, at, by: what was read, and the axis whose values are the methods.
      scale: what the numbers mean (``"raw test_return"``, or the normalisation applied).
      pooled: the axes pooled into runs (``split=False``), else ``()``.
    """

    settings: dict[str, dict[str, np.ndarray]]
    tasks: list[str]
    metric: str
    at: str | int
    by: str
    scale: str
    pooled: tuple[str, ...] = ()

    @property
    def methods(self) -> list[str]:
        return list(next(iter(self.settings.values())))

    def only(self) -> dict[str, np.ndarray]:
        """The one setting's ``{method: [runs, tasks]}``; refused when there are several."""
        if len(self.settings) != 1:
            raise ValueError(f"argument 'where': {len(self.settings)} settings ({list(self.settings)[:4]} ...); "
                             "choose one with where={axis: value}, or pool them with split=False")
        return next(iter(self.settings.values()))


def _tasks(results: Any) -> list[tuple[str, SweepResult]]:
    if isinstance(results, SweepResult):
        results = [results]
    if isinstance(results, Mapping):
        items = [(str(k), v) for k, v in results.items()]
    elif isinstance(results, Sequence) and not isinstance(results, str):
        items = [((r.name or f"task{i}") if isinstance(r, SweepResult) else str(i), r) for i, r in enumerate(results)]
        names = [n for n, _ in items]
        dup = _checks.repeated(names)
        if dup:
            raise ValueError(f"argument 'results': several results are named {dup}; pass {{task name: result}}")
    else:
        raise ValueError(f"argument 'results' must be a SweepResult, a list of them or {{task: SweepResult}}; "
                         f"got {type(results).__name__}")
    if not items:
        raise ValueError("argument 'results' is empty; give at least one SweepResult")
    bad = [n for n, r in items if not isinstance(r, SweepResult)]
    if bad:
        raise ValueError(f"argument 'results': {bad} are not SweepResults (ecjax.sweeps.load reads a folder)")
    return items


def _readable(r: SweepResult) -> list[str]:
    return [k for k in r.metrics if k in r.scalar_metrics or k in r.curve_metrics]


def default_metric(results: Any) -> str:
    """The learners' main return present in every result (:data:`MAIN_METRICS`), else a ValueError
    listing the metrics they share."""
    return _default_metric(_tasks(results))


def _default_metric(items: list[tuple[str, SweepResult]]) -> str:
    for m in MAIN_METRICS:
        if all(m in _readable(r) for _, r in items):
            return m
    common = [k for k in _readable(items[0][1]) if all(k in _readable(r) for _, r in items[1:])]
    raise ValueError(f"argument 'metric': none of {list(MAIN_METRICS)} is in every result; give one of {common}")


def _values(r: SweepResult, task: str, metric: str, at: str | int) -> np.ndarray:
    """``[N]`` floats: a scalar metric, or a curve at ``at``; ``name[j]`` picks index j of a trailing axis."""
    m, j = metric, None
    hit = re.fullmatch(r"(.+)\[(\d+)\]", metric)
    if hit and metric not in r.metrics:
        m, j = hit.group(1), int(hit.group(2))
    if m not in r.metrics:
        raise ValueError(f"argument 'metric': {task} has no metric '{m}'; its scalars and curves are {_readable(r)}")
    if m not in _readable(r):
        raise ValueError(f"argument 'metric': '{m}' is a table (shape {r.metrics[m].shape[1:]} per row) on {task}, "
                         f"not a scalar or a curve; those are {_readable(r)}")
    v = np.asarray(r.value(m, at), float)
    v = v.reshape(v.shape[0], -1) if v.ndim > 1 else v
    if v.ndim == 2 and j is None:
        raise ValueError(f"argument 'metric': '{m}' has {v.shape[1]} values per row on {task} (a trailing axis); "
                         f"pick one as '{m}[j]', j in 0..{v.shape[1] - 1}")
    if j is not None:
        if v.ndim != 2 or not j < v.shape[1]:
            raise ValueError(f"argument 'metric': '{m}' has no index {j} on {task} "
                             f"({'no trailing axis' if v.ndim == 1 else f'{v.shape[1]} values per row'})")
        v = v[:, j]
    return v


def method_labels(r: SweepResult, by: str) -> np.ndarray:
    """``[N]`` each row's method: its value of axis ``by`` as text.  Criteria are named
    (``standard``, ``expected``, ``surrogate``) whether the table holds names or, as older results
    do, indices."""
    if by not in r.grid.names:
        raise ValueError(f"argument 'by': no axis '{by}'; axes are {list(r.grid.names)}")
    if by == "criterion":
        from ecjax.criterion_names import NAMES, criterion_index

        col = r.axis_column(by)
        return np.asarray([NAMES[criterion_index(c if isinstance(c, str) else int(c))] for c in col], object)
    return np.asarray(_display(r, by), object)


def _display(r: SweepResult, name: str) -> list[str]:
    """Each row's value of axis ``name`` as short text: a label, a number, or a short array."""
    ax = next(a for a in r.grid.axes if a.name == name)
    idx = r.axis_index[name]
    if ax.labels is not None:
        text = [l[len(name) + 1:] if l.startswith(f"{name}=") else l for l in ax.labels]  # "alpha=0.3" -> "0.3"
    elif ax.is_scalar:
        text = [f"{v:g}" if isinstance(v, float) else str(v) for v in ax.values.tolist()]
    else:
        flat = ax.values.reshape(len(ax), -1)
        text = (["[" + ", ".join(f"{x:g}" for x in row.tolist()) + "]" for row in flat] if flat.shape[1] <= 6
                else [f"#{i}" for i in range(len(ax))])
    return [text[i] for i in idx]


def _exact(r: SweepResult, name: str) -> list[Any]:
    """Each row's value of axis ``name`` as a hashable exact value (to match settings across tasks)."""
    ax = next(a for a in r.grid.axes if a.name == name)
    vals = [ax.labels[i] if ax.labels is not None else tuple(np.ravel(ax.values[i]).tolist())
            for i in range(len(ax))]
    return [vals[i] for i in r.axis_index[name]]


def score_matrices(results: Any, metric: str | None = None, *, at: str | int = "final", by: str = "criterion",
                   split: bool = True, where: Mapping[str, Any] | None = None) -> Scores:
    """rliable's score matrices from sweeps: one task per result, one method per value of ``by``.

    Args:
      results: a SweepResult (one task), a list of them (task names from ``result.name``), or
        ``{task name: SweepResult}``.
      metric: a scalar metric, or a curve read at ``at`` (:meth:`SweepResult.value`: ``"final"``,
        ``"last:K"``, an env step); ``"name[j]"`` takes index j of a curve with a trailing axis
        (``test_return_beta[1]``).  Default: :func:`default_metric`.
      by: the axis whose values are the methods compared (default the criterion).
      split: one comparison per combination of the other axes' values (a "setting"), each present in
        every task; with ``split=False`` the other axes are pooled into the runs.
      where: ``{axis: value}`` rows to keep first (:meth:`SweepResult.select`).

    Returns: :class:`Scores` with raw values (``scale`` says "raw <metric>"); see :func:`normalize`.
    Run ``i`` of a matrix is the i-th row in (other axes' index, seed) order, the same for every method.

    Raises ValueError (naming the argument) for an unknown metric, axis or value of ``where``, a table,
    a NaN or infinite score (naming its rows), a setting or method missing from some task, or unequal
    run counts across methods or tasks (rliable's matrices need one count).
    """
    items = _tasks(results)
    metric = metric if metric is not None else _default_metric(items)
    per_task: list[dict[tuple, dict[str, list[float]]]] = []
    displays: dict[tuple, str] = {}
    pooled: tuple[str, ...] = ()
    for task, r in items:
        if where:
            try:
                r = r.select(**{k: _where_value(k, v) for k, v in where.items()})
            except ValueError as e:
                raise ValueError(f"argument 'where': {e}") from None
            if len(r) == 0:
                raise ValueError(f"argument 'where': no rows of {task} match {dict(where)}")
        v = _values(r, task, metric, at)
        labels = method_labels(r, by)
        others = [n for n in r.grid.names if n != by]
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            who = "; ".join(", ".join(f"{n}={_display(r, n)[i]}" for n in r.grid.names) + f", seed={r.seeds[i]}"
                            for i in bad[:3])
            raise ValueError(f"argument 'metric': {metric} at {at} is not finite in {bad.size} row(s) of {task}: rows "
                             f"{bad[:8].tolist()}{' ...' if bad.size > 8 else ''} ({who}{' ...' if bad.size > 3 else ''})")
        if split:
            exact = [_exact(r, n) for n in others]
            disp = [_display(r, n) for n in others]
            keys = [tuple((n, e[i]) for n, e in zip(others, exact)) for i in range(len(r))]
            for i, k in enumerate(keys):
                displays.setdefault(k, ", ".join(f"{n}={d[i]}" for n, d in zip(others, disp)) or "all")
        else:
            keys = [()] * len(r)
            pooled = tuple(sorted(set(pooled) | set(others)))
        order = np.lexsort([r.seeds] + [r.axis_index[n] for n in reversed(others)])
        table: dict[tuple, dict[str, list[float]]] = {}
        for i in order:
            table.setdefault(keys[i], {}).setdefault(labels[i], []).append(float(v[i]))
        per_task.append(table)
    if not split:
        displays[()] = f"all (pooled over {', '.join(pooled)})" if pooled else "all"

    tasks = [t for t, _ in items]
    keys = list(per_task[0])
    for t, table in zip(tasks, per_task):
        missing = [displays[k] for k in keys if k not in table] + [displays[k] for k in table if k not in keys]
        if missing:
            raise ValueError(f"argument 'results': setting(s) {missing[:3]} are not in every task ({tasks[0]} vs {t}); "
                             "compare what they share with where={axis: value}, or pool with split=False")
    settings: dict[str, dict[str, np.ndarray]] = {}
    for k in keys:
        methods = list(dict.fromkeys(m for table in per_task for m in table[k]))
        counts = {m: {t: len(table[k].get(m, [])) for t, table in zip(tasks, per_task)} for m in methods}
        absent = [(m, t) for m in methods for t in tasks if counts[m][t] == 0]
        if absent:
            raise ValueError(f"argument 'results': {by}={absent[0][0]} has no runs on {absent[0][1]} "
                             f"({displays[k]}); every method must be in every task")
        n = {c for m in methods for c in counts[m].values()}
        if len(n) > 1:
            raise ValueError(f"argument 'results': unequal runs (seeds) per method and task in {displays[k]}: {counts}; "
                             "rliable's [runs, tasks] matrices need one count")
        settings[displays[k]] = {m: np.stack([np.asarray(table[k][m]) for table in per_task], axis=1)
                                 for m in methods}
    return Scores(settings, tasks, metric, at, by, f"raw {metric}", pooled)


def score_matrix(results: Any, metric: str | None = None, **kwargs: Any) -> dict[str, np.ndarray]:
    """``{method: [runs, tasks]}`` of the one setting :func:`score_matrices` finds (give ``where`` or
    ``split=False`` when the other axes have several values)."""
    return score_matrices(results, metric, **kwargs).only()


def _where_value(name: str, value: Any) -> Any:
    if name == "criterion":  # a name, an alias or an index: the index matches both kinds of table
        from ecjax.criterion_names import criterion_index

        return criterion_index(int(value) if isinstance(value, str) and value.isdigit() else value)
    return value


def resolve_method(scores: Scores | Mapping[str, np.ndarray], by: str, value: Any) -> str:
    """The method label ``value`` names: for the criterion a name, an alias (``ddqn``, ``qlearning``,
    ``ddpg`` are ``standard``) or an index; otherwise a label or a number close to one."""
    labels = scores.methods if isinstance(scores, Scores) else list(scores)
    text = str(value).strip()
    if by == "criterion":
        from ecjax.criterion_names import NAMES, criterion_index

        try:
            label = NAMES[criterion_index(int(text) if text.lstrip("-").isdigit() else text)]
        except ValueError as e:
            raise ValueError(f"argument 'baseline': {e}".replace("argument 'criterion' ", "")) from None
    elif text in labels:
        label = text
    else:
        try:
            want = float(text)
            close = [l for l in labels if _is_number(l) and np.isclose(float(l), want)]
        except ValueError:
            close = []
        label = close[0] if len(close) == 1 else text
    if label not in labels:
        raise ValueError(f"argument 'baseline': {by}={value} is not among the methods compared {labels}")
    return label


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def normalize(scores: Scores, mode: str = "minmax", baseline: str | None = None) -> Scores:
    """Puts every task on one scale, so scores can be pooled across tasks.

    ``mode``:
      * ``"none"``: raw values (right for one task, or tasks on the same scale);
      * ``"minmax"``: per task, ``(x - lo) / (hi - lo)`` with ``lo``/``hi`` the lowest / highest run of
        that task over every setting and method compared (0 = its worst run, 1 = its best); needs no
        reference score, but depends on which runs are compared;
      * ``"baseline"``: per task and setting, ``x / IQM(baseline)`` (the baseline = 1, 1.2 = 20% above
        it); needs the baseline's IQM > 0 on every task (returns can be negative: then use minmax).
        No untrained-agent or human reference exists for these tasks, so none is subtracted.

    P(X > Y) (:func:`improvement`) is computed per task and does not change with any of these.
    Returns a new :class:`Scores` whose ``scale`` says what was done.
    """
    if mode not in NORMALIZE:
        raise ValueError(f"argument 'normalize' must be one of {list(NORMALIZE)}; got {mode!r}")
    what = f"{scores.metric}" + (f" at {scores.at}" if scores.at != "final" else "")
    if mode == "none":
        return dataclasses.replace(scores, scale=f"raw {what}")
    if mode == "minmax":
        allx = np.concatenate([x for s in scores.settings.values() for x in s.values()], axis=0)
        lo, hi = allx.min(0), allx.max(0)
        flat = np.flatnonzero(hi == lo)
        if flat.size:
            t = flat[0]
            raise ValueError(f"argument 'normalize': every run of task {scores.tasks[t]} scores {lo[t]:g}; "
                             "min-max is undefined there (use 'none')")
        settings = {k: {m: (x - lo) / (hi - lo) for m, x in s.items()} for k, s in scores.settings.items()}
        return dataclasses.replace(scores, settings=settings,
                                   scale=f"{what}, min-max per task over all runs compared (0 = worst run, 1 = best)")
    if baseline is None:
        raise ValueError("argument 'baseline' is needed for normalize='baseline'")
    settings = {}
    for k, s in scores.settings.items():
        if baseline not in s:
            raise ValueError(f"argument 'baseline': no method '{baseline}' in {k}; methods are {list(s)}")
        ref = np.array([iqm(s[baseline][:, [t]]) for t in range(s[baseline].shape[1])])
        bad = np.flatnonzero(ref <= 0)
        if bad.size:
            raise ValueError(f"argument 'normalize': 'baseline' divides by {baseline}'s IQM, which is "
                             f"{ref[bad[0]]:g} <= 0 on {scores.tasks[bad[0]]} ({k}); use 'minmax'")
        settings[k] = {m: x / ref for m, x in s.items()}
    return dataclasses.replace(scores, settings=settings,
                               scale=f"{what} / {baseline}'s IQM per task and setting ({baseline} = 1)")


# -------------------------------------------------------------------------------------- estimates
def aggregate(scores: Mapping[str, np.ndarray], *, reps: int = 2000, seed: int = 0, level: float = 0.95,
              gap: float | None = None) -> pd.DataFrame:
    """Aggregate scores per method, with stratified bootstrap CIs (rliable).

    Args:
      scores: ``{method: [runs, tasks]}`` (finite; the same number of tasks for all).
      reps: bootstrap resamples; seed: their seed (see the module note); level: the CIs' coverage.
      gap: if given, also the optimality gap at threshold ``gap`` (``gap - mean(min(x, gap))``).

    Returns a DataFrame indexed by method with columns ``iqm`` (the 25% trimmed mean of all runs and
    tasks pooled), ``mean`` (mean over tasks of the per-task means), ``median`` (median over tasks of
    the per-task means), [``optimality_gap``], each with ``<stat>_lo`` / ``<stat>_hi``, then ``runs``
    and ``tasks``.
    """
    scores = _check_scores(scores)
    _check_options(reps, seed, level)
    if gap is not None and (isinstance(gap, bool) or not isinstance(gap, (int, float, np.integer, np.floating))
                            or not np.isfinite(gap)):
        raise ValueError(f"argument 'gap' must be a finite number (the optimality gap's threshold) or None; "
                         f"got {gap!r}")
    lib, metrics = _rliable()
    names = ["iqm", "mean", "median"]
    fns = [iqm, metrics.aggregate_mean, metrics.aggregate_median]
    if gap is not None:
        names.append("optimality_gap")
        fns.append(lambda x: metrics.aggregate_optimality_gap(x, gamma=float(gap)))

    def func(x):
        return np.array([f(x) for f in fns])

    rows = {}
    for m, x in scores.items():
        with _global_seed(_seed_for(int(seed), m)):
            pe, ci = lib.get_interval_estimates({m: x}, func, reps=int(reps), confidence_interval_size=float(level))
        row = {}
        for i, n in enumerate(names):
            row.update({n: float(pe[m][i]), f"{n}_lo": float(ci[m][0, i]), f"{n}_hi": float(ci[m][1, i])})
        rows[m] = {**row, "runs": x.shape[0], "tasks": x.shape[1]}
    return pd.DataFrame.from_dict(rows, orient="index")


def improvement(scores: Mapping[str, np.ndarray], baseline: str, *, reps: int = 2000, seed: int = 0,
                level: float = 0.95) -> pd.DataFrame:
    """P(X > Y): the probability that a run of method X beats a run of ``baseline`` Y on a task drawn
    at random (the Mann-Whitney U statistic per task, ties counting 1/2, averaged over tasks: rliable's
    ``probability_of_improvement``; see :func:`probability_of_improvement`), with CIs from resampling
    the runs of X and of Y independently within each task (rliable's ``StratifiedIndependentBootstrap``).

    Returns a DataFrame indexed by method (every method but the baseline) with columns ``p``,
    ``p_lo``, ``p_hi``, ``runs``, ``baseline_runs``, ``tasks``.
    """
    scores = _check_scores(scores)
    _check_options(reps, seed, level)
    if baseline not in scores:
        raise ValueError(f"argument 'baseline': no method '{baseline}'; methods are {list(scores)}")
    lib, _ = _rliable()
    y = scores[baseline]
    rows = {}
    for m, x in scores.items():
        if m == baseline:
            continue
        key = f"{m} > {baseline}"
        with _global_seed(_seed_for(int(seed), key)):
            pe, ci = lib.get_interval_estimates({key: (x, y)}, probability_of_improvement, reps=int(reps),
                                                confidence_interval_size=float(level))
        rows[m] = {"p": float(pe[key]), "p_lo": float(np.ravel(ci[key][0])[0]), "p_hi": float(np.ravel(ci[key][1])[0]),
                   "runs": x.shape[0], "baseline_runs": y.shape[0], "tasks": x.shape[1]}
    return pd.DataFrame.from_dict(rows, orient="index", columns=["p", "p_lo", "p_hi", "runs", "baseline_runs", "tasks"])


def iqm(x: np.ndarray) -> float:
    """The interquartile mean of all values of ``x [runs, tasks]``, pooled: rliable's ``aggregate_iqm``, the same
    bits (scipy's ``trim_mean`` at 25%: the same partition, then the mean of its middle), without scipy's argument
    handling around each call, which took 0.35 ms of a call: 4 s of ``ecjax compare``'s 2,000 resamples per
    method (tested equal to rliable's bit for bit)."""
    flat = np.asarray(x, float).ravel()
    low = int(0.25 * flat.size)
    return float(np.mean(np.partition(flat, (low, flat.size - low - 1))[low:flat.size - low]))


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """P(X > Y) of ``x [runs_x, tasks]`` over ``y [runs_y, tasks]``: per task the fraction of run pairs
    where x wins, ties counting 1/2 (the Mann-Whitney U statistic / (runs_x runs_y)), averaged over tasks.

    The number rliable's ``metrics.probability_of_improvement`` gives (the tests check it, and that
    bootstrapping either gives the same intervals), computed for all pairs at once: rliable calls
    ``scipy.stats.mannwhitneyu`` per task, about 0.4 ms each, so 2000 resamples of 4 tasks take
    3 s per method, this 0.1 s.  Pairs are counted by sorting (``O((n + m) log m)`` per task), so
    thousands of runs cost milliseconds, not an ``n x m`` array."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    p = np.empty(x.shape[1])
    for t in range(x.shape[1]):
        ys = np.sort(y[:, t])
        below = np.searchsorted(ys, x[:, t], "left")     # runs of y under each run of x
        upto = np.searchsorted(ys, x[:, t], "right")     # ... and those equal to it
        p[t] = (below.sum() + 0.5 * (upto - below).sum()) / (x.shape[0] * y.shape[0])
    return float(p.mean())


def default_taus(scores: Mapping[str, np.ndarray], n: int = 51) -> np.ndarray:
    """``[n]`` thresholds from the lowest to the highest score of all methods."""
    _checks.check_positive_int("n", n)  # n = 0 gave no thresholds, which profiles() then refused
    allx = np.concatenate([np.ravel(x) for x in _check_scores(scores).values()])
    return np.linspace(allx.min(), allx.max(), n)


def profiles(scores: Mapping[str, np.ndarray], taus: Sequence[float] | np.ndarray | None = None, *,
             reps: int = 2000, seed: int = 0, level: float = 0.95
             ) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Performance profiles (score distributions): the fraction of all runs, over all tasks, that
    score above each threshold τ, with stratified bootstrap CIs (rliable's
    ``create_performance_profile``).

    Returns ``(taus [K], {method: [K]}, {method: [2, K]})``: the thresholds (default
    :func:`default_taus`), each method's profile, and its lower / upper CI bounds.
    """
    scores = _check_scores(scores)
    _check_options(reps, seed, level)
    taus = default_taus(scores) if taus is None else np.asarray(taus, float)
    if taus.ndim != 1 or taus.size == 0 or not np.isfinite(taus).all():
        raise ValueError(f"argument 'taus' must be a non-empty 1-D array of finite thresholds; got shape {taus.shape}")
    lib, _ = _rliable()
    prof, cis = {}, {}
    for m, x in scores.items():
        with _global_seed(_seed_for(int(seed), f"profile {m}")):
            p, ci = lib.create_performance_profile({m: x}, taus, reps=int(reps), confidence_interval_size=float(level))
        prof[m], cis[m] = np.asarray(p[m], float), np.asarray(ci[m], float)
    return taus, prof, cis

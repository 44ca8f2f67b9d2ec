"""The labelled table a sweep returns."""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from ecjax import _checks
from ecjax import criterion_names as crit
from ecjax.sweeps import agents as agents_of
from ecjax.sweeps.grid import Grid


KEY_HASH = "key_hash"  # the saved table's column of each row's grid-point hash


def check_column_names(axes: Sequence[str], metrics: Sequence[str] = ()) -> None:
    """Refuses names that the table or the summary use for something else (the saved table kept one of the
    two columns: a metric ``seed`` came back as the rows' seeds, a count column held a metric's mean).

    Axes may not be ``seed``, ``key_hash`` or ``n`` (the summary's count); metrics may not be an axis,
    ``<axis>.value``, one of those three, or ``<m>_ci`` / ``<m>_n`` beside a metric ``m`` (its interval's
    columns in the summary).
    """
    own = {"seed", KEY_HASH, "n"}
    if own & set(axes):  # a config field of one of these names
        raise ValueError(f"grid axis {sorted(own & set(axes))} is named like the table's own columns ('seed', "
                         "'key_hash') or the summary's count 'n'; rename the config field")
    clash = sorted(set(metrics) & {*axes, *(f"{a}.value" for a in axes), *own})
    if clash:
        raise ValueError(f"the run's metric(s) {clash} are named like the table's own columns (the axes {list(axes)}, "
                         "'<axis>.value', 'seed', 'key_hash') or the summary's count 'n'; rename them")
    derived = sorted(m for m in metrics for end in ("_ci", "_n") if m.endswith(end) and m[:-len(end)] in metrics)
    if derived:
        raise ValueError(f"the run's metric(s) {derived} are named like the summary's columns of another metric "
                         "('<metric>_ci', '<metric>_n'); rename them")


@dataclasses.dataclass
class SweepResult:
    """One row per (grid point, seed).

    Attributes:
      grid: the grid that was swept.
      axes: ``{axis name: [N, ...]}`` each row's value of each axis.
      seeds: ``[N]`` each row's seed.
      key_hash: ``[N]`` the grid-point hash folded into each row's key.
      metrics: ``{metric: [N, ...]}``; scalar metrics are ``[N]``, curves ``[N, T, ...]``.
      step_axes: ``{metric: [T]}`` the step axis of curve metrics, where given.
      timing: ``compile_s``, ``run_s``, ``wall_s`` of the sweep call.
      name: the sweep's name, if any.
      axis_index: ``{axis name: [N]}`` each row's index into that axis' values.
      curves: ``{curve metric: step metric}`` the learner's curves and the per-row metric holding
        their env steps (:func:`ecjax.sweeps.metrics.declare`); other array metrics are tables.
      metadata: for a result read back by :func:`ecjax.sweeps.load`, the rest of its metadata
        (config, provenance, what the experiment added); empty for a fresh one.
      agents: ``{part: state dict}`` the parts of each agent's final state kept by ``sweep(keep=...)``,
        every leaf ``[N, ...]`` with row ``i`` the agent of row ``i`` (:mod:`ecjax.sweeps.agents`).
    """

    grid: Grid
    axes: dict[str, np.ndarray]
    seeds: np.ndarray
    key_hash: np.ndarray
    metrics: dict[str, np.ndarray]
    step_axes: dict[str, np.ndarray]
    timing: dict[str, float]
    name: str | None = None
    axis_index: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    curves: dict[str, str] = dataclasses.field(default_factory=dict)
    metadata: dict[str, Any] = dataclasses.field(default_factory=dict)
    agents: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.seeds.shape[0])

    @property
    def scalar_metrics(self) -> list[str]:
        return [k for k, v in self.metrics.items() if v.ndim == 1 and v.dtype != object]

    @property
    def array_metrics(self) -> list[str]:
        """Array-valued metrics (``[N, T, ...]``, or ``[N]`` of arrays when static axes change T)."""
        return [k for k, v in self.metrics.items() if v.ndim > 1 or v.dtype == object]

    @property
    def curve_metrics(self) -> list[str]:
        """The curves: declared ones (:attr:`curves`) and those given a step axis, in metric order.

        A result from a ``run`` that declares nothing treats every array metric as a curve."""
        if not self.curves and not self.step_axes:
            return self.array_metrics
        return [k for k in self.metrics if k in self.curves or k in self.step_axes]

    def axis_column(self, name: str) -> np.ndarray:
        """``[N]`` a table column for an axis: the value, or the label / index for array-valued axes."""
        ax = next(a for a in self.grid.axes if a.name == name)
        idx_rows = self.axis_index[name]
        if ax.labels is not None:
            return np.asarray(ax.labels, dtype=object)[idx_rows]
        if ax.is_scalar:
            return self.axes[name]
        return idx_rows

    def value_column(self, name: str) -> np.ndarray | None:
        """``[N]`` the exact number behind a labelled axis' label (a scalar, or a constant map), else None."""
        ax = next(a for a in self.grid.axes if a.name == name)
        if ax.labels is None or ax.values.dtype.kind not in "fiub":
            return None
        flat = ax.values.reshape(len(ax), -1)
        if flat.shape[1] == 0 or not (flat == flat[:, :1]).all():
            return None
        return flat[:, 0][self.axis_index[name]]

    def id_columns(self) -> dict[str, np.ndarray]:
        """The columns that say which agent a row is: each axis (and ``<axis>.value``), then ``seed``."""
        cols: dict[str, np.ndarray] = {}
        for n in self.grid.names:
            cols[n] = self.axis_column(n)
            value = self.value_column(n)
            if value is not None:
                cols[f"{n}.value"] = value
        cols["seed"] = self.seeds
        return cols

    def to_frame(self) -> pd.DataFrame:
        """A pandas table: axis columns, ``seed``, scalar metrics, curves as per-row arrays.

        A labelled axis whose values are numbers (α = 0.3 as a constant α(s) map, a criterion by
        name) also gets ``<axis>.value``, the exact number beside its label.
        """
        cols: dict[str, Any] = self.id_columns()
        for k, v in self.metrics.items():
            cols[k] = v if k in self.scalar_metrics else list(v)
        return pd.DataFrame(cols)

    def select(self, **conditions: Any) -> "SweepResult":
        """The rows whose axes (or ``seed``) equal the given values.

        A float matches exactly, or else the one value of the axis it is close to (``np.isclose``,
        e.g. 0.3 for ``np.linspace``'s 0.30000000000000004); two close values are ambiguous, refused.
        """
        mask = np.ones(len(self), bool)
        for n, want in conditions.items():
            if np.ndim(want) != 0:
                raise ValueError(f"select(): {n} takes one value; got {want!r:.60} (select each value alone)")
            col = self.seeds if n == "seed" else self.axis_column(n) if n in self.grid.names else None
            if n in self.grid.names and not isinstance(want, str) and self.value_column(n) is not None:
                col = self.value_column(n)  # a labelled axis given by its number (criterion=1, alpha=0.3)
            if col is None:
                raise ValueError(f"select(): unknown axis '{n}'; axes are {list(self.grid.names)} and 'seed'")
            if isinstance(want, str) and n == "criterion" and set(col.tolist()) <= set(crit.NAMES):
                want = crit.NAMES[crit.criterion_index(want)]  # an alias ("ddqn") names its criterion
            if col.dtype.kind in "fc":
                if isinstance(want, str):
                    raise ValueError(f"select(): axis '{n}' holds numbers; got the string {want!r}")
                match = _float_match(n, col.astype(float), float(want))
            else:
                match = col == want
            if len(col) and not match.any():  # a value the result does not hold selects nothing: refused
                raise ValueError(f"select(): {n}={want!r} matches no row; its values are {_values_of(col)}")
            mask &= match
        return dataclasses.replace(
            self,
            axes={k: v[mask] for k, v in self.axes.items()},
            axis_index={k: v[mask] for k, v in self.axis_index.items()},
            seeds=self.seeds[mask],
            key_hash=self.key_hash[mask],
            metrics={k: v[mask] for k, v in self.metrics.items()},
            agents=agents_of.tree_map(lambda x: x[mask], self.agents),
        )

    def agent(self, row: int) -> dict[str, Any]:
        """The kept parts of row ``row``'s agent, ``{part: state dict}`` (see :attr:`agents`)."""
        if not self.agents:
            raise ValueError("this result holds no agents; sweep with keep=(...) to keep them")
        if isinstance(row, bool) or not isinstance(row, (int, np.integer)) or not 0 <= row < len(self):
            raise ValueError(f"argument 'row' must be an integer in [0, {len(self) - 1}]; got {row!r}")
        return agents_of.row(self.agents, int(row))

    def steps(self, name: str) -> np.ndarray | None:
        """A curve's env steps: ``[T]`` (given to the sweep), ``[N, T]`` (the rows' step metric), or None."""
        self._check_metric(name)
        if name in self.step_axes:
            return self.step_axes[name]
        step = self.curves.get(name)
        return None if step is None or step not in self.metrics else self.metrics[step]

    def curve(self, name: str) -> tuple[np.ndarray | None, np.ndarray]:
        """``(steps [T] or [N, T] or None, values [N, T, ...])`` of a curve metric."""
        return self.steps(name), self.metrics[name]

    def value(self, name: str, at: str | int = "final") -> np.ndarray:
        """``[N, ...]`` one value per row: a scalar metric as it is; a curve at ``at``.

        ``at``: ``"final"`` (the last point), ``"last:k"`` (the NaN-aware mean of the last k points),
        or an int env step (the point recorded at that step).  Tables (arrays that are not curves,
        such as ``q [S, A]``) are refused: they have no final value.
        """
        self._check_metric(name)
        v = self.metrics[name]
        if name not in self.curve_metrics:
            if v.ndim == 1 and v.dtype != object:
                return v
            raise ValueError(f"metric '{name}' is a table, not a curve or a scalar; curves are {self.curve_metrics}")
        rows = [np.asarray(r, float) for r in v]
        if at == "final":
            return _stack([r[-1] for r in rows])
        if isinstance(at, str) and at.startswith("last:"):
            k = _positive(at[5:], "at")
            points = min((r.shape[0] for r in rows), default=k)
            if k > points:  # the mean of fewer points than asked for, under the label of k
                raise ValueError(f"argument 'at': 'last:{k}' averages {k} points; metric '{name}' has {points}")
            return _stack([_nanmean(r[-k:]) for r in rows])
        if isinstance(at, (int, np.integer)) and not isinstance(at, bool):
            steps = self.steps(name)
            if steps is None:
                raise ValueError(f"argument 'at': metric '{name}' has no step axis to find step {at} in")
            out = []
            for i, r in enumerate(rows):
                st = np.asarray(steps if np.ndim(steps) == 1 else steps[i])
                hit = np.flatnonzero(st == at)
                if hit.size == 0:
                    raise ValueError(f"argument 'at': metric '{name}' has no point at step {at}; its steps are "
                                     f"{st.tolist()[:8]}{' ...' if st.size > 8 else ''}")
                out.append(r[hit[0]])
            return _stack(out)
        raise ValueError(f"argument 'at' must be 'final', 'last:K' or an env step (int); got {at!r}")

    def summary(self, metrics: list[str] | None = None, level: float = 0.9, at: str | int = "final") -> pd.DataFrame:
        """Per grid point: ``n`` (rows), each metric's mean and ``<metric>_ci``, the half-width of a
        ``level`` t-interval over seeds.

        Scalar metrics as they are, curves at ``at`` (see :meth:`value`; a curve with a trailing axis,
        such as ``v_beta [T, B]``, gives one column per index).  NaNs (an evaluation with no finished
        episode) are left out; ``<metric>_n`` then says how many values remained.  Default metrics:
        every scalar and curve.
        """
        from ecjax.sweeps.stats import check_level, ci

        level = check_level(level)
        metrics = _names(metrics, [k for k in self.metrics if k in self.scalar_metrics or k in self.curve_metrics])
        values = {m: self.value(m, at) for m in metrics}
        ids = {n: self.axis_column(n) for n in self.grid.names}
        frame = pd.DataFrame({**ids, "_row": np.arange(len(self))})
        rows = []
        for key, sub in (frame.groupby(list(ids), sort=False) if ids else [((), frame)]):
            key = key if isinstance(key, tuple) else (key,)
            row = {**dict(zip(ids, key)), "n": len(sub)}
            idx = sub["_row"].to_numpy()
            for m in metrics:
                x = np.asarray(values[m][idx], float).reshape(len(idx), -1)
                for j in range(x.shape[1]):
                    col = m if x.shape[1] == 1 else f"{m}[{j}]"
                    row[col], row[f"{col}_ci"] = ci(x[:, j], level)
                    finite = int(np.isfinite(x[:, j]).sum())
                    if finite != len(idx):
                        row[f"{col}_n"] = finite
            rows.append(row)
        return pd.DataFrame(rows)

    def to_long(self, metrics: list[str] | None = None) -> pd.DataFrame:
        """A tidy table of curves (for pandas / seaborn): one row per (agent, curve, point, index).

        Columns: the id columns (axes, ``<axis>.value``, ``seed``), ``metric``, ``point`` (the curve
        index), ``step`` (env steps, NaN where unknown), ``index`` (the trailing index, e.g. into a β
        grid; 0 for plain curves) and ``value``.  ``to_long().to_csv(path)`` for other tools.
        """
        metrics = _names(metrics, self.curve_metrics)
        ids = self.id_columns()
        parts = []
        for m in metrics:
            if m not in self.curve_metrics:
                raise ValueError(f"argument 'metrics': '{m}' is not a curve; curves are {self.curve_metrics}")
            steps = self.steps(m)
            for i, r in enumerate(self.metrics[m]):
                flat = np.asarray(r, float).reshape(np.shape(r)[0], -1)
                T, B = flat.shape
                st = np.full(T, np.nan) if steps is None else np.asarray(
                    steps if np.ndim(steps) == 1 else steps[i], float)
                cols = {k: [v[i]] * (T * B) for k, v in ids.items()}
                parts.append(pd.DataFrame({**cols, "metric": m, "point": np.repeat(np.arange(T), B),
                                           "step": np.repeat(st, B), "index": np.tile(np.arange(B), T),
                                           "value": flat.ravel()}))
        return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()

    def _check_metric(self, name: str) -> None:
        if name not in self.metrics:
            raise ValueError(f"unknown metric '{name}'; metrics are {list(self.metrics)}")

    def metric(self, name: str, **conditions: Any) -> np.ndarray:
        """A metric's values, optionally for the rows matching ``conditions`` (see :meth:`select`)."""
        r = self.select(**conditions) if conditions else self
        if name not in r.metrics:
            raise ValueError(f"unknown metric '{name}'; metrics are {list(r.metrics)}")
        return r.metrics[name]


def _names(metrics: Any, default: list[str]) -> list[str]:
    """``metrics`` as a list of names: ``None`` the default, one string that name; refused empty or with a name
    twice (its rows would be counted twice by whatever reads the table)."""
    if metrics is None:
        return list(default)
    metrics = [metrics] if isinstance(metrics, str) else metrics
    if not isinstance(metrics, (list, tuple)) or not metrics or not all(isinstance(m, str) for m in metrics):
        raise ValueError(f"argument 'metrics' must be None (the default metrics), a name or a non-empty list of "
                         f"names; got {metrics!r:.80}")
    if _checks.repeated(metrics):
        raise ValueError(f"argument 'metrics' names {_checks.repeated(metrics)} twice; give each metric once")
    return list(metrics)


def _stack(xs: list) -> np.ndarray:
    return np.stack([np.asarray(x, float) for x in xs]) if xs else np.zeros(0)


def _nanmean(x: np.ndarray) -> np.ndarray:
    """The mean over axis 0 of the finite entries (NaN where there are none), without warnings."""
    finite = np.isfinite(x)
    n = finite.sum(0)
    return np.where(n > 0, np.where(finite, x, 0.0).sum(0) / np.maximum(n, 1), np.nan)


def _positive(text: str, name: str) -> int:
    try:
        k = int(text)
    except ValueError:
        k = 0
    if k < 1:
        raise ValueError(f"argument '{name}': 'last:K' needs a positive integer K; got {text!r}")
    return k


def _values_of(col: np.ndarray, most: int = 8) -> str:
    vals = list(dict.fromkeys(col.tolist()))
    return str(vals[:most])[:-1] + (", ...]" if len(vals) > most else "]")


def _float_match(name: str, col: np.ndarray, want: float) -> np.ndarray:
    exact = col == want
    if exact.any():
        return exact
    close = np.isclose(col, want)
    if len(np.unique(col[close])) > 1:
        raise ValueError(f"select(): {name}={want!r} is close to several of its values "
                         f"{np.unique(col[close]).tolist()[:4]}; give one of them exactly")
    return close

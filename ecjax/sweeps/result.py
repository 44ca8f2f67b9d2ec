"""The labelled table a sweep returns."""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import numpy as np
import pandas as pd

from ecjax.sweeps.grid import Grid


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

    def __len__(self) -> int:
        return int(self.seeds.shape[0])

    @property
    def scalar_metrics(self) -> list[str]:
        return [k for k, v in self.metrics.items() if v.ndim == 1 and v.dtype != object]

    @property
    def curve_metrics(self) -> list[str]:
        """Array-valued metrics (``[N, T, ...]``, or ``[N]`` of arrays when static axes change T)."""
        return [k for k, v in self.metrics.items() if v.ndim > 1 or v.dtype == object]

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
        """The rows whose axes (or ``seed``) equal the given values (floats compared with isclose)."""
        mask = np.ones(len(self), bool)
        for n, want in conditions.items():
            col = self.seeds if n == "seed" else self.axis_column(n) if n in self.grid.names else None
            if col is None:
                raise ValueError(f"select(): unknown axis '{n}'; axes are {list(self.grid.names)} and 'seed'")
            if col.dtype.kind in "fc":
                mask &= np.isclose(col.astype(float), float(want))
            else:
                mask &= col == want
        return dataclasses.replace(
            self,
            axes={k: v[mask] for k, v in self.axes.items()},
            axis_index={k: v[mask] for k, v in self.axis_index.items()},
            seeds=self.seeds[mask],
            key_hash=self.key_hash[mask],
            metrics={k: v[mask] for k, v in self.metrics.items()},
        )

    def summary(self, metrics: list[str] | None = None, level: float = 0.9) -> pd.DataFrame:
        """Mean and a ``level`` t-confidence interval over seeds, per grid point, for scalar metrics."""
        from scipy import stats  # optional dependency of the summary only

        metrics = metrics or self.scalar_metrics
        frame = self.to_frame()
        by = list(self.grid.names)
        rows = []
        groups = frame.groupby(by, sort=False) if by else [((), frame)]
        for key, sub in groups:
            key = key if isinstance(key, tuple) else (key,)
            row = dict(zip(by, key))
            row["n"] = len(sub)
            for m in metrics:
                x = sub[m].to_numpy(dtype=float)
                mean = float(np.mean(x))
                half = float(stats.t.ppf(0.5 + level / 2, len(x) - 1) * stats.sem(x)) if len(x) > 1 else float("nan")
                row[m] = mean
                row[f"{m}_ci"] = half
            rows.append(row)
        return pd.DataFrame(rows)

    def curve(self, name: str) -> tuple[np.ndarray | None, np.ndarray]:
        """``(steps [T] or None, values [N, T, ...])`` of a curve metric."""
        if name not in self.metrics:
            raise ValueError(f"unknown metric '{name}'; metrics are {list(self.metrics)}")
        return self.step_axes.get(name), self.metrics[name]

    def metric(self, name: str, **conditions: Any) -> np.ndarray:
        """A metric's values, optionally for the rows matching ``conditions`` (see :meth:`select`)."""
        r = self.select(**conditions) if conditions else self
        if name not in r.metrics:
            raise ValueError(f"unknown metric '{name}'; metrics are {list(r.metrics)}")
        return r.metrics[name]

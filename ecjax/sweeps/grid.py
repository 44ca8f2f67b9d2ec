"""Named grid axes and their cartesian product.

A grid is a product of *blocks*; a block is one axis, or several axes zipped
together (same length, varied jointly).  Axis values may be scalars (α, σ, a
learning rate) or arrays (a state map α(s) per grid point), with an optional
label per value for the table::

    grid(alpha=np.linspace(0, 1, 101), delta=[0.01, 0.1])           # 202 points
    grid(zipped(alpha=maps, alpha_name=...), criterion=[0, 1, 2])   # zip, then product
"""

from __future__ import annotations

import dataclasses
import hashlib
from typing import Any, Mapping, Sequence

import numpy as np

from ecjax import _checks


@dataclasses.dataclass(frozen=True)
class Axis:
    """One named axis: ``values[K, ...]`` and optional ``labels[K]``."""

    name: str
    values: np.ndarray
    labels: tuple[str, ...] | None = None

    def __len__(self) -> int:
        return self.values.shape[0]

    @property
    def is_scalar(self) -> bool:
        return self.values.ndim == 1


def _by_shape(values: np.ndarray) -> dict[str, Any]:
    """A big array axis described by its shape, and its per-point constants when every map is one."""
    flat = values.reshape(len(values), -1)
    const = values.dtype.kind in "fiub" and flat.shape[1] > 0 and bool((flat == flat[:, :1]).all())
    return {"shape": list(values.shape), "dtype": str(values.dtype),
            "constants": flat[:, 0].tolist() if const else None}


def from_description(desc: Mapping[str, Any]) -> np.ndarray:
    """The values of an axis described by :func:`_by_shape`, as a read-only view of its shape.

    Constant maps come back exactly; other maps as NaN, so that nothing reads a number that was
    not stored (the table's label or index column says which point a row is).
    """
    shape = tuple(desc["shape"])
    fill = np.asarray(desc["constants"]) if desc.get("constants") is not None else np.full(shape[0], np.nan)
    dtype = desc.get("dtype", "float64") if desc.get("constants") is not None else "float64"
    return np.broadcast_to(fill.astype(dtype).reshape((shape[0],) + (1,) * (len(shape) - 1)), shape)


def axis(name: str, values: Any, labels: Sequence[str] | None = None) -> Axis:
    """Builds an :class:`Axis`, refusing empty axes and mismatched labels."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"argument 'name' (an axis name) must be a non-empty string; got {name!r}")
    vals = np.asarray(values)
    if vals.ndim == 0:
        vals = vals[None]
    if vals.shape[0] == 0:
        raise ValueError(f"grid axis '{name}' is empty; give it at least one value")
    if not (np.issubdtype(vals.dtype, np.number) or vals.dtype == bool or vals.dtype.kind == "U"):
        raise ValueError(f"grid axis '{name}' must hold numbers (or strings, for a static field); got dtype {vals.dtype}")
    if labels is not None:
        labels = tuple(str(l) for l in labels)
        if len(labels) != vals.shape[0]:
            raise ValueError(f"argument 'labels': grid axis '{name}' has {vals.shape[0]} values but {len(labels)} labels")
        twice = _checks.repeated(labels)
        if twice:  # the table names points by their labels: two points of one label would be read as one
            raise ValueError(f"argument 'labels': grid axis '{name}' gives two values the label(s) {twice}; "
                             "label each value once")
    return Axis(name, vals, labels)


@dataclasses.dataclass(frozen=True)
class Zip:
    """Axes varied jointly: the i-th point takes the i-th value of each."""

    axes: tuple[Axis, ...]


def zipped(*axes: Axis, **named: Any) -> Zip:
    """Zips axes of equal length (``zipped(alpha=[...], lr=[...])``)."""
    all_axes = list(axes) + [a if isinstance(a, Axis) else axis(n, a) for n, a in named.items()]
    if not all_axes:
        raise ValueError("zipped() needs at least one axis")
    lengths = {a.name: len(a) for a in all_axes}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"arguments of zipped() (axes zipped together) must have equal lengths; got {lengths}")
    return Zip(tuple(all_axes))


@dataclasses.dataclass(frozen=True)
class Grid:
    """A cartesian product of blocks (each block one axis or a :class:`Zip`)."""

    blocks: tuple[tuple[Axis, ...], ...]

    @property
    def axes(self) -> tuple[Axis, ...]:
        return tuple(a for b in self.blocks for a in b)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.axes)

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(len(b[0]) for b in self.blocks)

    @property
    def size(self) -> int:
        return int(np.prod(self.shape)) if self.blocks else 1

    def indices(self) -> dict[str, np.ndarray]:
        """``{axis name: [size] index into that axis}``, product order (last block fastest)."""
        if not self.blocks:
            return {}
        mesh = np.meshgrid(*[np.arange(n) for n in self.shape], indexing="ij")
        out = {}
        for b, idx in zip(self.blocks, mesh):
            for a in b:
                out[a.name] = idx.ravel()
        return out

    def points(self) -> dict[str, np.ndarray]:
        """``{axis name: [size, ...] values}`` for every grid point."""
        return {a.name: a.values[self.indices()[a.name]] for a in self.axes}

    def describe(self) -> dict[str, Any]:
        """A JSON-able description (for results metadata)."""
        return {
            "blocks": [[a.name for a in b] for b in self.blocks],
            "axes": {
                a.name: {
                    # scalar axes always (a table is read back against them); big array axes by shape
                    "values": (a.values.tolist() if a.is_scalar or a.values.size <= 4096
                               else _by_shape(a.values)),
                    "labels": list(a.labels) if a.labels else None,
                }
                for a in self.axes
            },
            "size": self.size,
        }


def grid(*blocks: Axis | Zip, **axes: Any) -> Grid:
    """The product of the given axes / zipped groups, in order (keyword axes last)."""
    out: list[tuple[Axis, ...]] = []
    for b in blocks:
        if isinstance(b, Zip):
            out.append(b.axes)
        elif isinstance(b, Axis):
            out.append((b,))
        else:
            raise ValueError(f"grid() takes Axis or zipped(...) positionally; got {type(b).__name__}")
    out += [(axis(n, v),) for n, v in axes.items()]
    names = [a.name for b in out for a in b]
    dup = _checks.repeated(names)
    if dup:
        raise ValueError(f"grid axes must have distinct names; repeated: {dup}")
    return Grid(tuple(out))


def as_grid(g: Grid | Mapping[str, Any] | None) -> Grid:
    if g is None:
        return Grid(())
    if isinstance(g, Grid):
        return g
    if isinstance(g, Mapping):
        return grid(**g)
    raise ValueError(f"argument 'grid' must be a Grid or a mapping of axis name to values; got {type(g).__name__}")


def point_hash(names: Sequence[str], values: Sequence[np.ndarray]) -> int:
    """A stable 31-bit hash of one grid point (axis names and float64/int64 value bytes).

    Stable across processes, machines and batch compositions: an agent's key
    depends on what it is, never on where it sits in a batch.
    """
    h = hashlib.blake2b(digest_size=8)
    for n, v in sorted(zip(names, values), key=lambda t: t[0]):
        v = np.asarray(v)
        if v.dtype.kind == "U":
            h.update(f"{n}={v.item()};".encode())
            continue
        v = v.astype(np.int64) if (np.issubdtype(v.dtype, np.integer) or v.dtype == bool) else v.astype(np.float64)
        h.update(n.encode())
        h.update(b"=")
        h.update(np.ascontiguousarray(v).tobytes())
        h.update(b";")
    return int.from_bytes(h.digest()[:4], "little") & 0x7FFFFFFF

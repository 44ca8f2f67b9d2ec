"""Writing sweeps to ``results/<name>/``: a Parquet table, JSON metadata and a figure.

Every file is written atomically (a temporary file in the same folder, fsync,
rename), so no half-written file is ever readable as a result.  The metadata
carries the grid, the config, package versions, the git commit, the device and
the wall time, so a row can be traced back to the code that produced it.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import importlib.metadata
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any, Mapping

import jax
import numpy as np
import pandas as pd

from ecjax.sweeps.result import SweepResult

PACKAGES = ("ecjax", "jax", "jaxlib", "flax", "optax", "chex", "numpy", "scipy", "pandas", "pyarrow", "matplotlib", "gymnax",
            "brax", "mujoco", "mujoco-mjx")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


def package_versions() -> dict[str, str | None]:
    out = {}
    for p in PACKAGES:
        try:
            out[p] = importlib.metadata.version(p)
        except importlib.metadata.PackageNotFoundError:
            out[p] = None
    return out


def git_commit(path: str | os.PathLike = ".") -> dict[str, Any]:
    """``{"commit": sha or None, "dirty": bool or None}`` of the repository holding ``path``."""
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=path, capture_output=True, text=True, timeout=10)
        if sha.returncode != 0:
            return {"commit": None, "dirty": None}
        st = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=path, capture_output=True, text=True, timeout=10)
        return {"commit": sha.stdout.strip(), "dirty": bool(st.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


def device_info() -> dict[str, Any]:
    devs = jax.devices()
    return {
        "platform": devs[0].platform,
        "devices": [str(d) for d in devs],
        "device_kind": devs[0].device_kind,
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "x64": bool(jax.config.jax_enable_x64),
    }


def provenance() -> dict[str, Any]:
    """Versions, git commit, device, Python and the command line, for results metadata."""
    return {
        "versions": package_versions(),
        "git": git_commit(Path(__file__).resolve().parent),
        "device": device_info(),
        "python": sys.version.split()[0],
        "argv": sys.argv,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }


def describe(obj: Any, max_size: int = 256) -> Any:
    """A JSON-able description of a config pytree: small arrays as lists, big ones by shape and hash."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {"__type__": type(obj).__name__, **{f.name: describe(getattr(obj, f.name), max_size) for f in dataclasses.fields(obj)}}
    if isinstance(obj, Mapping):
        return {str(k): describe(v, max_size) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [describe(v, max_size) for v in obj]
    if isinstance(obj, (str, bool, int, float)) or obj is None:
        return obj
    if callable(obj):
        return f"<callable {getattr(obj, '__qualname__', repr(obj))}>"
    try:
        a = np.asarray(obj)
    except Exception:  # noqa: BLE001 - anything else is described by its repr
        return repr(obj)
    if a.dtype == object:
        return repr(obj)
    if a.size <= max_size:
        return a.tolist()
    return {"shape": list(a.shape), "dtype": str(a.dtype), "sha256": hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()}


def _atomic_write(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def save_json(obj: Any, path: str | os.PathLike) -> Path:
    """Writes ``obj`` as JSON to ``path`` atomically (for benchmark records and the like)."""
    path = Path(path)
    _atomic_write(path, lambda f: f.write(json.dumps(obj, indent=2, default=str).encode()))
    return path


def _table(result: SweepResult) -> pd.DataFrame:
    frame = result.to_frame()
    for k in result.curve_metrics:
        frame[k] = [np.asarray(v).tolist() for v in result.metrics[k]]
    return frame


def check_name(name: str) -> None:
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"argument 'name' must be a folder name of letters, digits, '_', '-' and '.'; got {name!r}")


def save(
    result: SweepResult,
    name: str,
    *,
    config: Any = None,
    root: str | os.PathLike = "results",
    figure: Any = None,
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Writes ``table.parquet``, ``metadata.json`` (and ``figure.png``) under ``root/name/``.

    Returns the folder.  ``extra`` is merged into the metadata (e.g. what the
    experiment concludes, or its own wall time).
    """
    check_name(name)
    out = Path(root) / name
    table = _table(result)
    meta = {
        "name": name,
        "rows": len(result),
        "grid": result.grid.describe(),
        "seeds": sorted(set(result.seeds.tolist())),
        "metrics": {k: list(v.shape[1:]) for k, v in result.metrics.items()},
        "step_axes": {k: v.tolist() for k, v in result.step_axes.items()},
        "timing": result.timing,
        "config": describe(config),
        **provenance(),
        **(dict(extra) if extra else {}),
    }
    _atomic_write(out / "table.parquet", lambda f: table.to_parquet(f, index=False))
    _atomic_write(out / "metadata.json", lambda f: f.write(json.dumps(meta, indent=2, default=str).encode()))
    if figure is not None:
        _atomic_write(out / "figure.png", lambda f: figure.savefig(f, format="png", dpi=130, bbox_inches="tight"))
    return out


def load(path: str | os.PathLike) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Reads back ``(table, metadata)`` from a folder written by :func:`save`."""
    path = Path(path)
    if not (path / "table.parquet").is_file() or not (path / "metadata.json").is_file():
        raise ValueError(f"argument 'path': {path} holds no sweep results (table.parquet and metadata.json)")
    table = pd.read_parquet(path / "table.parquet")
    meta = json.loads((path / "metadata.json").read_text())
    return table, meta

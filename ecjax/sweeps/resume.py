"""Finished chunks on disk, so that a killed sweep picks up where it stopped.

A sweep given ``resume=DIR`` writes each finished chunk to ``DIR/chunks/`` atomically (temporary file,
fsync, rename: a file either is there whole or not at all) and records in ``DIR/sweep.json`` the
sweep's fingerprint: a hash of the run function, the config, the grid, the seeds and the settings
that change numbers, with the package versions.  Running the same sweep again loads the finished
chunks and runs only the rest, with the chunk widths recorded the first time (results then match an
uninterrupted run).  A sweep with a different fingerprint refuses to mix with the old chunks unless
told to start over (``restart=True``).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from ecjax.sweeps.store import _atomic_write, describe, package_versions


def fingerprint(run, config, grid_description, seeds, settings: dict[str, Any]) -> dict[str, Any]:
    return {
        "run": f"{getattr(run, '__module__', '?')}.{getattr(run, '__qualname__', repr(run))}",
        "config": describe(config),
        "grid": grid_description,
        "seeds": [int(s) for s in seeds],
        "settings": settings,
        "packages": package_versions(),
    }


def _sha(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


class ChunkStore:
    """The finished chunks of one sweep under ``path`` (see the module docstring)."""

    def __init__(self, path: str | os.PathLike, fp: dict[str, Any], restart: bool = False, writer: bool = True):
        self.path = Path(path)
        self.chunks = self.path / "chunks"
        self.manifest = self.path / "sweep.json"
        self.sha = _sha(fp)
        self.writer = writer  # in a multi-process sweep only process 0 writes; the others read
        old = json.loads(self.manifest.read_text()) if self.manifest.exists() else None
        if old is not None and old.get("sha") != self.sha:
            if not restart:
                raise ValueError(
                    f"argument 'resume': {self.path} holds chunks of a different sweep (fingerprint "
                    f"{old.get('sha', '?')[:12]}, this one {self.sha[:12]}: run, config, grid, seeds, settings "
                    "or package versions changed); pass restart=True to discard them and start over")
            for f in self.chunks.glob("*.npz") if writer else ():
                f.unlink()
            old = None
        self.widths: dict[str, int] = dict(old.get("widths", {})) if old else {}
        self.fp = fp
        # Leftover temporaries of a killed run are never results: remove them.
        for f in self.chunks.glob(".*.tmp") if writer else ():
            f.unlink()
        self._write_manifest()

    def _write_manifest(self) -> None:
        if not self.writer:
            return
        body = {"sha": self.sha, "widths": self.widths, "fingerprint": self.fp}
        _atomic_write(self.manifest, lambda f: f.write(json.dumps(body, indent=1, default=str).encode()))

    def width(self, group: int) -> int | None:
        return self.widths.get(str(group))

    def set_width(self, group: int, width: int) -> None:
        if self.widths.get(str(group)) != width:
            self.widths[str(group)] = int(width)
            self._write_manifest()

    def _file(self, group: int, start: int, width: int) -> Path:
        return self.chunks / f"g{group:04d}-s{start:08d}-w{width}.npz"

    def load(self, group: int, start: int, width: int) -> dict[str, np.ndarray] | None:
        f = self._file(group, start, width)
        if not f.exists():
            return None
        with np.load(f, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}

    def save(self, group: int, start: int, width: int, flat: dict[str, np.ndarray]) -> None:
        if not self.writer:
            return

        def write(f):
            buf = io.BytesIO()
            np.savez(buf, **flat)
            f.write(buf.getvalue())

        _atomic_write(self._file(group, start, width), write)

    def done(self) -> int:
        return len(list(self.chunks.glob("*.npz")))

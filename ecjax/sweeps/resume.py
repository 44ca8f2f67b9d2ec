"""Finished chunks on disk, so that a killed sweep picks up where it stopped.

A sweep given ``resume=DIR`` writes each finished chunk to ``DIR/chunks/`` atomically (temporary file,
fsync, rename: a file either is there whole or not at all) and records in ``DIR/sweep.json`` the
sweep's fingerprint: a hash of the run function, the config, the grid, the seeds and the settings
that change numbers, with the package versions.  Running the same sweep again loads the finished
chunks and runs only the rest, with the chunk widths recorded the first time (results then match an
uninterrupted run).  A sweep with a different fingerprint refuses to mix with the old chunks unless
told to start over (``restart=True``).

Each chunk file also carries its own identity: the sweep's fingerprint hash, its group, start row and
width, its arrays' names, shapes and dtypes, and a SHA-256 over their bytes (the ``__chunk__`` entry).
A chunk that fails any of these checks (truncated, edited, copied over another chunk's name, or left by
another sweep) is never used: a :class:`DamagedChunkWarning` names it, it is deleted and run again, so a
resumed sweep gives the bits of an uninterrupted one or runs longer, never a wrong answer.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import time
import warnings
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ecjax.sweeps.store import describe, package_versions, save_bytes


def fingerprint(run, config, grid_description, seeds, settings: dict[str, Any]) -> dict[str, Any]:
    return {
        "run": f"{getattr(run, '__module__', '?')}.{getattr(run, '__qualname__', repr(run))}",
        "config": describe(config),
        "grid": grid_description,
        "seeds": [int(s) for s in seeds],
        "settings": settings,
        "packages": package_versions(),
    }


_HEADER = "__chunk__"  # the npz entry holding a chunk's identity and checksum (JSON as uint8)
_CHUNK_FORMAT = 1
# A temporary chunk file untouched this long belongs to a killed writer; younger ones may be another
# sweep's write in progress on the same folder, and are left alone.
_STALE_TMP_S = 3600.0


class DamagedChunkWarning(UserWarning):
    """A finished chunk on disk failed its checks; it is not used and its agents are run again."""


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
        old = self._read_manifest(restart)
        if old is not None and old.get("sha") != self.sha:
            if not restart:
                raise ValueError(
                    f"argument 'resume': {self.path} holds chunks of a different sweep (fingerprint "
                    f"{old['sha'][:12]}, this one {self.sha[:12]}: run, config, grid, seeds, settings "
                    "or package versions changed); pass restart=True (--restart) to discard them and start over")
            for f in self.chunks.glob("*.npz") if writer else ():
                f.unlink()
            old = None
        self.widths: dict[str, int] = dict(old.get("widths", {})) if old else {}
        self.fp = fp
        # Leftover temporaries of a killed run are never results: remove them.
        now = time.time()
        for f in self.chunks.glob(".*.tmp") if writer else ():
            try:
                if now - f.stat().st_mtime > _STALE_TMP_S:
                    f.unlink()
            except FileNotFoundError:
                pass  # its writer renamed or removed it meanwhile
        self._write_manifest()

    def _read_manifest(self, restart: bool) -> dict[str, Any] | None:
        if not self.manifest.exists():
            return None
        try:
            old = json.loads(self.manifest.read_bytes())
            if not isinstance(old, dict) or not isinstance(old.get("sha"), str):
                raise ValueError("not a sweep manifest (no fingerprint 'sha')")
            widths = old.get("widths", {})
            if not isinstance(widths, dict) or not all(
                    type(w) is int and w >= 1 for w in widths.values()):  # noqa: E721 - bool is no width
                raise ValueError("its 'widths' is not a mapping of groups to chunk widths")
            return old
        except (OSError, ValueError) as e:
            if restart:  # discarded below with the chunks it describes
                return {"sha": None}
            raise ValueError(f"argument 'resume': {self.manifest} is damaged ({e}); its chunks cannot be trusted, "
                             "pass restart=True (--restart) to discard them and start over") from None

    def _write_manifest(self) -> None:
        if not self.writer:
            return
        body = {"sha": self.sha, "widths": self.widths, "fingerprint": self.fp}
        save_bytes(json.dumps(body, indent=1, default=str).encode(), self.manifest)

    def width(self, group: int) -> int | None:
        return self.widths.get(str(group))

    def set_width(self, group: int, width: int) -> None:
        if self.widths.get(str(group)) != width:
            self.widths[str(group)] = int(width)
            self._write_manifest()

    def _file(self, group: int, start: int, width: int) -> Path:
        return self.chunks / f"g{group:04d}-s{start:08d}-w{width}.npz"

    def exists(self, group: int, start: int, width: int) -> bool:
        """Whether a file stands under the chunk's name (cheap; :meth:`load` verifies it)."""
        return self._file(group, start, width).exists()

    def load(self, group: int, start: int, width: int) -> dict[str, np.ndarray] | None:
        """The chunk's arrays, or None if it is not on disk or fails its checks (then it is run again)."""
        f = self._file(group, start, width)
        if not f.exists():
            return None
        try:
            with np.load(f, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
            why = self._check(arrays, group, start, width)
        except FileNotFoundError:
            return None  # removed meanwhile (another process found it damaged)
        except Exception as e:  # noqa: BLE001 - whatever stops it reading (truncation, a bad zip) means rerun
            why = f"it cannot be read ({type(e).__name__}: {e})"
        if why is None:
            return arrays
        warnings.warn(f"resume chunk {f}: {why}; it is not used, and its agents are run again",
                      DamagedChunkWarning, stacklevel=2)
        if self.writer:
            f.unlink(missing_ok=True)
        return None

    def _check(self, arrays: dict[str, np.ndarray], group: int, start: int, width: int) -> str | None:
        """What is wrong with a chunk read back, or None if it is this sweep's chunk, whole."""
        if _HEADER not in arrays:
            return "it carries no identity and checksum (written by an older ecjax, or not by a sweep)"
        try:
            head = json.loads(arrays.pop(_HEADER).tobytes())
        except ValueError as e:
            return f"its identity record is not readable ({e})"
        if not isinstance(head, dict) or head.get("format") != _CHUNK_FORMAT:
            return "its identity record is not one this ecjax writes"
        if head.get("sweep") != self.sha:
            return (f"it belongs to another sweep (fingerprint {str(head.get('sweep'))[:12]}, this one "
                    f"{self.sha[:12]})")
        where = {"group": group, "start": start, "width": width}
        said = {k: head.get(k) for k in where}
        if said != where:
            return f"it holds another chunk ({said}, this file's name says {where})"
        layout = _layout(arrays)
        if layout != head.get("arrays"):
            return f"its arrays ({layout}) are not those it lists ({head.get('arrays')})"
        if _digest(arrays) != head.get("sha256"):
            return "its arrays do not match their SHA-256 (the file was changed after it was written)"
        return None

    def save(self, group: int, start: int, width: int, flat: Mapping[str, np.ndarray]) -> None:
        if not self.writer:
            return
        if _HEADER in flat:
            raise ValueError(f"a sweep metric may not be named {_HEADER!r} (the resume chunks' own record)")
        arrays = {k: np.asarray(v) for k, v in flat.items()}
        head = {"format": _CHUNK_FORMAT, "sweep": self.sha, "group": int(group), "start": int(start),
                "width": int(width), "arrays": _layout(arrays), "sha256": _digest(arrays)}
        record = np.frombuffer(json.dumps(head).encode(), dtype=np.uint8)

        buf = io.BytesIO()
        np.savez(buf, **arrays, **{_HEADER: record})
        save_bytes(buf.getvalue(), self._file(group, start, width))

    def done(self) -> int:
        return len(list(self.chunks.glob("*.npz")))


def _layout(arrays: Mapping[str, np.ndarray]) -> list[list[Any]]:
    return [[k, list(arrays[k].shape), arrays[k].dtype.str] for k in sorted(arrays)]


def _digest(arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 over the arrays' names, dtypes, shapes and bytes, in name order."""
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(json.dumps([k, a.dtype.str, list(a.shape)]).encode())
        h.update(a.tobytes())
    return h.hexdigest()

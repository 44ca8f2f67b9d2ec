"""Writing sweeps to ``results/<name>/``: a Parquet table, JSON metadata, a figure and a manifest.

A results folder is whole or absent.  :func:`save` writes every file into a hidden temporary sibling
(``root/.name.tmp-XXXXXXXX``), fsyncs them, writes ``manifest.json`` last (each file's size and SHA-256)
and only then renames the folder into place.  An existing folder is replaced only when asked
(``overwrite=True``), by renaming it aside first, so no old file stays beside the new ones.  A save
killed part-way leaves hidden ``.name.tmp-*`` / ``.name.old-*`` siblings; :func:`load` never reads them
as results, and nothing deletes them on its own, since an ``.old`` one may hold the only copy of the
previous result.  :func:`load` checks every listed file against the manifest before it reads any, so a
damaged or edited folder is refused, not read.  The metadata carries the grid, the config, package
versions, the git commit, the device and the wall time, so a row can be traced back to the code that
produced it.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import errno
import hashlib
import importlib.metadata
import io
import json
import os
import types
import platform
import re
import secrets
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path, PurePosixPath
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from ecjax.sweeps import agents as agents_of
from ecjax.sweeps.grid import Axis, Grid, from_description
from ecjax.sweeps import result as result_of
from ecjax.sweeps.result import SweepResult

PACKAGES = ("ecjax", "jax", "jaxlib", "flax", "optax", "chex", "numpy", "scipy", "pandas", "pyarrow", "matplotlib", "gymnax",
            "brax", "mujoco", "mujoco-mjx")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
MANIFEST = "manifest.json"
FORMAT, VERSION = "ecjax-results", 1
# A killed save's siblings (".NAME.tmp-XXXXXXXX", ".NAME.old-XXXXXXXX"): never results.
_LEFTOVER = re.compile(r"^\..+\.(tmp|old)-[A-Za-z0-9_]+$")
_SUFFIX_LEN = len("..tmp-") + 8  # what a save adds to NAME for its temporary sibling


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
    import jax  # here, where results are written: reading them (ecjax show, plot, report) does not start JAX

    from ecjax import host

    devs = jax.devices()
    return {
        "platform": devs[0].platform,
        "devices": [str(d) for d in devs],
        "device_kind": devs[0].device_kind,
        "cpu_model": host.cpu_model(),
        "cpu_count": os.cpu_count(),
        "usable_cores": host.cpu_cores(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "x64": bool(jax.config.jax_enable_x64),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),  # they can change the compiled code and its rounding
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


def describe(obj: Any, max_size: int = 256, _depth: int = 0) -> Any:
    """A JSON-able description of a config pytree: small arrays as lists, big ones by shape and hash.

    Deterministic across processes (a resume fingerprint compares it): other objects, such as an
    environment instance, are described by their class and their attributes, never by a repr that
    holds a memory address.
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {"__type__": type(obj).__name__,
                **{f.name: describe(getattr(obj, f.name), max_size, _depth) for f in dataclasses.fields(obj)}}
    if isinstance(obj, Mapping):
        return {str(k): describe(v, max_size, _depth) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [describe(v, max_size, _depth) for v in obj]
    if isinstance(obj, (str, bool, int, float)) or obj is None:
        return obj
    if isinstance(obj, (bytes, bytearray)):
        return {"bytes": len(obj), "sha256": hashlib.sha256(obj).hexdigest()}
    if isinstance(obj, types.ModuleType):
        return f"<module {obj.__name__}>"
    if isinstance(obj, type) or callable(obj):
        kind = "class" if isinstance(obj, type) else "callable"
        return f"<{kind} {getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', repr(obj))}>"
    try:
        a = np.asarray(obj)
    except Exception:  # noqa: BLE001 - anything else is described as an object
        a = None
    if a is None or a.dtype == object:
        return _describe_object(obj, max_size, _depth)
    if a.size <= max_size:
        return a.tolist()
    return {"shape": list(a.shape), "dtype": str(a.dtype), "sha256": hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()}


def _describe_object(obj: Any, max_size: int, depth: int) -> dict[str, Any]:
    """``{"__object__": module.Class, attribute: description, ...}``, attributes to a depth of 3."""
    out: dict[str, Any] = {"__object__": f"{type(obj).__module__}.{type(obj).__qualname__}"}
    state = getattr(obj, "__dict__", None)
    if depth < 3 and isinstance(state, dict):
        out.update({k: describe(v, max_size, depth + 1) for k, v in sorted(state.items()) if not k.startswith("__")})
    return out


def _fsync_dir(path: Path) -> None:
    """Makes a folder's entries (new files, renames) durable, as fsync does for a file's bytes."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _umask() -> int:
    """The process's umask, read without changing it (os.umask would, for a moment, for every thread)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    return 0o022


def _atomic_write(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(fd, 0o666 & ~_umask())  # the mode a plain open() gives, not mkstemp's owner-only one
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def save_bytes(data: bytes, path: str | os.PathLike) -> Path:
    """Writes ``data`` to ``path`` atomically: the file is the old one or the new one whole, never a part."""
    path = Path(path)
    _atomic_write(path, lambda f: f.write(data))
    return path


def save_json(obj: Any, path: str | os.PathLike) -> Path:
    """Writes ``obj`` as JSON to ``path`` atomically (for benchmark records and the like)."""
    path = Path(path)
    _atomic_write(path, lambda f: f.write(json.dumps(obj, indent=2, default=str).encode()))
    return path



# ------------------------------------------------------------------------------------------ the table
def _dense(x: np.ndarray) -> pa.Array:
    """``[M, d1, ..., dk]`` as M nested lists, built on the array's own buffer (no Python objects)."""
    x = np.ascontiguousarray(x)
    arr = pa.array(x.reshape(-1))
    for i in range(x.ndim - 1, 0, -1):  # innermost first; counted from the shape, so empty axes keep their rows
        arr = _lists(np.arange(int(np.prod(x.shape[:i])) + 1, dtype=np.int64) * x.shape[i], arr)
    return arr


def _ragged(rows: list[np.ndarray]) -> pa.Array:
    """One list per row for rows of different lengths (a curve whose length a static axis sets)."""
    if any(r.ndim == 0 for r in rows):
        raise ValueError("a curve metric holds a scalar in some rows and an array in others; it cannot be tabled")
    offsets = np.zeros(len(rows) + 1, np.int64)
    np.cumsum([r.shape[0] for r in rows], out=offsets[1:])
    if len({r.shape[1:] for r in rows}) <= 1:
        values = _dense(np.concatenate(rows) if rows else np.zeros((0,)))
    else:  # inner lengths differ too: one level down, row by row (rare, and small)
        values = _ragged([np.asarray(x) for r in rows for x in r])
    return _lists(offsets, values)


def _lists(offsets: np.ndarray, values: pa.Array) -> pa.Array:
    # 32-bit offsets (Parquet's usual list type) unless the values outgrow them
    if offsets[-1] < 2**31 - 1:
        return pa.ListArray.from_arrays(pa.array(offsets.astype(np.int32)), values)
    return pa.LargeListArray.from_arrays(pa.array(offsets), values)


def _table(result: SweepResult) -> pa.Table:
    """The results as an Arrow table: axis columns, ``seed``, scalar metrics, curves as nested lists.

    Curves are built straight from the metric arrays' buffers, so the table costs about the data's
    bytes (Python lists of floats would cost several times that for a big sweep).  ``pd.read_parquet``
    gives each curve cell back as an array (nested ones as object arrays of arrays), as before.
    """
    cols: dict[str, Any] = {**result.id_columns(), KEY_HASH: result.key_hash}
    names = [*cols, *result.metrics]
    arrays = set(result.array_metrics)
    cols.update({k: v for k, v in result.metrics.items() if k not in arrays})
    table = pa.Table.from_pandas(pd.DataFrame(cols), preserve_index=False)
    for k in result.array_metrics:
        v = result.metrics[k]
        col = _ragged([np.asarray(r) for r in v]) if v.dtype == object else _dense(v)
        table = table.add_column(names.index(k), k, col)
    return table


# -------------------------------------------------------------------------------------------- checks
def check_name(name: str) -> None:
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"argument 'name' must be a folder name of letters, digits, '_', '-' and '.'; got {name!r}")


def _exists_error(out: Path) -> ValueError:
    return ValueError(f"argument 'name': {out} already exists; pass overwrite=True (--overwrite) to replace it")


def check_writable(root: str | os.PathLike, name: str, *, overwrite: bool = False) -> None:
    """Refuses, before a long sweep, a results folder that :func:`save` could not write at its end.

    Checks the name, that the name fits the filesystem with the temporary prefix and suffix a save
    adds, that ``root`` can be created and written (a probe file is created and removed; folders
    created for the check are removed again), and that ``root/name`` does not exist unless
    ``overwrite``.  Raises ``ValueError`` naming ``name`` or ``root`` (``--out``) and the OS's reason.
    """
    check_name(name)
    root = Path(root)
    out = root / name
    if os.path.lexists(out) and not overwrite:
        raise _exists_error(out)
    made = []
    try:
        for p in [*reversed(root.parents), root]:
            if not os.path.lexists(p):
                p.mkdir()
                made.append(p)
        if not root.is_dir():
            raise ValueError(f"argument 'root' (--out): {root} is not a folder")
        limit = os.pathconf(root, "PC_NAME_MAX")
        if len(os.fsencode(name)) + _SUFFIX_LEN > limit:
            raise ValueError(f"argument 'name': {name[:24]!r}… ({len(os.fsencode(name))} bytes) is too long for the "
                             f"filesystem of {root} (at most "
                             f"{limit - _SUFFIX_LEN} bytes, {limit} less the {_SUFFIX_LEN} a save's temporary name adds)")
        fd, probe = tempfile.mkstemp(prefix=f".{name}.probe-", dir=root)
        try:
            os.write(fd, b"ecjax")
            os.fsync(fd)
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as e:
        raise ValueError(f"argument 'root' (--out): {root} cannot be written ({e.strerror or e})") from e
    finally:
        for p in reversed(made):
            try:
                p.rmdir()
            except OSError:
                pass


# ---------------------------------------------------------------------------------------- manifests
def _file_digest(path: Path) -> tuple[int, str]:
    h = hashlib.sha256()
    size = 0
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            h.update(block)
            size += len(block)
    return size, h.hexdigest()


def _listed_files(folder: Path) -> list[str]:
    """Every plain file under ``folder`` (but the manifest), as sorted '/'-separated relative paths."""
    out = []
    for dirpath, dirnames, filenames in os.walk(folder):
        dirnames.sort()
        for fn in filenames:
            p = Path(dirpath) / fn
            rel = p.relative_to(folder).as_posix()
            if rel != MANIFEST and p.is_file() and not p.is_symlink():
                out.append(rel)
    return sorted(out)


def _self_digest(manifest: Mapping[str, Any]) -> str:
    """SHA-256 of the manifest's content, so that an edited manifest is caught, not only edited files."""
    body = {k: manifest.get(k) for k in ("format", "version", "files")}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def write_manifest(folder: str | os.PathLike) -> dict[str, Any]:
    """Writes ``folder/manifest.json``: every file in the folder with its size and SHA-256.

    :func:`save` calls this last, so a folder with a manifest was written whole.  Call it yourself
    only for a folder written by other means whose files you trust as they are (it vouches for them).
    Returns the manifest.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"argument 'folder': {folder} is not a folder")
    files = {}
    for rel in _listed_files(folder):
        size, sha = _file_digest(folder / rel)
        files[rel] = {"bytes": size, "sha256": sha}
    manifest = {"format": FORMAT, "version": VERSION, "files": files}
    manifest["manifest_sha256"] = _self_digest(manifest)
    _atomic_write(folder / MANIFEST, lambda f: f.write(json.dumps(manifest, indent=1).encode()))
    return manifest


def _leftover_hint(path: Path) -> str:
    olds = sorted(path.parent.glob(f".{path.name}.old-*")) if path.name else []
    if not olds:
        return ""
    return (f"; a save to it was interrupted and {olds[0].name} beside it may hold the previous result "
            f"(rename it back to {path.name}: load() then checks it whole)")


def _read_manifest(path: Path) -> dict[str, Any]:
    if _LEFTOVER.match(path.name):
        raise ValueError(f"argument 'path': {path} is the leftover of an interrupted save, not a result")
    if not path.is_dir():
        raise ValueError(f"argument 'path': {path} is not a results folder (no such folder){_leftover_hint(path)}")
    man = path / MANIFEST
    if not man.is_file():
        raise ValueError(f"argument 'path': {path} has no {MANIFEST} (the list of its files and their checksums): "
                         "it was not written whole by save(), or by an older ecjax; write_manifest() vouches for a "
                         "folder whose files you trust")
    try:
        manifest = json.loads(man.read_bytes())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: {MANIFEST} is not readable JSON ({e}); the folder is damaged or was edited") from None
    files = manifest.get("files") if isinstance(manifest, dict) else None
    ok = (isinstance(files, dict) and manifest.get("format") == FORMAT
          and isinstance(manifest.get("version"), int) and all(
              isinstance(e, dict) and isinstance(e.get("bytes"), int) and isinstance(e.get("sha256"), str)
              for e in files.values()))
    if not ok:
        raise ValueError(f"{path}: {MANIFEST} is not an ecjax results manifest (format {FORMAT!r}, a size and "
                         "sha256 per file); the folder is damaged or was edited")
    if manifest.get("manifest_sha256") != _self_digest(manifest):
        raise ValueError(f"{path}: {MANIFEST} does not match its own checksum (manifest_sha256); the folder is "
                         "damaged or was edited")
    if manifest["version"] > VERSION:
        raise ValueError(f"{path}: {MANIFEST} has format version {manifest['version']}; this ecjax reads up to "
                         f"{VERSION} (a newer ecjax wrote it)")
    for rel in files:
        parts = PurePosixPath(rel).parts
        if not parts or PurePosixPath(rel).is_absolute() or ".." in parts:
            raise ValueError(f"{path}: {MANIFEST} lists {rel!r}, which is not a file inside the folder")
    return manifest


def _check_file(path: Path, rel: str, entry: Mapping[str, Any], keep: bool) -> bytes | None:
    """Checks one listed file against its manifest entry; returns its bytes if ``keep`` (read once)."""
    f = path / rel
    damaged = "the folder is damaged or was edited"
    if not f.is_file():
        raise ValueError(f"{path}: {rel} is listed in its manifest but missing; {damaged}")
    size = f.stat().st_size
    if size != entry["bytes"]:
        raise ValueError(f"{path}: {rel} does not match its manifest (size {size} bytes, listed {entry['bytes']}); "
                         f"{damaged}")
    if keep:
        data = f.read_bytes()
        size, sha = len(data), hashlib.sha256(data).hexdigest()
    else:
        data = None
        size, sha = _file_digest(f)
    if size != entry["bytes"] or sha != entry["sha256"]:
        raise ValueError(f"{path}: {rel} does not match its manifest (sha256 {sha[:16]}…, listed "
                         f"{entry['sha256'][:16]}…); {damaged}")
    return data


def _verify(path: Path, keep: tuple[str, ...] = (), also: Callable[[str], bool] | None = None
            ) -> tuple[dict[str, Any], dict[str, bytes]]:
    """The manifest, and the checked bytes of the files in ``keep`` (and of those ``also`` accepts)."""
    manifest = _read_manifest(path)
    files = manifest["files"]
    missing = [k for k in keep if k not in files]
    if missing:
        raise ValueError(f"argument 'path': {path} holds no sweep results (its manifest lists no {', '.join(missing)})")
    kept = {}
    for rel, entry in files.items():
        data = _check_file(path, rel, entry, rel in keep or (also is not None and also(rel)))
        if data is not None:
            kept[rel] = data
    return manifest, kept


def _identity(path: Path) -> tuple[int, int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def _verify_stable(path: Path, keep: tuple[str, ...] = (), tries: int = 5, also: Callable[[str], bool] | None = None
                   ) -> tuple[dict[str, Any], dict[str, bytes]]:
    """:func:`_verify`, read again if a save replaced the folder meanwhile.

    An overwrite renames a whole new folder into place, so a reader can start on the old folder and
    find the new one (or, between the two renames, none) half-way: a mix that is refused, or a file
    gone from under it.  If the folder at ``path`` is another one after the read (or a file vanished),
    the read is repeated; what is returned always comes from one folder that matched its manifest.
    """
    for _ in range(tries):
        before = _identity(path)
        try:
            out = _verify(path, keep, also)
        except (ValueError, FileNotFoundError) as e:
            if before is not None and _identity(path) == before and not isinstance(e, FileNotFoundError):
                raise
            if before is None and _identity(path) is None:
                raise
            continue
        if _identity(path) == before:
            return out
    raise ValueError(f"argument 'path': {path} kept changing while it was read (saves to it in progress); "
                     "read it again when they are done")


def verify(path: str | os.PathLike) -> dict[str, Any]:
    """Checks every file a results folder's manifest lists (present, size, SHA-256); returns the manifest.

    Raises ``ValueError`` naming the folder and the file at the first one missing or changed.  Files the
    manifest does not list (e.g. a plot drawn later) are not part of the result and are not checked.
    """
    return _verify_stable(Path(path))[0]


# ---------------------------------------------------------------------------------------- save, load
def _token() -> str:
    return secrets.token_hex(4)  # 8 characters, as mkdtemp's; _SUFFIX_LEN counts on it


def _write_new(path: Path, write) -> None:
    """Writes a new file in the (private, temporary) folder and fsyncs it."""
    with open(path, "xb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())


def _taken(e: OSError) -> bool:
    """A rename refused because the target name is taken."""
    return e.errno in (errno.EEXIST, errno.ENOTEMPTY, errno.EISDIR, errno.ENOTDIR)


def _put_back(old: Path, out: Path) -> Path | None:
    """Renames the old result back to ``out`` if nothing took its place; returns what is left aside."""
    if not os.path.lexists(out):
        os.rename(old, out)
        return None
    return old


def _publish(out: Path, fill, overwrite: bool) -> None:
    """Fills a temporary sibling of ``out``, writes its manifest last, then renames it into place.

    With ``overwrite`` an existing ``out`` is first renamed aside and deleted only once the new folder
    is in place, so at every instant ``out`` is absent, the old result whole, or the new one whole.
    If the second rename fails, the old folder is renamed back; if it failed because another save's
    folder took the name in between, the one moved aside is superseded and this save tries again.
    """
    root = out.parent
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=root))
    old = None
    try:
        os.chmod(tmp, 0o777 & ~_umask())  # the mode a plain mkdir gives, not mkdtemp's owner-only one
        try:
            fill(tmp)
            write_manifest(tmp)
            _fsync_dir(tmp)
        except OSError as e:
            where = Path(e.filename).name if getattr(e, "filename", None) else "a file"
            raise OSError(e.errno, f"saving {out}: writing {where} failed ({e.strerror or e}); nothing was "
                                   f"saved and {out} is as it was") from e
        for _ in range(8):  # concurrent saves to one name: each retry sees the folder another one left
            try:
                os.rename(tmp, out)  # fails if out exists (unless it is an empty folder: nothing lost then)
                break
            except OSError as e:
                if not _taken(e):
                    raise
                if not overwrite:
                    raise _exists_error(out) from None
            aside = root / f".{out.name}.old-{_token()}"
            try:
                os.rename(out, aside)
            except FileNotFoundError:
                continue  # another save moved it aside first: try again
            old = aside
            try:
                os.rename(tmp, out)
            except OSError as e:
                if _taken(e) and os.path.lexists(out):
                    # another save put its folder in place between our two renames: the result we moved
                    # aside is superseded either way, and ours tries again
                    shutil.rmtree(old, ignore_errors=True)
                    old = None
                    continue
                old = _put_back(old, out)
                raise
            except BaseException:
                old = _put_back(old, out)
                raise
            break
        else:
            raise OSError(errno.EBUSY, f"saving {out}: other saves kept replacing it; nothing was saved")
        _fsync_dir(root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
        _fsync_dir(root)


def save(
    result: SweepResult,
    name: str,
    *,
    config: Any = None,
    root: str | os.PathLike = "results",
    figure: Any = None,
    extra: Mapping[str, Any] | None = None,
    overwrite: bool = False,
) -> Path:
    """Writes ``table.parquet``, ``metadata.json`` (and ``figure.png``) and ``manifest.json`` as ``root/name/``.

    A result with kept agents (``sweep(keep=...)``) also gets ``agents/<part>.msgpack``, one flax msgpack
    checkpoint per part (:mod:`ecjax.sweeps.agents`), listed in the manifest like every other file.
    The folder appears whole or not at all (see the module docstring).  An existing ``root/name`` is
    refused before anything is written unless ``overwrite=True``; then it is replaced as a whole, so
    none of its old files (an old plot, say) stay beside the new ones.  Returns the folder.  ``extra``
    is merged into the metadata (e.g. what the experiment concludes, or its own wall time).
    """
    check_name(name)
    out = Path(root) / name
    if os.path.lexists(out) and not overwrite:
        raise _exists_error(out)
    table = _table(result)
    meta = {
        "name": name,
        "rows": len(result),
        "grid": result.grid.describe(),
        "seeds": sorted(set(result.seeds.tolist())),
        "metrics": {k: list(v.shape[1:]) for k, v in result.metrics.items()},
        "step_axes": {k: v.tolist() for k, v in result.step_axes.items()},
        "curves": result.curves,
        "timing": result.timing,
        "config": describe(config),
        **({"agents": {"rows": len(result), "parts": agents_of.layout(result.agents)}} if result.agents else {}),
        **provenance(),
    }
    clash = sorted(set(extra or {}) & (set(meta) | RESERVED))
    if clash:
        raise ValueError(f"argument 'extra': keys {clash} are ecjax's own metadata ({sorted(set(meta) | RESERVED)}), "
                         "which load reads back; give them other names")
    meta.update(extra or {})
    body = json.dumps(meta, indent=2, default=str).encode()

    def fill(folder: Path) -> None:
        _write_new(folder / "table.parquet", lambda f: pq.write_table(table, f))
        _write_new(folder / "metadata.json", lambda f: f.write(body))
        if figure is not None:
            _write_new(folder / "figure.png", lambda f: figure.savefig(f, format="png", dpi=130, bbox_inches="tight"))
        if result.agents:
            (folder / agents_of.FOLDER).mkdir()
        for part, tree in result.agents.items():  # one part in memory as bytes at a time
            _write_new(folder / agents_of.file_name(part), lambda f: f.write(agents_of.to_bytes(tree)))

    _publish(out, fill, overwrite)
    return out


def load_table(path: str | os.PathLike) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Reads back ``(table, metadata)`` from a folder written by :func:`save`, after checking it.

    Every file the manifest lists is checked first (see :func:`verify`); the table and metadata are
    parsed from the very bytes that were checked.  A damaged, edited or half-written folder raises
    ``ValueError`` naming the folder and the file.
    """
    path = Path(path)
    _, data = _verify_stable(path, keep=("table.parquet", "metadata.json"))
    table = pd.read_parquet(io.BytesIO(data["table.parquet"]))
    meta = json.loads(data["metadata.json"])
    return table, meta


def load(path: str | os.PathLike, agents: bool | Sequence[str] = True) -> SweepResult:
    """The :class:`SweepResult` saved in a folder (verified first, see :func:`load_table`).

    ``summary``, ``select``, ``curve``, ``value`` and ``to_long`` work as on the sweep's own result;
    ``timing`` is the stored one and ``metadata`` holds the rest of ``metadata.json`` (config,
    provenance).  The grid is rebuilt from the metadata and checked against the table's columns.
    Array-valued axes too large to be stored in the metadata come back as their index.

    ``agents``: the kept parts to read into ``result.agents`` (every leaf ``[N, ...]``, checked against
    the metadata): all (``True``), none (``False``: their files are still verified, not parsed), or
    the named ones.
    """
    path = Path(path)
    if not (isinstance(agents, bool) or (isinstance(agents, Sequence) and not isinstance(agents, str)
                                         and all(isinstance(a, str) for a in agents))):
        raise ValueError(f"argument 'agents' must be True, False or a list of part names; got {agents!r}")
    files = None if isinstance(agents, bool) else {agents_of.file_name(a) for a in agents}
    wanted = lambda rel: bool(agents) and (rel.startswith(agents_of.FOLDER + "/") if files is None else rel in files)
    _, data = _verify_stable(path, keep=("table.parquet", "metadata.json"), also=wanted)
    table, meta = pd.read_parquet(io.BytesIO(data["table.parquet"])), json.loads(data["metadata.json"])
    result = from_table(table, meta, where=str(path))
    result.agents = _agents(data, meta.get("agents"), agents, str(path), len(result))
    return result


def _agents(data: Mapping[str, bytes], desc: Any, which: bool | Sequence[str], where: str, rows: int) -> dict:
    """The kept parts asked for, parsed from their verified bytes and checked against the metadata."""
    parts = desc.get("parts") if isinstance(desc, Mapping) else None
    if desc is not None and (not isinstance(parts, Mapping) or desc.get("rows") != rows):
        raise ValueError(f"{where}: metadata.json's 'agents' does not describe {rows} rows of parts; the folder is "
                         "damaged or was edited")
    names = list(parts or {}) if which is True else [] if which is False else list(which)
    unknown = [n for n in names if n not in (parts or {})]
    if unknown:
        raise ValueError(f"argument 'agents': {where} keeps no part(s) {unknown}; it keeps {list(parts or {})}")
    out = {}
    for n in names:
        if agents_of.file_name(n) not in data:
            raise ValueError(f"{where}: metadata.json lists the agents' part {n!r}, but the manifest lists no "
                             f"{agents_of.file_name(n)}; the folder is damaged or was edited")
        out[n] = agents_of.from_bytes(data[agents_of.file_name(n)], n, parts[n], rows, where)
    return out


def from_table(table: pd.DataFrame, meta: Mapping[str, Any], where: str = "the table") -> SweepResult:
    """A :class:`SweepResult` from a saved table and its metadata (see :func:`load`)."""
    if not isinstance(meta.get("grid"), Mapping) or "blocks" not in meta["grid"] or "axes" not in meta["grid"]:
        raise ValueError(f"argument 'path': {where}/metadata.json has no grid description; it was not written by "
                         "ecjax.sweeps.save")
    g = _grid_of(meta["grid"])
    n_seeds = len(meta.get("seeds") or [0])
    if len(table) != g.size * n_seeds or "seed" not in table.columns:
        raise ValueError(f"argument 'path': {where}/table.parquet has {len(table)} rows, but its grid "
                         f"({g.size} points) x {n_seeds} seeds has {g.size * n_seeds}")
    index = {k: np.repeat(v, n_seeds) for k, v in g.indices().items()}
    axes = {a.name: a.values[index[a.name]] for a in g.axes}
    result = SweepResult(grid=g, axes=axes, seeds=table["seed"].to_numpy(np.int64),
                         key_hash=(table[KEY_HASH].to_numpy(np.int64) if KEY_HASH in table.columns
                                   else np.full(len(table), -1, np.int64)),
                         metrics={}, step_axes={k: np.asarray(v) for k, v in meta.get("step_axes", {}).items()},
                         timing=dict(meta.get("timing", {})), name=meta.get("name"), axis_index=index,
                         curves=dict(meta.get("curves", {})))
    for name, col in result.id_columns().items():  # what is read back is checked against the grid
        if name != "seed" and (name not in table.columns or not _same(table[name].to_numpy(), col)):
            raise ValueError(f"argument 'path': {where}/table.parquet's column '{name}' does not match the grid in "
                             "metadata.json (rows out of product order, or edited)")
    ids = set(result.id_columns()) | {KEY_HASH}
    result.metrics = {c: _column(table[c]) for c in table.columns if c not in ids}
    result.metadata = {k: v for k, v in meta.items() if k not in ("grid", "step_axes", "timing", "curves")}
    return result


#: Metadata keys :func:`save` writes (some only sometimes) and :func:`load` reads: ``extra`` may not use them.
RESERVED = frozenset({"name", "rows", "grid", "seeds", "metrics", "step_axes", "curves", "timing", "config", "agents"})
KEY_HASH = result_of.KEY_HASH  # the table column holding each row's grid-point hash (the one folded into its key)


def _grid_of(desc: Mapping[str, Any]) -> Grid:
    blocks = []
    for names in desc["blocks"]:
        block = []
        for n in names:
            a = desc["axes"][n]
            labels = tuple(a["labels"]) if a.get("labels") else None
            values = a["values"]
            if isinstance(values, Mapping):  # a big array axis, described by shape
                values = from_description(values)
            block.append(Axis(n, np.asarray(values), labels))
        blocks.append(tuple(block))
    return Grid(tuple(blocks))


def _same(stored: np.ndarray, expected: np.ndarray) -> bool:
    if stored.shape != expected.shape:
        return False
    if np.asarray(expected).dtype.kind in "fc":
        return bool(np.allclose(stored.astype(float), expected.astype(float), rtol=0, atol=0, equal_nan=True))
    return bool((stored.astype(str) == np.asarray(expected).astype(str)).all())


def _cell(v: Any) -> np.ndarray:
    """A Parquet list cell (nested lists come back as object arrays of arrays) as one array."""
    if isinstance(v, np.ndarray) and v.dtype == object:
        return np.stack([_cell(x) for x in v]) if len(v) else np.zeros((0,))
    return np.asarray(v)


def _column(col: pd.Series) -> np.ndarray:
    """A table column as a metric: ``[N]`` scalars, ``[N, T, ...]`` arrays, or ``[N]`` of arrays if ragged."""
    first = col.iloc[0] if len(col) else None
    if not isinstance(first, (np.ndarray, list)):
        return col.to_numpy()
    cells = [_cell(v) for v in col]
    if len({c.shape for c in cells}) == 1 and cells[0].dtype != object:
        return np.stack(cells)
    out = np.empty(len(cells), dtype=object)
    out[:] = cells
    return out

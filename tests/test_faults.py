"""Fault injection: a killed save, a full disk, read-only folders, damaged chunks and results, races.

Each test breaks something on purpose and checks that nothing wrong is ever read back as right: the
reader gets the old result whole, the new one whole, or a refusal that names the file.
"""

import errno
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import warnings
import zipfile
from pathlib import Path

import jax
import matplotlib
import numpy as np
import pandas as pd
import pytest

from ecjax.sweeps import DamagedChunkWarning, check_writable, load_table, save, sweep, verify, write_manifest
from ecjax.sweeps import store as store_mod

matplotlib.use("Agg")

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}


def run(cfg, key):
    """A learner that costs nothing: a curve and a scalar from the agent's key."""
    return {"curve": jax.random.normal(key, (6,)), "final": jax.random.uniform(key)}


def result(seeds):
    return sweep(run, None, None, seeds=seeds, progress=False)


def same_table(a: pd.DataFrame, b: pd.DataFrame) -> bool:
    if list(a.columns) != list(b.columns) or len(a) != len(b):
        return False
    return all(np.array_equal(np.stack(a[c].to_numpy()) if a[c].dtype == object else a[c].to_numpy(),
                              np.stack(b[c].to_numpy()) if b[c].dtype == object else b[c].to_numpy())
               for c in a.columns)


def siblings(root: Path, name: str = "x") -> list[str]:
    return sorted(p.name for p in root.iterdir() if p.name.startswith(f".{name}."))


def flip(path: Path, at: int) -> None:
    b = bytearray(path.read_bytes())
    b[at] ^= 1
    path.write_bytes(bytes(b))


@pytest.fixture(scope="module")
def old_new():
    return result([0, 1, 2]), result([5, 6, 7])


# ------------------------------------------------------------------------------ saves and overwrites
def test_an_existing_folder_is_refused_before_anything_is_written(tmp_path, old_new):
    old, new = old_new
    want = load_table(save(old, "x", root=tmp_path))[0]
    before = sorted(p.name for p in tmp_path.iterdir())
    for call in (lambda: save(new, "x", root=tmp_path), lambda: check_writable(tmp_path, "x")):
        with pytest.raises(ValueError, match=r"argument 'name'.*x already exists.*overwrite=True"):
            call()
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert same_table(load_table(tmp_path / "x")[0], want)


def test_an_overwrite_replaces_the_folder_whole_and_later_files_are_ignored(tmp_path, old_new):
    old, new = old_new
    out = save(old, "x", root=tmp_path)
    (out / "plot.png").write_bytes(b"drawn later, not part of the result")
    load_table(out)  # a file the manifest does not list is ignored
    save(new, "x", root=tmp_path, overwrite=True)
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "metadata.json", "table.parquet"]
    assert load_table(out)[1]["seeds"] == [5, 6, 7] and siblings(tmp_path) == []


def test_an_overwrite_whose_second_rename_fails_puts_the_old_result_back(tmp_path, old_new, monkeypatch):
    old, new = old_new
    out = save(old, "x", root=tmp_path)
    want = load_table(out)[0]
    real = os.rename
    moved = []

    def rename(src, dst):
        if len(moved) == 1:  # the old folder is aside: the rename of the new one into place fails, once
            moved.append("failed")
            raise OSError(errno.EIO, "simulated failure", str(src))
        if Path(src) == out:
            moved.append(dst)
        return real(src, dst)

    monkeypatch.setattr(os, "rename", rename)
    with pytest.raises(OSError):
        save(new, "x", root=tmp_path, overwrite=True)
    monkeypatch.undo()
    assert moved  # the failure did come between the two renames
    assert same_table(load_table(out)[0], want) and siblings(tmp_path) == []


CHILD_SAVE = """
import os, shutil, signal, sys
import jax
jax.config.update("jax_enable_x64", True)
from ecjax.sweeps import save, sweep
sys.path.insert(0, {tests!r})
from test_faults import run
root, n = sys.argv[1], int(sys.argv[2])
res = sweep(run, None, None, seeds=[5, 6, 7], progress=False)
calls = [0]
def hook(real):
    def f(*a, **k):
        calls[0] += 1
        if calls[0] == n:  # killed just before the n-th rename (or the removal of the old folder)
            os.kill(os.getpid(), signal.SIGKILL)
        return real(*a, **k)
    return f
os.rename, os.replace, shutil.rmtree = hook(os.rename), hook(os.replace), hook(shutil.rmtree)
save(res, "x", root=root, overwrite=True)
"""


def test_a_save_killed_at_any_of_its_renames_leaves_old_or_new_whole_never_a_mix(tmp_path, old_new, monkeypatch):
    old, new = old_new
    ref = tmp_path / "ref"
    want_old = load_table(save(old, "x", root=ref))[0]
    # How many renames (and removals) an overwrite makes: count them in this process.
    count = [0]
    for mod, fn in ((os, "rename"), (os, "replace"), (shutil, "rmtree")):
        real = getattr(mod, fn)
        monkeypatch.setattr(mod, fn, lambda *a, _r=real, **k: (count.__setitem__(0, count[0] + 1), _r(*a, **k))[1])
    want_new = load_table(save(new, "x", root=ref, overwrite=True))[0]
    monkeypatch.undo()
    assert count[0] >= 3
    roots = [tmp_path / f"kill{n}" for n in range(1, count[0] + 1)]
    for r in roots:
        save(old, "x", root=r)
    code = CHILD_SAVE.format(tests=str(Path(__file__).parent))
    procs = [subprocess.Popen([sys.executable, "-c", code, str(r), str(n)], env=ENV, stderr=subprocess.PIPE)
             for n, r in enumerate(roots, 1)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == -signal.SIGKILL, err.decode()[-2000:]
    seen = []
    for r in roots:
        try:
            table = load_table(r / "x")[0]
        except ValueError as e:  # refused: the old result must still be there whole, beside it
            assert "interrupted" in str(e), e
            olds = [r / s for s in siblings(r) if ".old-" in s]
            assert len(olds) == 1 and same_table(load_unchecked_name(olds[0]), want_old)
            seen.append("refused")
            continue
        seen.append("old" if same_table(table, want_old) else "new" if same_table(table, want_new) else "MIXED")
        for s in siblings(r):  # a killed save's leftovers are never read as results
            with pytest.raises(ValueError, match="leftover of an interrupted save"):
                load_table(r / s)
    # killed before the manifest: old; between the renames: refused; after the last one: new
    assert "MIXED" not in seen and {"old", "refused", "new"} <= set(seen), seen


def load_unchecked_name(folder: Path) -> pd.DataFrame:
    """A leftover folder's table, after verifying it (load refuses leftovers by their name)."""
    tmp = folder.parent / "renamed-back"
    shutil.copytree(folder, tmp)
    try:
        return load_table(tmp)[0]
    finally:
        shutil.rmtree(tmp)


# -------------------------------------------------------------------------- a full disk, read-only
def test_a_full_disk_mid_save_leaves_no_folder_and_the_old_one_intact(tmp_path, old_new, monkeypatch):
    old, new = old_new
    real = store_mod._write_new

    def write_new(path, write):
        if path.name == "metadata.json":  # the table went down, the next file finds the disk full
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return real(path, write)

    monkeypatch.setattr(store_mod, "_write_new", write_new)
    with pytest.raises(OSError, match=r"saving .*fresh.*metadata.json.*No space left") as e:
        save(new, "fresh", root=tmp_path)
    assert e.value.errno == errno.ENOSPC
    assert not any(tmp_path.iterdir())  # no folder under the name, no temporary
    monkeypatch.undo()
    out = save(old, "x", root=tmp_path)
    want = load_table(out)[0]
    monkeypatch.setattr(store_mod, "_write_new", write_new)
    with pytest.raises(OSError, match="No space left"):
        save(new, "x", root=tmp_path, overwrite=True)
    assert same_table(load_table(out)[0], want) and siblings(tmp_path) == []


@pytest.fixture
def tmpfs(tmp_path):
    """A small tmpfs mounted for the test (needs mount rights: root in a container, usually)."""
    mounted = []

    def mount(size: str, read_only: bool = False) -> Path:
        where = tmp_path / f"mnt{len(mounted)}"
        where.mkdir()
        opts = f"size={size}" + (",ro" if read_only else "")
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(where)], capture_output=True)
        if done.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here ({done.stderr.decode().strip() or done.returncode})")
        mounted.append(where)
        return where

    yield mount
    for where in mounted:
        subprocess.run(["umount", str(where)], check=False)


def test_a_really_full_disk_leaves_the_old_result_intact(tmpfs):
    disk = tmpfs("512k")
    small = sweep(run, None, None, seeds=[0, 1], progress=False)
    out = save(small, "x", root=disk)
    want = load_table(out)[0]
    big = sweep(lambda c, k: {"noise": jax.random.normal(k, (40_000,))}, None, None, seeds=[0, 1], progress=False)
    with pytest.raises(OSError, match=r"saving .*x.*No space left") as e:  # 640 kB of incompressible numbers
        save(big, "x", root=disk, overwrite=True)
    assert e.value.errno == errno.ENOSPC
    assert same_table(load_table(out)[0], want) and siblings(disk) == []


def test_a_read_only_root_is_refused_before_the_sweep(tmp_path, tmpfs):
    ro = tmpfs("64k", read_only=True)
    with pytest.raises(ValueError, match=r"argument 'root' \(--out\).*cannot be written \(Read-only file system\)"):
        check_writable(ro, "x")
    with pytest.raises(ValueError, match=r"argument 'root' \(--out\).*cannot be written"):
        check_writable(ro / "sub", "x")


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores permission bits (the read-only mount test covers it)")
def test_a_root_without_write_permission_is_refused(tmp_path):
    tmp_path.chmod(0o555)
    try:
        with pytest.raises(ValueError, match=r"argument 'root' \(--out\).*Permission denied"):
            check_writable(tmp_path, "x")
    finally:
        tmp_path.chmod(0o755)


def test_the_preflight_refuses_names_the_filesystem_cannot_hold_and_creates_nothing(tmp_path):
    limit = os.pathconf(tmp_path, "PC_NAME_MAX")
    with pytest.raises(ValueError, match="argument 'name'.*too long"):
        check_writable(tmp_path, "a" * (limit - 5))  # fits alone, not with a save's temporary suffix
    check_writable(tmp_path / "a" / "b", "x")
    assert not any(tmp_path.iterdir())  # the folders made for the probe are gone again
    with pytest.raises(ValueError, match="argument 'root'.*not a folder|argument 'root'.*cannot be written"):
        (tmp_path / "file").write_text("")
        check_writable(tmp_path / "file", "x")


# ----------------------------------------------------------------------- damaged results folders
@pytest.fixture(scope="module")
def saved(tmp_path_factory, old_new):
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    out = save(old_new[0], "x", root=tmp_path_factory.mktemp("saved"), figure=fig)
    plt.close(fig)
    return out


@pytest.mark.parametrize("name", ["table.parquet", "metadata.json", "figure.png", "manifest.json"])
def test_a_flipped_byte_anywhere_in_a_results_folder_is_refused_naming_the_file(name, saved, tmp_path):
    size = (saved / name).stat().st_size
    # every byte of the manifest; a spread of bytes (the first, the last, between) of the others
    positions = range(size) if name == "manifest.json" else sorted({0, size - 1, *range(0, size, max(1, size // 40))})
    for at in positions:
        folder = tmp_path / f"at{at}"
        shutil.copytree(saved, folder)
        flip(folder / name, at)
        with pytest.raises(ValueError, match=name.replace(".", r"\.")):
            load_table(folder)
        shutil.rmtree(folder)


@pytest.mark.parametrize("damage, match", [
    (lambda f: (f / "metadata.json").unlink(), "metadata.json is listed in its manifest but missing"),
    (lambda f: (f / "manifest.json").unlink(), "no manifest.json"),
    (lambda f: (f / "table.parquet").write_bytes((f / "table.parquet").read_bytes()[:-10]),
     r"table.parquet does not match its manifest \(size"),
    (lambda f: (f / "metadata.json").write_text("{}"), "metadata.json does not match its manifest"),
])
def test_a_missing_truncated_or_rewritten_file_is_refused(damage, match, saved, tmp_path):
    folder = tmp_path / "y"
    shutil.copytree(saved, folder)
    damage(folder)
    with pytest.raises(ValueError, match=match):
        load_table(folder)


def test_a_folder_written_by_other_means_is_refused_until_vouched_for(saved, tmp_path):
    folder = tmp_path / "by-hand"
    folder.mkdir()
    for name in ("table.parquet", "metadata.json"):
        shutil.copyfile(saved / name, folder / name)
    with pytest.raises(ValueError, match=r"argument 'path'.*has no manifest\.json"):
        load_table(folder)
    assert set(write_manifest(folder)["files"]) == {"table.parquet", "metadata.json"}
    assert same_table(load_table(folder)[0], load_table(saved)[0])


def test_committed_results_folders_verify():
    folders = sorted({p.parent for p in (ROOT / "results").rglob("table.parquet")})
    assert folders
    for f in folders:
        assert set(verify(f)["files"]) >= {"table.parquet", "metadata.json"}, f


# ------------------------------------------------------------------------------ damaged resume chunks
SEEDS = 12  # chunks of 4: three chunk files


@pytest.fixture(scope="module")
def uninterrupted():
    return sweep(run, None, None, seeds=SEEDS, chunk_size=4, progress=False)


def resumable(folder, **kw):
    return sweep(run, None, None, seeds=SEEDS, chunk_size=4, progress=False, resume=folder, **kw)


def chunk_files(folder: Path) -> list[Path]:
    return sorted((folder / "chunks").glob("*.npz"))


def bitwise(a, b):
    assert a.metrics.keys() == b.metrics.keys()
    for k in a.metrics:
        assert a.metrics[k].dtype == b.metrics[k].dtype and a.metrics[k].tobytes() == b.metrics[k].tobytes(), k


def swap(files):
    shutil.copyfile(files[0], files[1])  # chunk A's file under chunk B's name
    return files[1], "holds another chunk"


def flip_data(files):
    f = files[1]
    with zipfile.ZipFile(f) as z:
        info = z.getinfo("curve.npy")
    flip(f, info.header_offset + 30 + len(info.filename) + len(info.extra) + info.file_size - 3)  # in its numbers
    return f, "cannot be read"  # the zip's own CRC catches it


def edit(files):
    f = files[1]
    with np.load(f) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["curve"][0, 0] += 1.0  # a consistent file with other numbers: only the checksum can tell
    np.savez(f, **arrays)
    return f, "do not match their SHA-256"


def truncate(files):
    f = files[1]
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    return f, "cannot be read"


def unidentified(files):
    f = files[1]
    with np.load(f) as z:
        arrays = {k: z[k] for k in z.files if k != "__chunk__"}
    np.savez(f, **arrays)  # as an older ecjax wrote them
    return f, "carries no identity"


def foreign(files):
    other = files[0].parents[2] / "other"
    sweep(run, None, None, seeds=SEEDS + 4, chunk_size=4, progress=False, resume=other)  # another sweep
    shutil.copyfile(chunk_files(other)[1], files[1])  # the same file name, another sweep's numbers
    return files[1], "belongs to another sweep"


@pytest.mark.parametrize("damage", [swap, flip_data, edit, truncate, unidentified, foreign],
                         ids=lambda f: f.__name__)
def test_a_damaged_chunk_is_named_and_run_again_to_the_uninterrupted_bits(damage, tmp_path, uninterrupted):
    folder = tmp_path / "sweep" / "resume"
    first = resumable(folder)
    bitwise(first, uninterrupted)
    files = chunk_files(folder)
    assert len(files) == 3
    bad, why = damage(files)
    with pytest.warns(DamagedChunkWarning, match=rf"{bad.name}.*{why}") as record:
        again = resumable(folder)
    assert sum(issubclass(w.category, DamagedChunkWarning) for w in record) == 1  # warned once, not per look
    assert again.timing["chunks_run"] == 1
    bitwise(again, uninterrupted)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DamagedChunkWarning)
        third = resumable(folder)  # the rerun chunk was written back whole
    assert third.timing["chunks_run"] == 0
    bitwise(third, uninterrupted)


def test_a_damaged_sweep_manifest_names_itself_and_restart(tmp_path, uninterrupted):
    resumable(tmp_path)
    for body in ("{not json", '{"widths": {}}', '{"sha": "x", "widths": {"0": "four"}}', "\xff\xfe"):
        (tmp_path / "sweep.json").write_text(body, encoding="latin-1")
        with pytest.raises(ValueError, match=r"argument 'resume'.*sweep.json is damaged.*restart=True \(--restart\)"):
            resumable(tmp_path)
    fresh = resumable(tmp_path, restart=True)
    assert fresh.timing["chunks_run"] == 3
    bitwise(fresh, uninterrupted)


def test_a_new_store_leaves_another_writers_fresh_temporary_alone(tmp_path):
    resumable(tmp_path)
    fresh, stale = tmp_path / "chunks" / ".g0000-fresh.npz.abc.tmp", tmp_path / "chunks" / ".g0000-stale.npz.abc.tmp"
    fresh.write_bytes(b"being written by another sweep")
    stale.write_bytes(b"left by a killed one")
    os.utime(stale, (time.time() - 7200, time.time() - 7200))
    resumable(tmp_path)
    assert fresh.exists() and not stale.exists()


# -------------------------------------------------------------------------------------- concurrency
def test_concurrent_overwrites_of_one_name_end_in_one_whole_result(tmp_path, old_new):
    old, new = old_new
    want = {(0, 1, 2): load_table(save(old, "a", root=tmp_path / "ref"))[0],
            (5, 6, 7): load_table(save(new, "b", root=tmp_path / "ref"))[0]}
    root = tmp_path / "race"
    errors = []

    def saver(res):
        try:
            for _ in range(15):
                save(res, "x", root=root, overwrite=True)
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=saver, args=(r,)) for r in (old, new)]
    for t in threads:
        t.start()
    seen = []
    while any(t.is_alive() for t in threads):
        try:
            seen.append(load_table(root / "x")[0])  # a reader during the race: a whole result or a refusal
        except ValueError:
            pass
    for t in threads:
        t.join()
    assert not errors, errors
    table, meta = load_table(root / "x")
    assert same_table(table, want[tuple(meta["seeds"])])
    assert seen  # the reader did look during the race
    for t in seen:
        assert any(same_table(t, w) for w in want.values())
    assert siblings(root) == []


def test_concurrent_first_saves_of_one_name_let_one_win_and_refuse_the_other(tmp_path, old_new):
    barrier = threading.Barrier(2)
    outcome = []

    def saver(res):
        barrier.wait()
        try:
            save(res, "x", root=tmp_path)
            outcome.append("saved")
        except ValueError as e:
            outcome.append(str(e))

    threads = [threading.Thread(target=saver, args=(r,)) for r in old_new]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert outcome.count("saved") >= 1
    assert all(o == "saved" or "already exists" in o for o in outcome)
    verify(tmp_path / "x")
    assert siblings(tmp_path) == []


CHILD_SWEEP = """
import sys, warnings
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
from ecjax.sweeps import DamagedChunkWarning
warnings.simplefilter("error", DamagedChunkWarning)  # a whole chunk written by the other process is never damaged
sys.path.insert(0, {tests!r})
from test_faults import resumable
res = resumable(sys.argv[1])
np.savez(sys.argv[2], **res.metrics)
"""


def test_two_processes_on_one_resume_folder_both_get_the_uninterrupted_bits(tmp_path, uninterrupted):
    folder = tmp_path / "resume"
    code = CHILD_SWEEP.format(tests=str(Path(__file__).parent))
    procs = [subprocess.Popen([sys.executable, "-c", code, str(folder),
                               str(tmp_path / f"out{i}.npz")], env=ENV, stderr=subprocess.PIPE) for i in (0, 1)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err.decode()[-3000:]
    for i in (0, 1):
        with np.load(tmp_path / f"out{i}.npz") as z:
            for k in uninterrupted.metrics:
                assert z[k].tobytes() == uninterrupted.metrics[k].tobytes(), k
    again = resumable(folder)  # the chunks they left are whole and this sweep's
    assert again.timing["chunks_run"] == 0
    bitwise(again, uninterrupted)


# ------------------------------------------------------------------------------- the table's cells
def test_curves_built_from_buffers_read_back_as_per_row_lists_did(tmp_path):
    """The table is built from the metric arrays (no Python lists); each cell reads back as before."""
    import jax.numpy as jnp
    from flax import struct

    @struct.dataclass
    class Cfg:
        alpha: jax.Array = 0.1
        horizon: int = struct.field(pytree_node=False, default=3)

    def learner(c, key):
        t = c.horizon
        return {"curve": jnp.arange(t) * c.alpha, "nan": jnp.full((2,), jnp.nan), "grid": jnp.ones((t, 2)) * c.alpha,
                "f32": jax.random.normal(key, (t,), jnp.float32), "empty": jnp.zeros((2, 0)), "flag": jnp.arange(t) > 1}

    from ecjax.sweeps import grid

    for g in (grid(alpha=[0.1, 0.2]), grid(alpha=[0.1, 0.2], horizon=[2, 4])):  # the second: ragged (object) curves
        res = sweep(learner, Cfg(), g, seeds=2, progress=False)
        table = load_table(save(res, "t", root=tmp_path, overwrite=True))[0]
        for k in res.curve_metrics:
            for row, cell in zip(res.metrics[k], table[k]):
                np.testing.assert_array_equal(nested(cell, row.dtype).reshape(row.shape), row, err_msg=k)
                leaf = cell
                while leaf.dtype == object and len(leaf):
                    leaf = leaf[0]
                assert leaf.dtype == row.dtype or leaf.size == 0, k  # float32 stays float32, NaN stays NaN


def nested(v, dtype):
    """A cell (an array, or an object array of them) as one array."""
    if v.dtype == object:
        return np.array([nested(x, dtype) for x in v], dtype=dtype) if len(v) else np.zeros((0,), dtype)
    return v


def test_a_read_that_a_save_overtakes_is_read_again_from_the_new_folder(tmp_path, old_new, monkeypatch):
    # The reader has the old manifest when an overwrite swaps the folder: it must return the new result
    # whole (it refused before, or raised FileNotFoundError when it fell between the two renames).
    old, new = old_new
    want = load_table(save(new, "b", root=tmp_path / "ref"))[0]
    save(old, "x", root=tmp_path)
    real, calls = store_mod._check_file, []

    def overtaken(path, rel, entry, keep):
        if not calls:
            calls.append(rel)
            save(new, "x", root=tmp_path, overwrite=True)
        return real(path, rel, entry, keep)

    monkeypatch.setattr(store_mod, "_check_file", overtaken)
    assert same_table(load_table(tmp_path / "x")[0], want)


def test_a_folder_removed_under_a_reader_is_a_refusal_not_a_traceback(tmp_path, old_new, monkeypatch):
    old, _ = old_new
    save(old, "x", root=tmp_path)
    real = store_mod._check_file

    def removed(path, rel, entry, keep):
        if (tmp_path / "x").exists():
            shutil.rmtree(tmp_path / "x")
        return real(path, rel, entry, keep)

    monkeypatch.setattr(store_mod, "_check_file", removed)
    with pytest.raises(ValueError, match="argument 'path'"):
        load_table(tmp_path / "x")


def test_a_config_holding_an_env_object_has_one_description_and_a_deep_sweep_resumes(tmp_path):
    # An env instance used to be described by its repr, memory address included, so a resumed deep
    # sweep never matched its own chunks ("holds chunks of a different sweep").
    import json

    from ecjax.deep import ddqn
    from ecjax.envs.cliff import t_cliff_walking
    from ecjax.envs.finite_env import FiniteMDPEnv
    from helpers import small_ddqn

    from ecjax.deep import ddpg

    for build in (lambda: small_ddqn("Breakout-MinAtar"), lambda: ddpg.ddpg_config("quadratic_bandit")):
        a, b = store_mod.describe(build()), store_mod.describe(build())
        assert a == b and "0x" not in json.dumps(a)   # JSON-able (metadata), and the same every time
    mdp, _ = t_cliff_walking(dtype=np.float32)
    d = lambda env: store_mod.describe(env)
    assert d(FiniteMDPEnv(mdp, max_steps_in_episode=50)) == d(FiniteMDPEnv(mdp, max_steps_in_episode=50))
    assert d(FiniteMDPEnv(mdp, max_steps_in_episode=50)) != d(FiniteMDPEnv(mdp, max_steps_in_episode=40))
    assert d(FiniteMDPEnv(mdp)) != d(FiniteMDPEnv(mdp.replace(r=mdp.r * 2)))
    first = sweep(ddqn.train, small_ddqn(), seeds=2, resume=tmp_path / "r")
    again = sweep(ddqn.train, small_ddqn(), seeds=2, resume=tmp_path / "r")
    assert again.timing["chunks_run"] == 0
    np.testing.assert_array_equal(again.metrics["td_loss"], first.metrics["td_loss"])

"""The reproducibility suite, for each learner family (tabular α-Q-learning, α-DDQN, σ-DDPG).

What research code relies on: the same seed gives the same bits, different seeds differ, an agent gives
the same bits alone, inside a larger sweep, in another chunking, with the progress bar on, on 2 forced
host devices and over 2 processes (jax.distributed on loopback: the same bits as 2 devices; for the
deep learners, one device's numbers to rounding); a stored row re-run from its metadata
matches, and a mismatch in versions, commit or device is reported.

The tabular learners are bitwise the same in any chunking; the deep ones for the same per-device batch
width (see ``sweep``), so their sweeps here run 2 agents per device everywhere (``tests/families.py``).
DDPG's cases that compile its program again (the same seed twice, the stored row's rerun, 2 devices and
2 processes) run under ``-m slow``; the tabular and DDQN families keep each property in the default suite.
"""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from families import FAMILIES, run, setup
from ecjax import cli
from ecjax.sweeps import load_table, progress, sweep
from ecjax.sweeps.store import write_manifest
from ecjax.sweeps.progress import Progress

ROOT = Path(__file__).resolve().parents[1]
SPMD = Path(__file__).with_name("scripts") / "spmd_check.py"


def same(a: dict, b: dict, what: str) -> None:
    assert set(a) == set(b), what
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=f"{what}: {k}")


_BASE: dict = {}


def base(fam):
    """The family's sweep on one device (computed once)."""
    if fam not in _BASE:
        _BASE[fam] = run(fam)
    return _BASE[fam]


# DDPG's case is slow-marked (its compile): the tabular and DDQN cases keep the property in the default suite.
@pytest.mark.parametrize("fam", [f if f != "ddpg" else pytest.param(f, marks=pytest.mark.slow) for f in FAMILIES])
def test_the_same_seed_twice_is_bitwise_identical_and_the_progress_bar_changes_nothing(fam, monkeypatch):
    seen = {"callbacks": 0}
    advance, close = Progress.advance, Progress.close

    def counting(self, steps):
        seen["callbacks"] += 1
        advance(self, steps)

    def closing(self):
        seen.update(n=self.bar.n, total=self.bar.total, unit=self.bar.unit)
        close(self)

    monkeypatch.setattr(Progress, "advance", counting)
    monkeypatch.setattr(Progress, "close", closing)
    again = run(fam, progress=True)  # compiled again, now with the in-loop progress callbacks
    same(again.metrics, base(fam).metrics, f"{fam}: second run with progress")
    # the callbacks came from inside the jitted loop, a few dozen per block of agents, and the bar ends full
    steps = setup(fam)[1].num_steps
    assert seen["unit"] == "agent-step" and seen["n"] == seen["total"] == len(again) * steps
    calls = again.timing["chunks"]  # one device, no slices: one block of agents per chunk
    assert calls <= seen["callbacks"] <= calls * (progress.TICKS + 1), seen


@pytest.mark.parametrize("fam", FAMILIES)
def test_different_seeds_differ(fam):
    res = base(fam)
    learned = {"tabular": "q", "ddqn": "td_loss", "ddpg": "critic_loss"}[fam]
    for i in range(0, len(res), 2):  # rows i, i + 1: one grid point, seeds 0 and 1
        assert res.seeds[i] != res.seeds[i + 1] and res.key_hash[i] == res.key_hash[i + 1]
        assert not np.array_equal(res.metrics[learned][i], res.metrics[learned][i + 1]), (fam, i)


@pytest.mark.parametrize("fam", FAMILIES)
def test_an_agent_alone_and_in_another_chunking_matches_its_row(fam):
    train, cfg, g, seeds, chunk = setup(fam)
    whole = base(fam)
    # Alone: the last grid point with seed 1, in a call of the sweep's width (a lone agent's copies pad it).
    if fam == "tabular":
        from ecjax.sweeps import axis, grid

        row = whole.select(alpha="prior", criterion=2, seed=1)
        alone_grid = grid(axis("alpha", g.axes[0].values[-1:], labels=g.axes[0].labels[-1:]), criterion=[2])
    else:
        from ecjax.sweeps import grid

        row = whole.select(criterion=2, seed=1)
        alone_grid = grid(criterion=[2])
    alone = sweep(train, cfg, alone_grid, seeds=[1], pad_to=chunk)
    same(alone.metrics, row.metrics, f"{fam}: alone")
    # Another chunking, and a larger sweep: seeds shifted by one put every agent at another position.
    if fam == "tabular":  # 180 agents in chunks of 7 (slices inside a call: tests/test_tabular.py)
        big = sweep(train, cfg, g, seeds=30, chunk_size=7)
        for s in (0, 1):
            same(big.select(seed=s).metrics, whole.select(seed=s).metrics, "chunks of 7")
    else:
        shifted = sweep(train, cfg, g, seeds=[1, 2], chunk_size=chunk)
        same(shifted.select(seed=1).metrics, whole.select(seed=1).metrics, f"{fam}: shifted chunks")


def _env() -> dict:
    """A subprocess's environment: this checkout importable, no inherited XLA flags."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    env.pop("XLA_FLAGS", None)
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _spmd_runs(out: Path, families: tuple[str, ...]) -> Path:
    """Runs ``families``' sweeps on 2 forced host devices and in 2 processes (loopback), concurrently, into
    ``out / "devices"`` and ``out / "processes"``."""
    env = _env()
    port = _free_port()
    names = ",".join(families)
    cmds = {"devices": [str(out / "devices"), names, "devices", "2"]}
    for pid in (0, 1):
        cmds[f"process{pid}"] = [str(out / "processes"), names, "process", str(pid), "2", str(port)]
    procs = {k: subprocess.Popen([sys.executable, str(SPMD), *argv], env=env, stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True) for k, argv in cmds.items()}
    errors = {}
    for k, p in procs.items():
        try:
            _, err = p.communicate(timeout=600)
        except subprocess.TimeoutExpired:
            p.kill()
            _, err = p.communicate()
        if p.returncode != 0:
            errors[k] = err[-3000:]
    assert not errors, errors
    return out


# DDPG's runs have a fixture of their own, used by its slow-marked cases (its compile, in three processes).
FAST = tuple(f for f in FAMILIES if f != "ddpg")


@pytest.fixture(scope="module")
def spmd(tmp_path_factory):
    """The tabular and DDQN families' sweeps on 2 forced devices and in 2 processes."""
    return _spmd_runs(tmp_path_factory.mktemp("spmd"), FAST)


@pytest.fixture(scope="module")
def spmd_ddpg(tmp_path_factory):
    """The DDPG family's sweep on 2 forced devices and in 2 processes."""
    return _spmd_runs(tmp_path_factory.mktemp("spmd_ddpg"), ("ddpg",))


@pytest.mark.parametrize("fam", [f if f != "ddpg" else pytest.param(f, marks=pytest.mark.slow) for f in FAMILIES])
def test_two_forced_devices_and_two_processes_give_the_same_bits(fam, request):
    spmd = request.getfixturevalue("spmd_ddpg" if fam == "ddpg" else "spmd")
    runs = {}
    for where in ("devices", "processes"):
        with np.load(spmd / where / f"{fam}.npz") as z:
            runs[where] = {k: z[k] for k in z.files}
    # 2 devices of one process and 1 device in each of 2 processes: the same program per device, the same bits
    same(runs["processes"], runs["devices"], f"{fam}: 2 processes against 2 devices")
    info = json.loads((spmd / "processes" / "info.json").read_text())
    # only process 0 wrote (the tabular sweep's one resume chunk); a sweep left at its default devices spans
    # every process's devices
    chunks = int(fam != "ddpg")
    assert info == {"processes": 2, "devices": 2, "local": 1, "resume_chunks": chunks, "default_sweep_devices": 2}
    two = json.loads((spmd / "devices" / "info.json").read_text())
    assert two["devices"] == 2 and two["default_sweep_devices"] == 2  # host.use_all_cores(2), then the default
    one = base(fam).metrics
    if fam == "tabular":  # fixed-order reductions: bitwise on any number of devices
        same(runs["devices"], one, f"{fam}: 2 devices against one")
    else:
        # XLA compiles a program partitioned over devices a little differently from a one-device program
        # (e.g. a reduction's order): the same agents, to float rounding, until training amplifies it.
        # DDQN here happens to stay bitwise, DDPG drifts from its second block on.  Within 1% of each curve's
        # scale: a relative tolerance alone fails on returns near zero (DDPG's -0.0147 against -0.0145, on a
        # curve whose other agents score -0.5).
        for k, v in one.items():
            assert runs["devices"][k].shape == v.shape, k
            if v.dtype.kind == "f" and v.ndim == 2:
                finite = np.abs(v[:, 0][np.isfinite(v[:, 0])])  # a curve NaN throughout compares NaN positions only
                np.testing.assert_allclose(runs["devices"][k][:, 0], v[:, 0], rtol=1e-2,
                                           atol=1e-2 * float(finite.max(initial=0.0)), err_msg=f"{fam}: {k}")


@pytest.mark.slow
def test_four_forced_devices_give_the_bits_of_two(spmd, spmd_ddpg, tmp_path):
    done = subprocess.run([sys.executable, str(SPMD), str(tmp_path), ",".join(FAMILIES), "devices", "4"],
                          env=_env(), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    for fam in FAMILIES:
        two_devices = (spmd_ddpg if fam == "ddpg" else spmd) / "devices" / f"{fam}.npz"
        with np.load(tmp_path / f"{fam}.npz") as four, np.load(two_devices) as two:
            same(dict(four), dict(two), f"{fam}: 4 devices against 2")  # 2 agents per device on both


def test_bad_devices_are_refused_before_compiling():
    import jax

    run_ = lambda c, k: jax.random.uniform(k)
    for bad in (len(jax.local_devices()) + 1, "gpu", [0, 1], 0):
        with pytest.raises(ValueError, match="argument 'devices'"):
            sweep(run_, None, None, seeds=2, devices=bad)


RERUN = {
    "ddqn": ["ddqn", "--set", "env=CartPole-v1", "--set", "num_steps=400", "--set", "eval_every=200",
             "--set", "learning_starts=100", "--set", "buffer_size=400", "--set", "eval_envs=1",
             "--set", "eval_steps=20", "--grid", "alpha=0.1,0.3"],
    "ddpg": ["ddpg", "--set", "env=quadratic_bandit", "--set", "num_steps=400", "--set", "eval_every=200",
             "--set", "learning_starts=64", "--set", "buffer_size=400", "--set", "eval_envs=1",
             "--set", "eval_steps=1", "--set", "max_episode_steps=1", "--grid", "sigma=0.1,0.3"],
}


@pytest.mark.parametrize("fam", [f if f != "ddpg" else pytest.param(f, marks=pytest.mark.slow)
                                 for f in RERUN])  # the tabular family: tests/test_cli.py; DDPG's case slow
def test_a_stored_row_reruns_alone_from_its_metadata_and_a_changed_one_is_reported(fam, tmp_path, capsys):
    argv = ["sweep", *RERUN[fam], "--grid", "criterion=0,1,2", "--seeds", "2", "--chunk-size", "4",
            "--name", fam, "--out", str(tmp_path), "--quiet"]
    assert cli.main(argv) == 0
    table, meta = load_table(tmp_path / fam)
    assert len(table) == 12 and meta["cli"]["chunk_widths"] == [4]
    assert meta["versions"]["jax"] and meta["git"]["commit"] is not None and meta["device"]["devices"]
    capsys.readouterr()
    # show reads the learner's own outputs: no β grid (test_return_beta [T, 0] crashed show before), criteria by name
    assert cli.main(["show", str(tmp_path / fam), "--at", "last:2"]) == 0
    out = capsys.readouterr().out
    assert "test_return (curve)" in out and "surrogate" in out and "no values" in out
    assert meta["device"]["cpu_model"]
    meta["device"] = {**meta["device"], "devices": ["TPU_0(not here)"], "cpu_model": "Other CPU"}  # as if elsewhere
    (tmp_path / fam / "metadata.json").write_text(json.dumps(meta))
    write_manifest(tmp_path / fam)  # an edited folder is refused unless vouched for
    assert cli.main(["rerun", str(tmp_path / fam), "--row", "9"]) == 0  # the same numbers; the device is noted
    out = capsys.readouterr().out
    assert "identical" in out and "device differ" in out and "CPU model differ: stored Other CPU" in out

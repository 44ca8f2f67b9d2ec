"""Resumable sweeps: finished chunks on disk, a killed run picked up, a changed sweep refused."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ecjax.sweeps import grid, sweep

from helpers import ToyConfig, toy_run

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = Path(__file__).with_name("scripts") / "resume_run.py"
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}


def test_a_finished_sweep_reruns_from_its_chunks(tmp_path):
    g = grid(alpha=[0.1, 0.2, 0.3], lr=[1.0, 2.0])
    first = sweep(toy_run, ToyConfig(), g, seeds=5, chunk_size=4, resume=tmp_path)
    assert first.timing["chunks_run"] == first.timing["chunks"] == 8
    assert len(list((tmp_path / "chunks").glob("*.npz"))) == 8
    again = sweep(toy_run, ToyConfig(), g, seeds=5, chunk_size=4, resume=tmp_path)
    assert again.timing["chunks_run"] == 0 and again.timing["compile_s"] == 0.0
    for k in first.metrics:
        np.testing.assert_array_equal(again.metrics[k], first.metrics[k])


def test_a_changed_sweep_refuses_the_old_chunks_unless_restarted(tmp_path):
    g = grid(alpha=[0.1, 0.2])
    sweep(toy_run, ToyConfig(), g, seeds=3, chunk_size=2, resume=tmp_path)
    for change in (dict(config=ToyConfig(lr=2.0)), dict(seeds=4), dict(grid=grid(alpha=[0.1, 0.3]))):
        kw = {"config": ToyConfig(), "grid": g, "seeds": 3, **change}
        with pytest.raises(ValueError, match="argument 'resume'.*different sweep"):
            sweep(toy_run, kw["config"], kw["grid"], seeds=kw["seeds"], chunk_size=2, resume=tmp_path)
    fresh = sweep(toy_run, ToyConfig(lr=2.0), g, seeds=3, chunk_size=2, resume=tmp_path, restart=True)
    assert fresh.timing["chunks_run"] == fresh.timing["chunks"]
    direct = sweep(toy_run, ToyConfig(lr=2.0), g, seeds=3)
    np.testing.assert_array_equal(fresh.metrics["final"], direct.metrics["final"])


@pytest.mark.slow  # a killed process; resume itself stays covered by tests/test_faults.py and tests/test_cli.py
def test_a_run_killed_mid_chunk_resumes_to_the_uninterrupted_result(tmp_path):
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    killed.mkdir(), clean.mkdir()
    proc = subprocess.Popen([sys.executable, str(SCRIPT), str(killed)], env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline and len(list((killed / "chunks").glob("*.npz"))) < 3:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)  # most likely inside the next chunk's compiled call
    proc.wait()
    n_done = len(list((killed / "chunks").glob("*.npz")))
    assert 3 <= n_done < 15, n_done  # 240 agents in chunks of 16: 15 chunks
    for f in (killed / "chunks").iterdir():
        if f.suffix == ".npz":
            np.load(f)  # every chunk on disk reads back whole
    for d, extra in ((killed, []), (clean, ["--no-resume"])):
        subprocess.run([sys.executable, str(SCRIPT), str(d), *extra], env=ENV, check=True, capture_output=True,
                       timeout=600)
    a, b = np.load(killed / "final.npz"), np.load(clean / "final.npz")
    assert int(a["chunks_run"]) == 15 - n_done and int(b["chunks_run"]) == 15
    for k in b.files:
        if k not in ("chunks_run", "chunks"):
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)

"""ecjax.host: one host device per core, the user's own choice kept, and a warning when cores would idle."""

import platform
import subprocess
import sys
import warnings
from pathlib import Path

import jax
import pytest

from ecjax import host
from ecjax.sweeps import store, sweep

ROOT = Path(__file__).resolve().parents[1]
run_ = lambda c, k: jax.random.uniform(k)


@pytest.mark.parametrize("bad", [0, -1, True, 2.0, "2"])
def test_bad_counts_are_refused(bad):
    with pytest.raises(ValueError, match="argument 'count'"):
        host.use_all_cores(bad)


def test_the_users_choice_is_kept(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false --xla_force_host_platform_device_count=5")
    assert host.use_all_cores() == 5  # nothing changed: JAX started long ago with its own count


def test_after_jax_started_another_count_is_refused_with_the_fix(monkeypatch):
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    have = jax.local_device_count("cpu")
    assert host.use_all_cores(have) == have  # what it already has is fine
    with pytest.raises(RuntimeError, match=r"before any JAX operation"):
        host.use_all_cores(have + 1)


def test_a_sweep_on_fewer_devices_than_cores_warns_and_an_explicit_one_device_does_not(monkeypatch):
    n = jax.local_device_count()
    monkeypatch.setattr(host, "cpu_cores", lambda: n + 3)
    with pytest.warns(host.CoresWarning, match=rf"runs on {n} CPU device\(s\) while the process has {n + 3} cores"):
        sweep(run_, None, None, seeds=2)  # the default, devices="all"
    with warnings.catch_warnings():
        warnings.simplefilter("error", host.CoresWarning)
        sweep(run_, None, None, seeds=2, devices=None)


def test_a_fresh_process_gets_one_device_per_core_and_the_sweep_uses_them():
    code = ("import jax, ecjax.host as h; from ecjax.sweeps import sweep; n = h.use_all_cores(3); "
            "r = sweep(lambda c, k: jax.random.uniform(k), None, None, seeds=6); "
            "print(n, jax.local_device_count(), r.timing['devices'], h.cpu_cores())")
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    n, local, used, cores = map(int, out.stdout.split())
    assert (n, local, used) == (3, 3, 3) and cores >= 1


def test_cpu_model_reads_the_model_name_and_falls_back_where_there_is_none(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: Made Up\nmodel name\t: Made Up CPU 9000 @ 3.0GHz\nflags\t: fpu\n")
    assert host.cpu_model(info) == "Made Up CPU 9000 @ 3.0GHz"
    info.write_text("processor\t: 0\nmodel name\t:  \n")  # present but empty: not a model
    assert host.cpu_model(info) == (platform.processor() or "unknown")
    assert host.cpu_model(tmp_path / "absent") == (platform.processor() or "unknown")


def test_results_record_the_cpu_model_and_the_usable_cores():
    dev = store.device_info()
    assert dev["cpu_model"] == host.cpu_model() and dev["usable_cores"] == host.cpu_cores() >= 1

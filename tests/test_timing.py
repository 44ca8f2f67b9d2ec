"""The benchmarks' timing (``experiments/_timing.py``): what every figure in results/benchmarks is measured by."""

import sys

import jax
import jax.numpy as jnp
import pytest

from _timing import check_repeats, fastest, pinned_worker, timed, timed_rounds, workers


def _calls(log, name):
    def fn(x):
        jax.debug.callback(lambda: log.append(name))
        return x + 1.0
    return fn


def test_timed_rounds_runs_each_program_once_per_round_in_turn_after_one_untimed_round():
    # A run and its parts timed minutes apart on a drifting host biased their ratio (negative "overheads").
    log = []
    out = timed_rounds({"run": (_calls(log, "run"), jnp.zeros(3)), "part": (_calls(log, "part"), jnp.ones(2))},
                       repeats=2)
    assert log == ["run", "part"] * 3
    assert list(out) == ["run", "part"]
    assert all(s > 0 and c > 0 for s, c in out.values())


def test_timed_is_one_program_s_rounds():
    log = []
    seconds, compile_s = timed(_calls(log, "only"), jnp.zeros(3), repeats=3)
    assert log == ["only"] * 4 and seconds > 0 and compile_s > 0


@pytest.mark.parametrize("repeats", [0, -1, True, 2.0])
def test_repeats_must_be_a_positive_int(repeats):
    with pytest.raises(ValueError, match="argument 'repeats' must be an int >= 1"):
        timed_rounds({"a": (_calls([], "a"), jnp.zeros(1))}, repeats=repeats)
    with pytest.raises(ValueError, match="argument 'repeats'"):
        check_repeats(repeats)


def test_fastest_is_the_rounds_run_seconds():
    out = fastest({"a": (_calls([], "a"), jnp.zeros(2)), "b": (_calls([], "b"), jnp.zeros(2))}, repeats=1)
    assert list(out) == ["a", "b"] and all(isinstance(s, float) and s > 0 for s in out.values())


def test_workers_run_together_and_return_each_last_json_line_or_raise():
    say = lambda v: [sys.executable, "-c", f"import json; print('noise'); print(json.dumps({{'v': {v}}}))"]
    assert workers([say(1), say(2)]) == [{"v": 1}, {"v": 2}]
    with pytest.raises(RuntimeError, match=r"exit codes \[0, 3\]"):
        workers([say(1), [sys.executable, "-c", "raise SystemExit(3)"]])


def test_the_scaling_benchmark_measures_on_one_device_unless_told(monkeypatch):
    # Since sweep's default became every device, the benchmark's "one call on one device" passed no devices and
    # ran on every device (its sharding overhead then compared two devices with two).
    import ecjax.sweeps
    import bench_scaling

    calls = []

    class Result:
        timing = {"run_s": 2.0, "compile_s": 1.0, "chunks": 1, "devices": 1,
                  "calls": [{"xla_agent_bytes": 8, "chunk_width": 4, "agent_bytes_estimate": 10}]}

    monkeypatch.setattr(ecjax.sweeps, "sweep", lambda *a, **kw: calls.append(kw) or Result())
    m = bench_scaling.measure(None, None, 4, 10)
    bench_scaling.measure(None, None, 4, 10, devices=2, chunk_size=2)
    assert [c["devices"] for c in calls] == [None, 2] and calls[1]["chunk_size"] == 2
    assert m["devices"] == 1 and m["agent_steps_per_s"] == 20.0 and m["xla_call_bytes"] == 32


@pytest.mark.slow
def test_the_scaling_benchmark_times_one_device_and_the_sharding_against_one_core(tmp_path):
    # The whole script on a tiny tabular sweep (about 30-50 s): every variant on the devices it names, and the
    # sharding taken against a worker on one core (one device is not one core: XLA's thread pool kept 1.4 of 2
    # cores busy).
    import json
    import os
    import subprocess
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "experiments" / "bench_scaling.py"
    done = subprocess.run([sys.executable, str(script), "--families", "tabular", "--tabular-agents", "4",
                           "--tabular-steps", "20", "--repeats", "1", "--out", str(tmp_path)],
                          capture_output=True, text=True)
    if len(os.sched_getaffinity(0)) < 2:  # two devices would share one core: refused before any work, in one line
        assert done.returncode == 2 and "argument --host-devices (2) is more than the 1 core(s)" in done.stderr
        assert not (tmp_path / "benchmarks").exists()
        return
    assert done.returncode == 0, done.stderr[-2000:]
    fam = json.loads((tmp_path / "benchmarks" / "scaling.json").read_text())["families"]["tabular"]
    assert [c["devices"] for c in fam["curve"]] == [1]
    assert fam["devices"] == {"one_call": 1, "chunked": 1, "sharded": 2, "progress": 1, "one_call_one_core": 1}
    assert len(fam["one_core_worker_cores"]) == 1
    rate, speedup = fam["agent_steps_per_s"], fam["sharded_speedup"]
    assert speedup["over_one_core"] == pytest.approx(rate["sharded"] / rate["one_call_one_core"])
    assert fam["overhead"]["sharded"] == pytest.approx(1 - speedup["over_one_core"] / 2)


def test_a_pinned_worker_runs_on_its_cores_alone_and_a_failing_one_names_them():
    import os

    core = min(os.sched_getaffinity(0))
    cmd = [sys.executable, "-c", "import json, os; print('noise'); print(json.dumps(sorted(os.sched_getaffinity(0))))"]
    assert pinned_worker(cmd, {core}) == [core]
    with pytest.raises(RuntimeError, match=rf"cores \[{core}\] failed \(exit code 3\):\n.*boom"):
        pinned_worker([sys.executable, "-c", "import sys; sys.stderr.write('boom'); sys.exit(3)"], {core})


def test_the_ceiling_loop_times_the_kernel_alone_and_computes_its_outputs_whole():
    # A mean over the outputs is not the kernel's work: XLA:CPU ran one over a [100, 400, 64] gradient as a
    # YNNPACK reduce-window slower than the kernel itself (the ceiling's "100-agent anomaly").
    import numpy as np
    import bench_ceiling

    kernel = jax.vmap(jax.grad(lambda w, x: jnp.sum(jnp.tanh(x @ w))))  # its gradient needs no reduction
    w = jax.random.normal(jax.random.key(0), (3, 8, 5), jnp.float32) * 0.3
    x = jax.random.normal(jax.random.key(1), (3, 4, 8), jnp.float32)
    run = jax.jit(bench_ceiling._looped(kernel, 0))
    hlo = run.lower((w, x), jnp.int32(1)).compile().as_text()
    assert [line for line in hlo.splitlines() if " reduce(" in line or " reduce-window(" in line] == []
    out = run((w, x), jnp.int32(3))
    assert out.shape == w.shape
    np.testing.assert_allclose(out, kernel(w, x), rtol=1e-5, atol=1e-6)


def test_the_update_alone_and_its_ceiling_kernel_are_timed_in_the_same_rounds(monkeypatch):
    # The fraction of the ceiling divided the update's rate by the kernel's from another process, minutes earlier.
    import _timing
    import bench_ceiling

    seen = []
    monkeypatch.setattr(_timing, "fastest", lambda programs, repeats: seen.append(programs) or
                        {"update": 2.0, "ceiling": 0.5})
    update = (lambda k: k, jnp.zeros(1))
    secs, gflops = bench_ceiling._with_ceiling(update, "ddqn_mlp_b32_fwdbwd_fp32", 1, 7)
    case = bench_ceiling.case_named("ddqn_mlp_b32_fwdbwd_fp32", 1)
    assert len(seen) == 1 and set(seen[0]) == {"update", "ceiling"} and seen[0]["update"] is update
    assert int(seen[0]["ceiling"][-1]) == 7  # as many kernel passes as the program has updates
    assert secs == 2.0 and gflops == case["flops"] * 7 / 0.5 / 1e9


@pytest.mark.parametrize("bench", ["bench_ddqn", "bench_ddpg"])
def test_the_update_alone_is_the_updates_loop_alone_on_a_buffer_made_outside_it(bench):
    # The init and the buffer's random fill ran inside the timed program: α-DDQN's "update alone" at 10 agents
    # and 200 updates (the ceiling benchmark's setting) was 1.5x its updates' own time.
    import importlib
    import re

    import numpy as np

    from ecjax.deep import ddpg, ddqn

    mod = importlib.import_module(bench)
    if bench == "bench_ddqn":
        cfg = ddqn.ddqn_config("CartPole-v1", num_steps=300, eval_every=300, learning_starts=100, buffer_size=256,
                               batch_size=8, target_period=100)
    else:
        cfg = ddpg.ddpg_config("quadratic_bandit", num_steps=300, eval_every=300, learning_starts=64,
                               buffer_size=256, batch_size=8, max_episode_steps=1)
    fn, state = mod.part_programs(cfg, 2, ("update",))["update"]
    ts = state[0]
    assert int(ts.buffer.size[0]) == 256 and float(np.abs(np.asarray(ts.buffer.data["obs"])).sum()) > 0
    shape = ",".join(map(str, ts.buffer.data["obs"].shape))
    hlo = jax.jit(fn).lower(state).compile().as_text()
    made = {m.group(1) for m in re.finditer(rf"= f32\[{shape}\]\S* ([\w-]+)\(", hlo)}
    assert made and made <= {"parameter", "get-tuple-element"}, made  # read, never made, copied or written
    assert np.all(np.isfinite(np.asarray(fn(state))))

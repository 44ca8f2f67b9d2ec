"""Timing shared by the benchmarks: ecjax's and the rejax baselines' (``bench_*_rejax.py``, which run in their own
virtual environment without ecjax: this module needs only jax and numpy).

Every figure is a compiled program's run time: compiled ahead of time (nothing can recompile), one untimed call
first (the first call of a program pays for its buffers' first touch and the thread pool's start), then the fastest
of ``repeats`` calls; programs whose times are compared are timed in interleaved rounds (``timed_rounds``).  Both
libraries are timed by the same function.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np


def check_repeats(repeats: int) -> None:
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"argument 'repeats' must be an int >= 1; got {repeats!r}")


def timed(fn, *args, repeats: int = 2) -> tuple[float, float]:
    """``(run seconds, compile seconds)`` of ``jax.jit(fn)(*args)``: the fastest of ``repeats`` calls after one
    untimed call."""
    return timed_rounds({"": (fn, *args)}, repeats=repeats)[""]


def timed_rounds(programs: dict, repeats: int = 2) -> dict[str, tuple[float, float]]:
    """``{name: (run seconds, compile seconds)}`` of ``jax.jit(fn)(*args)`` for each ``name: (fn, *args)``.

    All are compiled first; then one untimed call of each, then ``repeats`` rounds in which each program runs
    once, in turn; each keeps its fastest call.  Programs compared with each other (a run and its parts, two
    settings) are so timed minutes apart at most and in the same rounds: a shared host whose speed drifts by
    15-30% over minutes slows them alike instead of biasing their ratio.
    """
    check_repeats(repeats)
    compiled, out = {}, {}
    for name, (fn, *args) in programs.items():
        t = time.perf_counter()
        compiled[name] = jax.jit(fn).lower(*args).compile(), args
        out[name] = [float("inf"), time.perf_counter() - t]
    for timed_round in range(repeats + 1):  # round 0 is the untimed one
        for name, (program, args) in compiled.items():
            t = time.perf_counter()
            jax.block_until_ready(program(*args))
            if timed_round:
                out[name][0] = min(out[name][0], time.perf_counter() - t)
    return {name: (best, compile_s) for name, (best, compile_s) in out.items()}


def fastest(programs: dict, repeats: int = 2) -> dict[str, float]:
    """``{name: run seconds}`` of :func:`timed_rounds` (the compile seconds dropped)."""
    return {name: seconds for name, (seconds, _) in timed_rounds(programs, repeats).items()}


def worker_record(stdout: str) -> dict:
    """A worker's record: the JSON object on the last line of its stdout (what it printed before is its log)."""
    return json.loads(stdout.strip().splitlines()[-1])


def workers(commands: list[list[str]], env: dict | None = None) -> list[dict]:
    """Starts every command at once (the benchmarks' worker processes), waits for all, and returns each one's
    record: the JSON object on the last line of its stdout.  A worker that fails raises, naming the exit codes."""
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, text=True) for cmd in commands]
    outs = [q.communicate()[0] for q in procs]
    if any(q.returncode for q in procs):
        raise RuntimeError(f"a worker process failed (exit codes {[q.returncode for q in procs]})")
    return [worker_record(out) for out in outs]


def pinned_worker(cmd: list[str], cores: set[int], env: dict | None = None) -> dict:
    """Runs ``cmd`` in a fresh process on ``cores`` alone (its CPU affinity, set before it starts, so that XLA and
    Numba size their threads to it) and returns its record: the JSON object on the last line of its stdout.  A
    worker that fails raises, naming its cores and the end of its stderr."""
    # A trampoline sets the affinity and execs the command: a preexec_fn would fork a process whose threads (JAX's)
    # may hold locks the child then waits on.
    pin = ("import os, sys; os.sched_setaffinity(0, set(map(int, sys.argv[1].split(','))));"
           " os.execvp(sys.argv[2], sys.argv[2:])")
    done = subprocess.run([sys.executable, "-c", pin, ",".join(map(str, sorted(cores))), *cmd], env=env,
                          capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"a worker on cores {sorted(cores)} failed (exit code {done.returncode}):\n"
                           f"{done.stderr[-3000:]}")
    return worker_record(done.stdout)


def time_agents(algo, agents, steps: int, out: dict, repeats: int = 2) -> dict:
    """rejax: ``jit(vmap(algo.train))`` at each agent count; fills ``out["compile_s"]`` and
    ``out["agent_steps_per_s"]`` per agent count, adds versions."""
    out.setdefault("agent_steps_per_s", {})
    out.setdefault("compile_s", {})
    for n in agents:
        run_s, out["compile_s"][str(n)] = timed(jax.vmap(algo.train), jax.random.split(jax.random.key(0), n),
                                                repeats=repeats)
        out["agent_steps_per_s"][str(n)] = n * steps / run_s
    out["versions"] = {"jax": jax.__version__, "numpy": np.__version__}
    out["repeats"] = repeats
    return out


def prepared(setup, loop, keys) -> tuple:
    """``(vmap(loop), states)``, ``states = jit(vmap(setup))(keys)`` computed now: a part timed alone (an env's
    stepping, an update) whose initial state (a learner's ``init``, a replay buffer's random fill) is made once,
    outside the timed program, so that its time is the loop's alone."""
    return jax.vmap(loop), jax.block_until_ready(jax.jit(jax.vmap(setup))(keys))


def read_only_buffer_scan(step, ts, n: int, size_at):
    """``ts`` after ``ts = step(ts, i)`` for ``i < n``, with ``ts.buffer`` held fixed (its ``size`` set to
    ``size_at(i)`` at each step): the buffer is not in the loop's carry, so XLA neither copies it into the loop
    nor writes it back, as the learner's loop does not (an update only reads its buffer)."""
    buf = ts.buffer

    def body(carry, i):
        return step(carry.replace(buffer=buf.replace(size=size_at(i))), i).replace(buffer=None), None

    carry, _ = jax.lax.scan(body, ts.replace(buffer=None), jnp.arange(n))
    return carry


def random_rows(example, key, rows: int, int_high: int = 2):
    """``rows`` random transitions shaped like a replay buffer's ``data`` (leaves ``[capacity, ...]``): floats
    uniform in [-1, 1], booleans true 5% of the time, integers uniform in ``[0, int_high)``.  What an update alone
    samples from, so that its batches vary from one update to the next as the learner's do."""
    leaves, tree = jax.tree.flatten(example)
    keys = jax.random.split(key, len(leaves))

    def draw(k, x):
        shape = (rows, *x.shape[1:])
        if x.dtype == jnp.bool_:
            return jax.random.bernoulli(k, 0.05, shape)
        if jnp.issubdtype(x.dtype, jnp.integer):
            return jax.random.randint(k, shape, 0, int_high, x.dtype)
        return jax.random.uniform(k, shape, x.dtype, -1.0, 1.0)

    return jax.tree.unflatten(tree, [draw(k, x) for k, x in zip(keys, leaves)])

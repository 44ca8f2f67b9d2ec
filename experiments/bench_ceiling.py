"""Benchmark: the XLA:CPU matmul ceiling at the deep learners' exact shapes, and how close their updates get.

1. Kernels, in fp32 and bf16, each ``jax.vmap``-ed over an agent axis (per-agent weights and data, as
   the sweeps run them) at 1, 10 and 100 agents:

   * σ-DDPG's critic MLP (64, 64) on obs + action (InvertedPendulum 4 + 1, HalfCheetah 17 + 6), at the
     batch of 64 and at Expected σ-DDPG's D = 10 noise draws per transition (640 rows), forward and
     forward + backward (``value_and_grad`` of an MSE w.r.t. the weights);
   * α-DDQN's MLP (64, 64) on the flattened 10×10×4 Breakout-MinAtar frame, batch 32, forward and
     forward + backward; MinAtar's 3×3, 16-channel VALID convolution written as an XLA convolution
     and as 3×3 patches times a [36, 16] kernel (``ecjax.deep.networks.patches3x3``), forward and
     forward + backward; and the whole MinAtar network (patches form, 1,024 → 128 → 3) forward + backward;
   * reference points: one 2048² @ 2048² matmul, and one shared-weight [6400, 64] @ [64, 64].

   Each kernel runs inside one jitted ``fori_loop`` (a dynamic trip count, so one compile; each
   iteration's weights get a negligible scalar from the previous iteration's outputs, which are the loop's
   carry, so nothing is hoisted and nothing but the kernel is timed; the data stay fixed, where the
   update-alone timings below sample their batches as the learner does), warmed up twice, then timed
   as the median of ``--repeats`` windows of at least ``--window`` seconds.
   GFLOP/s = 2·M·N·K summed over the kernel's matmuls (analytic, written beside each case) / seconds.
2. The same kernels under each ``--xla-flags`` variant (candidate XLA:CPU options of jaxlib 0.10.2, whose
   dots go to YNNPACK by default: YNNPACK dot fusions, oneDNN), at ``--variant-agents`` (1 and 100), each
   in a fresh subprocess because ``XLA_FLAGS`` is read once, when the backend starts; the default flags
   run in a subprocess too.  Each case's output (a plain ``jit`` call, outside the timing loop) is
   hashed, so the json says whether a variant's results are bitwise equal to the default flags'.  A
   kernel whose process dies (oneDNN aborts on some shapes) is recorded as such, and the rest run in a
   new process.  ``--probe-flags`` variants are only compiled (fp32, 100 agents): does the compiled
   program change at all, and which library gets the dots?
3. Each learner's network update alone, ``bench_ddpg`` / ``bench_ddqn``'s update program (the
   shared settings: DDPG MLP (64, 64) batch 64; DDQN MLP (64, 64) batch 32), as a fraction of the
   ceiling at its shapes (the fp32 forward + backward MLP kernel at the same batch and agent count, timed
   in the same rounds as the update, as many passes as it has updates; the kernel phase's figure beside it).
   FLOPs per update: the dot instructions of XLA's compiled HLO of one vmapped update, counted
   (2·|out|·|contracted|); ``cost_analysis()['flops']`` (which also counts elementwise work and Adam)
   is recorded beside it.

Only ratios within one run count: the machine may be shared (the load average at the start and the
end is recorded).  Writes ``results/benchmarks/ceiling.json`` and ``ceiling.md``.

    python experiments/bench_ceiling.py            # ~15 minutes on a shared 2-core box (load 3)
    python experiments/bench_ceiling.py --quick    # ~1.5 minutes (load 3): fp32, 100 agents, one variant
    python experiments/bench_ceiling.py --xla-flags=--xla_cpu_experimental_ynn_fusion_type=dot
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import _timing
from ecjax.deep.networks import patches3x3
from ecjax.sweeps.store import provenance, save_json

# Candidate XLA:CPU options of jaxlib 0.10.2 that may route a dot to another kernel library (the
# flag names are in ``XLA_FLAGS=--help``'s list).  "" is the default flags.
DEFAULT_VARIANTS = ["--xla_cpu_experimental_ynn_fusion_type=dot",
                    "--xla_cpu_use_onednn=true --xla_cpu_experimental_onednn_fusion_type=dot"]
# Candidates only compiled (no timing): does the compiled HLO change at all, and which library runs the dots?
# (Runtime-only options such as --xla_cpu_multi_thread_eigen, and --xla_cpu_max_isa, which bounds LLVM's codegen of
# the loop fusions and not the library calls, would not show in the compiled HLO: time them with --xla-flags.)
DEFAULT_PROBES = ["--xla_cpu_experimental_xnn_fusion_type=dot",
                  "--xla_cpu_experimental_xnn_graph_fusion_mode=XNN_GRAPH_FUSION_MODE_GREEDY",
                  "--xla_cpu_use_onednn=true", "--xla_cpu_experimental_onednn_custom_call=true",
                  "--xla_cpu_use_xnnpack=false"]
DTYPES = {"fp32": jnp.float32, "bf16": jnp.bfloat16}
H = 64                                                     # both learners' hidden widths
DDPG_ENVS = {"inverted_pendulum": (4, 1), "halfcheetah": (17, 6)}  # (obs, action)
DDPG_BATCH, EXPECTED_DRAWS = 64, 10
MINATAR = (10, 10, 4, 3)                                   # Breakout-MinAtar: H, W, channels, actions
DDQN_BATCH, CONV_CH, MINATAR_HIDDEN = 32, 16, 128
TAG = "CEILING_JSON "


# ------------------------------------------------------------------------------------------ kernels
def _mlp(params, x):
    for w, b in params[:-1]:
        x = jax.nn.relu(x @ w + b)
    w, b = params[-1]
    return x @ w + b


def _mse(f):
    return lambda params, x, y: jnp.mean((f(params, x) - y) ** 2)


def _mlp_flops(rows, sizes, backward):
    """2·M·K·N per layer forward; backward adds dW for every layer and dX for all but the first."""
    layers = [2 * rows * i * o for i, o in zip(sizes[:-1], sizes[1:])]
    return sum(layers) * (1 + backward) + backward * sum(layers[1:])


def _rand(key, shape, dtype, scale=1.0):
    return (scale * jax.random.normal(key, shape, jnp.float32)).astype(dtype)


def _mlp_case(name, group, n, dt, rows, sizes, backward, desc):
    k = jax.random.split(jax.random.key(len(name) * 7919 + n), 2 * len(sizes) + 2)
    params = [(_rand(k[2 * j], (n, i, o), dt, i ** -0.5), _rand(k[2 * j + 1], (n, o), dt, 0.1))
              for j, (i, o) in enumerate(zip(sizes[:-1], sizes[1:]))]
    x = _rand(k[-2], (n, rows, sizes[0]), dt)
    y = _rand(k[-1], (n, rows, sizes[-1]), dt)
    f = jax.vmap(jax.value_and_grad(_mse(_mlp)) if backward else _mlp)
    args = (params, x, y) if backward else (params, x)
    return dict(name=name, group=group, agents=n, fn=f, args=args, weights=0,
                flops=n * _mlp_flops(rows, sizes, backward), shape=desc)


def _conv_xla(w, x):        # x [B, 10, 10, C], w [3, 3, C, 16] -> [B, 8, 8, 16]
    return jax.lax.conv_general_dilated(x, w, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))


def _conv_patches(w, x):    # the same function as ecjax's MinAtar network computes it
    return patches3x3(x) @ w.reshape(-1, w.shape[-1])


def _minatar(params, x):
    (wc, bc), (w1, b1), (w2, b2) = params
    h = jax.nn.relu(_conv_patches(wc, x) + bc)
    h = jax.nn.relu(h.reshape(*h.shape[:-3], -1) @ w1 + b1)
    return h @ w2 + b2


def _conv_cases(n, dt, tag):
    Hh, W, C, A = MINATAR
    B, O = DDQN_BATCH, (Hh - 2) * (W - 2)
    k = jax.random.split(jax.random.key(n + 17), 8)
    x = (jax.random.uniform(k[0], (n, B, Hh, W, C)) < 0.1).astype(dt)
    wc = _rand(k[1], (n, 3, 3, C, CONV_CH), dt, (9 * C) ** -0.5)
    conv_flops = n * 2 * B * O * 9 * C * CONV_CH
    shape = f"[{B}, {Hh}, {W}, {C}] * [3, 3, {C}, {CONV_CH}] VALID = [{B * O}, {9 * C}] @ [{9 * C}, {CONV_CH}]"
    out = []
    for form, conv in (("xla_conv", _conv_xla), ("patches_matmul", _conv_patches)):
        y = _rand(k[2], (n, B, Hh - 2, W - 2, CONV_CH), dt)
        out.append(dict(name=f"ddqn_conv_{form}_fwd_{tag}", group="ddqn", agents=n, fn=jax.vmap(conv), args=(wc, x),
                        weights=0, flops=conv_flops, shape=shape))
        # backward: dW only (the input is data): one more conv-sized contraction
        out.append(dict(name=f"ddqn_conv_{form}_fwdbwd_{tag}", group="ddqn", agents=n,
                        fn=jax.vmap(jax.value_and_grad(_mse(conv))), args=(wc, x, y), weights=0, flops=2 * conv_flops,
                        shape=shape))
    params = [(wc, _rand(k[3], (n, CONV_CH), dt, 0.1)),
              (_rand(k[4], (n, O * CONV_CH, MINATAR_HIDDEN), dt, (O * CONV_CH) ** -0.5),
               _rand(k[5], (n, MINATAR_HIDDEN), dt, 0.1)),
              (_rand(k[6], (n, MINATAR_HIDDEN, A), dt, MINATAR_HIDDEN ** -0.5), jnp.zeros((n, A), dt))]
    y = _rand(k[7], (n, B, A), dt)
    dense = _mlp_flops(B, [O * CONV_CH, MINATAR_HIDDEN, A], True) + 2 * B * O * CONV_CH * MINATAR_HIDDEN  # + its dX
    out.append(dict(name=f"ddqn_minatar_net_fwdbwd_{tag}", group="ddqn", agents=n,
                    fn=jax.vmap(jax.value_and_grad(_mse(_minatar))), args=(params, x, y), weights=0,
                    flops=n * dense + 2 * conv_flops,
                    shape=f"patches conv {shape}, then [{B}, {O * CONV_CH}] @ [{O * CONV_CH}, {MINATAR_HIDDEN}]"
                          f" @ [{MINATAR_HIDDEN}, {A}]"))
    return out


def cases(agents, dtypes):
    """The kernels, one at a time (each built when it is reached)."""
    for tag in dtypes:
        dt = DTYPES[tag]
        for n in agents:
            for env, (o, d) in DDPG_ENVS.items():
                sizes = [o + d, H, H, 1]
                for rows, what in ((DDPG_BATCH, "b64"), (EXPECTED_DRAWS * DDPG_BATCH, "expected640")):
                    for bwd in (False, True):
                        yield _mlp_case(f"ddpg_critic_{env}_{what}_{'fwdbwd' if bwd else 'fwd'}_{tag}", "ddpg",
                                        n, dt, rows, sizes, bwd,
                                        f"[{rows}, {o + d}] @ [{o + d}, {H}] @ [{H}, {H}] @ [{H}, 1]")
            Hh, W, C, A = MINATAR
            for bwd in (False, True):
                yield _mlp_case(f"ddqn_mlp_b32_{'fwdbwd' if bwd else 'fwd'}_{tag}", "ddqn", n, dt, DDQN_BATCH,
                                [Hh * W * C, H, H, A], bwd,
                                f"[{DDQN_BATCH}, {Hh * W * C}] @ [{Hh * W * C}, {H}] @ [{H}, {H}] @ [{H}, {A}]")
            yield from _conv_cases(n, dt, tag)
        k = jax.random.split(jax.random.key(3), 4)
        yield dict(name=f"square_2048_{tag}", group="reference", agents=1, fn=jnp.matmul, weights=1,
                   args=(_rand(k[0], (2048, 2048), dt), _rand(k[1], (2048, 2048), dt, 2048 ** -0.5)),
                   flops=2 * 2048 ** 3, shape="[2048, 2048] @ [2048, 2048]")
        yield dict(name=f"shared_6400x64x64_{tag}", group="reference", agents=1, fn=jnp.matmul, weights=1,
                   args=(_rand(k[2], (6400, 64), dt), _rand(k[3], (64, 64), dt, 0.125)),
                   flops=2 * 6400 * 64 * 64, shape="[6400, 64] @ [64, 64], one weight for all rows")


def case_named(name: str, agents: int, dtype: str = "fp32") -> dict:
    """The kernel ``name`` of :func:`cases` at ``agents`` agents."""
    return next(c for c in cases([agents], [dtype]) if c["name"] == name)


# ------------------------------------------------------------------------------------------- timing
def _looped(fn, weights):
    """``(args, reps) -> outputs``: ``fn`` run ``reps`` times in one ``fori_loop``, its last outputs returned.

    Each iteration adds a negligible scalar from one element of each of the previous iteration's outputs to the
    weights (argument ``weights``), so no iteration can be hoisted, and the outputs are the loop's carry, so every
    iteration computes them whole.  Nothing else is done with them: a reduction over them is not the kernel's
    work, and XLA:CPU runs a mean over a [100, 400, 64] gradient as a YNNPACK reduce-window that takes longer
    than the forward and backward passes themselves.  The data stay fixed, so XLA may hoist data-only work (a
    transposed copy of the batch) out of the loop; ``bench_ddpg``/``bench_ddqn``'s update alone samples a new
    batch each update, as the learner does."""

    def run(args, reps):
        def body(_, out):
            c = sum(leaf.reshape(-1)[0].astype(jnp.float32) for leaf in jax.tree.leaves(out))
            a = list(args)
            a[weights] = jax.tree.map(lambda w: w + (jnp.clip(c, -1.0, 1.0) * 1e-30).astype(w.dtype), a[weights])
            return fn(*a)

        zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(fn, *args))
        return jax.lax.fori_loop(0, reps, body, zeros)

    return run


def measure(case, window, repeats) -> dict:
    run = jax.jit(_looped(case["fn"], case["weights"]))
    t = time.perf_counter()
    compiled = run.lower(case["args"], jnp.int32(1)).compile()
    compile_s = time.perf_counter() - t

    def once(reps):
        t = time.perf_counter()
        jax.block_until_ready(compiled(case["args"], jnp.int32(reps)))
        return time.perf_counter() - t

    once(1)
    reps = 1
    while (dt := once(reps)) < window / 4:      # second warm-up, and the trip count for one window
        reps *= max(2, min(64, int(window / 4 / max(dt, 1e-7))))
    reps = max(1, int(np.ceil(reps * window / dt)))
    per = statistics.median(once(reps) / reps for _ in range(repeats))

    plain = jax.jit(case["fn"]).lower(*case["args"]).compile()
    text = plain.as_text()
    out = jax.tree.leaves(plain(*case["args"]))
    digest = hashlib.sha256(b"".join(np.asarray(o).tobytes() for o in out)).hexdigest()[:16]
    return {"seconds": per, "gflops": case["flops"] / per / 1e9, "reps_per_window": reps, "compile_s": compile_s,
            "output_sha256": digest, **hlo_summary(text)}


def hlo_summary(text: str) -> dict:
    """Which libraries the compiled program calls, the element type its dots run in, and a hash of the
    program without metadata (equal hashes: the same compiled program)."""
    kinds = sorted(set(re.findall(r'"kind":"(__\w+)"', text)) | set(re.findall(r'custom_call_target="([^"]+)"', text)))
    dots = sorted(set(re.findall(r"=\s*(\w+)\[[\d,]*\]\S*\s+dot\(", text)))
    lines = text.splitlines()
    first = next((i for i, l in enumerate(lines) if l.startswith(("%", "ENTRY"))), 0)  # past the source tables
    bare = re.sub(r",?\s*metadata=\{[^}]*\}", "", "\n".join(lines[first:]))
    return {"library_fusions": kinds, "dot_element_types": dots, "hlo_dot_flops": hlo_dot_flops(text),
            "hlo_sha256": hashlib.sha256(bare.encode()).hexdigest()[:16]}


def hlo_dot_flops(text: str) -> int:
    """2·|out|·|contracted| summed over the ``dot`` instructions of an optimised HLO module (each computation
    counted once: a loop body once, not per trip)."""
    shapes = {m[1]: [int(d) for d in m[2].split(",") if d]
              for m in re.finditer(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*\w+\[([\d,]*)\]", text, re.M)}
    total = 0
    for line in text.splitlines():
        m = re.search(r"=\s*\w+\[([\d,]*)\]\S*\s+dot\(%?([\w.\-]+),", line)
        if not m:
            continue
        out = [int(d) for d in m[1].split(",") if d]
        lhs = shapes.get(m[2], [])
        contr = re.search(r"lhs_contracting_dims=\{([\d,]*)\}", line)
        k = int(np.prod([lhs[int(d)] for d in contr[1].split(",") if d])) if contr and lhs else 0
        total += 2 * int(np.prod(out)) * k
    return total


def worker(a) -> None:
    """One phase, in this process, under whatever ``XLA_FLAGS`` it was started with; each kernel's row is printed
    as it completes (a tagged json line), so that a crash inside XLA loses only the kernel it happened in."""
    if a.phase == "update":
        print(TAG + json.dumps({"update_alone": update_alone(a.agents)}), flush=True)
        return
    for case in cases(a.agents, a.dtypes):
        key = f"{case['name']}@{case['agents']}"
        if key in a.skip:
            continue
        print(TAG + json.dumps({"start": key}), flush=True)
        if a.phase == "probe":  # compile only
            r = hlo_summary(jax.jit(case["fn"]).lower(*case["args"]).compile().as_text())
        else:
            r = measure(case, a.window, a.repeats)
            print(f"{case['name']:<52} n={case['agents']:<4} {r['gflops']:8.2f} GFLOP/s  {r['library_fusions']}",
                  file=sys.stderr, flush=True)
        r.update(agents=case["agents"], group=case["group"], shape=case["shape"], flops=case["flops"])
        print(TAG + json.dumps({"key": key, "row": r}), flush=True)


def run_worker(a, phase: str, flags: str, agents=None, dtypes=None, tries: int = 8) -> dict:
    """``phase`` in a fresh process with ``flags`` appended to ``XLA_FLAGS`` (read once, when JAX's backend
    starts).  Where the process dies inside a kernel, that kernel is recorded as failed and the rest are run
    in a new process."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {flags}".strip()
    res = {"xla_flags": env["XLA_FLAGS"], "label": flags or "default", "phase": phase}
    rows, failed = {}, {}
    t = time.perf_counter()
    for _ in range(tries):
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", phase, "--agents",
               *map(str, agents or a.agents), "--dtypes", *(dtypes or a.dtypes), "--window", str(a.window),
               "--repeats", str(a.repeats), *(["--skip", *rows, *failed] if rows or failed else [])]
        print(f"--- {phase}, XLA_FLAGS={env['XLA_FLAGS']!r}", file=sys.stderr, flush=True)
        done = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, text=True)
        started = None
        for line in done.stdout.splitlines():
            if not line.startswith(TAG):
                continue
            msg = json.loads(line[len(TAG):])
            if "start" in msg:
                started = msg["start"]
            elif "key" in msg:
                rows[msg["key"]], started = msg["row"], None
            else:
                res.update(msg)
        if done.returncode == 0:
            break
        if started is None or phase == "update":
            res["error"] = f"exit status {done.returncode}"
            break
        failed[started] = f"the process died in this kernel (exit status {done.returncode})"
    else:
        res["error"] = f"gave up after {tries} processes died; the kernels not listed were not run"
    if phase != "update":
        res["kernels"] = rows
    if failed:
        res["failed_kernels"] = failed
    res["wall_s"] = time.perf_counter() - t
    return res


# -------------------------------------------------------------------------------------- update alone
def _abstract(f, *args):
    """(HLO dot FLOPs, cost_analysis flops) of ``jit(f)`` compiled at ``args``' shapes (nothing is run)."""
    c = jax.jit(f).lower(*args).compile()
    ca = c.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    return hlo_dot_flops(c.as_text()), float((ca or {}).get("flops", float("nan")))


def _with_ceiling(update, case_name, n, reps) -> tuple[float, float]:
    """(seconds of the update program ``(fn, keys)``, GFLOP/s of the ceiling kernel ``case_name`` at ``n``
    agents), timed in the same rounds (``_timing.fastest``), the kernel looped ``reps`` times: as many
    forward + backward passes as the program has updates, so both take about as long and the host's drift
    over minutes cannot bias their ratio (the kernel phase runs in another process, minutes earlier)."""
    case = case_named(case_name, n)
    kernel = (_looped(case["fn"], case["weights"]), case["args"], jnp.int32(reps))
    secs = _timing.fastest({"update": update, "ceiling": kernel}, repeats=2)
    return secs["update"], case["flops"] * reps / secs["ceiling"] / 1e9


def update_alone(agents) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import bench_ddpg
    import bench_ddqn
    from ecjax.deep import ddpg, ddqn
    from ecjax.envs import control

    out = {}
    for env in DDPG_ENVS:
        for n in agents:
            n_updates = max(250, 2000 // n)
            shared, _ = bench_ddpg.configs(env, control.default_backend(env), 250 + n_updates, 250, 10_000)
            case = f"ddpg_critic_{env}_b64_fwdbwd_fp32"
            secs, ceiling = _with_ceiling(bench_ddpg.part_programs(shared, n, ("update",))["update"], case, n,
                                          n_updates)
            keys = jax.random.split(jax.random.key(0), n)
            ts = jax.eval_shape(jax.vmap(lambda k: ddpg.init(shared, k)), keys)
            B, O, d = shared.batch_size, shared.obs_size, shared.action_size
            S = jax.ShapeDtypeStruct
            batch = {"obs": S((n, B, O), jnp.float32), "action": S((n, B, d), jnp.float32),
                     "reward": S((n, B), jnp.float32), "next_obs": S((n, B, O), jnp.float32),
                     "terminated": S((n, B), jnp.bool_), "noise": S((n, B, d), jnp.float32)}
            dot, ca = _abstract(jax.vmap(lambda t, b, k: ddpg.learn(shared, t, b, k, k)[0]), ts, batch, keys)
            out[f"ddpg_{env}_{n}"] = dict(learner="ddpg", env=env, agents=n, updates=n_updates, seconds=secs,
                                          dot_flops_per_update=dot, cost_analysis_flops_per_update=ca,
                                          ceiling_case=case, ceiling_gflops_same_rounds=ceiling)
            print(f"ddpg {env} n={n}: {n * n_updates / secs:.0f} updates/s, {dot * n_updates / secs / 1e9:.2f} "
                  "GFLOP/s (dots)", file=sys.stderr, flush=True)
    for n in agents:
        n_updates = max(240, 2000 // n // 20 * 20)
        shared, _ = bench_ddqn.configs(1000 + n_updates)
        case = "ddqn_mlp_b32_fwdbwd_fp32"
        secs, ceiling = _with_ceiling(bench_ddqn.part_programs(shared, n, ("update",))["update"], case, n, n_updates)
        net = ddqn.network(shared)
        keys = jax.random.split(jax.random.key(0), n)
        ts = jax.eval_shape(jax.vmap(lambda k: ddqn.init(shared, net, k)), keys)

        def grads(ts):  # the update's matmuls: the target and the gradient (Adam has none)
            batch = jax.tree.map(lambda d: d[: shared.batch_size], ts.buffer.data)
            y = ddqn.td_targets(shared, net, ts.params, ts.target_params, batch)
            return jax.grad(lambda p: ddqn.loss_fn(shared, net, p, ts.target_params, batch, y)[0])(ts.params)

        dot, ca = _abstract(jax.vmap(grads), ts)
        out[f"ddqn_{n}"] = dict(learner="ddqn", env="Breakout-MinAtar", agents=n, updates=n_updates, seconds=secs,
                                dot_flops_per_update=dot, cost_analysis_flops_per_update=ca,
                                cost_analysis_note="target and gradient only (no Adam)",
                                ceiling_case=case, ceiling_gflops_same_rounds=ceiling)
        print(f"ddqn n={n}: {n * n_updates / secs:.0f} updates/s, {dot * n_updates / secs / 1e9:.2f} GFLOP/s (dots)",
              file=sys.stderr, flush=True)
    for r in out.values():
        r["updates_per_s"] = r["agents"] * r["updates"] / r["seconds"]
        r["achieved_gflops"] = r["dot_flops_per_update"] * r["updates"] / r["seconds"] / 1e9
    return out


# ------------------------------------------------------------------------------------------- output
def markdown(rec) -> str:
    variants = [v for v in rec["variants"] if "kernels" in v]
    base = variants[0]["kernels"]
    short = ["default"] + [v["label"].replace("--xla_cpu_", "").replace("experimental_", "") for v in variants[1:]]
    lines = [f"# XLA:CPU matmul ceiling at the learners' shapes ({rec['device']['cpu_model']}, "
             f"jax {rec['versions'].get('jax')})", "",
             f"Load average {rec['loadavg_start'][0]:.2f} at the start, {rec['loadavg_end'][0]:.2f} at the end: the "
             "machine may be shared, so only ratios within this run count.  GFLOP/s = analytic 2·M·N·K / median "
             "time; `=` marks a variant whose output is bitwise equal to the default flags'.", "",
             "| kernel | agents | " + " | ".join(short) + " |", "|---|---:|" + "---:|" * len(short)]
    for name, r in base.items():
        cells = []
        for v in variants:
            k = v["kernels"].get(name)
            cells.append(("died" if name in v.get("failed_kernels", {}) else "—") if k is None else f"{k['gflops']:.1f}"
                         + ("" if v is variants[0] else (" =" if k["output_sha256"] == r["output_sha256"] else " ≠")))
        lines.append(f"| {name.split('@')[0]} | {r['agents']} | " + " | ".join(cells) + " |")
    for u in rec.get("update_alone", []):
        if "update_alone" not in u:
            lines += ["", f"Update alone under {u['label']}: {u.get('error')}"]
            continue
        lines += ["", f"## Update alone vs the ceiling at its shapes (XLA_FLAGS variant: {u['label']}; fp32)", "",
                  "| learner | agents | updates/s | dot GFLOP/s | ceiling GFLOP/s (fwd+bwd MLP kernel, same rounds) "
                  "| fraction | the kernel phase's ceiling | cost_analysis / dot FLOPs |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|"]
        for r in u["update_alone"].values():
            lines.append(f"| {r['learner']} {r['env']} | {r['agents']} | {r['updates_per_s']:.0f} | "
                         f"{r['achieved_gflops']:.2f} | {r['ceiling_gflops']:.2f} | {r['fraction_of_ceiling']:.2f} | "
                         f"{r['ceiling_gflops_kernel_phase']:.2f} | "
                         f"{r['cost_analysis_flops_per_update'] / max(r['dot_flops_per_update'], 1):.2f} |")
    if rec.get("probes"):
        lines += ["", "## Flags only compiled (fp32, 100 agents): the same compiled program as the default flags?", ""]
        for v in rec["probes"][1:]:
            same = v.get("same_compiled_program_as_default")
            libs = sorted({k for r in v.get("kernels", {}).values() for k in r["library_fusions"]})
            lines.append(f"- `{v['label']}`: " + (v.get("error", "") if same is None else
                         f"{sum(same.values())}/{len(same)} kernels unchanged; libraries {libs}"))
    lines += ["", "    " + rec["command"], ""]
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agents", type=int, nargs="+", default=None, help="agent counts (default 1 10 100; --quick 100)")
    p.add_argument("--variant-agents", type=int, nargs="+", default=None,
                   help="agent counts at which the --xla-flags variants are timed (default 1 100; --quick 100)")
    p.add_argument("--dtypes", nargs="+", default=None, help="fp32 and/or bf16 (default both; --quick fp32)")
    p.add_argument("--xla-flags", action="append", default=None, metavar="FLAGS",
                   help="an XLA_FLAGS variant timed beside the default flags; repeat for more; write it as "
                        "--xla-flags=--xla_cpu_... (argparse reads a bare '--xla_...' as an option); "
                        f"--xla-flags= alone: none (default: {DEFAULT_VARIANTS})")
    p.add_argument("--probe-flags", action="append", default=None, metavar="FLAGS",
                   help=f"a variant only compiled, fp32 at the largest agent count (default: {DEFAULT_PROBES})")
    p.add_argument("--update-flags", action="append", default=None, metavar="FLAGS",
                   help="a variant under which the update-alone phase runs too (default: none)")
    p.add_argument("--window", type=float, default=None, help="seconds per timed window (default 0.2; --quick 0.05)")
    p.add_argument("--repeats", type=int, default=3, help="timed windows per kernel (the median is kept)")
    p.add_argument("--update", action=argparse.BooleanOptionalAction, default=None,
                   help="time each learner's update alone (bench_ddpg/bench_ddqn parts) against the ceiling "
                        "(default: on, off with --quick)")
    p.add_argument("--quick", action="store_true",
                   help="fp32 at 100 agents, the first variant only, 0.05 s windows, no update phase, no probes")
    p.add_argument("--worker", choices=["kernels", "probe", "update"], default=None, dest="phase",
                   help=argparse.SUPPRESS)
    p.add_argument("--skip", nargs="*", default=[], help=argparse.SUPPRESS)
    p.add_argument("--out", default="results/benchmarks")
    a = p.parse_args(argv)
    a.agents = a.agents or ([100] if a.quick else [1, 10, 100])
    a.dtypes = a.dtypes or (["fp32"] if a.quick else list(DTYPES))
    a.variant_agents = a.variant_agents or ([100] if a.quick else [1, 100])
    a.window = a.window if a.window is not None else (0.05 if a.quick else 0.2)
    a.update = (not a.quick) if a.update is None else a.update
    if min(a.agents) < 1:
        p.error(f"argument --agents must be >= 1; got {a.agents}")
    if not a.phase and not set(a.variant_agents) <= set(a.agents):
        p.error(f"argument --variant-agents must be among --agents {a.agents}; got {a.variant_agents}")
    if a.repeats < 1:
        p.error(f"argument --repeats must be >= 1; got {a.repeats}")
    if not 0 < a.window <= 10:
        p.error(f"argument --window must be in (0, 10] seconds; got {a.window}")
    for d in a.dtypes:
        if d not in DTYPES:
            p.error(f"argument --dtypes: {d!r} is not one of {list(DTYPES)}")
    flags = DEFAULT_VARIANTS[:1 if a.quick else None] if a.xla_flags is None else [f.strip() for f in a.xla_flags if f.strip()]
    probes = (([] if a.quick else DEFAULT_PROBES) if a.probe_flags is None
              else [f.strip() for f in a.probe_flags if f.strip()])
    update_flags = [] if a.update_flags is None else [f.strip() for f in a.update_flags if f.strip()]
    for name, given in (("--xla-flags", flags), ("--probe-flags", probes), ("--update-flags", update_flags)):
        for f in given:
            if not all(w.startswith("--xla_") for w in f.split()):
                p.error(f"argument {name}: each variant must be XLA flags like '--xla_cpu_...'; got {f!r}")
    if a.phase:
        worker(a)
        return

    t0 = time.perf_counter()
    rec = {"benchmark": "XLA:CPU matmul GFLOP/s at the deep learners' shapes, per XLA_FLAGS variant",
           "command": " ".join(["python", "experiments/bench_ceiling.py", *(argv if argv is not None else sys.argv[1:])]),
           "settings": {k: v for k, v in vars(a).items() if k != "phase"}, "loadavg_start": os.getloadavg(),
           "cpu_affinity": sorted(os.sched_getaffinity(0)),
           "variants": [run_worker(a, "kernels", f, agents=None if not f else a.variant_agents) for f in ["", *flags]]}
    base = rec["variants"][0]
    if not base.get("kernels"):
        raise SystemExit(f"the default-flags worker failed: {base.get('error')}")
    for v in rec["variants"][1:]:
        if "kernels" in v:
            same = {k: r["output_sha256"] == base["kernels"][k]["output_sha256"] for k, r in v["kernels"].items()}
            v.update(bitwise_equal_to_default=same, all_bitwise_equal_to_default=all(same.values()),
                     speedup_vs_default={k: r["gflops"] / base["kernels"][k]["gflops"] for k, r in v["kernels"].items()})
    if probes:
        ref = run_worker(a, "probe", "", agents=[max(a.agents)], dtypes=["fp32"])
        rec["probes"] = [ref] + [run_worker(a, "probe", f, agents=[max(a.agents)], dtypes=["fp32"]) for f in probes]
        for v in rec["probes"][1:]:
            if "kernels" in v:
                v["same_compiled_program_as_default"] = {k: r["hlo_sha256"] == ref["kernels"][k]["hlo_sha256"]
                                                         for k, r in v["kernels"].items()}
    if a.update:
        rec["update_alone"] = []
        for f in ["", *update_flags]:
            u = run_worker(a, "update", f)
            kern = next((v for v in rec["variants"] if v["label"] == (f or "default") and "kernels" in v), base)
            for r in u.get("update_alone", {}).values():
                key = f"{r['ceiling_case']}@{r['agents']}"
                r["ceiling_gflops"] = r["ceiling_gflops_same_rounds"]
                r["ceiling_gflops_kernel_phase"] = (kern["kernels"].get(key) or base["kernels"][key])["gflops"]
                r["ceiling_gflops_kernel_phase_default_flags"] = base["kernels"][key]["gflops"]
                r["fraction_of_ceiling"] = r["achieved_gflops"] / r["ceiling_gflops"]
            rec["update_alone"].append(u)
    rec["flops_note"] = ("kernels: analytic 2·M·N·K over the kernel's matmuls ('flops'; 'hlo_dot_flops' is the "
                         "count from the compiled HLO's dot instructions, which misses any dot XLA rewrote into "
                         "other ops, e.g. the K = 1 backward of the critic's last layer); update alone: the HLO "
                         "dot count of one vmapped update (cost_analysis()['flops'], all ops, beside it)")
    rec["loadavg_end"] = os.getloadavg()
    rec["wall_s"] = time.perf_counter() - t0
    rec.update(provenance())
    out = Path(a.out)
    save_json(rec, out / "ceiling.json")
    (out / "ceiling.md").write_text(markdown(rec))
    print(f"written to {out}/ceiling.json and ceiling.md in {rec['wall_s']:.0f}s", file=sys.stderr)


if __name__ == "__main__":
    main()

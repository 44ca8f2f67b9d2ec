"""The one-call sweep: ``run(config, key) -> metrics`` over a grid × seeds, as one ``jit(vmap)``.

``config`` is a ``flax.struct`` dataclass (rejax style): numeric hyperparameters
are pytree leaves and can be grid axes (swept in the one vmapped call); shapes
and choices are static fields (``struct.field(pytree_node=False)``), and a grid
axis over a static field is run as one compiled call per value.  Nested fields
are addressed with dots (``"mdp.gamma"``).

Each agent's PRNG key is ``fold_in(key(seed), hash(grid point))``: it depends on
the agent's seed and grid point only, never on its position in the batch, so an
agent gives the same result alone or inside any sweep.  Axes named in
``common_random_numbers`` are left out of the hash (agents that differ only in
those axes share their randomness).

Bitwise, too: XLA compiles a batch of one agent to scalar code whose float
rounding (fused multiply-adds) can differ by an ulp from the vectorised code of
any larger batch, and tabular learners amplify an ulp into a different argmax
later.  So every compiled batch holds at least two agents (a lone agent is
padded with a copy of itself, dropped afterwards), and the learners reduce in a
fixed order (:func:`ecjax.criterion.policy_average`).  With ``batch_size`` the
agents of one call are run ``batch_size`` at a time inside the same jit
(``lax.map``), which keeps each slice's state in cache; results do not change.
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ecjax.sweeps import distributed, memory
from ecjax.sweeps.progress import Progress, reporting
from ecjax.sweeps.resume import ChunkStore, fingerprint
from ecjax.sweeps.grid import Grid, as_grid, point_hash
from ecjax.sweeps.result import SweepResult


def _get(config: Any, path: str) -> Any:
    obj = config
    for part in path.split("."):
        if not dataclasses.is_dataclass(obj) or part not in {f.name for f in dataclasses.fields(obj)}:
            fields = sorted(f.name for f in dataclasses.fields(obj)) if dataclasses.is_dataclass(obj) else []
            raise ValueError(f"unknown grid axis '{path}': {type(obj).__name__} has no field '{part}' (fields: {fields})")
        obj = getattr(obj, part)
    return obj


def _set(config: Any, path: str, value: Any) -> Any:
    head, _, rest = path.partition(".")
    if not rest:
        return config.replace(**{head: value})
    return config.replace(**{head: _set(getattr(config, head), rest, value)})


def _is_static(config: Any, path: str) -> bool:
    obj = config
    parts = path.split(".")
    for part in parts[:-1]:
        obj = getattr(obj, part)
    f = {f.name: f for f in dataclasses.fields(obj)}[parts[-1]]
    return not f.metadata.get("pytree_node", True)


def agent_keys(seeds: np.ndarray, hashes: np.ndarray) -> jax.Array:
    """``[N]`` typed keys ``fold_in(key(seed), hash)``: one per agent, position-free."""
    return jax.vmap(lambda s, h: jax.random.fold_in(jax.random.key(s), h))(
        jnp.asarray(seeds, jnp.uint32), jnp.asarray(hashes, jnp.uint32)
    )


def _seeds(seeds: int | Sequence[int]) -> np.ndarray:
    if isinstance(seeds, (int, np.integer)) and not isinstance(seeds, bool):
        if seeds < 1:
            raise ValueError(f"argument 'seeds' must be >= 1 (a count) or a list of seeds; got {seeds}")
        return np.arange(int(seeds), dtype=np.int64)
    if isinstance(seeds, (str, bytes, float)) or not hasattr(seeds, "__iter__"):
        raise ValueError(f"argument 'seeds' must be a count >= 1 or a list of seeds; got {seeds!r}")
    arr = np.asarray(list(seeds))
    if arr.size == 0:
        raise ValueError("argument 'seeds' is empty; give a count >= 1 or a list of non-negative integers")
    if not np.issubdtype(arr.dtype, np.integer) or (arr < 0).any() or (arr >= 2**32).any():
        raise ValueError("argument 'seeds' must hold integers in [0, 2**32)")
    if len(set(arr.tolist())) != arr.size:
        raise ValueError("argument 'seeds' has repeated seeds; repeated agents would be identical")
    return arr.astype(np.int64)


def _check_values(config: Any, name: str, values: np.ndarray) -> None:
    """An axis' values must fit the config field's shape; each value must pass ``config.check()``."""
    current = _get(config, name)
    want = np.shape(current)
    if values.shape[1:] != want:
        raise ValueError(
            f"grid axis '{name}' has values of shape {values.shape[1:]} but config field '{name}' has shape {want}"
        )


def validate(config: Any, grid: Grid) -> None:
    """Checks names, shapes and (via ``config.check()`` if defined) every axis value, before any work."""
    check = getattr(config, "check", None)
    for a in grid.axes:
        _check_values(config, a.name, a.values)
    if check is None:
        return
    check()
    for a in grid.axes:
        for v in a.values:
            _set(config, a.name, _cast_like(_get(config, a.name), v)).check()


def _cast_like(current: Any, value: Any) -> Any:
    if isinstance(current, (bool, int, float, str)) or current is None:
        return value.item() if isinstance(value, np.ndarray) and value.ndim == 0 else value
    return jnp.asarray(value, dtype=jnp.asarray(current).dtype)


def sweep(
    run: Callable[[Any, jax.Array], Any],
    config: Any,
    grid: Grid | Mapping[str, Any] | None = None,
    seeds: int | Sequence[int] = 1,
    *,
    common_random_numbers: Sequence[str] = (),
    step_axes: Mapping[str, Any] | None = None,
    name: str | None = None,
    batch_size: int | None = None,
    split_axes: Sequence[str] = (),
    devices: int | str | Sequence[Any] | None = None,
    memory_budget: int | float | str | None = None,
    chunk_size: int | None = None,
    resume: str | os.PathLike | None = None,
    restart: bool = False,
    progress: bool = False,
    pad_to: int | None = None,
) -> SweepResult:
    """Runs ``run(config', key)`` for every (grid point, seed) and returns one labelled table.

    Args:
      run: a pure, jittable ``run(config, key) -> metrics`` (a pytree of arrays; scalars
        become columns, arrays become curves kept with their step axis).
      config: a ``flax.struct`` dataclass; grid axes name its fields.
      grid: a :class:`~ecjax.sweeps.grid.Grid` or ``{name: values}`` (cartesian product).
      seeds: a count (seeds 0..n-1) or explicit non-negative integer seeds.
      common_random_numbers: axis names excluded from the key derivation.
      step_axes: ``{metric name: steps}`` for curve metrics (the x-axis of each curve).
      name: optional sweep name (kept in the result).
      batch_size: run the vmapped agents this many at a time inside the one compiled call
        (``lax.map``; the agent count is padded to a multiple).  ``None``: all at once.  Smaller
        slices keep the agents' state in cache; it changes speed and memory, never results.
      split_axes: traced (numeric) axes to run as one compiled call per value, as static axes
        are.  A learner's ``lax.cond`` on such a leaf then stays a real branch and skips the other
        values' work (σ-DDPG's criterion: only Expected pays for its noise draws).  Keys and
        rows are as without it; numbers agree to rounding, not bitwise (an unbatched leaf can
        compile to fused multiply-adds that a batched one does not).
      devices: shard the agent axis over several devices, one jit (``shard_map``: each device
        runs its block of agents as one device would).  ``None``: the default device; ``"all"``:
        every local device; an int: that many local devices; or a list of devices.  On a CPU,
        ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (set before JAX starts) makes N
        host devices, one thread each.  Each device's block holds at least two agents.  After
        ``jax.distributed.initialize`` (several processes or hosts), ``None`` and ``"all"`` mean every
        device of every process (:mod:`ecjax.sweeps.distributed`).
      memory_budget: bytes one compiled call may use (an int, or ``"8GiB"``, ``"500MB"``); default
        half the memory available now.  Before compiling, one agent's memory is estimated from its
        jaxpr (:mod:`ecjax.sweeps.memory`); agents that would not fit in one call run in chunks of
        as many as fit, one after the other through the same compiled function.  A sweep whose
        single agent does not fit is refused, with the estimate in the message.
      chunk_size: at most this many agents per compiled call (default: as many as the budget allows).
        Per-agent results never depend on the chunking for the tabular learners (bitwise); for the
        deep learners they are bitwise for the same chunk size (XLA CPU may round differently
        for different batch widths).
      resume: a folder where each finished chunk is written atomically (:mod:`ecjax.sweeps.resume`);
        re-running the same sweep after it was killed loads them and runs only the rest, and ends
        with the rows of an uninterrupted run.  A different sweep (config, grid, seeds, settings or
        package versions) is refused there unless ``restart=True``, which discards the old chunks.
      progress: a progress bar over agent-steps (rate, ETA), fed from inside the jitted loop by the
        learners' :func:`ecjax.sweeps.progress.tick` (a host callback a few dozen times per run, that
        changes no result); over agents, chunk by chunk, for a ``run`` that does not tick.
      pad_to: run every compiled call at exactly this width, padding with copies of the last agent:
        an agent re-run alone at its original chunk width runs the same program, so it matches its
        row bitwise for the deep learners too (``ecjax rerun``).

    Returns:
      A :class:`SweepResult` with one row per (grid point, seed), grid points in
      product order and seeds innermost.

    Raises:
      ValueError: unknown axis names, empty or mismatched axes, values that fail
        ``config.check()``, or bad seeds; raised before anything is compiled.
    """
    if not callable(run):
        raise TypeError(f"argument 'run' must be a function run(config, key) -> metrics; got {type(run).__name__}")
    g = as_grid(grid)
    seeds_arr = _seeds(seeds)
    if not isinstance(progress, bool):
        raise ValueError(f"argument 'progress' must be True or False; got {progress!r}")
    if resume is not None and os.path.exists(resume) and not os.path.isdir(resume):
        raise ValueError(f"argument 'resume' must be a folder; {resume} is a file")
    if step_axes is not None and (not isinstance(step_axes, Mapping)
                                  or any(np.ndim(v) != 1 for v in step_axes.values())):
        raise ValueError("argument 'step_axes' must map metric names to 1-d arrays of steps")
    if batch_size is not None and (isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer))
                                   or batch_size < 2):
        raise ValueError(f"argument 'batch_size' must be None or an integer >= 2; got {batch_size!r}")
    for n in common_random_numbers:
        if n not in g.names:
            raise ValueError(f"argument 'common_random_numbers' names '{n}', which is not a grid axis ({list(g.names)})")
    for n in split_axes:
        if n not in g.names:
            raise ValueError(f"argument 'split_axes' names '{n}', which is not a grid axis ({list(g.names)})")
    mesh = _mesh(devices)
    # Every process of a multi-process sweep must plan the same chunks: process 0's budget is used.
    budget = distributed.same_everywhere(memory.parse_budget(memory_budget))
    if chunk_size is not None and (isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer))
                                   or chunk_size < 2):
        raise ValueError(f"argument 'chunk_size' must be None or an integer >= 2; got {chunk_size!r}")
    if pad_to is not None and (isinstance(pad_to, bool) or not isinstance(pad_to, (int, np.integer)) or pad_to < 2
                               or pad_to % (1 if mesh is None else mesh.size)):
        raise ValueError(f"argument 'pad_to' must be None or an integer >= 2 and a multiple of the device count; "
                         f"got {pad_to!r}")
    validate(config, g)
    store = None
    if resume is not None:
        settings = {"common_random_numbers": list(common_random_numbers), "split_axes": list(split_axes),
                    "batch_size": batch_size, "chunk_size": chunk_size, "devices": 1 if mesh is None else mesh.size}
        store = ChunkStore(resume, fingerprint(run, config, g.describe(), seeds_arr, settings), restart=restart,
                           writer=distributed.is_writer())
        distributed.barrier("ecjax.sweep.resume")  # process 0 has set the folder up before anyone reads it

    P, n_seeds = g.size, seeds_arr.size
    N = P * n_seeds
    pts = g.points()
    row_vals = {k: np.repeat(v, n_seeds, axis=0) for k, v in pts.items()}
    row_seeds = np.tile(seeds_arr, P)
    key_names = [n for n in g.names if n not in set(common_random_numbers)]
    hashes_pt = np.array([point_hash(key_names, [pts[n][i] for n in key_names]) for i in range(P)], dtype=np.int64)
    row_hash = np.repeat(hashes_pt, n_seeds)
    # Raw key data (uint32 [N, 2]): plain arrays travel to other processes' devices; `one` wraps them.
    keys = np.asarray(jax.random.key_data(agent_keys(row_seeds, row_hash)))

    static_names = [n for n in g.names if _is_static(config, n) or n in split_axes]
    traced_names = [n for n in g.names if n not in static_names]
    for n in traced_names:
        if row_vals[n].dtype.kind == "U":
            raise ValueError(f"grid axis '{n}' holds strings, but config field '{n}' is a traced (numeric) leaf")
    # One compiled call per combination of static values (shapes, choices); one jit(vmap) each.
    value_key = lambda v: v.item() if v.ndim == 0 else tuple(v.ravel().tolist())
    static_rows = [tuple(value_key(row_vals[n][i]) for n in static_names) for i in range(N)]
    groups: dict[tuple, list[int]] = {}
    for i, combo in enumerate(static_rows):
        groups.setdefault(combo, []).append(i)

    t0 = time.perf_counter()
    compile_s = run_s = 0.0
    chunks = chunks_run = 0
    plan: list[dict[str, int]] = []
    pieces: list[tuple[np.ndarray, Any]] = []
    bar = Progress(N, name or "sweep", show=distributed.is_writer()) if progress else None
    for gi, rows in enumerate(groups.values()):
        rows = np.asarray(rows)
        cfg = config
        for n in static_names:
            cfg = _set(cfg, n, _cast_like(_get(config, n), row_vals[n][rows[0]]))
        batched = {n: jnp.asarray(row_vals[n][rows], dtype=jnp.asarray(_get(config, n)).dtype) for n in traced_names}

        def one(c, vals, key_data):
            for n, v in vals.items():
                c = _set(c, n, v)
            return run(c, jax.random.wrap_key_data(key_data))

        n = rows.size
        D = 1 if mesh is None else mesh.size
        one_vals = jax.tree.map(lambda v: v[0], batched)
        with reporting(bar):  # tracing declares the learner's steps to the progress bar
            per_agent = memory.agent_bytes(one, cfg, one_vals, keys[rows[0]])
        stored = store.width(gi) if store is not None else None
        stored = pad_to if pad_to is not None else stored
        if stored is not None:  # resuming (the first run's widths) or padding to a given width
            width = stored
            bs = None if batch_size is None or batch_size >= width // D else batch_size
        else:
            width, bs = _chunk_width(n, D, batch_size, chunk_size, per_agent, budget)

        def chunk_args(start, width):
            chunk = rows[start:start + width]
            # Pad to the chunk width (>= 2 agents per device, a multiple of the slice) with copies of the last one.
            pad = np.concatenate([np.arange(chunk.size), np.full(width - chunk.size, chunk.size - 1)])
            return chunk, distributed.place(
                (cfg, jax.tree.map(lambda v: v[start:start + width][pad], batched), keys[chunk][pad]), mesh)

        def compile_for(width, bs):
            nonlocal compile_s
            tc = time.perf_counter()
            with reporting(bar):
                compiled = jax.jit(_sharded(_batched(one, bs), mesh)).lower(*chunk_args(0, width)[1]).compile()
            compile_s += time.perf_counter() - tc
            return compiled, _xla_bytes(compiled)

        compiled = xla_bytes = None
        if store is None or any(store.load(gi, s0, width) is None for s0 in range(0, n, width)):
            compiled, xla_bytes = compile_for(width, bs)
            for _ in range(3 if stored is None else 0):
                if xla_bytes is None or xla_bytes <= budget:
                    break
                # XLA needs more than the estimate: replan from its own figure (5% margin), compile again.
                measured = max(per_agent, int(1.05 * xla_bytes / width))
                new_width, new_bs = _chunk_width(n, D, batch_size, chunk_size, measured, budget)
                if new_width >= width:
                    break
                width, bs = new_width, new_bs
                compiled, xla_bytes = compile_for(width, bs)
            distributed.check_same(width, "chunk width")
        if store is not None:
            store.set_width(gi, width)
        per_callback = bs or width // D  # agents behind one progress callback: a device's block, or a slice
        for start in range(0, n, width):
            chunk, args = chunk_args(start, width)
            flat = store.load(gi, start, width) if store is not None else None
            loaded = flat is not None
            if not loaded:
                if bar is not None:
                    bar.start_chunk(chunk.size, width, per_callback)
                tr = time.perf_counter()
                out = distributed.gather(jax.block_until_ready(compiled(*args)))
                run_s += time.perf_counter() - tr
                flat = {k: v[: chunk.size] for k, v in _flatten(out).items()}
                if store is not None:
                    store.save(gi, start, width, flat)
                chunks_run += 1
            if bar is not None:
                bar.end_chunk(chunk.size, ran=not loaded)
            pieces.append((chunk, flat))
            chunks += 1
        plan.append({"agents": int(n), "chunk_width": int(width), "agent_bytes_estimate": int(per_agent),
                     "xla_agent_bytes": None if xla_bytes is None else int(-(-xla_bytes // width))})

    if bar is not None:
        bar.close()
    metrics = _assemble(pieces, N)
    return SweepResult(
        grid=g,
        axes=row_vals,
        seeds=row_seeds,
        key_hash=row_hash,
        metrics=metrics,
        step_axes={k: np.asarray(v) for k, v in (step_axes or {}).items()},
        timing={"compile_s": compile_s, "run_s": run_s, "wall_s": time.perf_counter() - t0, "chunks": chunks,
                "chunks_run": chunks_run,
                "memory_budget": budget, "calls": plan},
        name=name,
        axis_index={k: np.repeat(v, n_seeds) for k, v in g.indices().items()},
    )


def _xla_bytes(compiled) -> int | None:
    """What XLA allocates for a compiled call (arguments, outputs, temporaries), if it says."""
    try:
        m = compiled.memory_analysis()
        return int(m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes)
    except Exception:  # not every backend reports it
        return None


def _chunk_width(n: int, D: int, batch_size: int | None, chunk_size: int | None, per_agent: int,
                 budget: int) -> tuple[int, int | None]:
    """Agents per compiled call (a multiple of D, >= 2 per device, a multiple of the slice) and the slice."""
    fit = budget // max(per_agent, 1)
    smallest = 2 * D if batch_size is None else D * -(-2 // batch_size) * batch_size
    if fit < smallest:
        raise ValueError(
            f"argument 'memory_budget': one agent needs about {memory.human(per_agent)} (estimated from its "
            f"program), and a call holds at least {smallest} agent(s) ({D} device(s), >= 2 agents each); the "
            f"budget is {memory.human(budget)}. Raise the budget or shrink the agent (e.g. its replay buffer).")
    want = min(n, fit, chunk_size if chunk_size is not None else n)
    per_device = max(2, -(-want // D))
    bs = None if batch_size is None or batch_size >= per_device else batch_size
    if bs is not None:
        per_device = -(-per_device // bs) * bs
    # Round down (not up) while over the budget or the requested chunk size.
    limit = min(fit, chunk_size if chunk_size is not None else fit)
    step = D * (bs or 1)
    width = D * per_device
    while width > max(limit, smallest) and width - step >= smallest:
        width -= step
    return width, bs


def _mesh(devices) -> Any:
    """A one-axis ("agents") mesh over the requested devices, or ``None`` for the default device."""
    if distributed.multi():  # jax.distributed: one mesh over every process's devices
        if devices not in (None, "all"):
            raise ValueError(f"argument 'devices': a multi-process sweep ({jax.process_count()} processes) spans "
                             f"every process's devices; pass None or 'all'; got {devices!r}")
        return jax.sharding.Mesh(np.asarray(jax.devices()), ("agents",))
    if devices is None:
        return None
    local = jax.local_devices()
    if isinstance(devices, str):
        if devices != "all":
            raise ValueError(f"argument 'devices' must be None, 'all', a count or a list of devices; got {devices!r}")
        chosen = local
    elif isinstance(devices, (int, np.integer)) and not isinstance(devices, bool):
        if not 1 <= devices <= len(local):
            raise ValueError(f"argument 'devices' asks for {devices} devices; {len(local)} local device(s) exist "
                             "(on a CPU, XLA_FLAGS=--xla_force_host_platform_device_count=N makes N)")
        chosen = local[: int(devices)]
    else:
        chosen = list(devices)
        if not chosen or not all(isinstance(d, jax.Device) for d in chosen) or len(set(chosen)) != len(chosen):
            raise ValueError(f"argument 'devices' must list distinct jax devices; got {devices!r}")
    return jax.sharding.Mesh(np.asarray(chosen), ("agents",))


def _sharded(f: Callable, mesh) -> Callable:
    """``f(config, vals, keys)`` with the agent axis split over ``mesh``; the config is replicated."""
    if mesh is None:
        return f
    P = jax.sharding.PartitionSpec
    return jax.shard_map(f, mesh=mesh, in_specs=(P(), P("agents"), P("agents")), out_specs=P("agents"),
                         check_vma=False)


def _batched(one: Callable, batch_size: int | None) -> Callable:
    """``one(config, vals, key)`` over a leading agent axis of ``vals`` and ``key``."""
    if batch_size is None:
        return jax.vmap(one, in_axes=(None, 0, 0))
    return lambda c, vals, keys: jax.lax.map(lambda vk: one(c, *vk), (vals, keys), batch_size=batch_size)


def _flatten(tree: Any, prefix: str = "") -> dict[str, np.ndarray]:
    if isinstance(tree, Mapping):
        out = {}
        for k, v in tree.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    if dataclasses.is_dataclass(tree):
        return _flatten({f.name: getattr(tree, f.name) for f in dataclasses.fields(tree)}, prefix)
    if isinstance(tree, (tuple, list)):
        return _flatten({str(i): v for i, v in enumerate(tree)}, prefix)
    return {prefix[:-1] or "value": np.asarray(tree)}


def _assemble(pieces, N) -> dict[str, np.ndarray]:
    flat = [(rows, _flatten(out)) for rows, out in pieces]
    names = list(flat[0][1])
    metrics = {}
    for n in names:
        first = flat[0][1][n]
        if all(f[n].shape[1:] == first.shape[1:] for _, f in flat):
            arr = np.empty((N, *first.shape[1:]), dtype=first.dtype)
            for rows, f in flat:
                arr[rows] = f[n]
        else:  # static axes changed a curve's length: keep one array per row
            arr = np.empty(N, dtype=object)
            for rows, f in flat:
                for j, r in enumerate(rows):
                    arr[r] = f[n][j]
        metrics[n] = arr
    return metrics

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

from ecjax import host
from ecjax.sweeps import agents as agents_of
from ecjax.sweeps import distributed, fields, memory
from ecjax.sweeps import metrics as metrics_of
from ecjax.sweeps.progress import Progress, reporting
from ecjax.sweeps.resume import ChunkStore, fingerprint
from ecjax.sweeps.grid import Grid, as_grid, point_hash
from ecjax.sweeps import result as result_of
from ecjax.sweeps.result import SweepResult

validate = fields.validate  # kept here too: sweep's own entry point for "check a grid against a config"


def agent_keys(seeds: np.ndarray, hashes: np.ndarray) -> jax.Array:
    """``[N]`` typed keys ``fold_in(key(seed), hash)``: one per agent, position-free."""
    return jax.vmap(lambda s, h: jax.random.fold_in(jax.random.key(s), h))(
        jnp.asarray(seeds, jnp.uint32), jnp.asarray(hashes, jnp.uint32)
    )


def _seed_count(seeds: int | Sequence[int]) -> int:
    """How many seeds, checked before any array of them is made (a count of 10**9 allocates nothing)."""
    if isinstance(seeds, (int, np.integer)) and not isinstance(seeds, bool):
        if seeds < 1:
            raise ValueError(f"argument 'seeds' must be >= 1 (a count) or a list of seeds; got {seeds}")
        return int(seeds)
    if isinstance(seeds, (str, bytes, float)) or not hasattr(seeds, "__len__"):
        raise ValueError(f"argument 'seeds' must be a count >= 1 or a list of seeds; got {seeds!r}")
    return len(seeds)


def _seeds(seeds: int | Sequence[int]) -> np.ndarray:
    if isinstance(seeds, (int, np.integer)) and not isinstance(seeds, bool):
        return np.arange(_seed_count(seeds), dtype=np.int64)
    _seed_count(seeds)
    arr = np.asarray(list(seeds))
    if arr.size == 0:
        raise ValueError("argument 'seeds' is empty; give a count >= 1 or a list of non-negative integers")
    if not np.issubdtype(arr.dtype, np.integer) or (arr < 0).any() or (arr >= 2**32).any():
        raise ValueError("argument 'seeds' must hold integers in [0, 2**32)")
    if len(set(arr.tolist())) != arr.size:
        raise ValueError("argument 'seeds' has repeated seeds; repeated agents would be identical")
    return arr.astype(np.int64)


def _check_int(name: str, value: Any, minimum: int) -> None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum):
        raise ValueError(f"argument '{name}' must be None or an integer >= {minimum}; got {value!r}")


def _check_options(run, g: Grid, *, progress, resume, step_axes, batch_size, chunk_size, common_random_numbers,
                   split_axes) -> None:
    """The sweep's own arguments (the grid's values are checked against the config separately)."""
    if not callable(run):
        raise TypeError(f"argument 'run' must be a function run(config, key) -> metrics; got {type(run).__name__}")
    if not isinstance(progress, bool):
        raise ValueError(f"argument 'progress' must be True or False; got {progress!r}")
    if resume is not None and os.path.exists(resume) and not os.path.isdir(resume):
        raise ValueError(f"argument 'resume' must be a folder; {resume} is a file")
    if step_axes is not None and (not isinstance(step_axes, Mapping)
                                  or any(np.ndim(v) != 1 for v in step_axes.values())):
        raise ValueError("argument 'step_axes' must map metric names to 1-d arrays of steps")
    _check_int("batch_size", batch_size, 2)
    _check_int("chunk_size", chunk_size, 2)
    result_of.check_column_names(g.names)
    for arg, names in (("common_random_numbers", common_random_numbers), ("split_axes", split_axes)):
        for n in names:
            if n not in g.names:
                raise ValueError(f"argument '{arg}' names '{n}', which is not a grid axis ({list(g.names)})")


@dataclasses.dataclass
class _Rows:
    """Every agent of the sweep, in product order with seeds innermost."""

    vals: dict[str, np.ndarray]      # {axis: [N, ...]} each row's value
    seeds: np.ndarray                # [N]
    hashes: np.ndarray               # [N] the grid-point hash folded into each key
    keys: np.ndarray                 # [N, 2] uint32 raw key data (plain arrays travel to other processes)
    index: dict[str, np.ndarray]     # {axis: [N]} each row's index into its axis


def _rows(g: Grid, seeds: np.ndarray, common_random_numbers: Sequence[str]) -> _Rows:
    n_seeds = seeds.size
    pts = g.points()
    key_names = [n for n in g.names if n not in set(common_random_numbers)]
    hashes = np.array([point_hash(key_names, [pts[n][i] for n in key_names]) for i in range(g.size)], dtype=np.int64)
    row_seeds, row_hash = np.tile(seeds, g.size), np.repeat(hashes, n_seeds)
    return _Rows(vals={k: np.repeat(v, n_seeds, axis=0) for k, v in pts.items()}, seeds=row_seeds, hashes=row_hash,
                 keys=np.asarray(jax.random.key_data(agent_keys(row_seeds, row_hash))),
                 index={k: np.repeat(v, n_seeds) for k, v in g.indices().items()})


def _row_bytes(g: Grid) -> int:
    """Host bytes per row before any result: seed, hash, key, and each axis' value and index."""
    return 8 + 8 + 8 + sum(8 + a.values[0].nbytes for a in g.axes)


@dataclasses.dataclass
class _Group:
    """The rows sharing one combination of static values: one compiled program."""

    rows: np.ndarray                 # [n] row numbers
    config: Any                      # the config with the group's static values set
    batched: dict[str, np.ndarray]   # {traced axis: [n, ...]} values, in the field's dtype
    agent_bytes: int                 # one agent's estimated peak (memory.trace)
    outputs: dict[str, jax.ShapeDtypeStruct]  # one agent's flattened metrics (and kept parts)
    label: str                       # its static values, for messages ("num_steps=1000, criterion=2")
    skeleton: Any = None             # one agent's kept parts, nested (state dicts of ShapeDtypeStructs)


def _groups(config: Any, rows: _Rows, static_names: list[str], traced_names: list[str], one, bar) -> list[_Group]:
    """One group per combination of static values, in order of first appearance, each traced once."""
    value_key = lambda v: v.item() if v.ndim == 0 else tuple(v.ravel().tolist())
    combos: dict[tuple, list[int]] = {}
    for i in range(rows.seeds.size):
        combos.setdefault(tuple(value_key(rows.vals[n][i]) for n in static_names), []).append(i)
    out = []
    for members in combos.values():
        idx = np.asarray(members)
        cfg = config
        for n in static_names:
            cfg = fields.replace(cfg, n, fields.cast(config, n, rows.vals[n][idx[0]]))
        batched = {n: np.asarray(rows.vals[n][idx], dtype=jnp.asarray(fields.get(config, n)).dtype)
                   for n in traced_names}
        with reporting(bar):  # tracing declares the learner's steps to the progress bar
            peak, shapes = memory.trace(one, cfg, {n: v[0] for n, v in batched.items()}, rows.keys[idx[0]])
        label = ", ".join(f"{n}={fields.label(rows.vals[n][idx[0]])}" for n in static_names
                          if np.ndim(rows.vals[n][idx[0]]) == 0)
        flat = _flatten(shapes, leaf=lambda x: x)
        _check_outputs(flat)
        out.append(_Group(idx, cfg, batched, peak, flat, label,
                          shapes.get(agents_of.KEY) if isinstance(shapes, Mapping) else None))
    return out


def _check_outputs(flat: Mapping[str, Any]) -> None:
    """Each metric an array of real numbers, integers or bools (what the table stores): a ``None`` failed with
    an AttributeError, and a complex metric only when the finished sweep was saved."""
    for name, x in flat.items():
        kind = np.dtype(x.dtype).kind if hasattr(x, "dtype") else None
        if not name.startswith(agents_of.KEY) and kind not in tuple("biuf"):
            what = f"of dtype {x.dtype}" if kind else type(x).__name__
            raise ValueError(f"the run's metric '{name}' is {what}; metrics must be arrays of real numbers, "
                             "integers or bools")


def _agent_skeleton(groups: list[_Group]) -> Any:
    """The kept parts' structure, the same in every group: one ``[N, ...]`` array per leaf."""
    first = groups[0].skeleton
    agents_of.check_names(first)
    shape = lambda sk: [(p, tuple(x.shape), str(x.dtype)) for p, x in agents_of.leaves(sk)]
    for g in groups[1:]:
        if shape(g.skeleton) != shape(first):
            raise ValueError(f"argument 'keep': the kept parts differ in structure or shape between the static "
                             f"groups '{groups[0].label}' and '{g.label}' (a static axis changes the agent); sweep "
                             "them separately")
    return first


def _split_agents(metrics: dict[str, np.ndarray], skeleton: Any) -> dict[str, Any]:
    """Takes the kept parts' arrays out of ``metrics``: ``{part: state dict of [N, ...] arrays}``."""
    prefix = agents_of.KEY + "."
    flat = {k[len(prefix):]: metrics.pop(k) for k in list(metrics) if k.startswith(prefix)}
    return agents_of.unflatten(skeleton, flat)


def _split_names(config: Any, g: Grid, split_axes: Sequence[str]) -> tuple[list[str], list[str]]:
    """The axes run as one compiled call per value (static fields and ``split_axes``), and the traced rest."""
    static = [n for n in g.names if fields.is_static(config, n) or n in split_axes]
    return static, [n for n in g.names if n not in static]


def _check_traced(step_axes: Mapping[str, Any] | None, groups: list[_Group], g: Grid) -> None:
    """What only the traced outputs show, before any run: the metrics' names (:func:`result.check_column_names`)
    and each step axis naming a metric the run returns, with as many points as it has steps (a misspelt name was
    dropped, and a wrong length drawn against the wrong steps)."""
    result_of.check_column_names(g.names, [n for n in groups[0].outputs if not n.startswith(agents_of.KEY)])
    for name, steps in (step_axes or {}).items():
        if name not in groups[0].outputs:
            raise ValueError(f"argument 'step_axes': '{name}' is not a metric of this run; its metrics are "
                             f"{sorted(groups[0].outputs)}")
        for g in groups:
            shape = g.outputs[name].shape
            if not shape or shape[0] != len(steps):
                has = f"{shape[0]} points" if shape else "no points (a scalar)"
                raise ValueError(f"argument 'step_axes': '{name}' is given {len(steps)} steps but has {has}"
                                 + (f" where {g.label}" if g.label else ""))


def _allocate(groups: list[_Group], N: int) -> dict[str, np.ndarray]:
    """The result arrays, filled chunk by chunk: ``[N, ...]``, or ``[N]`` of arrays where static axes
    change a metric's shape."""
    names = list(groups[0].outputs)
    metrics = {}
    for name in names:
        shapes = {(tuple(g.outputs[name].shape), np.dtype(g.outputs[name].dtype)) for g in groups}
        if len(shapes) == 1:
            shape, dtype = shapes.pop()
            metrics[name] = np.empty((N, *shape), dtype)
        else:
            metrics[name] = np.empty(N, dtype=object)
    return metrics


def _fill(metrics: dict[str, np.ndarray], rows: np.ndarray, flat: dict[str, np.ndarray]) -> None:
    for k, v in flat.items():
        if metrics[k].dtype == object:
            for j, r in enumerate(rows):
                metrics[k][r] = v[j]
        else:
            metrics[k][rows] = v


def _host_bytes(groups: list[_Group], g: Grid, N: int) -> int:
    """What the sweep keeps on the host: its rows and every agent's results."""
    results = sum(g_.rows.size * sum(memory.nbytes(s) for s in g_.outputs.values()) for g_ in groups)
    return N * _row_bytes(g) + results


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
    devices: int | str | Sequence[Any] | None = "all",
    memory_budget: int | float | str | None = None,
    chunk_size: int | None = None,
    resume: str | os.PathLike | None = None,
    restart: bool = False,
    progress: bool = False,
    pad_to: int | None = None,
    keep: Sequence[str] | None = None,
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
        runs its block of agents as one device would).  ``"all"`` (default): every local device;
        ``None``: the default device alone; an int: that many local devices; or a list of devices.
        On a CPU, :func:`ecjax.host.use_all_cores` makes one device per core (fewer warn once,
        :class:`ecjax.host.CoresWarning`).  Each device's block holds at least two agents.  After
        ``jax.distributed.initialize`` (several processes or hosts), ``None`` and ``"all"`` mean every
        device of every process (:mod:`ecjax.sweeps.distributed`).
      memory_budget: bytes the sweep may use (an int, or ``"8GiB"``, ``"500MB"``); default half the
        memory available now.  It bounds what the sweep keeps on the host (its rows and every agent's
        results, counted before anything is allocated) plus one compiled call: before compiling, one
        agent's memory is estimated from its jaxpr (:mod:`ecjax.sweeps.memory`), and agents that
        would not fit in what the host tables leave run in chunks of as many as fit, one after the
        other through the same compiled function.  A sweep whose host tables, or single agent, do
        not fit is refused before any work, with the figures in the message.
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
      keep: parts of each agent's final state to return as ``result.agents`` (``("params",)``), ``[N, ...]``
        leaves aligned with the rows, through chunks, devices and ``resume`` as the metrics: fields of the
        state the learner declares, or metrics, which then leave the table (:mod:`ecjax.sweeps.agents`).

    Returns:
      A :class:`SweepResult` with one row per (grid point, seed), grid points in
      product order and seeds innermost.

    Raises:
      ValueError: before anything is compiled: unknown, empty or mismatched axes, values not of
        their field's type or failing ``config.check()`` (:mod:`ecjax.sweeps.fields`), bad seeds,
        or a sweep too big for the memory budget.
    """
    g = as_grid(grid)
    _check_options(run, g, progress=progress, resume=resume, step_axes=step_axes, batch_size=batch_size,
                   chunk_size=chunk_size, common_random_numbers=common_random_numbers, split_axes=split_axes)
    keep = agents_of.check_keep(keep)
    n_seeds = _seed_count(seeds)
    mesh = _mesh(devices)
    # Every process of a multi-process sweep must plan the same chunks: process 0's budget is used.
    budget = distributed.same_everywhere(memory.parse_budget(memory_budget))
    _check_pad_to(pad_to, mesh)
    g = fields.prepare(config, g)
    N = g.size * n_seeds
    memory.check_host("the sweep's rows (keys, seeds, axis values)", N * _row_bytes(g), budget, N)
    seeds_arr = _seeds(seeds)
    fields.validate(config, g)

    t0 = time.perf_counter()
    rows = _rows(g, seeds_arr, common_random_numbers)
    static_names, traced_names = _split_names(config, g, split_axes)

    one = _agent_fn(run, keep)
    bar = Progress(N, name or "sweep", show=distributed.is_writer()) if progress else None
    groups = _groups(config, rows, static_names, traced_names, one, bar)
    _check_traced(step_axes, groups, g)
    skeleton = _agent_skeleton(groups) if keep else None
    host = _host_bytes(groups, g, N)
    memory.check_host("the sweep's rows and results", host, budget, N)
    store = None if resume is None else _chunk_store(resume, restart, fingerprint(run, config, g.describe(), seeds_arr,
        _resume_settings(run, keep, common_random_numbers, split_axes, batch_size, chunk_size, mesh)))
    metrics = _allocate(groups, N)
    runner = _Runner(one, mesh, store, bar, budget - host, budget, batch_size, chunk_size, pad_to, rows.keys, metrics)
    for gi, group in enumerate(groups):
        runner.run_group(gi, group, len(groups))
    if bar is not None:
        bar.close()
    kept = _split_agents(metrics, skeleton) if keep else {}
    return SweepResult(grid=g, axes=rows.vals, seeds=rows.seeds, key_hash=rows.hashes, metrics=metrics,
                       step_axes={k: np.asarray(v) for k, v in (step_axes or {}).items()},
                       timing=runner.timing(time.perf_counter() - t0, host), name=name, axis_index=rows.index,
                       curves=metrics_of.curves_of(run), agents=kept)


def _resume_settings(run, keep, common_random_numbers, split_axes, batch_size, chunk_size, mesh) -> dict[str, Any]:
    """The settings a resume fingerprint holds besides the config, grid and seeds.  Kept parts are recorded
    only when there are some, so that the chunks of a sweep that keeps nothing resume as before."""
    return {"common_random_numbers": list(common_random_numbers), "split_axes": list(split_axes),
            "batch_size": batch_size, "chunk_size": chunk_size, "devices": 1 if mesh is None else mesh.size,
            **({"keep": list(keep), "agents": agents_of.source(run)} if keep else {})}


def _agent_fn(run: Callable, keep: tuple[str, ...]) -> Callable:
    """``one(config, axis values, key data)``: one agent, its axis values set in its config (and its kept
    parts returned beside its metrics, :func:`ecjax.sweeps.agents.kept`)."""
    learner = agents_of.kept(run, keep) if keep else run

    def one(c, vals, key_data):
        for n, v in vals.items():
            c = fields.replace(c, n, v)
        return learner(c, jax.random.wrap_key_data(key_data))

    return one


def _check_pad_to(pad_to, mesh) -> None:
    if pad_to is not None and (isinstance(pad_to, bool) or not isinstance(pad_to, (int, np.integer)) or pad_to < 2
                               or pad_to % (1 if mesh is None else mesh.size)):
        raise ValueError(f"argument 'pad_to' must be None or an integer >= 2 and a multiple of the device count; "
                         f"got {pad_to!r}")


def _chunk_store(resume, restart: bool, fp: dict[str, Any]) -> ChunkStore:
    store = ChunkStore(resume, fp, restart=restart, writer=distributed.is_writer())
    distributed.barrier("ecjax.sweep.resume")  # process 0 has set the folder up before anyone reads it
    return store


class _Runner:
    """Runs each group's agents chunk by chunk through one compiled call, into the result arrays."""

    def __init__(self, one, mesh, store, bar, device_budget, budget, batch_size, chunk_size, pad_to, keys, metrics):
        self.one, self.mesh, self.store, self.bar = one, mesh, store, bar
        self.device_budget, self.budget = device_budget, budget
        self.batch_size, self.chunk_size, self.pad_to = batch_size, chunk_size, pad_to
        self.keys, self.metrics = keys, metrics
        self.D = 1 if mesh is None else mesh.size
        self.compile_s = self.run_s = 0.0
        self.chunks = self.chunks_run = 0
        self.plan: list[dict[str, Any]] = []

    def timing(self, wall_s: float, host: int) -> dict[str, Any]:
        """The sweep's timing and plan, as :attr:`SweepResult.timing` holds them."""
        return {"compile_s": self.compile_s, "run_s": self.run_s, "wall_s": wall_s, "chunks": self.chunks,
                "chunks_run": self.chunks_run, "memory_budget": self.budget, "host_bytes": host, "calls": self.plan,
                "devices": self.D}

    def _args(self, group: _Group, start: int, width: int):
        chunk = group.rows[start:start + width]
        # Pad to the chunk width (>= 2 agents per device, a multiple of the slice) with copies of the last one.
        pad = np.concatenate([np.arange(chunk.size), np.full(width - chunk.size, chunk.size - 1)])
        vals = {n: v[start:start + width][pad] for n, v in group.batched.items()}
        return chunk, distributed.place((group.config, vals, self.keys[chunk][pad]), self.mesh)

    def _compile(self, group: _Group, width: int, bs: int | None):
        if self.bar is not None:
            self.bar.compiling(self.gi, self.groups, group.label)
        tc = time.perf_counter()
        with reporting(self.bar):
            fn = jax.jit(_sharded(_batched(self.one, bs), self.mesh))
            compiled = fn.lower(*self._args(group, 0, width)[1]).compile()
        self.compile_s += time.perf_counter() - tc
        if self.bar is not None:
            self.bar.compiled(time.perf_counter() - tc)
        return compiled, _xla_bytes(compiled)

    def _width(self, gi: int, group: _Group) -> tuple[int, int | None, bool]:
        """The chunk width and ``lax.map`` slice: a resumed sweep's, ``pad_to``, or planned from the budget."""
        stored = self.pad_to if self.pad_to is not None else (self.store.width(gi) if self.store else None)
        if stored is not None:
            bs = None if self.batch_size is None or self.batch_size >= stored // self.D else self.batch_size
            return stored, bs, True
        width, bs = _chunk_width(group.rows.size, self.D, self.batch_size, self.chunk_size, group.agent_bytes,
                                 self.device_budget, self.budget)
        return width, bs, False

    def run_group(self, gi: int, group: _Group, groups: int) -> None:
        self.gi, self.groups = gi, groups
        n = group.rows.size
        width, bs, fixed = self._width(gi, group)
        compiled = xla_bytes = None
        if self.store is None or not all(self.store.exists(gi, s0, width) for s0 in range(0, n, width)):
            compiled, xla_bytes = self._compile(group, width, bs)
            for _ in range(0 if fixed else 3):
                if xla_bytes is None or xla_bytes <= self.device_budget:
                    break
                # XLA needs more than the estimate: replan from its own figure (5% margin), compile again.
                measured = max(group.agent_bytes, int(1.05 * xla_bytes / width))
                new_width, new_bs = _chunk_width(n, self.D, self.batch_size, self.chunk_size, measured,
                                                 self.device_budget, self.budget)
                if new_width >= width:
                    break
                width, bs = new_width, new_bs
                compiled, xla_bytes = self._compile(group, width, bs)
            distributed.check_same(width, "chunk width")
        if self.store is not None:
            self.store.set_width(gi, width)
        per_callback = bs or width // self.D  # agents behind one progress callback: a device's block, or a slice
        for start in range(0, n, width):
            chunk, args = self._args(group, start, width)
            flat = self.store.load(gi, start, width) if self.store is not None else None
            loaded = flat is not None
            if not loaded:
                if compiled is None:  # a stored chunk failed its checks: rerun it, at the stored width
                    compiled, xla_bytes = self._compile(group, width, bs)
                if self.bar is not None:
                    self.bar.start_chunk(chunk.size, width, per_callback)
                tr = time.perf_counter()
                out = distributed.gather(jax.block_until_ready(compiled(*args)))
                self.run_s += time.perf_counter() - tr
                flat = {k: v[: chunk.size] for k, v in _flatten(out).items()}
                if self.store is not None:
                    self.store.save(gi, start, width, flat)
                self.chunks_run += 1
            if self.bar is not None:
                self.bar.end_chunk(chunk.size, ran=not loaded)
            _fill(self.metrics, chunk, flat)
            self.chunks += 1
        self.plan.append({"agents": int(n), "chunk_width": int(width), "agent_bytes_estimate": int(group.agent_bytes),
                          "xla_agent_bytes": None if xla_bytes is None else int(-(-xla_bytes // width))})


def _xla_bytes(compiled) -> int | None:
    """What XLA allocates for a compiled call (arguments, outputs, temporaries), if it says."""
    try:
        m = compiled.memory_analysis()
        return int(m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes)
    except Exception:  # not every backend reports it
        return None


def _chunk_width(n: int, D: int, batch_size: int | None, chunk_size: int | None, per_agent: int,
                 budget: int, total_budget: int | None = None) -> tuple[int, int | None]:
    """Agents per compiled call (a multiple of D, >= 2 per device, a multiple of the slice) and the slice.

    ``budget`` is what a call may use: the memory budget less the sweep's host tables
    (``total_budget``, for the message).
    """
    fit = max(budget, 0) // max(per_agent, 1)
    smallest = 2 * D if batch_size is None else D * -(-2 // batch_size) * batch_size
    if fit < smallest:
        left = "" if total_budget is None or total_budget == budget else (
            f" ({memory.human(max(budget, 0))} of the {memory.human(total_budget)} budget left after the sweep's "
            "host tables)")
        raise ValueError(
            f"argument 'memory_budget': one agent needs about {memory.human(per_agent)} (estimated from its "
            f"program), and a call holds at least {smallest} agent(s) ({D} device(s), >= 2 agents each); the "
            f"budget for a call is {memory.human(max(budget, 0))}{left}. Raise the budget or shrink the agent "
            "(e.g. its replay buffer).")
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
        host.check_cores(len(local))
        if len(local) == 1:  # the one-device program, as devices=None
            return None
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


def _flatten(tree: Any, prefix: str = "", leaf: Callable[[Any], Any] = np.asarray) -> dict[str, Any]:
    """``{"a.b": leaf(x)}`` for a pytree of metrics (dicts, dataclasses, tuples), dotted names."""
    if isinstance(tree, Mapping):
        out: dict[str, Any] = {}
        for k, v in tree.items():
            part = _flatten(v, f"{prefix}{k}.", leaf)
            if twice := sorted(set(part) & set(out)):  # {"a.b": x, "a": {"b": y}}: one would overwrite the other
                raise ValueError(f"the run's metrics give the name(s) {twice} twice (nested keys are joined with "
                                 "'.', an unnamed output is 'value'); rename one")
            out.update(part)
        return out
    if dataclasses.is_dataclass(tree):
        return _flatten({f.name: getattr(tree, f.name) for f in dataclasses.fields(tree)}, prefix, leaf)
    if isinstance(tree, (tuple, list)):
        return _flatten({str(i): v for i, v in enumerate(tree)}, prefix, leaf)
    return {prefix[:-1] or "value": leaf(tree)}

"""The ``ecjax`` command: run a sweep from the shell, summarise it, plot it, and re-run one of its rows.

    ecjax list                              # the experiments and their config keys (type, default, doc)
    ecjax sweep cliff-qlearning --grid alpha=0:0.5:11 --grid criterion=standard,expected,surrogate --seeds 100 --name s
    ecjax sweep ddpg --config study.toml --devices all --budget 8GiB
    ecjax show results/my_sweep             # mean and 90% CI per grid point
    ecjax plot results/my_sweep             # curves per grid point -> results/my_sweep/plot.png
    ecjax rerun results/my_sweep --row 17   # that agent alone, checked against its row
    ecjax sweep ddqn --set env=Breakout-MinAtar --keep params --name b   # keep each agent's parameters
    ecjax eval results/b --row 3 --episodes 100 --beta 0.001 0.01        # a saved agent's test scores
    ecjax render results/b --row 3          # an episode as a GIF (MinAtar, T-Cliff) or HTML (Brax)

Over several processes or hosts, start the same command in each (process 0 writes the results)::

    ecjax sweep ddpg --config study.toml --coordinator 10.0.0.1:1234 --num-processes 2 --process-id 0

A config file is TOML (read with ``tomllib``, so nothing in it is executed)::

    experiment = "ddpg"
    seeds = 5
    [config]            # keyword arguments of the experiment's config builder
    env = "inverted_pendulum"
    num_steps = 30000
    [grid]              # one axis per key: a list, or "start:stop:count" (inclusive linspace)
    sigma = "0:0.5:6"
    criterion = [0, 1, 2]

Command-line ``--set key=value`` and ``--grid`` entries override the file's.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tomllib
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ecjax import _checks


# ------------------------------------------------------------------------------------------ registry
def _cliff_qlearning(settings: dict[str, Any]):
    from ecjax.envs.cliff import DEFAULT_LAYOUT, t_cliff_walking
    from ecjax.tabular import qlearning

    kw = dict(settings)
    mdp, _ = t_cliff_walking(gamma=float(kw.pop("gamma", 0.99)), layout=kw.pop("layout", DEFAULT_LAYOUT))
    return qlearning.train, qlearning.qlearning_config(mdp, **kw)


def _ddqn(settings: dict[str, Any]):
    from ecjax.deep import ddqn

    kw = dict(settings)
    if "env" not in kw:
        raise ValueError("experiment 'ddqn' needs config key 'env' (e.g. --set env=Breakout-MinAtar)")
    return ddqn.train, ddqn.ddqn_config(kw.pop("env"), **kw)


def _ddpg(settings: dict[str, Any]):
    from ecjax.deep import ddpg

    kw = dict(settings)
    if "env" not in kw:
        raise ValueError("experiment 'ddpg' needs config key 'env' (e.g. --set env=inverted_pendulum)")
    return ddpg.train, ddpg.ddpg_config(kw.pop("env"), **kw)


@dataclasses.dataclass(frozen=True)
class Experiment:
    """One experiment the command knows: a line saying what it is, ``make(settings) -> (train, config)``,
    and its config builder (``module:function``, ``module:ConfigClass``), from whose signature and
    field declarations its keys, types, defaults and docs are read (:func:`ecjax.sweeps.fields.arguments`)."""

    what: str
    make: Callable[[dict[str, Any]], tuple[Callable, Any]]
    builder: str
    config: str
    drop: tuple[str, ...] = ()
    extra: Callable[[], tuple[Any, ...]] = tuple

    def arguments(self) -> list:
        """The experiment's config keys as :class:`ecjax.sweeps.fields.Argument` rows, in signature order."""
        import importlib

        from ecjax.sweeps import fields

        (mod, fn), (cmod, cls) = self.builder.split(":"), self.config.split(":")
        return fields.arguments(getattr(importlib.import_module(mod), fn), getattr(importlib.import_module(cmod), cls),
                                drop=self.drop, extra=self.extra())

    def keys(self) -> list[str]:
        return sorted(a.name for a in self.arguments())


def _cliff_extra() -> tuple:
    """The CLI's own keys for cliff-qlearning: the T-Cliff-Walking MDP's arguments."""
    from ecjax.envs.cliff import DEFAULT_LAYOUT, LAYOUTS
    from ecjax.sweeps.fields import Argument

    return (Argument("gamma", "float", "0.99", "T-Cliff-Walking's discount γ"),
            Argument("layout", "str", repr(DEFAULT_LAYOUT), f"the layout: one of {', '.join(LAYOUTS)}"))


EXPERIMENTS: dict[str, Experiment] = {
    "cliff-qlearning": Experiment("tabular Q / Expected / Surrogate α-Q-learning on T-Cliff-Walking", _cliff_qlearning,
                                  "ecjax.tabular.qlearning:qlearning_config", "ecjax.tabular.qlearning:QLearningConfig",
                                  drop=("mdp",), extra=_cliff_extra),
    "ddqn": Experiment("α-DDQN on a gymnax env (MinAtar, classic control, T-Cliff one-hot)", _ddqn,
                       "ecjax.deep.ddqn:ddqn_config", "ecjax.deep.ddqn:DDQNConfig"),
    "ddpg": Experiment("σ-DDPG on a Brax task or a toy task", _ddpg,
                       "ecjax.deep.ddpg:ddpg_config", "ecjax.deep.ddpg:DDPGConfig"),
}


# ------------------------------------------------------------------------------------------- parsing
def _value(text: str) -> Any:
    """A command-line value: JSON if it parses (numbers, lists, true/false), Python's True/False (a switch
    takes bools only: the string "False" would be refused) and nan/inf (refused by the checks, as numbers),
    else the string itself."""
    if text in ("True", "False"):
        return text == "True"
    if text.strip().lower().lstrip("+-") in ("nan", "inf", "infinity"):  # JSON spells them NaN, Infinity only
        return float(text)
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_axis(name: str, spec: Any) -> list:
    """``"a:b:n"`` -> n points from a to b inclusive; ``"1,2,3"`` or a list -> those values."""
    if isinstance(spec, str) and spec.count(":") == 2:
        try:
            a, b, n = spec.split(":")
            a, b, n = float(a), float(b), int(n)
        except ValueError:
            raise ValueError(f"grid axis '{name}': '{spec}' is not start:stop:count") from None
        if n < 1:
            raise ValueError(f"grid axis '{name}': count must be >= 1; got {n}")
        return np.linspace(a, b, n).tolist()
    if isinstance(spec, str):
        return [_value(v) for v in spec.split(",") if v != ""]
    if isinstance(spec, (list, tuple)):
        return list(spec)
    return [spec]


def _key_value(text: str, what: str) -> tuple[str, str]:
    if "=" not in text or text.startswith("="):
        raise ValueError(f"argument {what}: expected NAME=VALUE; got {text!r}")
    k, v = text.split("=", 1)
    return k.strip(), v


def _flag_pairs(items: list[str] | None, flag: str) -> dict[str, str]:
    """``{key: value}`` of a repeated ``KEY=VALUE`` flag; a key given twice is refused (the first was dropped)."""
    out: dict[str, str] = {}
    for item in items or []:
        k, v = _key_value(item, flag)
        if k in out:
            raise ValueError(f"argument {flag}: '{k}' is given twice ({out[k]!r} and {v!r}); give it once")
        out[k] = v
    return out


def resolve(args) -> dict[str, Any]:
    """The sweep's spec from the config file and the command line: experiment, settings, grid, seeds."""
    spec: dict[str, Any] = {}
    if args.config:
        path = Path(args.config)
        if not path.is_file():
            raise ValueError(f"argument --config: no such file {path}")
        try:
            with open(path, "rb") as f:
                spec = tomllib.load(f)
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"argument --config: {path} is not valid TOML ({e})") from None
        except UnicodeDecodeError:
            raise ValueError(f"argument --config: {path} is not UTF-8 text (TOML files are UTF-8)") from None
        _check_toml(path, spec)
    experiment = args.experiment or spec.get("experiment")
    if experiment not in EXPERIMENTS:
        raise ValueError(f"argument EXPERIMENT must be one of {sorted(EXPERIMENTS)}; got {experiment!r}")
    settings = dict(spec.get("config", {}))
    for k, v in _flag_pairs(args.set, "--set").items():
        settings[k] = _value(v)
    valid = EXPERIMENTS[experiment].keys()
    unknown = sorted(set(settings) - set(valid))
    if unknown:
        raise ValueError(f"argument --set / [config]: experiment '{experiment}' has no key(s) {unknown}; valid keys: "
                         f"{', '.join(valid)} (ecjax list {experiment}: their types, defaults and docs)")
    grid_spec = {k: parse_axis(k, v) for k, v in spec.get("grid", {}).items()}
    for k, v in _flag_pairs(args.grid, "--grid").items():
        grid_spec[k] = parse_axis(k, v)
    keep = [k for item in (args.keep or []) for k in item.split(",") if k] if args.keep else list(spec.get("keep", []))
    seeds = args.seeds if args.seeds is not None else spec.get("seeds", 1)
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"argument --seeds must be a positive integer; got {seeds!r}")
    return {"experiment": experiment, "settings": settings, "grid": grid_spec, "seeds": seeds,
            "split_axes": list(spec.get("split_axes", [])), "keep": keep}


def _check_toml(path: Path, spec: dict[str, Any]) -> None:
    """The config file's top-level keys and their types, named in the message."""
    types = {"experiment": (str, "a string"), "seeds": (int, "a positive integer"), "config": (dict, "a table"),
             "grid": (dict, "a table"), "split_axes": (list, "a list of axis names"),
             "keep": (list, "a list of part names of the agents' final state")}
    unknown = set(spec) - set(types)
    if unknown:
        raise ValueError(f"argument --config: {path} has unknown top-level keys {sorted(unknown)}; allowed: "
                         f"{', '.join(types)}")
    for key, (cls, what) in types.items():
        if key in spec and (not isinstance(spec[key], cls) or isinstance(spec[key], bool)):
            raise ValueError(f"argument --config: in {path}, '{key}' must be {what}; got {spec[key]!r:.60}")
    for key in ("split_axes", "keep"):
        if not all(isinstance(n, str) for n in spec.get(key, [])):
            raise ValueError(f"argument --config: in {path}, '{key}' must be a list of names")


def build(spec: dict[str, Any]):
    """``(run, config, grid)`` of a resolved spec (the sweep broadcasts a scalar on a vector field, α(s))."""
    from ecjax.sweeps import axis, grid

    try:
        run, cfg = EXPERIMENTS[spec["experiment"]].make(spec["settings"])
    except TypeError as e:  # a value of the wrong kind for a config field (e.g. a list for a number)
        raise ValueError(f"argument --set / [config]: {e}") from None
    return run, cfg, grid(*[axis(name, values) for name, values in spec["grid"].items()])


# ---------------------------------------------------------------------------------------- commands
def one_line(text: str, width: int = 100) -> str:
    """``text`` cut to ``width`` characters at a word, with an ellipsis where it was cut."""
    text = " ".join(text.split())
    if len(text) <= width:
        return text
    return text[:width - 1].rsplit(" ", 1)[0] + " …"


def list_lines(names: list[str]) -> list[str]:
    """``ecjax list``'s lines: per experiment, its line and each config key with type, default and doc."""
    lines = []
    for name in names:
        ex = EXPERIMENTS[name]
        args = ex.arguments()
        w_name, w_type = max(len(a.name) for a in args), max(len(a.type) for a in args)
        w_default = min(max(len(a.default) for a in args), 24)
        lines += [f"{name}: {ex.what}", f"  (ecjax sweep {name} --set KEY=VALUE --grid KEY=A,B,C; built by "
                  f"{ex.builder.replace(':', '.')})"]
        lines += [f"  {a.name:<{w_name}}  {a.type:<{w_type}}  {one_line(a.default, 24):<{w_default}}  {one_line(a.doc)}"
                  for a in args]
        lines.append("")
    return lines[:-1]


def cmd_list(args) -> int:
    if args.experiment is not None and args.experiment not in EXPERIMENTS:
        raise ValueError(f"argument EXPERIMENT must be one of {sorted(EXPERIMENTS)}; got {args.experiment!r}")
    print("\n".join(list_lines([args.experiment] if args.experiment else list(EXPERIMENTS))))
    return 0


def cmd_sweep(args) -> int:
    import datetime

    from ecjax.sweeps import save, sweep
    from ecjax.sweeps.store import check_writable

    _host_devices(args.host_devices)  # before anything touches JAX
    _distributed(args)
    compilation_cache(args.no_cache)
    spec = resolve(args)
    name = args.name or f"{spec['experiment']}-{datetime.datetime.now():%Y%m%d-%H%M%S}"
    import jax

    writer = jax.process_index() == 0
    if writer:  # a finished sweep is never lost to a folder that could not be written
        check_writable(args.out, name, overwrite=args.overwrite or args.resume)
    devices = "all" if args.devices == "all" else _device_count(args.devices)
    run, cfg, g = build(spec)
    res = sweep(run, cfg, g, seeds=spec["seeds"], name=name, devices=devices, memory_budget=args.budget,
                chunk_size=args.chunk_size, batch_size=args.batch_size, split_axes=spec["split_axes"],
                progress=not args.quiet,
                resume=(Path(args.out) / f".{name}.resume") if args.resume else None, restart=args.restart,
                keep=spec["keep"] or None)
    widths = [c["chunk_width"] for c in res.timing["calls"]]
    spec = {**spec, "devices": res.timing["devices"], "chunk_widths": widths,  # the count used, for rerun
            "batch_size": args.batch_size}
    if writer:  # every process holds the whole result; one writes it
        out = save(res, name, config=cfg, root=args.out, overwrite=args.overwrite or args.resume,
                   extra={"cli": {**spec, "processes": jax.process_count()}})
        t = res.timing
        print(f"{len(res)} agents in {t['wall_s']:.1f}s (compile {t['compile_s']:.1f}s, run {t['run_s']:.1f}s, "
              f"{t['chunks_run']} of {t['chunks']} chunks run) -> {out}/")
    return 0


def compilation_cache(off: bool) -> str | None:
    """JAX's persistent compilation cache for the ``ecjax`` command, in the user's cache folder
    (``$XDG_CACHE_HOME/ecjax/xla``, else ``~/.cache/ecjax/xla``): a sweep run again, or a row re-run,
    skips its tens of seconds of compiling.  JAX keys each entry on the program, the compiler's
    flags and versions, so a hit is the program a fresh compile gives.  ``--no-cache`` turns it off."""
    import os

    if off or os.environ.get("ECJAX_NO_CACHE"):
        return None
    import jax

    folder = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "ecjax" / "xla"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # an unwritable cache folder costs compile time, never a result
    if jax.config.jax_compilation_cache_dir is None:  # a cache set by the caller (e.g. the tests) is kept
        jax.config.update("jax_compilation_cache_dir", str(folder))
    return str(folder)


def _device_count(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"argument --devices must be 'all' or a count of local devices; got {text!r}") from None


def _host_devices(count: int | None) -> None:
    """One host device per core (or ``--host-devices N``), so that the sweep shards over every core.

    Run in-process after JAX has started (``cli.main`` from Python), the default keeps JAX's devices as
    they are (the sweep warns if they are fewer than the cores); an explicit count that cannot be had is
    refused."""
    from ecjax import host

    if count is not None and count < 1:
        raise ValueError(f"argument --host-devices must be a positive integer; got {count}")
    try:
        host.use_all_cores(count)
    except RuntimeError as e:
        if count is not None:
            raise ValueError(f"argument --host-devices: {e}") from e


def _distributed(args) -> None:
    """``--distributed`` or ``--coordinator/--num-processes/--process-id``: one sweep over several processes."""
    explicit = [args.coordinator, args.num_processes, args.process_id]
    if not args.distributed and all(v is None for v in explicit):
        return
    if any(v is None for v in explicit) and any(v is not None for v in explicit):
        raise ValueError("arguments --coordinator, --num-processes and --process-id go together (or use "
                         "--distributed alone where JAX finds its cluster itself, e.g. under SLURM)")
    if args.num_processes is not None and (args.num_processes < 1 or not 0 <= args.process_id < args.num_processes):
        raise ValueError(f"argument --process-id must lie in [0, --num-processes); got {args.process_id} of "
                         f"{args.num_processes}")
    import jax

    jax.distributed.initialize(coordinator_address=args.coordinator, num_processes=args.num_processes,
                               process_id=args.process_id)


def _load(path: str):
    """A verified results folder (:func:`ecjax.sweeps.load`) whose metadata and table the commands can read."""
    from ecjax.sweeps import load_table as load

    p = Path(path)
    if not p.is_dir():
        raise ValueError(f"argument RESULTS_DIR: {p} is not a folder")
    table, meta = load(p)
    missing = [k for k in ("name", "rows", "grid") if k not in meta]
    if missing or not isinstance(meta.get("grid"), dict) or "blocks" not in meta["grid"]:
        raise ValueError(f"argument RESULTS_DIR: {p}/metadata.json lacks {missing or ['grid.blocks']}; it was not "
                         "written by ecjax.sweeps.save")
    if len(table) == 0:
        raise ValueError(f"argument RESULTS_DIR: {p}/table.parquet has no rows")
    absent = [n for b in meta["grid"]["blocks"] for n in b if n not in table.columns]
    if absent:
        raise ValueError(f"argument RESULTS_DIR: {p}/table.parquet lacks the grid's axis columns {absent}")
    return table, meta


def _label_columns(by: list[str]) -> list[str]:
    """Columns that say which agent a row is (axes, their exact values, the seed), not what it measured."""
    return by + [f"{b}.value" for b in by] + ["seed"]


def _axis_columns(table, meta) -> list[str]:
    return [n for b in meta["grid"]["blocks"] for n in b]


def _result(path: str):
    """A verified results folder as a :class:`~ecjax.sweeps.SweepResult` (see :func:`_load`)."""
    from ecjax.sweeps import from_table

    table, meta = _load(path)
    return from_table(table, meta, where=str(path))


def _at(text: str) -> str | int:
    """``--at``: ``final``, ``last:K`` or an env step."""
    return int(text) if text.lstrip("-").isdigit() else text


def show_metrics(res, asked: list[str] | None) -> list[str]:
    """What ``show`` summarises: the asked metrics, else every scalar and curve but the step axes."""
    usable = [k for k in res.metrics if k in res.scalar_metrics or k in res.curve_metrics]
    if asked:
        bad = [m for m in asked if m not in usable]
        if bad:
            tables = [m for m in bad if m in res.metrics]
            raise ValueError(f"argument --metrics: {bad} " + ("are tables, not curves or scalars; " if tables else
                             "are not metrics; ") + f"choose from {usable}")
        if _checks.repeated(asked):
            raise ValueError(f"argument --metrics: {_checks.repeated(asked)} named twice; give each metric once")
        return list(asked)
    steps = set(res.curves.values())
    return [k for k in usable if k not in steps]


def cmd_show(args) -> int:
    from ecjax.sweeps.stats import check_level

    res = _result(args.results)
    check_level(args.level, "--level")
    metrics = show_metrics(res, args.metrics)
    summary = res.summary(metrics or None, level=args.level, at=args.at)  # none: a result of tables alone
    by = list(res.grid.names)
    n_seeds = len(set(res.seeds.tolist()))
    at = {"final": "the final point"}.get(args.at, f"{args.at}" if isinstance(args.at, str) else f"step {args.at}")
    print(f"{res.name}: {len(res)} agents = {res.grid.size} grid points x {n_seeds} seeds; mean ± "
          f"{args.level:.0%} t-interval over seeds; curves at {at}")
    import pandas as pd

    for m in metrics:
        cols = [c for c in summary.columns if c == m or (c.startswith(f"{m}[") and not c.endswith(("_ci", "_n")))]
        if not cols:
            print(f"\n{m}: no values (an empty trailing axis)")
            continue
        rows = []
        for _, r in summary.iterrows():
            row = {b: r[b] for b in by}
            for c in cols:
                mean, half = r[c], r[f"{c}_ci"]
                cell = "nan" if not np.isfinite(mean) else f"{mean:.4g}" + ("" if not np.isfinite(half) else f" ± {half:.2g}")
                if f"{c}_n" in summary.columns and np.isfinite(r.get(f"{c}_n", np.nan)):
                    cell += f" (n={int(r[f'{c}_n'])})"
                row[c] = cell
            rows.append(row)
        print(f"\n{m}" + (" (curve)" if m in res.curve_metrics else ""))
        print(pd.DataFrame(rows).to_string(index=False))
    return 0


def _cell(v: Any, dtype) -> np.ndarray:
    """A table cell (a scalar, or Parquet's nested lists read back as object arrays) as one array."""
    if isinstance(v, np.ndarray) and v.dtype == object:
        return np.array([_cell(x, dtype) for x in v], dtype=dtype) if len(v) else np.zeros((0,), dtype)
    return np.asarray(v, dtype=dtype)


def cmd_rerun(args) -> int:
    from ecjax.sweeps import axis, grid, sweep
    from ecjax.sweeps.store import provenance

    _host_devices(None)  # the sweep's own device layout, where this machine has the same cores
    import jax

    compilation_cache(args.no_cache)
    table, meta = _load(args.results)
    spec = meta.get("cli")
    if spec is None:
        raise ValueError(f"argument RESULTS_DIR: {args.results} was not written by 'ecjax sweep' (no 'cli' metadata)")
    if not 0 <= args.row < len(table):
        raise ValueError(f"argument --row must lie in [0, {len(table) - 1}]; got {args.row}")
    run, cfg, g = build(spec)
    n_seeds = spec["seeds"]
    point, seed = args.row // n_seeds, int(table["seed"].iloc[args.row])
    idx = g.indices()
    # the row's value as a slice, so that an axis of names (numpy str_ values) keeps its axis too
    one = grid(*[axis(a.name, a.values[idx[a.name][point]:idx[a.name][point] + 1], labels=None if a.labels is None
                      else [a.labels[idx[a.name][point]]]) for a in g.axes])
    # The agent alone, in a call of its group's original width (padded with copies of itself): the same
    # program, so the same numbers, for deep learners too.  Groups are the static-value combinations in
    # order of first appearance, as the sweep formed them.
    from ecjax.sweeps import fields

    static = [n for n in g.names if fields.is_static(cfg, n) or n in spec.get("split_axes", [])]
    pts = g.points()
    combos = [tuple(np.asarray(pts[n][i]).tolist() for n in static) for i in range(g.size)]
    group = list(dict.fromkeys(map(str, combos))).index(str(combos[point]))
    widths = spec.get("chunk_widths") or [2] * (group + 1)
    devices = spec.get("devices")
    if isinstance(devices, int) and devices > jax.local_device_count():
        print(f"note: the sweep ran on {devices} devices, this process has {jax.local_device_count()}: the deep "
              "learners' numbers may differ in rounding")
        devices = "all"
    res = sweep(run, cfg, one, seeds=[seed], devices=devices, pad_to=int(widths[group]),
                split_axes=spec.get("split_axes", []), progress=False, keep=spec.get("keep") or None,
                batch_size=spec.get("batch_size"))
    stored = table.iloc[args.row]
    mismatches = _agent_mismatches(args.results, args.row, res) if spec.get("keep") else []
    for k, v in res.metrics.items():
        col = k
        if col not in table.columns:
            continue
        got = np.asarray(v[0])
        want = _cell(stored[col], got.dtype)
        if want.shape != got.shape or not np.array_equal(want, got, equal_nan=got.dtype.kind in "fc"):
            diff = np.nanmax(np.abs(want.astype(float) - got.astype(float))) if want.shape == got.shape else "shape"
            mismatches.append(f"{k} (max |Δ| {diff})")
    now, stored_device = provenance(), meta.get("device") or {}
    env_notes = []
    for what, old, new in (("package versions", meta.get("versions"), now["versions"]),
                           ("git commit", (meta.get("git") or {}).get("commit"), now["git"]["commit"]),
                           ("device", stored_device.get("devices"), now["device"]["devices"]),
                           # XLA:CPU compiles for the host's instruction set (results before 2026-12-21 lack it)
                           ("CPU model", stored_device.get("cpu_model", now["device"]["cpu_model"]),
                            now["device"]["cpu_model"]),
                           ("process count", spec.get("processes", 1), 1)):
        if old != new:
            env_notes.append(f"{what} differ: stored {old}, now {new}")
    for note in env_notes:
        print(f"note: {note}")
    if mismatches:
        print(f"row {args.row} (seed {seed}) does NOT match: " + "; ".join(mismatches))
        return 1
    print(f"row {args.row} (seed {seed}) re-run alone: identical ({len(res.metrics)} metrics)")
    return 0


def _saved_agent(path: str, row: int):
    """A stored row's config, rebuilt as ``rerun`` does, and its agent: ``(config, agent, label)``.

    The agent is the row's kept parts (``--keep``), and for a tabular sweep its ``q`` and ``q_alpha``
    from the table where they were not kept.  Only the parts the learner's policy reads are parsed.
    """
    from ecjax import play
    from ecjax.sweeps import fields, load

    p = Path(path)
    if not (p / "metadata.json").is_file():
        raise ValueError(f"argument RESULTS_DIR: {p} is not a results folder (no metadata.json)")
    try:  # read unverified only to choose the parts to parse; load() below verifies everything first
        meta = json.loads((p / "metadata.json").read_bytes())
    except ValueError as e:
        raise ValueError(f"argument RESULTS_DIR: {p}/metadata.json is not readable JSON ({e})") from None
    spec = meta.get("cli") if isinstance(meta, dict) else None
    if not isinstance(spec, dict):
        raise ValueError(f"argument RESULTS_DIR: {p} was not written by 'ecjax sweep' (no 'cli' metadata); in code, "
                         "play a loaded agent with ecjax.play and its config")
    _, cfg, g = build(spec)
    fam = play.family(cfg)
    kept = (meta.get("agents") or {}).get("parts") or {}
    res = load(p, agents=[n for n in (*fam.needs, "q_alpha") if n in kept])
    if res.metadata.get("cli") != spec:
        raise ValueError(f"argument RESULTS_DIR: {p} changed while it was read; read it again")
    if isinstance(row, bool) or not 0 <= row < len(res):
        raise ValueError(f"argument --row must lie in [0, {len(res) - 1}]; got {row}")
    agent = {k: res.metrics[k][row] for k in (*fam.needs, "q_alpha") if k in res.metrics}
    agent.update(res.agent(row) if res.agents else {})
    label = ", ".join(f"{k}={v[row]}" for k, v in res.id_columns().items())
    return fields.at(cfg, g, row // spec["seeds"]), agent, label


def cmd_eval(args) -> int:
    from ecjax import play
    from ecjax.sweeps.stats import ci90

    compilation_cache(args.no_cache)
    _check_counts(args, ("episodes", "max_steps"))
    cfg, agent, label = _saved_agent(args.results, args.row)
    fam = play.family(cfg)
    levels = args.beta if args.beta is not None else [play.default_explore(cfg)]
    for x in levels:  # every level checked before the first is played
        play.check(cfg, agent, x, name="argument --beta")
    if twice := _checks.repeated(levels):
        raise ValueError(f"argument --beta gives {[float(x) for x in twice]} twice; give each level once")
    print(f"{args.results} row {args.row} ({label}): {fam.name}, {args.episodes} test episodes per "
          f"{fam.symbol}, seed {args.seed}; mean ± 90% t-interval over episodes")
    for i, x in enumerate(levels):
        out = play.evaluate(cfg, agent, x, episodes=args.episodes, seed=args.seed, max_steps=args.max_steps)
        if i == 0:
            print(f"scale: {out['scale']}")
        mean, half = ci90(out["score"])
        cut = int((~out["ended"]).sum())
        print(f"{fam.symbol} = {x:g}: {mean:.4g} ± {half:.2g}" + (f" (exact {out['exact']:.4g})" if "exact" in out
              else "") + (f"; {cut} of {args.episodes} episodes cut at the step limit" if cut else ""))
    return 0


def cmd_render(args) -> int:
    from ecjax import play, render
    from ecjax.sweeps.store import save_bytes

    compilation_cache(args.no_cache)
    _check_counts(args, ("steps",))
    render.check_fps(args.fps, "argument --fps")
    cfg, agent, label = _saved_agent(args.results, args.row)
    fam = play.family(cfg)
    x = args.beta if args.beta is not None else play.default_explore(cfg)
    play.check(cfg, agent, x, name="argument --beta")
    kind = "html" if fam.name == "ddpg" else "frames"
    suffixes = (".html",) if kind == "html" else (".gif", ".png")
    out = render.check_path(args.out or Path(args.results) / f"render_row{args.row}{suffixes[0]}", suffixes)
    if kind == "frames":
        _frames(cfg, fam, agent, args)  # refuses an env without a picture before anything is played
    ro = play.rollout(cfg, agent, x, seed=args.seed, steps=args.steps)
    if kind == "html":
        data = render.brax_html(cfg.env, ro["first"], ro["state"]).encode()
    else:
        data = render.image_bytes(_frames(cfg, fam, agent, args, ro), out.suffix, fps=args.fps)
    save_bytes(data, out)
    print(f"{args.results} row {args.row} ({label}): {len(ro['reward'])} steps at {fam.symbol} = {x:g}, score "
          f"{float(np.sum(ro['reward'])):.4g} (the sum of its rewards, undiscounted) -> {out}")
    return 0


def _check_counts(args, names: tuple[str, ...]) -> None:
    """``--seed`` in [0, 2**32) and the given options positive integers (or unset), before any work."""
    _checks.check_seed(args.seed, "argument --seed")
    for n in names:
        v = getattr(args, n)
        if v is not None and v < 1:
            raise ValueError(f"argument --{n.replace('_', '-')} must be a positive integer; got {v}")


def _frames(cfg, fam, agent, args, ro=None):
    """The episode's frames (or, without ``ro``, only the check that this env can be drawn)."""
    from ecjax import render

    if fam.name == "ddqn" and cfg.env_name.endswith("-MinAtar"):
        return None if ro is None else render.minatar_frames(ro["obs"])
    if fam.name == "ddqn" and cfg.env_name != "T-Cliff-Walking":
        raise ValueError(f"argument RESULTS_DIR: {cfg.env_name} has no picture here; ecjax render draws MinAtar "
                         "games, T-Cliff-Walking and Brax tasks")
    layout = _cliff_layout(args.results)
    mdp = cfg.env.mdp if fam.name == "ddqn" else cfg.mdp
    if ro is None:
        return render.grid_frames(layout, [], np.asarray(mdp.terminal))
    states = np.argmax(ro["obs"], -1) if fam.name == "ddqn" else ro["state"]
    return render.grid_frames(layout, states, np.asarray(mdp.terminal), goal=layout.goal, start=layout.start)


def _cliff_layout(path: str):
    """The T-Cliff-Walking layout of a stored sweep, rebuilt from its settings."""
    from ecjax.envs.cliff import DEFAULT_LAYOUT, t_cliff_walking

    spec = json.loads((Path(path) / "metadata.json").read_bytes())["cli"]
    settings = spec["settings"]
    if spec["experiment"] == "cliff-qlearning":
        return t_cliff_walking(gamma=float(settings.get("gamma", 0.99)), layout=settings.get("layout", DEFAULT_LAYOUT))[1]
    return t_cliff_walking(**(settings.get("env_kwargs") or {}))[1]


def _agent_mismatches(path: str, row: int, res) -> list[str]:
    """The kept parts' leaves of a re-run agent that differ from the stored agent of ``row``."""
    from ecjax.sweeps import agents, load

    stored, now = load(path).agent(row), res.agent(0)
    out = []
    for part in stored:
        mine = dict(agents.leaves(now.get(part, {})))
        for leaf, want in agents.leaves(stored[part]):
            got = mine.get(leaf)
            if got is None or np.shape(got) != np.shape(want) or not np.array_equal(got, want, equal_nan=True):
                out.append(f"agents {part}.{'.'.join(leaf)}")
    return out


def _check_given_once(parser: argparse.ArgumentParser, argv: list[str]) -> None:
    """A single-valued option given twice is refused: argparse keeps the last, dropping the first silently
    (``compare --baseline a --baseline b`` compared against b alone). ``--set``, ``--grid`` and ``--keep``
    collect their values and are checked where they are read."""
    for action in parser._actions:  # argparse keeps its actions here; no public accessor
        if type(action).__name__ != "_StoreAction" or not action.option_strings:
            continue
        count = sum(1 for a in argv for o in action.option_strings if a == o or a.startswith(o + "="))
        if count > 1:
            raise ValueError(f"argument {action.option_strings[-1]} is given {count} times; give it once")


def _agent_parsers(sub) -> None:
    """``eval`` and ``render``: a saved agent's test episodes, and one episode drawn."""
    for name, fn, text in (("eval", cmd_eval, "test episodes of a saved agent (sweep --keep): mean and a CI"),
                           ("render", cmd_render, "one episode of a saved agent as a GIF/PNG strip or Brax HTML")):
        e = sub.add_parser(name, help=text)
        e.add_argument("results", metavar="RESULTS_DIR")
        e.add_argument("--row", type=int, required=True)
        e.add_argument("--beta", type=float, nargs="+" if name == "eval" else None, default=None,
                       help="test exploration: ε for α-DDQN (default eval_eps), σ' for σ-DDPG (default 0), β of "
                            "the mixture π^β(π̂, π0) for tabular agents (default 0)" + ("; several allowed"
                                                                                     if name == "eval" else ""))
        e.add_argument("--seed", type=int, default=0, help="the test episodes' seed")
        e.add_argument("--no-cache", action="store_true", help="do not use the persistent compilation cache")
        if name == "eval":
            e.add_argument("--episodes", type=int, default=100)
            e.add_argument("--max-steps", type=int, default=None, help="cut episodes after this many steps")
        else:
            e.add_argument("--steps", type=int, default=None, help="at most this many steps (default the time limit)")
            e.add_argument("--out", default=None, help="a .gif or .png (frames) or .html (Brax) file; default "
                           "RESULTS_DIR/render_rowN.gif (.html)")
            e.add_argument("--fps", type=float, default=8.0, help="GIF frames per second, in (0, 50]")
        e.set_defaults(fn=fn)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="ecjax", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    ls = sub.add_parser("list", help="the experiments and their config keys: type, default, one line each")
    ls.add_argument("experiment", nargs="?", default=None, help=f"one of {sorted(EXPERIMENTS)} (default: all)")
    ls.set_defaults(fn=cmd_list)
    s = sub.add_parser("sweep", help="run a sweep and save it under results/NAME/")
    s.add_argument("experiment", nargs="?", default=None, help=f"one of {sorted(EXPERIMENTS)} (or the config's)")
    s.add_argument("--config", help="a TOML file: experiment, seeds, [config], [grid]")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="a config builder argument")
    s.add_argument("--grid", action="append", metavar="AXIS=SPEC", help="an axis: a,b,c or start:stop:count")
    s.add_argument("--seeds", type=int, default=None)
    s.add_argument("--devices", default="all", help="'all' (default) or a count of local devices")
    s.add_argument("--host-devices", type=int, default=None,
                   help="JAX CPU devices in this process (default: one per core of its affinity mask)")
    s.add_argument("--budget", default=None, help="memory budget per call, e.g. 8GiB (default: half the free memory)")
    s.add_argument("--chunk-size", type=int, default=None)
    s.add_argument("--batch-size", type=int, default=None,
                   help="agents per lax.map slice inside each compiled call: speed and memory only (tabular: 250-500 "
                        "keep their tables in cache, about 2x one vmap over thousands; bench_tabular.py)")
    s.add_argument("--resume", action="store_true",
                   help="keep finished chunks in OUT/.NAME.resume/ and pick a killed run up (replaces OUT/NAME)")
    s.add_argument("--restart", action="store_true", help="with --resume: discard chunks of a different sweep")
    s.add_argument("--overwrite", action="store_true", help="replace an existing OUT/NAME (as a whole)")
    s.add_argument("--keep", action="append", metavar="PART",
                   help="keep these parts of each agent's final state (e.g. params; comma-separated or repeated) "
                        "under OUT/NAME/agents/, for ecjax eval and render")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--no-cache", action="store_true", help="do not use the persistent compilation cache")
    s.add_argument("--distributed", action="store_true",
                   help="run over several processes: jax.distributed finds its cluster (SLURM, TPU pods, ...)")
    s.add_argument("--coordinator", default=None, metavar="HOST:PORT", help="process 0's address (jax.distributed)")
    s.add_argument("--num-processes", type=int, default=None)
    s.add_argument("--process-id", type=int, default=None)
    s.add_argument("--name", default=None, help="results folder name (default: EXPERIMENT-YYYYmmdd-HHMMSS)")
    s.add_argument("--out", default="results")
    s.set_defaults(fn=cmd_sweep)
    c = sub.add_parser("show", help="summary per grid point: mean and a t-interval over seeds, curves at a point")
    c.add_argument("results", metavar="RESULTS_DIR")
    c.add_argument("--metrics", nargs="+", default=None, help="scalars or curves (default: all but tables)")
    c.add_argument("--at", type=_at, default="final", help="where to read curves: final, last:K (mean of the last "
                   "K points, NaN-aware) or an env step")
    c.add_argument("--level", type=float, default=0.9, help="interval level (default 0.9)")
    c.set_defaults(fn=cmd_show)
    # report commands: each module below adds its own subcommand (add_parser(sub)).
    from ecjax.report import compare

    compare.add_parser(sub)
    from ecjax.report import figures, html

    figures.add_parser(sub)
    html.add_parser(sub)
    r = sub.add_parser("rerun", help="re-run one row alone from its metadata and check it matches")
    r.add_argument("results", metavar="RESULTS_DIR")
    r.add_argument("--row", type=int, required=True)
    r.add_argument("--no-cache", action="store_true", help="do not use the persistent compilation cache")
    r.set_defaults(fn=cmd_rerun)
    _agent_parsers(sub)
    args = p.parse_args(argv)
    try:
        _check_given_once(sub.choices[args.command], sys.argv[1:] if argv is None else list(argv))
        return args.fn(args)
    except ValueError as e:
        print(f"ecjax {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # the filesystem refused (disk full, permissions): say what and where
        where = f" ({e.filename})" if e.filename else ""
        print(f"ecjax {args.command}: error: {e.strerror or e}{where}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

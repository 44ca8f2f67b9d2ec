"""Trained agents as outputs of a sweep: a learner's final state, the parts a sweep keeps, their files.

A learner says what its final state is by declaring a state function beside its ``train``::

    agents.declare(train, state=train_state)      # train_state(config, key) -> (state, metrics)

``sweep(train, ..., keep=("params",))`` then runs ``train_state`` and keeps the named parts of each
agent's final state (fields of a dataclass state, keys of a mapping): ``result.agents`` is
``{part: pytree}`` whose leaves are ``[N, ...]`` arrays, row ``i`` the agent of the table's row ``i``.
A ``run`` that declares no state keeps the named *metrics* instead, taken out of the table (the
tabular learner's ``q`` and ``q_alpha``).

Parts are held in flax's state-dict form (:func:`flax.serialization.to_state_dict`): nested dicts of
arrays, as ``load`` gives them back, so code reads a fresh and a loaded sweep alike.  Flax parameters
are already in that form (``network.apply(params_of_row, obs)`` works on them); :func:`restore` puts
a part back into its typed structure (an optax state, a dataclass).  On disk each part is one
``agents/<part>.msgpack`` file (:func:`flax.serialization.msgpack_serialize`, readable without ecjax)
inside the results folder, listed in its manifest; the leaves' shapes and dtypes are in its metadata
and checked on read-back.
"""

from __future__ import annotations

import re
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ecjax import _checks

_ATTR = "__ecjax_state__"
#: The output name under which a sweep carries the kept parts through its chunks, devices and resume files.
KEY = "__agents__"
FOLDER = "agents"
_PART = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")  # a part is also a file name


def declare(run: Callable, *, state: Callable) -> Callable:
    """Marks ``state(config, key) -> (final state, metrics)`` as ``run``'s final state; returns ``run``.

    ``state``'s metrics must be ``run``'s (``run`` is usually ``lambda c, k: state(c, k)[1]``).
    """
    if not callable(state):
        raise ValueError(f"argument 'state' must be a function state(config, key) -> (state, metrics); got {state!r}")
    setattr(run, _ATTR, state)
    return run


def state_of(run: Callable) -> Callable | None:
    """The state function declared for ``run``, or None."""
    return getattr(run, _ATTR, None)


def source(run: Callable) -> str:
    """Where a sweep of ``run`` takes its agents from: the state function's name, or ``"metrics"``."""
    fn = state_of(run)
    return "metrics" if fn is None else f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', '?')}"


def check_keep(keep: Any) -> tuple[str, ...]:
    """``keep`` as a tuple of distinct part names (each a plain file name), or ``ValueError``."""
    if keep is None:
        return ()
    if isinstance(keep, str) or not isinstance(keep, Sequence) or not all(isinstance(k, str) for k in keep):
        raise ValueError(f"argument 'keep' must be a sequence of part names such as ('params',); got {keep!r}")
    bad = [k for k in keep if not _PART.match(k) or k.startswith(KEY)]
    if bad:
        raise ValueError(f"argument 'keep': {bad} are not part names (letters, digits, '_', '-', '.')")
    if len(set(keep)) != len(keep):
        raise ValueError(f"argument 'keep' names a part twice: {list(keep)}")
    return tuple(keep)


def _parts_of(state: Any) -> list[str]:
    import dataclasses

    if dataclasses.is_dataclass(state):
        return [f.name for f in dataclasses.fields(state)]
    return [str(k) for k in state] if isinstance(state, Mapping) else []


def select(state: Any, keep: Sequence[str], what: str = "final state") -> dict[str, Any]:
    """``{part: state's part}`` for each name in ``keep``; ``ValueError`` listing the parts there are."""
    parts = _parts_of(state)
    missing = [k for k in keep if k not in parts]
    if missing:
        raise ValueError(f"argument 'keep': the {what} ({type(state).__name__}) has no part(s) {missing}; its parts "
                         f"are {parts}")
    return {k: state[k] if isinstance(state, Mapping) else getattr(state, k) for k in keep}


def kept(run: Callable, keep: Sequence[str]) -> Callable:
    """``run`` as the sweep calls it when agents are kept: its metrics plus ``{KEY: {part: state dict}}``."""
    from flax import serialization

    state_fn = state_of(run)

    def one(config, key):
        if state_fn is None:
            metrics = run(config, key)
            if not isinstance(metrics, Mapping):
                raise ValueError("argument 'keep': this run declares no final state (ecjax.sweeps.agents.declare) "
                                 "and returns no mapping of metrics to keep parts of")
            parts = select(metrics, keep, "metrics (this run declares no final state)")
            metrics = {k: v for k, v in metrics.items() if k not in keep}
        else:
            state, metrics = state_fn(config, key)
            parts = select(state, keep)
        if KEY in metrics:
            raise ValueError(f"a sweep metric may not be named {KEY!r} (the kept agents' own output)")
        return {**metrics, KEY: {k: serialization.to_state_dict(v) for k, v in parts.items()}}

    return one


# ------------------------------------------------------------------------------------- nested dicts
def leaves(tree: Any, prefix: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], Any]]:
    """``[(path, leaf)]`` of a state dict (nested dicts), in key order; empty dicts hold no leaf."""
    if isinstance(tree, Mapping):
        return [x for k in tree for x in leaves(tree[k], (*prefix, str(k)))]
    return [(prefix, tree)]


def tree_map(fn: Callable[[Any], Any], tree: Any) -> Any:
    """``fn`` on every leaf of a state dict, its structure (empty dicts too) kept."""
    if isinstance(tree, Mapping):
        return {k: tree_map(fn, v) for k, v in tree.items()}
    return fn(tree)


def unflatten(skeleton: Any, flat: Mapping[str, np.ndarray]) -> Any:
    """The state dict of ``skeleton``'s structure whose leaf at path ``p`` is ``flat[".".join(p)]``."""
    def fill(tree, prefix):
        if isinstance(tree, Mapping):
            return {k: fill(v, (*prefix, str(k))) for k, v in tree.items()}
        return flat[".".join(prefix)]

    return fill(skeleton, ())


def check_names(skeleton: Any) -> None:
    """Refuses a state whose dotted leaf names collide (a key holding a '.'), before any work."""
    names = [".".join(p) for p, _ in leaves(skeleton)]
    dup = _checks.repeated(names)
    if dup:
        raise ValueError(f"argument 'keep': the kept parts' leaf names {dup[:3]} collide (a key holding '.')")


def layout(agents: Mapping[str, Any]) -> dict[str, dict[str, list]]:
    """``{part: {dotted leaf: [shape without the agent axis, dtype]}}``: what metadata records."""
    return {part: {".".join(p): [list(np.shape(x)[1:]), np.dtype(x.dtype).str] for p, x in leaves(tree)}
            for part, tree in agents.items()}


def row(agents: Mapping[str, Any], i: int) -> dict[str, Any]:
    """One agent: ``{part: state dict}`` of row ``i``."""
    return {part: tree_map(lambda x: np.asarray(x)[i], tree) for part, tree in agents.items()}


def restore(like: Any, part: Any) -> Any:
    """A kept part (state dict) in the typed structure of ``like`` (e.g. ``jax.eval_shape`` of the state's part)."""
    from flax import serialization

    return serialization.from_state_dict(like, part)


# ------------------------------------------------------------------------------------------ files
def file_name(part: str) -> str:
    """``agents/<part>.msgpack``: the part's file inside a results folder."""
    return f"{FOLDER}/{part}.msgpack"


def to_bytes(part: Any) -> bytes:
    """One part (a state dict of ``[N, ...]`` arrays) as flax msgpack bytes."""
    from flax import serialization

    return serialization.msgpack_serialize(tree_map(np.asarray, part))


def from_bytes(data: bytes, name: str, described: Mapping[str, list], rows: int, where: str) -> Any:
    """A part read back, checked against its metadata (every leaf, its shape ``[rows, ...]`` and dtype)."""
    from flax import serialization

    damaged = f"{where}: {file_name(name)} does not match metadata.json"
    try:
        tree = serialization.msgpack_restore(data)
    except Exception as e:  # noqa: BLE001 - any parse failure means the file is not what was written
        raise ValueError(f"{where}: {file_name(name)} is not a flax msgpack checkpoint ({type(e).__name__})") from None
    got = {".".join(p): x for p, x in leaves(tree)}
    if sorted(got) != sorted(described):
        raise ValueError(f"{damaged} (leaves {sorted(got)[:4]}, listed {sorted(described)[:4]}); the folder is "
                         "damaged or was edited")
    for leaf, (shape, dtype) in described.items():
        x = got[leaf]
        if not isinstance(x, np.ndarray) or x.shape != (rows, *shape) or x.dtype.str != dtype:
            raise ValueError(f"{damaged} (leaf {leaf!r}: {np.shape(x)} {getattr(x, 'dtype', type(x))}, listed "
                             f"{[rows, *shape]} {dtype}); the folder is damaged or was edited")
    return tree

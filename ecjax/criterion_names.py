"""The criterion axis's values: indices, names and aliases (:mod:`ecjax.criterion` is the criterion itself).

Without JAX, so that reading results (``ecjax show``, ``plot``, ``report``, ``compare``) does not start it;
:mod:`ecjax.criterion` exports the same names.
"""

from __future__ import annotations

STANDARD, EXPECTED, SURROGATE = 0, 1, 2
NAMES = ("standard", "expected", "surrogate")
#: Other names of the standard criterion: the plain algorithm each learner family extends.
ALIASES = {"qlearning": STANDARD, "ddqn": STANDARD, "ddpg": STANDARD}


def criterion_index(name_or_index) -> int:
    """``"expected"`` or ``1`` -> ``1`` (``"qlearning"``, ``"ddqn"``, ``"ddpg"`` name the standard
    criterion); refuses anything else, a float such as ``1.5`` included, with a clear message."""
    allowed = f"one of {NAMES + tuple(ALIASES)} or 0, 1, 2"
    if isinstance(name_or_index, str):
        if name_or_index in ALIASES:
            return ALIASES[name_or_index]
        if name_or_index not in NAMES:
            raise ValueError(f"argument 'criterion' must be {allowed}; got {name_or_index!r}")
        return NAMES.index(name_or_index)
    try:
        index = int(name_or_index)
    except (TypeError, ValueError):
        index = None
    if isinstance(name_or_index, bool) or index not in (STANDARD, EXPECTED, SURROGATE) or index != name_or_index:
        raise ValueError(f"argument 'criterion' must be {allowed}; got {name_or_index!r}")
    return index

"""Progress from inside the jitted training loop: a progress bar over agent-steps, with ETA.

A learner calls :func:`tick` in its training loop (the three learners do, once per unit of work).
Outside a sweep with ``progress=True`` it traces nothing: the program is exactly the one without
progress.  Inside, it traces a host callback (``jax.debug.callback``) under a ``lax.cond`` that fires
about :data:`TICKS` times per agent run, never every step, and the host side redraws the bar at most
twice a second.  The callback reads nothing from the agents (only the loop index, an unbatched scan
input), so under the sweep's ``vmap`` it runs once per device and slice, not once per agent, and it
cannot change any number the agents compute (``tests/test_reproducibility.py`` checks it bitwise).

The switch is read when the learner is traced (a context variable set by the sweep around its
tracing and compiling), so a learner wrapped in its own ``jax.jit`` elsewhere keeps whatever it was
traced with there.
"""

from __future__ import annotations

import contextlib
import contextvars
import sys
import threading
from typing import Iterator

import jax

TICKS = 50  # host callbacks per agent run, at most (per device and slice)

_ACTIVE: contextvars.ContextVar["Progress | None"] = contextvars.ContextVar("ecjax_progress", default=None)


def tick(done: jax.Array, total: int, every: int) -> None:
    """Reports, from inside a jitted loop, that ``done`` of this agent's ``total`` steps are done.

    Args:
      done: int scalar, the steps done after this call site: it must come from the loop index (an
        unbatched scan input), not from an agent's state, or ``vmap`` would run the callback once per agent.
      total: the agent's steps in the whole run (a Python int).
      every: steps between two passes through this call site (a Python int).
    """
    rep = _ACTIVE.get()
    if rep is None:
        return
    total, every = int(total), int(every)
    rep.declare(total)
    n = max(1, total // (TICKS * max(every, 1)))     # passes through the call site per report
    period = n * every
    jax.lax.cond((done // every) % n == 0, lambda: jax.debug.callback(rep.advance, period), lambda: None)


@contextlib.contextmanager
def reporting(rep: "Progress | None") -> Iterator[None]:
    """Traces learners (inside this block) with progress ticks that report to ``rep``."""
    token = _ACTIVE.set(rep)
    try:
        yield
    finally:
        _ACTIVE.reset(token)


class Progress:
    """A tqdm bar over a sweep's agent-steps (or over its agents, if the learner never ticks).

    The sweep tells it each chunk's real and compiled widths and how many agents each callback
    stands for (one device's block, or one ``lax.map`` slice); callbacks then advance the bar by
    their steps times those agents, scaled to the chunk's real agents, and the bar is set exactly
    when the chunk ends.  ``show=False`` keeps the callbacks (every process of a multi-process sweep
    compiles the same program) and draws nothing.
    """

    def __init__(self, n_agents: int, desc: str, show: bool = True):
        from tqdm.auto import tqdm

        self._tqdm = tqdm
        self.n_agents, self.desc, self.show = n_agents, desc, show
        self.steps: int | None = None      # per agent, declared by tick() when the learner is traced
        self.bar = None
        self.agents_done = 0
        self._lock = threading.Lock()
        self._raw = 0.0
        self._scale = 0.0
        self._base = 0
        self._cap = 0
        self._group = ""

    # -- trace time --
    def declare(self, steps: int) -> None:
        self.steps = steps

    # -- host loop --
    def _units(self, agents: int) -> int:
        return agents * (self.steps or 1)

    def _open(self) -> None:
        """Opens the bar, or re-estimates its total from the agents left (a group may have other step counts)."""
        if self.bar is None:
            unit = "agent-step" if self.steps else "agent"
            self.bar = self._tqdm(total=self._units(self.n_agents - self.agents_done), unit=unit, unit_scale=True,
                                  smoothing=0.1, mininterval=0.5, desc=self.desc + self._group, disable=not self.show)
        else:
            self.bar.total = self.bar.n + self._units(self.n_agents - self.agents_done)

    def compiling(self, group: int, groups: int, what: str) -> None:
        """A group's program is about to compile (tens of seconds, nothing to count): say so on its own
        line, and end the bar, so that no stale rate or ETA stands while it compiles; the next chunk
        opens a fresh bar over the agents left."""
        with self._lock:
            if self.bar is not None:
                self.bar.close()
                self.bar = None
            self._group = f" [{group + 1}/{groups}]" if groups > 1 else ""
            self._say(f"{self.desc}: compiling group {group + 1}/{groups}" + (f" ({what})" if what else "") + " ...")

    def compiled(self, seconds: float) -> None:
        self._say(f"{self.desc}: compiled in {seconds:.1f}s")

    def _say(self, text: str) -> None:
        if self.show:
            self._tqdm.write(text, file=sys.stderr)

    def start_chunk(self, real: int, width: int, agents_per_callback: int) -> None:
        with self._lock:
            self._open()
            self._raw, self._base, self._cap = 0.0, self.bar.n, self._units(real)
            self._scale = agents_per_callback * real / width

    def advance(self, steps) -> None:  # called by XLA threads through jax.debug.callback
        with self._lock:
            if not self._cap:
                return
            self._raw += int(steps) * self._scale
            target = self._base + min(int(self._raw), self._cap)
            if target > self.bar.n:
                self.bar.update(target - self.bar.n)

    def end_chunk(self, real: int, ran: bool = True) -> None:
        """A chunk is done: run now (``ran``) or loaded from a resumed sweep."""
        with self._lock:
            if not ran:
                self._open()
            start = self._base if ran else self.bar.n
            self.bar.update(start + self._units(real) - self.bar.n)
            self.agents_done += real
            self._cap = 0

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

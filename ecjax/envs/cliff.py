"""T-Cliff-Walking (Section 6.1 and Appendix "Cliff Walking"), as an exact MDP.

The paper's figure is not in its text.  What the text fixes: a 4 x 12 grid (row 0 at the
top), the start bottom-left, the goal bottom-right (+1), the cliff between them on the
bottom row (-1, the episode ends), green cells "the first three steps on top of the
cliff" (0.01 (1-γ) on entry), and an impenetrable barrier that leaves a bottleneck
between the two sides.  Where the barrier stands is not in the text; each named layout
in :data:`LAYOUTS` is a set of barrier cells, and ``experiments/cliff_layouts.py``
scores every candidate against the text's statements (README, "T-Cliff-Walking").

* start ``S`` = (3, 0), goal ``G`` = (3, 11): entering the goal pays +1 and ends the episode;
* the cliff ``C`` = (3, 1..10): entering it pays -1 and ends the episode;
* green cells (2, 1..3), above the first three cliff cells;
* the barrier ``#``: a move into it, or off the grid, leaves the agent in place (and pays
  the reward of the cell it stays in).

The passage is the run of cells every path from the start to the goal crosses that lie
directly under or over the barrier; :meth:`CliffLayout.prior_alpha` is the paper's map
α(s) = 0.1 "in the passage and the two states around it".  Actions are up, right, down,
left.  Barrier cells are not states (unless ``barrier_states=True``, which keeps all 48
cells so that layouts stack); states are indexed row-major.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from flax import struct

from ecjax import _checks
from ecjax.dp.mdp import FiniteMDP, finite_mdp

UP, RIGHT, DOWN, LEFT = 0, 1, 2, 3
_MOVES = {UP: (-1, 0), RIGHT: (0, 1), DOWN: (1, 0), LEFT: (0, -1)}
HEIGHT, WIDTH = 4, 12
START, GOAL = (HEIGHT - 1, 0), (HEIGHT - 1, WIDTH - 1)
CLIFF = frozenset((HEIGHT - 1, c) for c in range(1, WIDTH - 1))


def _block(rows, cols) -> frozenset:
    return frozenset((r, c) for r in rows for c in cols)


#: Named barriers (sets of (row, col) cells):
#:
#: * "corridor_5_9" (the default): a block over rows 0-1, columns 5-9, leaving a 5-cell passage along
#:   the cliff (row 2, columns 5-9).  The layout search ranks it first: it keeps the text's exact
#:   facts and, with q = 0, its learners find the goal most often (``results/cliff_layouts/``);
#: * "corridor": the earlier reconstruction, the same block over columns 4-8;
#: * "wall": a one-cell bottleneck at (2, 6) under a wall across rows 0-1 (the main text's
#:   "bottleneck state"), where the 0.3-optimal policy crosses, against the text.
LAYOUTS: dict[str, frozenset] = {
    "corridor_5_9": _block(range(0, 2), range(5, 10)),
    "corridor": _block(range(0, 2), range(4, 9)),
    "wall": _block(range(0, 2), range(6, 7)),
}
DEFAULT_LAYOUT = "corridor_5_9"


def _neighbours(cell, open_cells):
    r, c = cell
    return [(r + dr, c + dc) for dr, dc in _MOVES.values() if (r + dr, c + dc) in open_cells]


def reachable(open_cells: frozenset, removed=frozenset()) -> frozenset:
    """The cells reachable from the start through open, non-terminal cells (avoiding ``removed``);
    the goal and cliff cells entered are included, not passed through."""
    seen, todo = {START}, deque([START])
    while todo:
        for nxt in _neighbours(todo.popleft(), open_cells):
            if nxt not in seen and nxt not in removed:
                seen.add(nxt)
                if nxt not in CLIFF and nxt != GOAL:
                    todo.append(nxt)
    return frozenset(seen)


def _reaches_goal(open_cells: frozenset, removed=None) -> bool:
    return GOAL in reachable(open_cells, frozenset() if removed is None else {removed})


def find_passage(barrier) -> tuple | None:
    """The passage of a barrier: the cells every start-to-goal path crosses that lie directly under
    or over a barrier cell, in column order; ``None`` unless they form one horizontal run (one cell
    high), or the goal cannot be reached at all."""
    barrier = frozenset(barrier)
    open_cells = frozenset((r, c) for r in range(HEIGHT) for c in range(WIDTH)) - barrier
    if not _reaches_goal(open_cells):
        return None
    cut = [cell for cell in open_cells - CLIFF - {START, GOAL} if not _reaches_goal(open_cells, removed=cell)]
    run = sorted(cell for cell in cut if {(cell[0] - 1, cell[1]), (cell[0] + 1, cell[1])} & barrier)
    if not run or len({r for r, _ in run}) > 1 or run[-1][1] - run[0][1] != len(run) - 1:
        return None
    return tuple(run)


def barrier_cells(layout) -> frozenset:
    """The barrier of a layout: a name in :data:`LAYOUTS`, or an iterable of (row, col) cells."""
    if isinstance(layout, str):
        if layout not in LAYOUTS:
            raise ValueError(f"argument 'layout' must be one of {sorted(LAYOUTS)} or a set of (row, col) barrier "
                             f"cells; got {layout!r}")
        return LAYOUTS[layout]
    try:
        cells = frozenset((int(r), int(c)) for r, c in layout)
    except (TypeError, ValueError):
        raise ValueError(f"argument 'layout' must be a layout name or (row, col) barrier cells; got {layout!r}") from None
    bad = sorted(x for x in cells if not (0 <= x[0] < HEIGHT - 1 and 0 <= x[1] < WIDTH) or x == (HEIGHT - 2, 0))
    if bad:
        raise ValueError(f"argument 'layout': barrier cells must lie in rows 0-{HEIGHT - 2}, columns 0-{WIDTH - 1}, "
                         f"not above the start; got {bad}")
    return cells


@struct.dataclass
class CliffLayout:
    """Where each state sits on the grid, for plots and for α(s) maps (host-side numpy)."""

    height: int = struct.field(pytree_node=False)
    width: int = struct.field(pytree_node=False)
    cells: tuple = struct.field(pytree_node=False)          # state index -> (row, col)
    barrier: tuple = struct.field(pytree_node=False)        # barrier cells (row, col), sorted
    passage: tuple = struct.field(pytree_node=False)        # passage cells (row, col), in column order
    left: tuple = struct.field(pytree_node=False)           # open cells on the start's side of the passage
    start: int = struct.field(pytree_node=False)
    goal: int = struct.field(pytree_node=False)
    name: str = struct.field(pytree_node=False, default="")

    @property
    def corridor(self) -> tuple[int, int]:
        """First and last column of the passage."""
        return self.passage[0][1], self.passage[-1][1]

    def index(self, row: int, col: int) -> int:
        return self.cells.index((row, col))

    def grid(self, values) -> np.ndarray:
        """Lays a per-state array out on the ``[height, width]`` grid (NaN on barrier cells)."""
        out = np.full((self.height, self.width), np.nan)
        for i, (r, c) in enumerate(self.cells):
            if (r, c) not in self.barrier:
                out[r, c] = np.asarray(values)[i]
        return out

    def prior_alpha(self, inside: float = 0.1, outside: float = 0.3, margin: int = 1) -> np.ndarray:
        """``[S]`` the paper's prior-knowledge map: ``inside`` on the passage and ``margin`` cells
        each side of it (along its row), ``outside`` elsewhere."""
        row, (c0, c1) = self.passage[0][0], self.corridor
        a = np.full(len(self.cells), outside)
        for i, (r, c) in enumerate(self.cells):
            if r == row and c0 - margin <= c <= c1 + margin and (r, c) not in self.barrier:
                a[i] = inside
        return a

    def side(self, state: int) -> str:
        """'left', 'passage', 'right', 'terminal' (cliff, goal) or 'barrier' for a state."""
        cell = self.cells[state]
        if cell in self.barrier:
            return "barrier"
        if cell in CLIFF or cell == GOAL:
            return "terminal"
        if cell in self.passage:
            return "passage"
        return "left" if cell in self.left else "right"

    def picture(self) -> str:
        """The grid as text: S start, G goal, C cliff, g green, = passage, # barrier, . open."""
        marks = {START: "S", GOAL: "G", **{c: "C" for c in CLIFF}, **{c: "=" for c in self.passage},
                 **{c: "#" for c in self.barrier}, **{(HEIGHT - 2, c): "g" for c in (1, 2, 3)}}
        return "\n".join("".join(marks.get((r, c), ".") for c in range(self.width)) for r in range(self.height))


def _transitions(cells, index, open_cells, arrival_reward):
    S = len(cells)
    P, r = np.zeros((S, 4, S)), np.zeros((S, 4))
    for i, (row, col) in enumerate(cells):
        for a, (dr, dc) in _MOVES.items():
            nxt = (row + dr, col + dc)
            j = index[nxt] if nxt in open_cells and (row, col) in open_cells else i  # off-grid or barrier: stay
            P[i, a, j] = 1.0
            r[i, a] = arrival_reward(j)
    return P, r


def t_cliff_walking(
    gamma: float = 0.99,
    layout=DEFAULT_LAYOUT,
    goal_reward: float = 1.0,
    cliff_reward: float = -1.0,
    green_reward: float | None = None,
    green_cols: tuple[int, ...] = (1, 2, 3),
    dtype=None,
    barrier_states: bool = False,
) -> tuple[FiniteMDP, CliffLayout]:
    """The T-Cliff-Walking MDP and its layout.

    Args:
      gamma: discount (the paper: 0.99).
      layout: a name in :data:`LAYOUTS` (default :data:`DEFAULT_LAYOUT`) or the barrier's (row, col) cells.
      goal_reward, cliff_reward: paid on entering the goal / the cliff (episode ends).
      green_reward: paid on entering a green cell; default ``0.01 * (1 - gamma)``.
      green_cols: columns of the green cells in row 2.
      barrier_states: keep barrier cells as (unreachable, terminal) states, so every layout has 48.
    Returns:
      ``(mdp, layout)``; ``mdp.p0`` is the start cell.
    """
    name = layout if isinstance(layout, str) else ""
    barrier = barrier_cells(layout)
    if any(isinstance(c, bool) or not isinstance(c, (int, np.integer)) or not 0 <= c < WIDTH for c in green_cols):
        raise ValueError(f"argument 'green_cols' must hold column indices in [0, {WIDTH}); got {green_cols}")
    _checks.check_range("gamma", gamma, 0.0, 1.0, hi_open=True)
    passage = find_passage(barrier)
    if passage is None:
        raise ValueError("argument 'layout': the barrier must leave the goal reachable through one passage, one "
                         f"cell high, under or over it; got barrier {sorted(barrier)}")
    green_reward = 0.01 * (1.0 - gamma) if green_reward is None else green_reward
    every = [(r, c) for r in range(HEIGHT) for c in range(WIDTH)]
    open_cells = frozenset(every) - barrier
    cells = every if barrier_states else [x for x in every if x in open_cells]
    index = {cell: i for i, cell in enumerate(cells)}
    green = {(HEIGHT - 2, c) for c in green_cols}

    def arrival_reward(j: int) -> float:
        cell = cells[j]
        if cell == GOAL:
            return goal_reward
        if cell in CLIFF:
            return cliff_reward
        return green_reward if cell in green else 0.0

    P, r = _transitions(cells, index, open_cells, arrival_reward)
    terminal = np.array([x in CLIFF or x == GOAL or x in barrier for x in cells])
    p0 = np.zeros(len(cells))
    p0[index[START]] = 1.0
    mdp = finite_mdp(P, r, gamma, terminal=terminal, p0=p0, dtype=dtype)
    left = tuple(sorted(reachable(open_cells, frozenset(passage)) - CLIFF))
    return mdp, CliffLayout(height=HEIGHT, width=WIDTH, cells=tuple(cells), barrier=tuple(sorted(barrier)),
                            passage=passage, left=left, start=index[START], goal=index[GOAL], name=name)

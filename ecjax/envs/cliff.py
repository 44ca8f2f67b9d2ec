"""T-Cliff-Walking (Section 6.1 and Appendix "Cliff Walking"), as an exact MDP.

The paper's figure is not in its text; this is the reconstruction, 4 x 12 cells,
row 0 at the top (``#`` barrier, ``g`` green, ``C`` cliff)::

        col 0 1 2 3 4 5 6 7 8 9 10 11
    row 0   . . . . # # # # # .  .  .
    row 1   . . . . # # # # # .  .  .
    row 2   . g g g = = = = = .  .  .      = corridor (row 2, columns 4-8)
    row 3   S C C C C C C C C C  C  G

* start ``S`` = (3, 0), goal ``G`` = (3, 11): entering it pays +1 and ends the episode;
* the cliff ``C`` = (3, 1..10): entering it pays -1 and ends the episode;
* green cells (2, 1..3), above the first three cliff cells: entering one pays
  0.01 (1-γ) (the paper's 0.01·r_max with r_max = 1-γ);
* the barrier (rows 0-1 above the corridor) is impenetrable: the only way from
  the left side to the right is the corridor along the cliff.

Actions are up, right, down, left; a move into the barrier or off the grid
leaves the agent in place (and pays the reward of the cell it stays in).
Barrier cells are not states; states are the open cells, the cliff and the goal
(terminal), indexed row-major.  With uniform π0 and γ = 0.99, exact DP gives what
the paper reports (tests/test_cliff.py): the 0.3-optimal policy stays on the left
side, the optimal policy (α = 0) crosses to the goal, and the prior-knowledge map
α(s) = 0.1 on the corridor and the cell each side of it (0.3 elsewhere) crosses again.
The learners sample from this same ``P`` and ``r``.
"""

from __future__ import annotations

import numpy as np
from flax import struct

from ecjax import _checks
from ecjax.dp.mdp import FiniteMDP, finite_mdp

UP, RIGHT, DOWN, LEFT = 0, 1, 2, 3
_MOVES = {UP: (-1, 0), RIGHT: (0, 1), DOWN: (1, 0), LEFT: (0, -1)}


@struct.dataclass
class CliffLayout:
    """Where each state sits on the grid, for plots and for α(s) maps (host-side numpy)."""

    height: int = struct.field(pytree_node=False)
    width: int = struct.field(pytree_node=False)
    cells: tuple = struct.field(pytree_node=False)          # state index -> (row, col)
    corridor: tuple = struct.field(pytree_node=False)       # (first col, last col) of the corridor
    start: int = struct.field(pytree_node=False)
    goal: int = struct.field(pytree_node=False)

    def index(self, row: int, col: int) -> int:
        return self.cells.index((row, col))

    def grid(self, values) -> np.ndarray:
        """Lays a per-state array out on the ``[height, width]`` grid (NaN on barrier cells)."""
        out = np.full((self.height, self.width), np.nan)
        for i, (r, c) in enumerate(self.cells):
            out[r, c] = np.asarray(values)[i]
        return out

    def prior_alpha(self, inside: float = 0.1, outside: float = 0.3, margin: int = 1) -> np.ndarray:
        """``[S]`` the paper's prior-knowledge map: ``inside`` on the corridor and ``margin``
        cells each side of it (row 2), ``outside`` elsewhere."""
        c0, c1 = self.corridor
        a = np.full(len(self.cells), outside)
        for i, (r, c) in enumerate(self.cells):
            if r == self.height - 2 and c0 - margin <= c <= c1 + margin:
                a[i] = inside
        return a

    def side(self, state: int) -> str:
        """'left', 'corridor', 'right' or 'terminal' for a state."""
        r, c = self.cells[state]
        if r == self.height - 1 and state != self.start:
            return "terminal"
        c0, c1 = self.corridor
        return "left" if c < c0 else ("right" if c > c1 else "corridor")


def t_cliff_walking(
    gamma: float = 0.99,
    corridor: tuple[int, int] = (4, 8),
    goal_reward: float = 1.0,
    cliff_reward: float = -1.0,
    green_reward: float | None = None,
    green_cols: tuple[int, ...] = (1, 2, 3),
    dtype=None,
) -> tuple[FiniteMDP, CliffLayout]:
    """The T-Cliff-Walking MDP and its layout.

    Args:
      gamma: discount (the paper: 0.99).
      corridor: first and last column of the corridor in row 2 (barrier above it).
      goal_reward, cliff_reward: paid on entering the goal / the cliff (episode ends).
      green_reward: paid on entering a green cell; default ``0.01 * (1 - gamma)``.
      green_cols: columns of the green cells in row 2.
    Returns:
      ``(mdp, layout)``; ``mdp.p0`` is the start cell.
    """
    H, W = 4, 12
    c0, c1 = corridor
    if not (1 <= c0 <= c1 <= W - 2):
        raise ValueError(f"argument 'corridor' must satisfy 1 <= first <= last <= {W - 2}; got {corridor}")
    if any(isinstance(c, bool) or not isinstance(c, (int, np.integer)) or not 0 <= c < W for c in green_cols):
        raise ValueError(f"argument 'green_cols' must hold column indices in [0, {W}); got {green_cols}")
    _checks.check_range("gamma", gamma, 0.0, 1.0, hi_open=True)
    if green_reward is None:
        green_reward = 0.01 * (1.0 - gamma)
    barrier = {(r, c) for r in range(H - 2) for c in range(c0, c1 + 1)}
    cells = [(r, c) for r in range(H) for c in range(W) if (r, c) not in barrier]
    index = {cell: i for i, cell in enumerate(cells)}
    S, A = len(cells), 4
    start, goal = index[(H - 1, 0)], index[(H - 1, W - 1)]
    cliff = {index[(H - 1, c)] for c in range(1, W - 1)}
    green = {index[(H - 2, c)] for c in green_cols}
    terminal = np.zeros(S, bool)
    terminal[list(cliff | {goal})] = True

    def arrival_reward(j: int) -> float:
        if j == goal:
            return goal_reward
        if j in cliff:
            return cliff_reward
        return green_reward if j in green else 0.0

    P = np.zeros((S, A, S))
    r = np.zeros((S, A))
    for i, (row, col) in enumerate(cells):
        for a, (dr, dc) in _MOVES.items():
            nxt = (row + dr, col + dc)
            j = index.get(nxt, i)  # off-grid or barrier: stay
            P[i, a, j] = 1.0
            r[i, a] = arrival_reward(j)
    p0 = np.zeros(S)
    p0[start] = 1.0
    mdp = finite_mdp(P, r, gamma, terminal=terminal, p0=p0, dtype=dtype)
    layout = CliffLayout(height=H, width=W, cells=tuple(cells), corridor=(c0, c1), start=start, goal=goal)
    return mdp, layout

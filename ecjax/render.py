"""Pictures of a recorded episode (:func:`ecjax.play.rollout`): a GIF or a PNG strip of frames, or Brax's HTML viewer.

* MinAtar: each observation ``[10, 10, C]`` (one 0/1 channel per object kind) becomes an RGB frame, a
  colour per channel (MinAtar's own GUI draws them so), black where no channel is set.
* A finite MDP laid out on a grid (T-Cliff-Walking's :class:`~ecjax.envs.cliff.CliffLayout`, or any object
  with ``height``, ``width`` and ``cells``, state index -> (row, col)): the agent's cell in each frame.
* Brax: the task's physics states, drawn by ``brax.io.html.render`` (an interactive page).
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any, Sequence

import numpy as np

FORMATS = (".gif", ".png", ".html")
_CELL = 20  # pixels per MinAtar or grid cell


def minatar_frames(obs: np.ndarray) -> np.ndarray:
    """``obs [T, H, W, C]`` (0/1 channels) -> ``uint8 [T, H·20, W·20, 3]``: the last channel set at a
    cell gives its colour (matplotlib's ``cubehelix``, as MinAtar's GUI), black where none is."""
    import matplotlib

    obs = np.asarray(obs)
    if obs.ndim != 4:
        raise ValueError(f"argument 'obs' must be [T, H, W, C] MinAtar observations; got shape {obs.shape}")
    C = obs.shape[-1]
    palette = np.zeros((C + 1, 3))
    palette[1:] = matplotlib.colormaps["cubehelix"](np.linspace(0.25, 0.9, C))[:, :3]
    on = obs > 0.5
    # index 1 + the last set channel, 0 where none is
    top = np.where(on.any(-1), C - np.argmax(on[..., ::-1], axis=-1), 0)
    return _upscale((palette[top] * 255).astype(np.uint8))


_GRID_COLOURS = {"open": (235, 235, 235), "wall": (70, 70, 70), "terminal": (214, 96, 77), "goal": (90, 174, 97),
                 "start": (171, 205, 239), "agent": (255, 191, 0)}


def grid_frames(layout: Any, states: Sequence[int], terminal: np.ndarray, goal: int | None = None,
                start: int | None = None) -> np.ndarray:
    """``states [T]`` of a finite MDP on a grid -> ``uint8 [T, height·20, width·20, 3]``.

    Cells that are no state (or ``layout.barrier``) are dark, terminal states red (the cliff), ``goal``
    green, ``start`` light blue, the agent's cell amber with a dark border.
    """
    H, W = int(layout.height), int(layout.width)
    cells = list(layout.cells)
    terminal = np.asarray(terminal, bool)
    if len(cells) != terminal.size:
        raise ValueError(f"argument 'layout' places {len(cells)} states but the MDP has {terminal.size}")
    base = np.empty((H, W, 3), np.uint8)
    base[:] = _GRID_COLOURS["wall"]
    barrier = set(map(tuple, getattr(layout, "barrier", ())))
    for i, (r, c) in enumerate(cells):
        kind = ("wall" if (r, c) in barrier else "goal" if i == goal else "terminal" if terminal[i]
                else "start" if i == start else "open")
        base[r, c] = _GRID_COLOURS[kind]
    big = _upscale(base[None])[0]
    frames = np.repeat(big[None], len(states), axis=0)
    for t, s in enumerate(np.asarray(states, int)):
        r, c = cells[s]
        y, x = r * _CELL, c * _CELL
        frames[t, y + 2:y + _CELL - 2, x + 2:x + _CELL - 2] = (40, 40, 40)
        frames[t, y + 4:y + _CELL - 4, x + 4:x + _CELL - 4] = _GRID_COLOURS["agent"]
    return frames


def _upscale(frames: np.ndarray) -> np.ndarray:
    """Each cell a 20 x 20 block, with a thin grid line between cells."""
    big = np.repeat(np.repeat(frames, _CELL, axis=1), _CELL, axis=2)
    big[:, ::_CELL, :, :] = big[:, ::_CELL, :, :] // 2 + 20
    big[:, :, ::_CELL, :] = big[:, :, ::_CELL, :] // 2 + 20
    return big


def check_fps(fps: Any, name: str = "argument 'fps'") -> None:
    """GIF frame rates: a GIF's frame delays are whole hundredths of a second, and viewers show delays under
    two hundredths slower than asked (as 1/10 s), so a rate must lie in (0, 50]."""
    if isinstance(fps, (bool, np.bool_)) or not isinstance(fps, (int, float, np.integer, np.floating)) or \
            not 0 < fps <= 50:
        raise ValueError(f"{name} must be a number of frames per second in (0, 50]; got {fps!r}")


def image_bytes(frames: np.ndarray, fmt: str, fps: float = 8.0, max_frames: int = 16) -> bytes:
    """``frames [T, h, w, 3]`` as a GIF (every frame, ``fps`` per second, looping) or a PNG strip (at most
    ``max_frames`` frames, evenly spaced, side by side)."""
    from PIL import Image

    check_fps(fps)
    frames = np.asarray(frames, np.uint8)
    if frames.ndim != 4 or frames.shape[0] == 0 or frames.shape[-1] != 3:
        raise ValueError(f"argument 'frames' must be [T, h, w, 3] RGB frames, T >= 1; got shape {frames.shape}")
    if isinstance(max_frames, bool) or not isinstance(max_frames, (int, np.integer)) or max_frames < 1:
        raise ValueError(f"argument 'max_frames' must be a positive integer; got {max_frames!r}")
    buf = io.BytesIO()
    if fmt == ".gif":
        imgs = [Image.fromarray(f) for f in frames]
        imgs[0].save(buf, format="GIF", save_all=True, append_images=imgs[1:], duration=int(1000 / fps), loop=0)
    elif fmt == ".png":
        pick = np.unique(np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round().astype(int))
        gap = np.full((frames.shape[1], 4, 3), 255, np.uint8)
        strip = np.concatenate([x for i in pick for x in (frames[i], gap)][:-1], axis=1)
        Image.fromarray(strip).save(buf, format="PNG")
    else:
        raise ValueError(f"argument 'fmt' must be '.gif' or '.png' for frames; got {fmt!r}")
    return buf.getvalue()


def brax_html(env: Any, first: Any, states: Any, height: int = 480) -> str:
    """Brax's HTML viewer of an episode: ``first`` (the reset state) and ``states`` (the states after each
    step, a pytree of ``[T, ...]``), Brax ``State`` objects whose ``pipeline_state`` is drawn."""
    import jax
    from brax.io import html

    if getattr(first, "pipeline_state", None) is None or not hasattr(env, "sys"):
        raise ValueError("argument 'env': only Brax tasks (with a physics system and pipeline states) render as HTML")
    T = int(np.shape(states.reward)[0])
    seq = [first.pipeline_state] + [jax.tree.map(lambda x: x[t], states.pipeline_state) for t in range(T)]
    return html.render(env.sys, seq, height=height)


def check_path(path: str | Path, allowed: Sequence[str]) -> Path:
    """An output path whose suffix is one of ``allowed`` and whose folder exists."""
    p = Path(path)
    if p.suffix not in allowed:
        raise ValueError(f"argument --out: {p} must end in one of {list(allowed)} for this agent")
    if not p.parent.is_dir():
        raise ValueError(f"argument --out: the folder {p.parent} does not exist")
    return p

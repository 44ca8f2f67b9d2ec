"""Q-networks: MinAtar's standard network, and an MLP for classic control and one-hot MDPs."""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax.numpy as jnp
import numpy as np


def patches3x3(x):
    """``[..., H, W, C] -> [..., H-2, W-2, 9C]``: every 3×3 window, flattened (a VALID, stride-1 im2col)."""
    H, W = x.shape[-3], x.shape[-2]
    cols = [x[..., i:H - 2 + i, j:W - 2 + j, :] for i in range(3) for j in range(3)]
    return jnp.concatenate(cols, axis=-1)


class MinAtarQNetwork(nn.Module):
    """MinAtar's network (Young & Tian 2019): one 3×3 convolution with 16 channels (no padding), 128 units.

    ``obs [..., 10, 10, C] -> q [..., A]``.  The convolution is written as 3×3 patches times
    a dense kernel ``[9C, 16]``: the same function and parameter count, but when agents are
    vmapped (each with its own kernel) it stays a batched matmul, where a vmapped ``Conv``
    becomes a grouped convolution that XLA's CPU backend runs far slower.
    """

    num_actions: int
    channels: int = 16
    hidden: int = 128

    @nn.compact
    def __call__(self, obs):
        x = patches3x3(obs.astype(jnp.float32))
        x = nn.relu(nn.Dense(self.channels, name="conv3x3")(x))
        x = x.reshape(*x.shape[:-3], -1)
        x = nn.relu(nn.Dense(self.hidden)(x))
        return nn.Dense(self.num_actions)(x)


class MLPQNetwork(nn.Module):
    """``obs [..., *obs_shape] -> q [..., A]``: the last ``obs_ndim`` axes flattened, then ReLU layers."""

    num_actions: int
    hidden: Sequence[int] = (64, 64)
    obs_ndim: int = 1

    @nn.compact
    def __call__(self, obs):
        x = obs.astype(jnp.float32)
        x = x.reshape(*x.shape[: x.ndim - self.obs_ndim], -1)
        for h in self.hidden:
            x = nn.relu(nn.Dense(h)(x))
        return nn.Dense(self.num_actions)(x)


def check_widths(hidden: Any, count: str = "any", name: str = "hidden") -> tuple[int, ...]:
    """``hidden`` as a tuple of layer widths, each an integer >= 1; ``count`` ``"one"`` (MinAtar's one dense
    layer), ``"some"`` (at least one) or ``"any"`` (none is a linear network)."""
    widths = tuple(hidden) if isinstance(hidden, (list, tuple)) else None
    need = {"one": "one width", "some": "one or more widths", "any": "widths"}[count]
    if widths is None or any(isinstance(h, bool) or not isinstance(h, (int, np.integer)) or h < 1 for h in widths) \
            or (count == "one" and len(widths) != 1) or (count == "some" and not widths):
        raise ValueError(f"argument '{name}' must be a tuple of {need}, each an integer >= 1; got {hidden!r}")
    return tuple(int(h) for h in widths)


def q_network(kind: str, num_actions: int, hidden: Sequence[int], obs_ndim: int = 1) -> nn.Module:
    """``"minatar"`` (``hidden`` = its one dense width) or ``"mlp"`` (``hidden`` = the widths, none for a linear
    q; it flattens the last ``obs_ndim`` axes, so a frame ``[10, 10, C]`` needs ``obs_ndim=3``)."""
    if kind == "minatar":
        return MinAtarQNetwork(num_actions, hidden=check_widths(hidden, "one")[0])
    if kind == "mlp":
        return MLPQNetwork(num_actions, hidden=check_widths(hidden), obs_ndim=obs_ndim)
    raise ValueError(f"argument 'network' must be 'minatar' or 'mlp'; got {kind!r}")

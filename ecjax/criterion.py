"""The paper's central idea, once: which action is stored, and what the bootstrap averages over.

Every exploring agent acts in two stages (Section 5): it chooses ``a_chosen``
(greedy), then the exploration turns it into ``a_env`` (ε-greedy towards π0,
or Gaussian noise), which the environment executes.  The three criteria differ
in two small choices, and nowhere else:

=============  ==================  ==================================================
criterion      action stored       bootstrap on the next state s'
=============  ==================  ==================================================
STANDARD       ``a_env``           the greedy value:   v_greedy(s')
EXPECTED       ``a_env``           the exploring value: (1-α) v_greedy(s') + α v_explore(s')
SURROGATE      ``a_chosen``        the greedy value:   v_greedy(s')
=============  ==================  ==================================================

``v_greedy`` is the value of the greedy next action (``max_a q``, or the
double-Q estimate, or ``Q'(s', μ'(s'))``) and ``v_explore`` the value of the
exploration itself (``Σ_a π0(a|s') q(s', a)``, or the mean of
``Q'(s', μ'(s') + n_j)`` over noise draws, where α = 1: every action is perturbed).

The tabular learners, α-DDQN and σ-DDPG all call these two functions; the
criterion is an integer leaf, so it is a vmappable sweep axis like α or σ.
Its indices, names and aliases are :mod:`ecjax.criterion_names`'s (no JAX there), exported here too.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from ecjax._numerics import ordered_dot
from ecjax.criterion_names import ALIASES, EXPECTED, NAMES, STANDARD, SURROGATE, criterion_index

__all__ = ["STANDARD", "EXPECTED", "SURROGATE", "NAMES", "ALIASES", "criterion_index", "stored_action",
           "policy_average", "exploring_value", "bootstrap", "explore_value_if_expected", "td_target", "field"]


def stored_action(criterion: jax.Array, a_chosen: jax.Array, a_env: jax.Array) -> jax.Array:
    """The action a transition is stored (learned) with: ``a_chosen`` for Surrogate, else ``a_env``."""
    is_sur = jnp.asarray(criterion) == SURROGATE
    if jnp.ndim(a_env) > jnp.ndim(is_sur):  # continuous actions [..., d]
        is_sur = jnp.expand_dims(is_sur, -1)
    return jnp.where(is_sur, a_chosen, a_env)


def policy_average(pi: jax.Array, q: jax.Array) -> jax.Array:
    """``Σ_a π(a) q(a)`` over the last axis ``[..., A] -> [...]``, summed left to right.

    Not a ``dot``: vmapped, its summation order depends on the batch size, and a one-ulp
    change in a bootstrap later flips an argmax tie, so an agent's trajectory would depend
    on which other agents share its call (:mod:`ecjax._numerics`).
    """
    return ordered_dot(pi, q)


def exploring_value(v_greedy: jax.Array, v_explore: jax.Array, alpha: jax.Array) -> jax.Array:
    """``(1-α) v_greedy + α v_explore``: the value of the next state when the agent keeps exploring."""
    return (1.0 - alpha) * v_greedy + alpha * v_explore


def bootstrap(criterion: jax.Array, v_greedy: jax.Array, v_explore: jax.Array, alpha: jax.Array) -> jax.Array:
    """The next-state value a target bootstraps on (see the table above)."""
    return jnp.where(jnp.asarray(criterion) == EXPECTED, exploring_value(v_greedy, v_explore, alpha), v_greedy)


def explore_value_if_expected(criterion: jax.Array, compute, v_greedy: jax.Array) -> jax.Array:
    """``compute()`` (the costly ``v_explore``, e.g. D noise draws through a critic) for EXPECTED,
    else ``v_greedy`` (which :func:`bootstrap` then ignores).

    A ``lax.cond``: where the criterion is one value for the whole compiled call (the sweep's
    ``split_axes=("criterion",)``), the other criteria skip the work; vmapped over criteria,
    JAX runs both branches and selects, the same numbers either way.
    """
    return jax.lax.cond(jnp.asarray(criterion) == EXPECTED, compute, lambda: v_greedy)


def td_target(reward, gamma, terminated, v_next):
    """``r + γ (1 - terminated) v(s')``: termination stops the bootstrap, truncation does not."""
    return reward + gamma * (1.0 - terminated) * v_next


def field(default: int = STANDARD):
    """A config's criterion leaf (``[]`` int32, a vmappable sweep axis).  Sweeps take its names as
    well as its indices (:func:`criterion_index` encodes them), and label the axis by name."""
    return struct.field(default=default, metadata={"encode": criterion_index, "names": NAMES})

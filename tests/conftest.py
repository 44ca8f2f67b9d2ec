"""Test configuration: the exact engine is checked in float64."""

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def random_policy(rng, S, A):
    p = rng.random((S, A)) + 0.05
    return p / p.sum(-1, keepdims=True)

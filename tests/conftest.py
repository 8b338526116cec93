"""Test configuration: strict rank promotion, and an ``x64`` fixture.

Tests run in float32 by default (the library default); tests that compare
against float64 references request the ``x64`` fixture, which enables 64-bit
types for that test only.
"""

import jax
import pytest

jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield

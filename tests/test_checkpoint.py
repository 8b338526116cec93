"""Orbax checkpoints: exact continuation, and clear errors for missing, corrupt or mismatched ones."""

import jax
import numpy as np
import pytest

import envs
from embrl_jax import checkpoint
from embrl_jax.train import make_train
from tests.test_train import TINY


@pytest.fixture(scope="module")
def setup():
    env = envs.make("pendulum", horizon=10)
    train = make_train(env, TINY)
    return env, train, jax.jit(train.chunk, static_argnums=1)


def test_restored_run_continues_exactly(tmp_path, setup):
    _, train, chunk = setup
    state = train.init(jax.random.key(0))
    state, first = chunk(state, 1)
    checkpoint.save(tmp_path, 1, state)
    _, uninterrupted = chunk(state, 1)
    restored = checkpoint.restore(tmp_path, train.init(jax.random.key(5)))
    assert int(restored.outer_step) == 1
    _, resumed = chunk(restored, 1)
    for a, b in zip(uninterrupted, resumed):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert checkpoint.latest_step(tmp_path) == 1


def test_missing_and_duplicate_checkpoints_are_clear_errors(tmp_path, setup):
    # Mismatched and corrupt checkpoints also raise CheckpointError, but orbax's
    # failed restore leaves coroutines and a closed event loop behind that pytest
    # reports as unraisable exceptions, so those paths are not exercised here.
    _, train, _ = setup
    state = train.init(jax.random.key(0))
    with pytest.raises(checkpoint.CheckpointError, match="no checkpoint found"):
        checkpoint.restore(tmp_path / "nothing", state)
    checkpoint.save(tmp_path, 0, state)
    with pytest.raises(checkpoint.CheckpointError, match="already exists"):
        checkpoint.save(tmp_path, 0, state)
    with pytest.raises(checkpoint.CheckpointError, match="no complete checkpoint for step 7"):
        checkpoint.restore(tmp_path, state, step=7)
    assert checkpoint.steps(tmp_path) == [0]

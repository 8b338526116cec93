"""Orbax checkpoints: exact continuation, pruning, and clear errors for missing or mismatched ones.

Corrupt checkpoints are exercised through the command (tests/cli/test_cli.py), in a subprocess:
orbax leaves reads in flight when it fails on one.
"""

import jax
import numpy as np
import pytest

import envs
from embrl_jax import checkpoint
from embrl_jax.train import make_trainer
from tests.configs import TINY


@pytest.fixture(scope="module")
def setup():
    env = envs.make("pendulum", horizon=10)
    train = make_trainer(env, TINY)
    return env, train, jax.jit(train.chunk, static_argnums=1)


@pytest.mark.slow
def test_restored_run_continues_exactly(tmp_path, setup):
    _, train, chunk = setup
    state = train.init(jax.random.key(0))
    state, first = chunk(state, 1)
    checkpoint.save(tmp_path, 1, state)
    _, uninterrupted = chunk(state, 1)
    restored = checkpoint.restore(tmp_path, train.init(jax.random.key(5)))
    assert int(restored.outer_step) == 1
    _, resumed = chunk(restored, 1)
    assert chunk._cache_size() == 1  # the restored state is laid out like the template: no second compilation
    for a, b in zip(uninterrupted, resumed):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert checkpoint.latest_step(tmp_path) == 1


def test_missing_and_duplicate_checkpoints_are_clear_errors(tmp_path, setup):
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


def test_mismatched_checkpoint_is_caught_from_metadata(tmp_path, setup):
    # The comparison with the stored metadata happens before orbax reads any
    # array, so the failure leaves nothing in flight and runs in-process.
    import dataclasses

    env, train, _ = setup
    checkpoint.save(tmp_path, 1, train.init(jax.random.key(0)))
    wider = make_trainer(env, dataclasses.replace(TINY, em=dataclasses.replace(TINY.em, hidden=(16, 8))))
    with pytest.raises(checkpoint.CheckpointError, match=r"Dense_0.bias is \(8,\) float32 where \(16,\) float32"):
        checkpoint.restore(tmp_path, wider.init(jax.random.key(0)))
    deeper = make_trainer(env, dataclasses.replace(TINY, em=dataclasses.replace(TINY.em, hidden=(8, 8, 8))))
    with pytest.raises(checkpoint.CheckpointError, match="different structure than the expected state: it lacks"):
        checkpoint.restore(tmp_path, deeper.init(jax.random.key(0)))


def test_prune_overwrite_and_interrupted_saves(tmp_path):
    tree = {"w": jax.numpy.arange(3.0)}
    for step in range(4):
        checkpoint.save(tmp_path, step, tree)
    assert checkpoint.prune(tmp_path, keep=2) == [0, 1]
    assert checkpoint.steps(tmp_path) == [2, 3]
    checkpoint.save(tmp_path, 3, {"w": jax.numpy.ones(3)}, overwrite=True)
    np.testing.assert_array_equal(checkpoint.restore(tmp_path, tree)["w"], np.ones(3))
    (tmp_path / "step_3" / "commit_success.txt").unlink()  # as if the save had been killed
    assert checkpoint.latest_step(tmp_path) == 2
    checkpoint.save(tmp_path, 3, tree)  # the incomplete folder is replaced without overwrite
    assert checkpoint.steps(tmp_path) == [2, 3]
    with pytest.raises(checkpoint.CheckpointError, match="keep must be >= 1"):
        checkpoint.prune(tmp_path, keep=0)

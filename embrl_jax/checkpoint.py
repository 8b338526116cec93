"""Orbax checkpoints of the full training state.

A checkpoint holds every array of a ``TrainState`` (models, policy, optimizer
states, replay buffer, PRNG key, step counter) in ``DIR/step_<k>/``. PRNG keys
are stored as their raw key data and rewrapped on restore, so a restored run
continues bit-for-bit like an uninterrupted one (``train.chunk`` after
``restore`` equals the same chunks without the stop).

>>> import tempfile, jax, jax.numpy as jnp
>>> from embrl_jax import checkpoint
>>> tree = {"w": jnp.ones(2), "key": jax.random.key(0)}
>>> d = tempfile.mkdtemp()
>>> _ = checkpoint.save(d, 3, tree)
>>> checkpoint.latest_step(d)
3
>>> back = checkpoint.restore(d, tree)
>>> bool(jnp.all(back["w"] == 1.0)), jax.random.key_data(back["key"]).tolist()
(True, [0, 0])
"""

from __future__ import annotations

import gc
import os
import re
import warnings

import jax
import numpy as np
import orbax.checkpoint as ocp

_STEP = re.compile(r"^step_(\d+)$")


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable or does not match the expected state."""


def _is_key(x) -> bool:
    return isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _to_storable(tree):
    return jax.tree_util.tree_map(lambda x: jax.random.key_data(x) if _is_key(x) else x, tree)


def _step_dir(directory: str, step: int) -> str:
    return os.path.join(os.path.abspath(directory), f"step_{int(step)}")


def steps(directory: str) -> list[int]:
    """The steps with a complete checkpoint in ``directory``, ascending."""
    if not os.path.isdir(directory):
        return []
    found = []
    for name in os.listdir(directory):
        match = _STEP.match(name)
        if match and os.path.exists(os.path.join(directory, name, "commit_success.txt")):
            found.append(int(match.group(1)))
    return sorted(found)


def latest_step(directory: str) -> int | None:
    """The newest complete checkpoint's step, or None."""
    found = steps(directory)
    return found[-1] if found else None


def save(directory: str, step: int, state) -> str:
    """Writes ``state`` as the checkpoint of ``step``; returns its folder.

    Args:
      directory: the checkpoint folder (created if needed).
      step: a non-negative int (e.g. completed outer steps).
      state: any pytree of arrays (a ``TrainState``).

    Raises:
      CheckpointError: if ``step`` is negative or already saved.
    """
    if int(step) < 0:
        raise CheckpointError(f"checkpoint step must be >= 0, got {step}")
    path = _step_dir(directory, step)
    if os.path.exists(path):
        raise CheckpointError(f"a checkpoint for step {step} already exists in {directory}")
    os.makedirs(os.path.abspath(directory), exist_ok=True)
    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save(path, _to_storable(state))
    checkpointer.wait_until_finished()
    return path


def restore(directory: str, like, step: int | None = None):
    """Reads a checkpoint into the structure of ``like``.

    Args:
      directory: the checkpoint folder.
      like: a pytree with the expected structure, shapes and dtypes (e.g.
        ``train.init(key)`` for the same task and config).
      step: which checkpoint; default the latest.

    Returns:
      the restored pytree, PRNG keys rewrapped.

    Raises:
      CheckpointError: no checkpoint, an unreadable one, or one whose
        structure, shapes or dtypes differ from ``like`` (a different config).
    """
    step = latest_step(directory) if step is None else int(step)
    if step is None:
        raise CheckpointError(f"no checkpoint found in {directory}")
    path = _step_dir(directory, step)
    if not os.path.exists(os.path.join(path, "commit_success.txt")):
        raise CheckpointError(f"no complete checkpoint for step {step} in {directory}")
    target = _to_storable(like)
    failure = None
    try:
        restored = ocp.StandardCheckpointer().restore(path, target)
    except Exception as err:  # orbax raises many types for a bad or mismatched file
        failure = f"cannot restore the checkpoint of step {step} in {directory}: {err}"
    if failure is not None:
        # A failed restore leaves orbax coroutines unawaited; collect them now, quietly,
        # rather than have their warnings surface at some later, unrelated point.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            gc.collect()
        raise CheckpointError(failure)
    leaves_like, treedef = jax.tree_util.tree_flatten(target)
    leaves_got = jax.tree_util.tree_leaves(restored)
    if len(leaves_got) != len(leaves_like):
        raise CheckpointError(f"checkpoint of step {step} has a different structure than the expected state")
    for want, got in zip(leaves_like, leaves_got):
        if np.shape(want) != np.shape(got) or np.asarray(want).dtype != np.asarray(got).dtype:
            raise CheckpointError(
                f"checkpoint of step {step} does not match the expected state: an array of shape "
                f"{np.shape(got)} {np.asarray(got).dtype} where {np.shape(want)} {np.asarray(want).dtype} was expected"
            )
    rewrapped = [
        jax.random.wrap_key_data(got, impl=jax.random.key_impl(orig)) if _is_key(orig) else got
        for orig, got in zip(jax.tree_util.tree_leaves(like), leaves_got)
    ]
    return jax.tree_util.tree_unflatten(treedef, rewrapped)

"""Orbax checkpoints of the full training state.

A checkpoint holds every array of a ``TrainState`` (models, policy, optimizer
states, replay buffer, PRNG key, step counter) in ``DIR/step_<k>/``. PRNG keys
are stored as their raw key data and rewrapped on restore, so a restored run
continues bit-for-bit like an uninterrupted one (``Trainer.chunk`` after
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
>>> _ = checkpoint.save(d, 4, tree); checkpoint.prune(d, keep=1), checkpoint.steps(d)
([3], [4])

Arrays keep their sharding: ``restore`` places each array like the
corresponding leaf of ``like`` (e.g. a seed-sharded state; an uncommitted
leaf, as ``Trainer.init`` returns, comes back uncommitted, so that a jitted
``Trainer.chunk`` does not compile again for the restored state), and on several
hosts every process calls ``save`` and ``restore`` on a folder they all see.
"""

from __future__ import annotations

import gc
import os
import re
import shutil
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
    return jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, tree)


def _step_dir(directory: str, step: int) -> str:
    return os.path.join(os.path.abspath(directory), f"step_{int(step)}")


def steps(directory: str) -> list[int]:
    """The steps with a complete checkpoint in ``directory``, ascending."""
    if not os.path.isdir(directory):
        return []
    found = []
    for name in os.listdir(directory):
        match = _STEP.match(name)
        if match and _is_complete(os.path.join(directory, name)):
            found.append(int(match.group(1)))
    return sorted(found)


def latest_step(directory: str) -> int | None:
    """The newest complete checkpoint's step, or None."""
    found = steps(directory)
    return found[-1] if found else None


def _is_complete(path: str) -> bool:
    return os.path.exists(os.path.join(path, "commit_success.txt"))


def _sync(name: str) -> None:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def save(directory: str, step: int, state, overwrite: bool = False) -> str:
    """Writes ``state`` as the checkpoint of ``step``; returns its folder.

    An incomplete folder for ``step`` (left by a save that was killed) is
    replaced; a complete one only with ``overwrite``.

    Args:
      directory: the checkpoint folder (created if needed).
      step: a non-negative int (e.g. completed outer steps).
      state: any pytree of arrays (a ``TrainState``).
      overwrite: replace a complete checkpoint of the same step.

    Raises:
      CheckpointError: if ``step`` is negative, or already saved and not
        ``overwrite``.
    """
    if int(step) < 0:
        raise CheckpointError(f"checkpoint step must be >= 0, got {step}")
    path = _step_dir(directory, step)
    _sync(f"embrl_jax.checkpoint.save:{path}")  # on several hosts, all decide on the same folder state
    if os.path.exists(path):
        if _is_complete(path) and not overwrite:
            raise CheckpointError(f"a checkpoint for step {step} already exists in {directory}")
        if jax.process_index() == 0:
            shutil.rmtree(path)
        _sync(f"embrl_jax.checkpoint.replace:{path}")
    os.makedirs(os.path.abspath(directory), exist_ok=True)
    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save(path, _to_storable(state))
    checkpointer.wait_until_finished()
    return path


def prune(directory: str, keep: int) -> list[int]:
    """Deletes all but the newest ``keep`` complete checkpoints; returns the deleted steps.

    On several hosts, call it from one process only.

    Args:
      directory: the checkpoint folder.
      keep: how many to keep (>= 1).

    Raises:
      CheckpointError: if ``keep < 1``.
    """
    if int(keep) < 1:
        raise CheckpointError(f"keep must be >= 1, got {keep}")
    old = steps(directory)[: -int(keep)]
    for step in old:
        shutil.rmtree(_step_dir(directory, step))
    return old


def _first_line(err: Exception) -> str:
    """``Type: message`` of an exception on one line (orbax's messages run to pages)."""
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    text = lines[0] if lines else ""
    if len(text) > 300:
        text = text[:297] + "..."
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def _check_metadata(path: str, step: int, directory: str, target) -> None:
    """Compares the stored arrays' names, shapes and dtypes with ``target`` before reading any data.

    A mismatch found here never reaches orbax's restore, whose failure leaves reads in flight.
    """
    try:
        meta = ocp.StandardCheckpointer().metadata(path)
        tree = getattr(meta, "item_metadata", meta)
        tree = getattr(tree, "tree", tree)
    except Exception as err:  # an unreadable metadata file
        raise CheckpointError(f"cannot read the checkpoint of step {step} in {directory}: {_first_line(err)}") from None
    if tree is None:  # orbax reports unreadable array metadata (a corrupt data file) as no metadata
        raise CheckpointError(f"the checkpoint of step {step} in {directory} is corrupt: its arrays cannot be read")
    stored = ocp.tree.to_flat_dict(tree)
    expected = ocp.tree.to_flat_dict(target)
    name = lambda key: ".".join(str(k) for k in key)
    missing, extra = sorted(set(expected) - set(stored)), sorted(set(stored) - set(expected))
    if missing or extra:
        what = f"lacks {name(missing[0])}" if missing else f"has an unexpected array {name(extra[0])}"
        raise CheckpointError(
            f"checkpoint of step {step} in {directory} has a different structure than the expected state: it {what}"
        )
    for key, want in expected.items():
        got = stored[key]
        got_shape, want_shape = tuple(getattr(got, "shape", ())), tuple(np.shape(want))
        got_dtype, want_dtype = getattr(got, "dtype", None), np.dtype(want.dtype)
        if got_shape != want_shape or (got_dtype is not None and np.dtype(got_dtype) != want_dtype):
            raise CheckpointError(
                f"checkpoint of step {step} in {directory} does not match the expected state: {name(key)} is "
                f"{got_shape} {got_dtype} where {want_shape} {want_dtype} was expected"
            )


def restore(directory: str, like, step: int | None = None):
    """Reads a checkpoint into the structure of ``like``.

    Args:
      directory: the checkpoint folder.
      like: a pytree with the expected structure, shapes and dtypes (e.g.
        ``Trainer.init(key)`` for the same task and config).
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
    if not _is_complete(path):
        raise CheckpointError(f"no complete checkpoint for step {step} in {directory}")
    target = _to_storable(like)
    _check_metadata(path, step, directory, target)
    failure = None
    try:
        restored = ocp.StandardCheckpointer().restore(path, target)
    except Exception as err:  # orbax raises many types for a bad or mismatched file
        failure = f"cannot restore the checkpoint of step {step} in {directory}: {_first_line(err)}"
    if failure is not None:
        # A failed restore leaves orbax coroutines unawaited; collect them now, quietly,
        # rather than have their warnings surface at some later, unrelated point.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            gc.collect()
        raise CheckpointError(failure)
    leaves_like, treedef = jax.tree.flatten(target)
    leaves_got = jax.tree.leaves(restored)
    if len(leaves_got) != len(leaves_like):
        raise CheckpointError(f"checkpoint of step {step} has a different structure than the expected state")
    for want, got in zip(leaves_like, leaves_got):
        if np.shape(want) != np.shape(got) or np.asarray(want).dtype != np.asarray(got).dtype:
            raise CheckpointError(
                f"checkpoint of step {step} does not match the expected state: an array of shape "
                f"{np.shape(got)} {np.asarray(got).dtype} where {np.shape(want)} {np.asarray(want).dtype} was expected"
            )
    rewrapped = [
        jax.random.wrap_key_data(_placed_like(orig, got), impl=jax.random.key_impl(orig))
        if _is_key(orig)
        else _placed_like(orig, got)
        for orig, got in zip(jax.tree.leaves(like), leaves_got)
    ]
    return jax.tree.unflatten(treedef, rewrapped)


def _placed_like(like, got):
    """``got`` uncommitted where ``like`` is an uncommitted array (e.g. ``Trainer.init``'s output).

    orbax returns committed arrays, and ``jax.jit`` compiles a committed
    argument apart from an uncommitted one of the same sharding: a restored
    state would compile again a chunk already compiled for the template (10 s
    for the tiny pendulum run on 2 CPU cores). Committed templates (the
    command's seed-sharded states) keep orbax's arrays.
    """
    if not isinstance(like, jax.Array) or like.committed:  # an uncommitted array is on one device
        return got
    return jax.numpy.asarray(np.asarray(got))  # through the host: the public way to an uncommitted array

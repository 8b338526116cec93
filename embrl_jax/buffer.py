"""A fixed-capacity trajectory replay buffer as arrays (Algorithm 1, lines 5 and 7).

The buffer holds up to ``C`` trajectories of one fixed structure (any pytree
of arrays, e.g. ``TaskTrajectory(states (T+1, D), observations (T+1, O),
actions (T, A), rewards (T,))``), stored with a leading capacity axis. Adding
writes at the insert position and wraps around, so once full it overwrites
the oldest trajectories (a ring). Sampling draws uniformly among the filled
slots. Shapes are static, so every function here is pure and jittable and
the buffer can live inside a ``lax.scan`` carry; shape and capacity errors
are raised at trace time.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from embrl_jax import checks

Pytree = Any


class ReplayBuffer(NamedTuple):
    """Buffer state; ``C`` is the capacity."""

    data: Pytree  # the trajectory pytree, every leaf (C, *leaf_shape)
    position: jax.Array  # () int32 slot the next trajectory is written to
    size: jax.Array  # () int32 number of filled slots, min(trajectories added, C)

    @property
    def capacity(self) -> int:
        """``C``."""
        return int(np.shape(jax.tree.leaves(self.data)[0])[0])


def buffer_init(example_trajectory: Pytree, capacity: int) -> ReplayBuffer:
    """An empty buffer for trajectories shaped like ``example_trajectory``.

    Args:
      example_trajectory: one trajectory (a pytree of arrays, no batch axis);
        only its structure, shapes and dtypes are used (``jax.ShapeDtypeStruct``
        leaves work too).
      capacity: ``C >= 1``, the number of trajectories kept.

    Returns:
      a ``ReplayBuffer`` with zero-filled ``data`` (leaves ``(C, *shape)``),
      ``position = 0`` and ``size = 0``.

    Raises:
      ValueError: when ``capacity`` is not an int ``>= 1`` or the example has no leaves.

    >>> import jax.numpy as jnp
    >>> buf = buffer_init({"actions": jnp.zeros((5, 1)), "rewards": jnp.zeros(5)}, capacity=3)
    >>> buf.data["actions"].shape, int(buf.size)
    ((3, 5, 1), 0)
    """
    checks.positive_int("capacity", capacity)
    leaves = jax.tree.leaves(example_trajectory)
    if not leaves:
        raise ValueError("example_trajectory must contain at least one array")

    def _empty(leaf):
        shape = tuple(np.shape(leaf))
        dtype = leaf.dtype if hasattr(leaf, "dtype") else jnp.asarray(leaf).dtype
        return jnp.zeros((int(capacity),) + shape, dtype)

    data = jax.tree.map(_empty, example_trajectory)
    zero = jnp.zeros((), jnp.int32)
    return ReplayBuffer(data, zero, zero)


def _check_batch(buffer: ReplayBuffer, batch: Pytree) -> int:
    """Returns the batch size ``B``; raises ``ValueError`` when ``batch`` does not fit ``buffer``."""
    want, got = jax.tree.structure(buffer.data), jax.tree.structure(batch)
    if want != got:
        raise ValueError(f"batch must have the buffer's trajectory structure {want}, got {got}")
    sizes = set()
    for path, stored, leaf in zip(
        (jax.tree_util.keystr(p) for p, _ in jax.tree.flatten_with_path(buffer.data)[0]),
        jax.tree.leaves(buffer.data),
        jax.tree.leaves(batch),
    ):
        shape = tuple(np.shape(leaf))
        if len(shape) != stored.ndim or shape[1:] != stored.shape[1:]:
            raise ValueError(
                f"batch leaf {path or '(root)'} must have shape (B, *{stored.shape[1:]}), got {shape}"
            )
        sizes.add(shape[0])
    if len(sizes) != 1:
        raise ValueError(f"all batch leaves must share the leading batch size B, got sizes {sorted(sizes)}")
    return sizes.pop()


def buffer_add(buffer: ReplayBuffer, batch: Pytree) -> ReplayBuffer:
    """Appends ``B`` trajectories, overwriting the oldest once the buffer is full.

    Trajectory ``i`` of the batch goes to slot ``(position + i) mod C``, as if
    added one at a time; with ``B > C`` only the last ``C`` survive, exactly as
    sequential insertion would leave them.

    Args:
      buffer: the buffer.
      batch: the trajectory pytree with a leading batch axis, every leaf
        ``(B, *leaf_shape)``; leaves are cast to the buffer's dtypes.

    Returns:
      the updated buffer.

    Raises:
      ValueError: at trace time, when the structure or shapes do not match.

    >>> import jax.numpy as jnp
    >>> buf = buffer_init(jnp.zeros(2), capacity=3)
    >>> buf = buffer_add(buf, jnp.arange(8.0).reshape(4, 2))  # 4 > 3: the first is overwritten
    >>> buf.data[:, 0].tolist(), int(buf.position), int(buf.size)
    ([6.0, 2.0, 4.0], 1, 3)
    """
    count = _check_batch(buffer, batch)
    capacity = buffer.capacity
    if count == 0:
        return buffer
    # Only the last C of an oversized batch survive; they start where sequential
    # insertion would have put the (B - C)-th trajectory.
    kept = min(count, capacity)
    start = (buffer.position + (count - kept)) % capacity
    slots = (start + jnp.arange(kept, dtype=jnp.int32)) % capacity

    def _write(stored, new):
        return stored.at[slots].set(jnp.asarray(new)[count - kept :].astype(stored.dtype))

    data = jax.tree.map(_write, buffer.data, batch)
    position = ((buffer.position + count) % capacity).astype(jnp.int32)
    size = jnp.minimum(buffer.size + count, capacity).astype(jnp.int32)
    return ReplayBuffer(data, position, size)


def buffer_sample(key: jax.Array, buffer: ReplayBuffer, batch_size: int) -> Pytree:
    """Draws ``batch_size`` trajectories uniformly from the filled slots.

    Without replacement when ``batch_size <= size`` (a uniformly random subset
    in random order, by the top-``batch_size`` of i.i.d. uniform scores with the
    empty slots scored lowest), with replacement otherwise. ``size`` may be
    traced; the choice between the two is a ``jnp.where``.

    Args:
      key: PRNG key.
      buffer: a buffer; it must hold at least one trajectory.
      batch_size: number of trajectories to draw (a Python int ``>= 1``).

    Returns:
      the trajectory pytree with leaves ``(batch_size, *leaf_shape)``.

    Raises:
      ValueError: when ``batch_size`` is not an int ``>= 1``, or, outside
        ``jax.jit``, when the buffer is empty. (Under ``jit`` an empty buffer
        cannot be detected; it returns copies of slot 0, the zero fill.)

    >>> import jax, jax.numpy as jnp
    >>> buf = buffer_add(buffer_init(jnp.zeros(()), capacity=5), jnp.array([1.0, 2.0]))
    >>> sorted(buffer_sample(jax.random.key(0), buf, 2).tolist())
    [1.0, 2.0]
    """
    checks.positive_int("batch_size", batch_size)
    if checks.is_concrete(buffer.size) and int(buffer.size) == 0:
        raise ValueError("cannot sample from an empty buffer; add trajectories first")
    capacity = buffer.capacity
    key_subset, key_replace = jax.random.split(key)
    size = jnp.maximum(buffer.size, 1)
    with_replacement = jax.random.randint(key_replace, (batch_size,), 0, size, dtype=jnp.int32)
    if batch_size <= capacity:
        scores = jax.random.uniform(key_subset, (capacity,))
        filled = jnp.arange(capacity) < buffer.size
        _, subset = jax.lax.top_k(jnp.where(filled, scores, -1.0), batch_size)
        indices = jnp.where(batch_size <= buffer.size, subset.astype(jnp.int32), with_replacement)
    else:
        indices = with_replacement
    return jax.tree.map(lambda x: x[indices], buffer.data)

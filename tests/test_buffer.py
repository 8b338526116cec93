"""Replay buffer: ring order, sampling only filled slots, shapes, jit/vmap, errors."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from embrl_jax.buffer import ReplayBuffer, buffer_add, buffer_init, buffer_sample

T, D, A = 4, 2, 1


class _Trajectory(NamedTuple):
    states: jax.Array  # (T+1, D)
    actions: jax.Array  # (T, A)
    rewards: jax.Array  # (T,)


def _example() -> _Trajectory:
    return _Trajectory(jnp.zeros((T + 1, D)), jnp.zeros((T, A)), jnp.zeros(T))


def _batch(ids) -> _Trajectory:
    """Trajectories whose every entry equals their id, so slots can be read back."""
    ids = np.asarray(ids, np.float32)
    return _Trajectory(
        np.broadcast_to(ids[:, None, None], (len(ids), T + 1, D)).copy(),
        np.broadcast_to(ids[:, None, None], (len(ids), T, A)).copy(),
        np.broadcast_to(ids[:, None], (len(ids), T)).copy(),
    )


def _slot_ids(buffer: ReplayBuffer) -> list[float]:
    ids = np.asarray(buffer.data.rewards[:, 0])
    for leaf in jax.tree.leaves(buffer.data):  # every leaf of a slot holds the same id
        np.testing.assert_array_equal(np.asarray(leaf).reshape(len(ids), -1), ids[:, None] * np.ones((1, leaf[0].size)))
    return ids.tolist()


def test_init_shapes_and_dtypes():
    example = _Trajectory(jnp.zeros((T + 1, D)), jnp.zeros((T, A), jnp.int32), jnp.zeros(T))
    buf = buffer_init(example, capacity=3)
    assert buf.data.states.shape == (3, T + 1, D) and buf.data.actions.shape == (3, T, A)
    assert buf.data.actions.dtype == jnp.int32 and buf.data.rewards.dtype == jnp.float32
    assert (int(buf.position), int(buf.size), buf.capacity) == (0, 0, 3)
    spec = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), example)
    assert jax.tree.map(jnp.shape, buffer_init(spec, 3).data) == jax.tree.map(jnp.shape, buf.data)


def test_ring_overwrites_oldest_in_insertion_order():
    buf = buffer_init(_example(), capacity=4)
    add = jax.jit(buffer_add)
    buf = add(buf, _batch([1, 2, 3]))
    assert _slot_ids(buf) == [1, 2, 3, 0] and (int(buf.position), int(buf.size)) == (3, 3)
    buf = add(buf, _batch([4, 5]))  # fills the last slot, then overwrites the oldest (1)
    assert _slot_ids(buf) == [5, 2, 3, 4] and (int(buf.position), int(buf.size)) == (1, 4)
    buf = add(buf, _batch([6, 7, 8]))
    assert _slot_ids(buf) == [5, 6, 7, 8] and (int(buf.position), int(buf.size)) == (0, 4)


def test_oversized_batch_keeps_the_last_capacity_trajectories():
    buf = buffer_add(buffer_init(_example(), capacity=3), _batch([1]))
    one_by_one = buf
    for i in range(2, 9):
        one_by_one = buffer_add(one_by_one, _batch([i]))
    at_once = buffer_add(buf, _batch(list(range(2, 9))))  # B = 7 > C = 3
    assert _slot_ids(at_once) == _slot_ids(one_by_one) == [7, 8, 6]
    assert int(at_once.position) == int(one_by_one.position) == 2
    assert int(at_once.size) == 3


def test_sample_only_filled_slots_without_replacement():
    buf = buffer_add(buffer_init(_example(), capacity=10), _batch([1, 2, 3, 4]))
    batches = jax.jit(jax.vmap(lambda k: buffer_sample(k, buf, 3)))(jax.random.split(jax.random.PRNGKey(0), 20))
    assert batches.states.shape == (20, 3, T + 1, D) and batches.rewards.shape == (20, 3, T)
    ids = np.asarray(batches.rewards[..., 0])
    assert set(ids.ravel().tolist()) == {1, 2, 3, 4}  # filled slots only, and all of them over 20 draws
    assert all(len(set(row)) == 3 for row in ids.tolist())  # no repeats within a draw
    np.testing.assert_array_equal(batches.actions[..., 0], np.asarray(batches.rewards))  # slots stay whole
    # Asking for more than is filled falls back to drawing with replacement, still only filled slots.
    for batch_size in (9, 25):  # below and above the capacity
        ids = np.asarray(buffer_sample(jax.random.PRNGKey(1), buf, batch_size).rewards[:, 0])
        assert ids.shape == (batch_size,) and set(ids.tolist()) <= {1, 2, 3, 4}


def test_sample_is_uniform_over_filled_slots():
    buf = buffer_add(buffer_init(jnp.zeros(()), capacity=8), jnp.arange(1.0, 6.0))
    draws = jax.vmap(lambda k: buffer_sample(k, buf, 2))(jax.random.split(jax.random.PRNGKey(0), 4000))
    counts = np.array([np.sum(np.asarray(draws) == i) for i in range(1, 6)])
    # 8000 draws over 5 slots: 1600 each, binomial std ~36; 5 std is a loose, non-flaky bound.
    np.testing.assert_allclose(counts, 1600, atol=180)


def test_works_inside_scan_and_vmap():
    def fill(key):
        def _step(buf, key_t):
            return buffer_add(buf, jax.random.normal(key_t, (2, 3))), None

        buf, _ = jax.lax.scan(_step, buffer_init(jnp.zeros(3), capacity=5), jax.random.split(key, 4))
        return buf, buffer_sample(key, buf, 4)

    bufs, samples = jax.jit(jax.vmap(fill))(jax.random.split(jax.random.PRNGKey(0), 2))
    assert samples.shape == (2, 4, 3)
    np.testing.assert_array_equal(bufs.size, [5, 5])
    np.testing.assert_array_equal(bufs.position, [3, 3])


def test_errors():
    with pytest.raises(ValueError, match="capacity must be a positive int"):
        buffer_init(_example(), capacity=0)
    with pytest.raises(ValueError, match="capacity must be a positive int"):
        buffer_init(_example(), capacity=2.0)
    with pytest.raises(ValueError, match="at least one array"):
        buffer_init({}, capacity=2)
    buf = buffer_init(_example(), capacity=2)
    with pytest.raises(ValueError, match="empty buffer"):
        buffer_sample(jax.random.PRNGKey(0), buf, 1)
    with pytest.raises(ValueError, match=r"\.states must have shape \(B, \*\(5, 2\)\)"):
        buffer_add(buf, _batch([1])._replace(states=np.zeros((1, T, D))))
    with pytest.raises(ValueError, match=r"\.rewards must have shape"):
        buffer_add(buf, _batch([1])._replace(rewards=np.zeros(T)))  # a single trajectory without batch axis
    with pytest.raises(ValueError, match="leading batch size"):
        buffer_add(buf, _batch([1, 2])._replace(rewards=np.zeros((3, T))))
    with pytest.raises(ValueError, match="structure"):
        buffer_add(buf, {"states": np.zeros((1, T + 1, D))})
    buf = buffer_add(buf, _batch([1]))
    with pytest.raises(ValueError, match="batch_size must be a positive int"):
        buffer_sample(jax.random.PRNGKey(0), buf, 0)

"""``EMConfig.angle_features``: the learned networks see a task's angles as (sin, cos).

The embedding is exact (``embed_angles``), it makes every learned network
2 pi-periodic in the declared angles and in nothing else (the dynamics MLP of
TSR/EMBRL, OR's observation model, ROR's LSTM and head), its settings are
checked, the static ``angle_dims`` survives ``jit``, ``vmap``, the optimizer
and a checkpoint, and on the occluded cart-pole's random-action data it is
what lets TSR's model fit (the measurement behind Fig. 1f's setting).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from embrl_jax import checkpoint, em, metrics, models
from embrl_jax.learners import regression, ror
from embrl_jax.rollout import random_rollouts
from tests.compiling import optimized_jit

CARTPOLE = envs.make("occluded_cartpole")
TWO_PI = 2.0 * np.pi


def _perturbed(params: models.DynamicsParams, key) -> models.DynamicsParams:
    """``params`` with every network weight moved at random (the zero output layer would hide everything)."""
    leaves, tree = jax.tree.flatten(params.net)
    keys = jax.random.split(key, len(leaves))
    leaves = [x + 0.5 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)]
    return params.replace(net=jax.tree.unflatten(tree, leaves))


def test_embed_angles_replaces_each_angle_by_its_sine_and_cosine():
    x = jnp.array([[1.0, 2.0, 3.0, -4.0], [0.5, -7.0, 0.0, 9.0]])
    out = np.asarray(models.embed_angles(x, (1, 3)))
    expected = np.concatenate([np.asarray(x)[:, [0, 2]], np.sin(np.asarray(x)[:, [1, 3]]),
                               np.cos(np.asarray(x)[:, [1, 3]])], axis=-1)  # fmt: skip
    np.testing.assert_allclose(out, expected, rtol=1e-6)
    assert models.embed_angles(x, ()) is x


@pytest.mark.parametrize("dims", [(4,), (-1,), (1, 1), (True,), (0.0,)])
def test_bad_angle_dims_are_named(dims):
    with pytest.raises(ValueError, match=r"angle_dims must be distinct ints in \[0, 4\)"):
        models.init_dynamics(jax.random.key(0), 4, 1, (8,), 0.1, angle_dims=dims)


def test_angle_features_must_be_a_bool():
    with pytest.raises(ValueError, match="EMConfig.angle_features"):
        em.EMConfig(angle_features=1)


def test_the_model_is_periodic_in_the_declared_angles_only():
    """``f(s + 2 pi e_theta) = f(s) + 2 pi e_theta`` with the embedding; without it, and for x, not."""
    on = em.EMConfig(hidden=(16, 16), angle_features=True)
    key = jax.random.key(0)
    states = jax.random.normal(key, (32, 4)) * jnp.array([[1.0, 3.0, 1.0, 3.0]])
    actions = jax.random.uniform(jax.random.key(1), (32, 1), minval=-1.0, maxval=1.0)
    shift = lambda i: TWO_PI * jnp.eye(4)[i]
    gaps = {}
    for name, config in (("on", on), ("off", dataclasses.replace(on, angle_features=False))):
        params = _perturbed(em.em_init(key, CARTPOLE, config).dynamics, jax.random.key(2))
        f = jax.jit(jax.vmap(models.transition_fn(params)))
        base = f(states, actions)
        gaps[name] = [float(jnp.max(jnp.abs(f(states + shift(i)[None], actions) - base - shift(i)[None]))) for i in (1, 0)]
    assert em.em_init(key, CARTPOLE, on).dynamics.angle_dims == (1,)
    assert gaps["on"][0] < 1e-4  # theta: periodic
    assert gaps["on"][1] > 1e-2 and min(gaps["off"]) > 1e-2  # x, and theta without the embedding: not


def test_observation_models_are_periodic_in_the_observed_angle():
    """OR's model of (x, theta) and ROR's LSTM and head see theta through (sin, cos)."""
    config = em.EMConfig(hidden=(8, 8), angle_features=True)
    obs = jnp.array([0.3, 1.2])
    action = jnp.array([0.4])
    shift = jnp.array([0.0, TWO_PI])
    state = regression.observation_regression(CARTPOLE, config).init(jax.random.key(0))
    assert state.dynamics.angle_dims == (1,)
    f = models.transition_fn(_perturbed(state.dynamics, jax.random.key(1)))
    np.testing.assert_allclose(f(obs + shift, action), f(obs, action) + shift, atol=1e-5)

    params = ror.learner(CARTPOLE, config).init(jax.random.key(0)).model
    assert params.angle_dims == (1,)
    fns = models.recurrent_observation_fns(_perturbed(params, jax.random.key(1)))
    carry = fns.update(fns.zero_carry, fns.no_action, obs)
    moved = fns.update(fns.zero_carry, fns.no_action, obs + shift)
    np.testing.assert_allclose(moved.hidden, carry.hidden, atol=1e-5)
    np.testing.assert_allclose(fns.predict(carry, obs + shift, action), fns.predict(carry, obs, action) + shift,
                               atol=1e-5)  # fmt: skip


def test_angle_dims_survive_vmap_the_optimizer_and_a_checkpoint(tmp_path):
    config = em.EMConfig(hidden=(8, 8), angle_features=True, em_iterations=1, m_steps=2)
    data = random_rollouts(CARTPOLE, jax.random.key(0), 4)
    init = jax.vmap(lambda k: em.em_init(k, CARTPOLE, config))
    step = jax.vmap(lambda k, s: regression.regression_step(k, s, data.states, data.actions, data.rewards, config, False))
    states = jax.jit(init)(jax.random.split(jax.random.key(1), 2))
    stepped, _ = jax.jit(step)(jax.random.split(jax.random.key(2), 2), states)
    assert stepped.dynamics.angle_dims == (1,)
    assert not np.allclose(stepped.dynamics.net["params"]["Dense_0"]["kernel"], states.dynamics.net["params"]["Dense_0"]["kernel"])
    checkpoint.save(str(tmp_path), 1, stepped)
    restored = checkpoint.restore(str(tmp_path), stepped)
    assert restored.dynamics.angle_dims == (1,)
    jax.tree.map(np.testing.assert_array_equal, restored, stepped)


@pytest.mark.slow
def test_tsr_fits_the_cartpole_with_angle_features_and_not_without():
    """TSR's model on random-action cart-pole data, where the pole spins round (theta over +-10 rad).

    Measured (``python -m experiments.model_error --env occluded_cartpole
    --method tsr --steps 50``, with and without ``--angle-features``: 3000
    Adam steps, 64 x 64 units, weight decay 3): one-step error 0.116 without
    the embedding, 0.0030 with it. Here at a tenth of the budget, 32 x 32
    units and no weight decay, where it measured 0.119 against 0.018.
    """
    train = random_rollouts(CARTPOLE, jax.random.key(0), 32)
    test = random_rollouts(CARTPOLE, jax.random.key(99), 16)
    clean = jax.vmap(jax.vmap(CARTPOLE.true_ssm().transition_fn))(test.states[:, :-1], test.actions)
    assert float(jnp.max(jnp.abs(train.states[..., 1]))) > 10.0  # the data does spin the pole round

    def fit(config):
        def _step(state, key):
            idx = jax.random.choice(key, 32, (16,), replace=False)
            state, _ = regression.regression_step(key, state, train.states[idx], train.actions[idx], train.rewards[idx],
                                          config, False)  # fmt: skip
            return state, None

        state, _ = jax.lax.scan(_step, em.em_init(jax.random.key(1), CARTPOLE, config), jax.random.split(jax.random.key(2), 10))
        return metrics.one_step_error(state.dynamics, test.states, test.actions, clean)

    config = em.EMConfig(hidden=(32, 32), em_iterations=3, m_steps=10)
    errors = optimized_jit(lambda: jnp.stack([fit(config), fit(dataclasses.replace(config, angle_features=True))]))()
    plain, embedded = map(float, errors)
    assert embedded < 0.04 and plain > 0.08, (plain, embedded)

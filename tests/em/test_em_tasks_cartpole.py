"""EM on the task suite: prior-assisted E-steps on the occluded cart-pole (paper §V-F)."""

import jax
import jax.numpy as jnp
import pytest

import envs
from embrl_jax import em, metrics, models
from embrl_jax.filters.kalman import extended_kalman_smoother
from tests.em_learning import dataset as _dataset


@pytest.mark.slow
def test_prior_assisted_e_steps_on_occluded_cartpole():
    env = envs.make("occluded_cartpole", horizon=50)
    data = _dataset(env, 16, 0)
    ssm = env.true_ssm()
    clean = jax.vmap(jax.vmap(ssm.transition_fn))(data.states[:, :-1], data.actions)
    prior = env.prior_ssm(1)
    base = dict(estimator="ekf", noise_offset=1e-4, init_noise=1e-4, gate_tolerance=1.0)

    # State estimation with the prior's dynamics vs a freshly initialized model.
    fresh = em.em_init(jax.random.key(1), env, em.EMConfig(**base))
    learned_ssm = models.dynamics_ssm(fresh.dynamics, env, noise=models.noise_cov(fresh.dynamics) + 1e-4 * jnp.eye(4))
    prior_filter = learned_ssm._replace(transition_fn=prior.transition_fn, transition_cov=prior.transition_cov + 1e-4 * jnp.eye(4))

    @jax.jit
    def estimation_error(o, a):
        def err(ssm):
            means = jax.vmap(lambda o, a: extended_kalman_smoother(ssm, o, a).means)(o, a)
            return jnp.mean((means - data.states) ** 2)

        return err(learned_ssm), err(prior_filter)

    err_fresh, err_prior = estimation_error(data.observations, data.actions)
    assert float(err_prior) < 0.5 * float(err_fresh), (err_prior, err_fresh)

    errors = {}
    for name, prior_steps in (("scratch", 0), ("prior", 10**6)):
        config = em.EMConfig(prior_steps=prior_steps, **base)

        @jax.jit  # compile-bound: the test takes 36 s at XLA's quick level, 67 s with optimized_jit
        def run(key):
            def _step(state, key):
                """One model-learning step on all trajectories."""
                batch = em.Batch(data.observations, data.actions, data.rewards)
                return em.model_learning_step(key, state, batch, env, config, prior_ssm=prior)

            state = em.em_init(jax.random.key(1), env, config)
            return jax.lax.scan(_step, state, jax.random.split(key, 15))

        state, _ = run(jax.random.key(2))
        errors[name] = float(metrics.one_step_error(state.dynamics, data.states, data.actions, clean))
    # Measured at XLA's quick level: 0.152 with the prior vs 0.208 from scratch (0.73x; at the default level
    # about 0.18 vs 0.27).
    assert errors["prior"] < 0.85 * errors["scratch"], errors


def test_prior_steps_need_a_prior():
    env = envs.make("occluded_cartpole", horizon=5)
    data = _dataset(env, 2, 0)
    config = em.EMConfig(estimator="ekf", prior_steps=3)
    state = em.em_init(jax.random.key(0), env, config)
    with pytest.raises(ValueError, match="prior_steps > 0 needs a prior_ssm"):
        em.model_learning_step(jax.random.key(1), state, em.Batch(data.observations, data.actions, data.rewards), env, config)

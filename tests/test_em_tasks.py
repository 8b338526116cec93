"""EM on the task suite: P-EMBRL vs OR vs TSR on pendulum, prior-assisted E-steps on the cart-pole."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from embrl_jax import em, models
from embrl_jax.filters.kalman import extended_kalman_smoother
from embrl_jax.rollout import rollout
from tests.compiling import optimized_jit


def _random_policy(key, obs, t):
    del obs, t
    return jax.random.uniform(key, (1,), minval=-1.0, maxval=1.0)


def _dataset(env, num, seed):
    return jax.jit(jax.vmap(lambda k: rollout(k, env, _random_policy)))(jax.random.split(jax.random.key(seed), num))


def _learn(method, env, data, config, steps, batch_size=16):
    """``steps`` model-learning steps on random batches of ``data``, one jitted scan."""
    num = data.actions.shape[0]
    state_dim = env.obs_dim if method == "or" else env.state_dim

    def _step(state, key):
        """One model-learning step on a random batch."""
        key_batch, key_step = jax.random.split(key)
        idx = jax.random.choice(key_batch, num, (batch_size,), replace=False)
        if method == "tsr":
            return em.regression_step(key_step, state, data.states[idx], data.actions[idx], data.rewards[idx], config, False)
        if method == "or":
            return em.regression_step(
                key_step, state, data.observations[idx], data.actions[idx], data.rewards[idx], config, False
            )
        batch = em.Batch(data.observations[idx], data.actions[idx], data.rewards[idx])
        return em.model_learning_step(key_step, state, batch, env, config)

    @optimized_jit
    def run(key):
        key_init, key_steps = jax.random.split(key)
        state = em.em_init(key_init, env, config, state_dim=state_dim)
        return jax.lax.scan(_step, state, jax.random.split(key_steps, steps))

    return run(jax.random.key(1))


@pytest.fixture(scope="module")
def pendulum():
    env = envs.make("pendulum")
    train, test = _dataset(env, 32, 0), _dataset(env, 32, 99)
    ssm = env.true_ssm()
    clean = jax.vmap(jax.vmap(ssm.transition_fn))(test.states[:, :-1], test.actions)
    return env, train, test, clean


def test_p_embrl_model_beats_observation_regression_on_pendulum(pendulum):
    env, train, test, clean = pendulum
    # 128 particles and 16 smoothed trajectories (half of EMConfig's defaults):
    # the P-EMBRL learner took 58 s instead of 94 s and measured no worse
    # (0.0368 against 0.0376 with the defaults).
    config = em.EMConfig(
        estimator="pf", init_noise=0.01, noise_offset=1e-3, gate_tolerance=1.0, num_particles=128, num_smoothed=16
    )
    errors, noisy = {}, {}
    for method in ("pf", "or", "tsr"):
        state, infos = _learn(method, env, train, config, steps=10)
        errors[method] = float(em.one_step_error(state.dynamics, test.states, test.actions, clean))
        noisy[method] = float(em.one_step_error(state.dynamics, test.states, test.actions))
        assert np.all(np.isfinite(np.asarray(infos.m_loss)))
        if method == "pf":
            assert float(jnp.mean(infos.accept_rate)) > 0.5
            assert np.all(np.asarray(infos.elbo_after) > np.asarray(infos.elbo_before)[0])
    # Observed with R = I, OR's regression on noisy inputs is badly attenuated
    # (measured 0.270); P-EMBRL, inferring states, gets within 2x of TSR, which
    # sees the true states (measured 0.037 vs 0.026 after 10 steps).
    assert errors["pf"] < 0.2 * errors["or"], errors
    assert errors["pf"] < 2.0 * errors["tsr"], errors
    # Against the true next states (noise included, the error the linear
    # system identification test compares with the true model's); measured
    # 0.0373 (P-EMBRL), 0.272 (OR), 0.0265 (TSR):
    assert noisy["pf"] < 0.2 * noisy["or"], noisy
    assert noisy["pf"] < 2.0 * noisy["tsr"], noisy


def _random_actions(key, obs, t):
    del obs, t
    return jax.random.uniform(key, (2,), minval=-1.0, maxval=1.0)


def test_ek_embrl_model_beats_observation_regression_on_diff_drive():
    env = envs.make("diff_drive")
    split = lambda seed: jax.random.split(jax.random.key(seed), 32)
    sample = jax.jit(jax.vmap(lambda k: rollout(k, env, _random_actions)))
    train, test = sample(split(0)), sample(split(99))
    clean = jax.vmap(jax.vmap(env.true_ssm().transition_fn))(test.states[:, :-1], test.actions)
    # Weight decay 3: without it EM overfits 32 trajectories through the latent
    # states (its ELBO passes the true model's while the error on true states
    # grows; see EMConfig.weight_decay) and ends near 4e-3.
    config = em.EMConfig(estimator="ekf", gate_tolerance=1.0, weight_decay=3.0)
    errors, noisy = {}, {}
    for method in ("ekf", "or", "tsr"):
        state, infos = _learn(method, env, train, config, steps=20)
        errors[method] = float(em.one_step_error(state.dynamics, test.states, test.actions, clean))
        noisy[method] = float(em.one_step_error(state.dynamics, test.states, test.actions))
        assert np.all(np.isfinite(np.asarray(infos.m_loss)))
    # One-step error against the true next states, noise included (the error
    # the linear system identification test compares with the true model's;
    # the true model's own is the transition noise, 1.00e-3 here): EK-EMBRL
    # within 2x of TSR and far below OR. Measured 1.43e-3 (EK-EMBRL), 2.39e-2
    # (OR), 1.05e-3 (TSR); without weight decay EM measured 5.2e-3 and would
    # fail it.
    assert noisy["ekf"] < 2.0 * noisy["tsr"], noisy
    assert noisy["ekf"] < 0.2 * noisy["or"], noisy
    # Against the noise-free transition, which leaves only the model's own
    # error: measured 4.3e-4 (EK-EMBRL), 2.3e-2 (OR), 5.0e-5 (TSR). EM stays
    # about 9x above TSR on this part. No learner from these observations is
    # expected to be within 2x of TSR on it at R / Q = 100: maximum likelihood
    # of the true two-constant kinematics from the observations is 7.5-13x
    # TSR's error on the same model class (experiments/efficiency.py).
    assert errors["ekf"] < 0.05 * errors["or"], errors
    assert errors["ekf"] < 12.0 * errors["tsr"], errors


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

    @optimized_jit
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

        @optimized_jit
        def run(key):
            def _step(state, key):
                """One model-learning step on all trajectories."""
                batch = em.Batch(data.observations, data.actions, data.rewards)
                return em.model_learning_step(key, state, batch, env, config, prior_ssm=prior)

            state = em.em_init(jax.random.key(1), env, config)
            return jax.lax.scan(_step, state, jax.random.split(key, 15))

        state, _ = run(jax.random.key(2))
        errors[name] = float(em.one_step_error(state.dynamics, data.states, data.actions, clean))
    # Measured: ~0.18 with the prior vs ~0.27 from scratch.
    assert errors["prior"] < 0.85 * errors["scratch"], errors


def test_prior_steps_need_a_prior():
    env = envs.make("occluded_cartpole", horizon=5)
    data = _dataset(env, 2, 0)
    config = em.EMConfig(estimator="ekf", prior_steps=3)
    state = em.em_init(jax.random.key(0), env, config)
    with pytest.raises(ValueError, match="prior_steps > 0 needs a prior_ssm"):
        em.model_learning_step(jax.random.key(1), state, em.Batch(data.observations, data.actions, data.rewards), env, config)

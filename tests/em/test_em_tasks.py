"""EM on the task suite: P-EMBRL vs OR vs TSR on pendulum (model error on held-out true states)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from embrl_jax import em, metrics
from tests.em_learning import dataset as _dataset
from tests.em_learning import learn as _learn

pytestmark = pytest.mark.slow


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
        errors[method] = float(metrics.one_step_error(state.dynamics, test.states, test.actions, clean))
        noisy[method] = float(metrics.one_step_error(state.dynamics, test.states, test.actions))
        assert np.all(np.isfinite(np.asarray(infos.m_loss)))
        if method == "pf":
            assert float(jnp.mean(infos.accept_rate)) > 0.5
            # Each model-learning step raises the ELBO of its own batch: the gates
            # bound a fall by eps per update, and the steps climb (measured after -
            # before: +1058, +94, +108, +295, +4.3, +38, +24, +1.3, +9.1, +1.4 nats).
            before, after = np.asarray(infos.elbo_before), np.asarray(infos.elbo_after)
            assert np.all(after >= before - config.gate_tolerance), (before, after)
            assert after[-1] > before[0] + 500.0, (before, after)  # -1936 -> -403 from the identity model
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

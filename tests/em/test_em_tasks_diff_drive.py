"""EM on the task suite: EK-EMBRL vs OR vs TSR on diff_drive (model error on held-out true states)."""

import jax
import numpy as np
import pytest

import envs
from embrl_jax import em, metrics
from embrl_jax.rollout import rollout
from tests.em_learning import learn as _learn

pytestmark = pytest.mark.slow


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
        errors[method] = float(metrics.one_step_error(state.dynamics, test.states, test.actions, clean))
        noisy[method] = float(metrics.one_step_error(state.dynamics, test.states, test.actions))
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

"""The ECME noise search (``EMConfig.noise_search``, ``em.searched_noise``) against exact likelihoods.

On the linear-Gaussian task of ``tests/linear_task.py`` with the true mean
map, the factor the search picks must be the one whose ``Q`` gives the batch
the highest exact log-likelihood (``reference.exact_log_likelihood``, the
joint Gaussian of all observations in float64): for the EKF, whose
likelihood is exact there, and for the particle filter, whose estimate's
Monte Carlo error is far below the gaps between the candidates.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from embrl_jax import em, models
from tests import reference
from tests.linear_task import LINEAR, linear_data, linear_env

FACTORS = (0.1, 0.3, 1.0, 3.0, 10.0)
HORIZON = 50


def _linear(params, state, action):
    return params["A"] @ state + params["B"] @ action


def _dynamics(noise):
    params = {"A": jnp.asarray(LINEAR.A, jnp.float32), "B": jnp.asarray(LINEAR.B, jnp.float32)}
    return models.parametric_dynamics(params, _linear, 2, init_noise=noise)


def _exact_best(batch, noise):
    """The factor of ``FACTORS`` with the highest exact batch-mean log-likelihood, and all of them."""
    obs, act = np.asarray(batch.observations, np.float64), np.asarray(batch.actions, np.float64)
    values = [
        np.mean([reference.exact_log_likelihood(LINEAR._replace(Q=c * noise * np.eye(2)), o, a) for o, a in zip(obs, act)])
        for c in FACTORS
    ]
    return FACTORS[int(np.argmax(values))], values


@pytest.fixture(scope="module")
def batch():
    return linear_data(3, 16, HORIZON)[1]


def test_scale_noise_multiplies_q_including_its_correlations():
    dyn = _dynamics(0.1)
    dyn = dyn.replace(chol_raw=dyn.chol_raw.at[1, 0].set(0.2))  # a correlated Q_phi
    scaled = models.scale_noise(dyn, 2.5)
    np.testing.assert_allclose(models.noise_cov(scaled), 2.5 * models.noise_cov(dyn), rtol=1e-6)


@pytest.mark.parametrize("estimator", ["ekf", "pf"])
@pytest.mark.parametrize("noise", [0.1, 0.001])  # ten times the true 0.01, and a tenth of it
def test_search_picks_the_factor_of_highest_exact_likelihood(batch, estimator, noise):
    config = em.EMConfig(estimator=estimator, num_particles=512, noise_search=FACTORS)
    best, values = _exact_best(batch, noise)
    assert sorted(values)[-1] - sorted(values)[-2] > 1.0, values  # the answer is not a Monte Carlo tie
    search = jax.jit(lambda k, d: em.searched_noise(k, d, batch, linear_env(LINEAR), config))
    dyn, factor = search(jax.random.key(0), _dynamics(noise))
    assert float(factor) == pytest.approx(best), (float(factor), values)
    np.testing.assert_allclose(models.noise_cov(dyn), best * noise * np.eye(2), rtol=1e-5)


def test_model_learning_step_applies_the_search_and_reports_its_factor(batch):
    env = linear_env(LINEAR)
    config = em.EMConfig(estimator="ekf", noise_search=FACTORS, m_steps=1, em_iterations=1, learning_rate=1e-9,
                         noise_learning_rate=1e-9)  # fmt: skip
    state = em.em_init_parametric(jax.random.key(0), _dynamics(0.1).net, _linear, env,
                                  dataclasses.replace(config, init_noise=0.1))
    step = jax.jit(lambda k, s, c: em.model_learning_step(k, s, batch, env, c), static_argnums=2)
    new, info = step(jax.random.key(1), state, config)
    best, _ = _exact_best(batch, 0.1)
    assert float(info.noise_factor) == pytest.approx(best)
    np.testing.assert_allclose(info.q_diag, best * 0.1 * np.ones(2), rtol=1e-3)  # the M-step's 1e-9 steps aside
    _, off = step(jax.random.key(1), state, dataclasses.replace(config, noise_search=None))
    assert float(off.noise_factor) == 1.0
    np.testing.assert_allclose(off.q_diag, 0.1 * np.ones(2), rtol=1e-3)


@pytest.mark.parametrize("bad", [(), (0.5, 2.0), (0.0, 1.0), (1.0, float("inf")), [0.5, 1.0]])
def test_bad_factors_are_refused_by_name(bad):
    with pytest.raises(ValueError, match="EMConfig.noise_search"):
        em.EMConfig(noise_search=bad)

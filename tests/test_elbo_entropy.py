"""The particle entropy's bias correction and the particle ELBO, against a linear-Gaussian model's exact answers.

The exact posterior ``p(s_{0:T} | o_{0:T}, a)`` (its mean, dense covariance
and entropy) comes from the joint Gaussian of ``tests/reference.py``, which
shares no code with the library; its draws are exact and independent.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from embrl_jax import backward_simulation_smoother, bootstrap_particle_filter, particle_expected_log_joint
from embrl_jax.elbo import particle_entropy, wishart_log_det_bias
from tests.reference import (
    exact_log_likelihood,
    exact_posterior,
    exact_posterior_entropy,
    random_linear_model,
    simulate,
    to_ssm,
)

T = 60
SETS = 20  # independent sets of M exact draws per M

_rng = np.random.default_rng(11)
MODEL = random_linear_model(_rng, state_dim=2, obs_dim=1, action_dim=1)
ACTIONS = _rng.normal(size=(T, 1))
_, OBSERVATIONS = simulate(_rng, MODEL, ACTIONS)
EXACT_ENTROPY = exact_posterior_entropy(MODEL, OBSERVATIONS, ACTIONS)


def test_wishart_bias_matches_sampled_covariances():
    """``E[log|S|] - log|Sigma|`` of 1/M sample covariances, by 20000 NumPy draws, at 3 standard errors."""
    rng = np.random.default_rng(0)
    for dim, m in ((2, 8), (4, 32), (3, 5)):
        a = rng.normal(size=(dim, dim))
        cov = a @ a.T + dim * np.eye(dim)
        x = rng.multivariate_normal(np.zeros(dim), cov, size=(20000, m))
        centered = x - x.mean(axis=1, keepdims=True)
        sample = np.einsum("kmd,kme->kde", centered, centered) / m
        logdet = np.linalg.slogdet(sample)[1] - np.linalg.slogdet(cov)[1]
        se = logdet.std(ddof=1) / np.sqrt(len(logdet))
        assert abs(logdet.mean() - wishart_log_det_bias(dim, m)) < 3 * se, (dim, m)
    assert np.isnan(wishart_log_det_bias(3, 3))


@pytest.fixture(scope="module")
def entropies():
    """``{M: (corrected, plug-in) (SETS,)}`` from exact posterior draws, float64."""
    mean, cov = exact_posterior(MODEL, OBSERVATIONS, ACTIONS)
    chol = np.linalg.cholesky(cov)
    rng = np.random.default_rng(1)
    out = {}
    with jax.enable_x64(True):
        estimate = jax.jit(jax.vmap(lambda x: (particle_entropy(x), particle_entropy(x, "markov-plugin"))))
        for m in (8, 32, 128):
            draws = (rng.normal(size=(SETS, m, cov.shape[0])) @ chol.T).reshape(SETS, m, T + 1, 2) + mean
            out[m] = tuple(np.asarray(e) for e in estimate(jnp.asarray(draws)))
    return out


@pytest.mark.parametrize(("m", "tolerance"), [(8, 5.0), (32, 2.0), (128, 1.0)])
def test_corrected_markov_entropy_is_close_to_the_exact_one(entropies, m, tolerance):
    corrected, plugin = entropies[m]
    assert abs(corrected.mean() - EXACT_ENTROPY) < tolerance, (corrected.mean(), EXACT_ENTROPY)
    # The correction is what closes the gap (the plug-in is 2.4 nats low even at M = 128).
    assert plugin.mean() < EXACT_ENTROPY - tolerance
    np.testing.assert_allclose(corrected - plugin, corrected[0] - plugin[0])  # a constant of M, T and D


def test_particle_elbo_is_below_the_log_likelihood():
    """Backward-smoother draws: mean ELBO over keys at or below log p(o) within 3 standard errors."""
    exact = exact_log_likelihood(MODEL, OBSERVATIONS, ACTIONS)
    with jax.enable_x64(True):
        ssm = to_ssm(MODEL)

        def elbo(key):
            key_filter, key_smooth = jax.random.split(key)
            result = bootstrap_particle_filter(key_filter, ssm, OBSERVATIONS, ACTIONS, 512)
            paths = backward_simulation_smoother(key_smooth, ssm, result, ACTIONS, 32)
            return particle_expected_log_joint(ssm, paths, OBSERVATIONS, ACTIONS) + particle_entropy(paths)

        values = np.asarray(jax.jit(jax.vmap(elbo))(jax.random.split(jax.random.key(0), 16)))
    se = values.std(ddof=1) / np.sqrt(len(values))
    assert np.all(np.isfinite(values))
    assert values.mean() <= exact + 3 * se, (values.mean(), exact, se)
    assert values.mean() > exact - 15.0  # and not far below: the bound is nearly tight at the smoother

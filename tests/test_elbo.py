"""Gaussian ELBO terms: exact identity, entropy, Monte Carlo agreement, gradients."""

import jax
from jax.flatten_util import ravel_pytree
import jax.numpy as jnp
import numpy as np
import pytest

from embrl_jax import (
    GaussianSSM,
    extended_kalman_filter,
    extended_kalman_smoother,
    gaussian_entropy,
    gaussian_expected_log_joint,
    log_joint,
    sample_gaussian_posterior,
    sample_trajectory,
)
from tests import reference

T = 12


def _problem(seed):
    rng = np.random.default_rng(seed)
    model = reference.random_linear_model(rng, state_dim=3, obs_dim=2, action_dim=1)
    actions = rng.normal(size=(T, 1))
    _, observations = reference.simulate(rng, model, actions)
    observations[5] = np.nan
    observations[9, 1] = np.nan
    return model, observations, actions


@pytest.mark.parametrize("seed", [0, 1])
def test_elbo_is_exact_at_smoother_posterior_and_lower_at_filter(x64, seed):
    model, observations, actions = _problem(seed)
    ssm = reference.to_ssm(model)
    exact = reference.exact_log_likelihood(model, observations, actions)

    @jax.jit
    def elbos(o, a):
        filt = extended_kalman_filter(ssm, o, a)
        post = extended_kalman_smoother(ssm, o, a)
        smooth = gaussian_expected_log_joint(ssm, post, o, a) + gaussian_entropy(post)
        filtered = gaussian_expected_log_joint(ssm, filt, o, a) + gaussian_entropy(filt)
        return smooth, filtered, gaussian_entropy(post)

    smooth, filtered, entropy = elbos(observations, actions)
    np.testing.assert_allclose(smooth, exact, rtol=1e-6)
    np.testing.assert_allclose(entropy, reference.exact_posterior_entropy(model, observations, actions), rtol=1e-6)
    # The filtered chain is a different distribution, so the gap is a KL divergence:
    # clearly positive, not round-off.
    assert filtered < exact - 1e-2


def _nonlinear_ssm(params, dt=0.1):
    w, b, log_q = params["w"], params["b"], params["log_q"]

    def f(s, a):
        return s + dt * jnp.tanh(w @ s + b) + dt * jnp.concatenate([a, -a])

    return GaussianSSM(
        transition_fn=f,
        observation_fn=lambda s: jnp.stack([s[0] + 0.1 * jnp.sin(s[1]), s[1]]),
        transition_cov=jnp.diag(jnp.exp(log_q)),
        observation_cov=0.05 * jnp.eye(2, dtype=w.dtype),
        init_mean=jnp.zeros(2, w.dtype),
        init_cov=0.05 * jnp.eye(2, dtype=w.dtype),
    )


def _params(dtype):
    return {
        "w": jnp.array([[0.2, -0.5], [0.4, 0.1]], dtype),
        "b": jnp.array([0.1, -0.2], dtype),
        "log_q": jnp.log(jnp.array([0.01, 0.02], dtype)),
    }


def test_expected_log_joint_matches_monte_carlo_on_near_linear_model(x64):
    params = _params(jnp.float64)
    ssm = _nonlinear_ssm(params)
    actions = 0.5 * jnp.cos(jnp.arange(T, dtype=jnp.float64))[:, None]
    traj = sample_trajectory(jax.random.key(0), ssm, actions)
    num_samples = 4000

    @jax.jit
    def run(key):
        post = extended_kalman_smoother(ssm, traj.observations, actions)
        closed = gaussian_expected_log_joint(ssm, post, traj.observations, actions)
        samples = sample_gaussian_posterior(key, post, num_samples)
        values = jax.vmap(lambda s: log_joint(ssm, s, traj.observations, actions))(samples)
        return closed, values, samples, post

    closed, values, samples, post = run(jax.random.key(1))
    mc = float(np.mean(values))
    se = float(np.std(values) / np.sqrt(num_samples))
    # The samples really come from the posterior (marginal means within 5 SE).
    np.testing.assert_allclose(
        samples.mean(0), post.means, atol=5 * float(np.sqrt(np.max(post.covs)) / np.sqrt(num_samples))
    )
    # Linearization bias at these posterior widths (~0.1) is far below the MC error.
    assert abs(float(closed) - mc) < 4 * se, (float(closed), mc, se)


def test_expected_log_joint_gradient_matches_finite_differences(x64):
    params = _params(jnp.float64)
    ssm = _nonlinear_ssm(params)
    actions = 0.3 * jnp.ones((T, 1))
    traj = sample_trajectory(jax.random.key(3), ssm, actions)
    post = extended_kalman_smoother(ssm, traj.observations, actions)  # fixed q, as in an M-step

    def objective(p):
        return gaussian_expected_log_joint(_nonlinear_ssm(p), post, traj.observations, actions)

    grad = jax.jit(jax.grad(objective))(params)
    objective = jax.jit(objective)
    eps = 1e-6
    flat, unravel = ravel_pytree(params)
    fd = np.zeros(flat.shape[0])
    for i in range(flat.shape[0]):
        step = np.zeros(flat.shape[0])
        step[i] = eps
        fd[i] = (objective(unravel(flat + step)) - objective(unravel(flat - step))) / (2 * eps)
    flat_grad = ravel_pytree(grad)[0]
    # Central differences: O(eps^2) truncation plus ~1e-16 / eps round-off, far below 1e-6.
    np.testing.assert_allclose(flat_grad, fd, rtol=1e-6, atol=1e-6)
    assert np.all(np.abs(fd) > 1e-3), "every parameter should matter"


def test_float32_batch_under_vmap():
    params = _params(jnp.float32)
    ssm = _nonlinear_ssm(params)
    actions = jnp.zeros((3, T, 1))
    keys = jax.random.split(jax.random.key(4), 3)
    obs = jax.vmap(lambda k, a: sample_trajectory(k, ssm, a).observations)(keys, actions)

    @jax.jit
    @jax.vmap
    def elbo(o, a):
        post = extended_kalman_smoother(ssm, o, a)
        return gaussian_expected_log_joint(ssm, post, o, a) + gaussian_entropy(post), post.log_likelihood

    values, log_lik = elbo(obs, actions)
    assert values.dtype == jnp.float32 and values.shape == (3,)
    assert np.all(np.isfinite(values))
    # Near-linear model: the EKS ELBO sits just below the EKF log-likelihood.
    np.testing.assert_allclose(values, log_lik, rtol=2e-2)

"""``jax.grad`` of the particle filter's log-likelihood against the exact score of a linear-Gaussian model.

The exact score ``d log p(o | a) / d theta`` is a central finite difference
(step 1e-5, float64) of the joint-Gaussian log-likelihood of
``tests/reference.py``, which shares no code with the library. The model's
transition matrix is ``A (1 + theta_0)`` and its observation matrix ``C (1 +
theta_1)``, at ``theta = 0``. Every key is an independent filter run; the mean
gradient over ``K`` keys is compared with the exact score at 3 standard errors
(``sd / sqrt(K)``; two comparisons, so a false failure has chance below 0.6%).
T is short (15 steps) so that the ancestral paths the estimate follows have
not yet collapsed onto a few ancestors, which would make its standard error
too wide to tell a right gradient from a wrong one. Measured here (N = 1024,
K = 128): stop-gradient resampling 4.92 ± 0.46 and 10.02 ± 0.37 against the
exact 5.11 and 9.38; without it 7.03 ± 0.26 (7 standard errors off) and
9.86 ± 0.20.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from embrl_jax import GaussianSSM, bootstrap_particle_filter, pf_init, pf_step
from tests.reference import exact_log_likelihood, random_linear_model, simulate

pytestmark = pytest.mark.slow  # the full suite runs it; the fast tier (-m "not slow") does not

T, N, K = 15, 1024, 128
Z = 3.0

_rng = np.random.default_rng(3)
MODEL = random_linear_model(_rng, state_dim=2, obs_dim=1, action_dim=1)
ACTIONS = _rng.normal(size=(T, 1))
_, OBSERVATIONS = simulate(_rng, MODEL, ACTIONS)


def _model(theta):
    return MODEL._replace(A=MODEL.A * (1 + theta[0]), C=MODEL.C * (1 + theta[1]))


def _exact_score(h=1e-5):
    basis = np.eye(2) * h
    return np.array([
        (exact_log_likelihood(_model(e), OBSERVATIONS, ACTIONS) - exact_log_likelihood(_model(-e), OBSERVATIONS, ACTIONS))
        / (2 * h)
        for e in basis
    ])  # fmt: skip


def _ssm(theta):
    m = jax.tree.map(jnp.asarray, MODEL._asdict())
    a, c = m["A"] * (1 + theta[0]), m["C"] * (1 + theta[1])
    return GaussianSSM(
        lambda s, u: a @ s + m["B"] @ u + m["c"], lambda s: c @ s + m["d"], m["Q"], m["R"], m["m0"], m["P0"]
    )


def _gradients(stop_gradient_resampling):
    def log_likelihood(theta, key):
        result = bootstrap_particle_filter(
            key, _ssm(theta), OBSERVATIONS, ACTIONS, N, stop_gradient_resampling=stop_gradient_resampling
        )
        return result.log_likelihood, result.particles

    run = jax.jit(jax.vmap(jax.value_and_grad(log_likelihood, has_aux=True), in_axes=(None, 0)))
    (values, particles), grads = run(jnp.zeros(2), jax.random.split(jax.random.key(0), K))
    return np.asarray(values), np.asarray(particles), np.asarray(grads)


@pytest.fixture(scope="module")
def runs():
    with jax.enable_x64(True):
        return {flag: _gradients(flag) for flag in (True, False)}


def test_gradient_is_the_exact_score_within_monte_carlo_error(runs):
    exact = _exact_score()
    _, _, grads = runs[True]
    mean, se = grads.mean(0), grads.std(0, ddof=1) / np.sqrt(K)
    assert np.all(np.abs(mean - exact) <= Z * se), f"mean {mean}, exact {exact}, se {se}"
    # The interval is narrow enough to reject the gradient without the correction.
    _, _, old = runs[False]
    assert np.abs(old.mean(0)[0] - exact[0]) > Z * se[0]


def test_gradient_without_stop_gradient_resampling_is_biased(runs):
    exact = _exact_score()
    _, _, grads = runs[False]
    mean, se = grads.mean(0), grads.std(0, ddof=1) / np.sqrt(K)
    assert np.abs(mean[0] - exact[0]) > 2 * Z * se[0], f"transition gradient {mean[0]} ± {se[0]}, exact {exact[0]}"


def test_forward_pass_is_unchanged_bit_for_bit(runs):
    values, particles, _ = runs[True]
    old_values, old_particles, _ = runs[False]
    np.testing.assert_array_equal(values, old_values)
    np.testing.assert_array_equal(particles, old_particles)


def test_online_step_carries_the_same_gradient():
    """``pf_init`` + ``pf_step`` give the offline filter's gradient of the summed log-weights' normalizers."""
    obs, acts = jnp.asarray(OBSERVATIONS[:4], jnp.float32), jnp.asarray(ACTIONS[:3], jnp.float32)

    def offline(theta, key):
        return bootstrap_particle_filter(key, _ssm(theta), obs, acts, 64).log_weights[-1, 0]

    def online(theta, key):
        key_init, key_steps = jax.random.split(key)
        ssm = _ssm(theta)
        belief = pf_init(key_init, ssm, obs[0], 64)
        for t, k in enumerate(jax.random.split(key_steps, 3)):
            belief = pf_step(k, ssm, belief, acts[t], obs[t + 1])
        return belief.log_weights[0]

    key = jax.random.key(1)
    theta = jnp.zeros(2, jnp.float32)
    np.testing.assert_allclose(jax.grad(online)(theta, key), jax.grad(offline)(theta, key), rtol=1e-5, atol=1e-5)


def test_flag_must_be_boolean():
    with pytest.raises((TypeError, ValueError), match="stop_gradient_resampling"):
        bootstrap_particle_filter(
            jax.random.key(0), _ssm(jnp.zeros(2)), OBSERVATIONS, ACTIONS, 8, stop_gradient_resampling="yes"
        )

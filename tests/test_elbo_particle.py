"""Particle ELBO terms: Monte Carlo Q, the Markov-chain and plug-in entropies against closed forms.

Tolerances: a Monte Carlo estimate is compared with its exact value at
``Z = 4.5`` standard errors (chance of a false failure per comparison below
7e-6), the standard error being either known in closed form or the sample
standard deviation over independent runs divided by sqrt(runs).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import special, stats

from embrl_jax import extended_kalman_smoother, gaussian_expected_log_joint, log_joint, sample_gaussian_posterior
from embrl_jax.elbo import (
    gaussian_entropy,
    particle_entropy,
    particle_expected_log_joint,
    particle_observation_terms,
    weighted_particle_entropy,
)
from embrl_jax.filters.particle import ancestral_paths, backward_simulation_smoother, bootstrap_particle_filter
from tests.reference import kalman_reference, random_linear_model, simulate, to_ssm

Z = 4.5
T = 12

_rng = np.random.default_rng(21)
MODEL = random_linear_model(_rng, state_dim=2, obs_dim=2, action_dim=1)
ACTIONS = _rng.normal(size=(T, 1))
_, OBSERVATIONS = simulate(_rng, MODEL, ACTIONS)
OBSERVATIONS[3] = np.nan
OBSERVATIONS[7, 1] = np.nan
REF = kalman_reference(MODEL, OBSERVATIONS, ACTIONS)
# Separate float32 copies for the float32 tests: in this jax version a NumPy float64
# array once converted inside an x64 trace can come back as float64 outside it.
OBS32, ACT32 = OBSERVATIONS.astype(np.float32), ACTIONS.astype(np.float32)


def _exact_posterior_q(ssm):
    posterior = extended_kalman_smoother(ssm, OBSERVATIONS, ACTIONS)
    return posterior, gaussian_expected_log_joint(ssm, posterior, OBSERVATIONS, ACTIONS)


@jax.jit
def _q_on_exact_samples(key):
    ssm = to_ssm(MODEL, jnp.float64)
    posterior, q_exact = _exact_posterior_q(ssm)
    samples = sample_gaussian_posterior(key, posterior, 4000)
    values = jax.vmap(lambda s: log_joint(ssm, s, OBSERVATIONS, ACTIONS))(samples)
    return q_exact, particle_expected_log_joint(ssm, samples, OBSERVATIONS, ACTIONS), values


@pytest.fixture(scope="module")
def exact_samples():
    with jax.enable_x64(True):
        return jax.tree.map(np.asarray, _q_on_exact_samples(jax.random.PRNGKey(0)))


def test_monte_carlo_q_matches_closed_form_on_exact_samples(exact_samples):
    q_exact, q_mc, values = exact_samples
    # I.i.d. samples: standard error sd / sqrt(M).
    se = values.std(ddof=1) / np.sqrt(values.shape[0])
    assert abs(q_mc - q_exact) <= Z * se
    assert q_mc == pytest.approx(values.mean(), rel=1e-12)


@jax.jit
def _particle_runs(keys):
    ssm = to_ssm(MODEL, jnp.float64)

    def one(key):
        key_filter, key_smooth = jax.random.split(key)
        result = bootstrap_particle_filter(key_filter, ssm, OBSERVATIONS, ACTIONS, 1000)
        smoothed = backward_simulation_smoother(key_smooth, ssm, result, ACTIONS, 100)
        q_smoothed = particle_expected_log_joint(ssm, smoothed, OBSERVATIONS, ACTIONS)
        q_genealogy = particle_expected_log_joint(
            ssm, ancestral_paths(result), OBSERVATIONS, ACTIONS, log_weights=result.log_weights[-1]
        )
        h_filtered = weighted_particle_entropy(result.particles, result.log_weights)
        return q_smoothed, q_genealogy, h_filtered, result.ess

    return jax.vmap(one)(keys)


@pytest.fixture(scope="module")
def particle_runs():
    with jax.enable_x64(True):
        return jax.tree.map(np.asarray, _particle_runs(jax.random.split(jax.random.PRNGKey(1), 48)))


def _mean_and_se(x):
    return x.mean(), x.std(ddof=1) / np.sqrt(x.shape[0])


def test_monte_carlo_q_on_particle_smoother_matches_closed_form(exact_samples, particle_runs):
    # Each key is an independent filter + backward simulation; the spread over
    # keys includes the filter's extra variance. Its O(1/N) bias is far below Z se.
    q_exact, _, values = exact_samples
    q_smoothed, q_genealogy, _, _ = particle_runs
    mean, se = _mean_and_se(q_smoothed)
    assert abs(mean - q_exact) <= Z * se
    # The per-run error is bounded by a small multiple of the i.i.d. error of M = 100 draws.
    iid = values.std(ddof=1) / np.sqrt(100)
    assert q_smoothed.std(ddof=1) <= 3.0 * iid
    # The weighted genealogy (all ancestral paths, terminal weights) is consistent too,
    # with a larger spread (path degeneracy).
    mean, se = _mean_and_se(q_genealogy)
    assert abs(mean - q_exact) <= Z * se
    assert q_genealogy.std(ddof=1) <= 10.0 * iid


def _gaussian_entropy_of_marginals(covs):
    dim = covs.shape[-1]
    return 0.5 * np.sum(dim * np.log(2 * np.pi * np.e) + np.linalg.slogdet(covs)[1])


def test_weighted_entropy_of_filter_matches_kalman_marginals(particle_runs):
    _, _, h_filtered, ess = particle_runs
    exact = _gaussian_entropy_of_marginals(REF.filt_covs)
    mean, se = _mean_and_se(h_filtered)
    # log|Sigma^| from an effective sample of size n is biased by about -D (D + 1) / (2 n)
    # (first-order Wishart expansion); allow that bias at each step's mean ESS.
    dim = 2
    bias = np.sum(dim * (dim + 1) / (2 * ess.mean(axis=0)))
    assert abs(mean - exact) <= Z * se + bias
    assert bias < 0.5, "the allowance must stay small for the test to mean anything"


def test_plug_in_entropy_matches_wishart_expectation(x64):
    # Independent draws at each t from the exact smoothed marginals N(m_t, P_t).
    # For the 1/M sample covariance S of M Gaussian draws, M S ~ Wishart(P, M-1):
    #   E log|S| = log|P| + D log(2/M) + sum_{i<D} digamma((M-1-i)/2)
    #   Var log|S| = sum_{i<D} trigamma((M-1-i)/2)
    # and the time steps are independent, so the variances add.
    m, dim = 500, 2
    chol = np.linalg.cholesky(REF.smooth_covs)
    eps = np.random.default_rng(3).normal(size=(m, T + 1, dim))
    samples = REF.smooth_means + np.einsum("tij,mtj->mti", chol, eps)
    h = float(jax.jit(particle_entropy, static_argnums=1)(jnp.asarray(samples), "marginal"))
    i = np.arange(dim)
    shift = dim * np.log(2 / m) + np.sum(special.digamma((m - 1 - i) / 2))
    expected = _gaussian_entropy_of_marginals(REF.smooth_covs) + 0.5 * (T + 1) * shift
    sd = 0.5 * np.sqrt((T + 1) * np.sum(special.polygamma(1, (m - 1 - i) / 2)))
    assert abs(h - expected) <= Z * sd


def _wishart_log_det_shift(m, dim, dof):
    """``E log|W / m| - log|Sigma|`` for ``W ~ Wishart(Sigma, dof)``."""
    return dim * np.log(2 / m) + np.sum(special.digamma((dof - np.arange(dim)) / 2))


@jax.jit
def _markov_entropies(key):
    ssm = to_ssm(MODEL, jnp.float64)
    posterior, _ = _exact_posterior_q(ssm)

    def one(k):
        samples = sample_gaussian_posterior(k, posterior, 100)
        return particle_entropy(samples), particle_entropy(samples, "marginal"), particle_entropy(samples, "markov-plugin")

    return gaussian_entropy(posterior), jax.vmap(one)(jax.random.split(key, 64))


def test_markov_entropy_matches_gauss_markov_chain(x64):
    # The exact smoothed posterior is a Gauss-Markov chain with entropy H (closed form).
    # From M i.i.d. paths the estimator's log-determinants are those of Wishart
    # matrices: M S_0 ~ W(P_0, M-1), and the residual scatter of regressing s_{t+1} on
    # s_t (with intercept) ~ W(Sigma_{t+1|t}, M-1-D), so its expectation is exact:
    #   E H^ = H + 1/2 [shift(M-1) + T shift(M-1-D)]
    # for the plug-in; the default estimator subtracts that shift (computed in the
    # library from the joint and marginal sample covariances, which gives the same
    # shift), so its expectation is H. The terms of one run are dependent; the
    # standard error comes from 64 runs.
    m, dim = 100, 2
    exact, (markov, marginal, plugin) = jax.tree.map(np.asarray, _markov_entropies(jax.random.PRNGKey(8)))
    expected = exact + 0.5 * (_wishart_log_det_shift(m, dim, m - 1) + T * _wishart_log_det_shift(m, dim, m - 1 - dim))
    mean, se = _mean_and_se(plugin)
    assert abs(mean - expected) <= Z * se, (mean, expected, se)
    mean, se = _mean_and_se(markov)
    assert abs(mean - exact) <= Z * se, (mean, exact, se)
    np.testing.assert_allclose(markov - plugin, exact - expected, rtol=1e-9)
    # The paper's plug-in sums marginal entropies: far above the joint entropy here.
    assert marginal.mean() - exact > 10.0 * se + 1.0


def test_weighted_estimates_equal_repeated_samples(x64):
    rng = np.random.default_rng(4)
    paths = rng.normal(size=(6, T + 1, 2))
    counts = np.array([1, 3, 2, 1, 4, 2])
    repeated = np.repeat(paths, counts, axis=0)
    log_w = np.log(counts) + 7.0  # unnormalized

    @jax.jit
    def both(paths, log_w, repeated):
        ssm = to_ssm(MODEL, jnp.float64)
        particles = jnp.swapaxes(paths, 0, 1)  # (T+1, N, D)
        return (
            particle_expected_log_joint(ssm, paths, OBSERVATIONS, ACTIONS, log_weights=log_w),
            particle_expected_log_joint(ssm, repeated, OBSERVATIONS, ACTIONS),
            weighted_particle_entropy(particles, jnp.broadcast_to(log_w, (T + 1, 6))),
            particle_entropy(repeated, "marginal"),
        )

    q_w, q_rep, h_w, h_rep = both(paths, log_w, repeated)
    np.testing.assert_allclose(q_w, q_rep, rtol=1e-12)
    np.testing.assert_allclose(h_w, h_rep, rtol=1e-10)


def test_custom_observation_log_prob_in_q(x64):
    obs = np.nan_to_num(OBSERVATIONS, nan=0.2)
    obs[3] = np.nan  # an all-NaN row contributes 0 in both
    c, d, r = (jnp.asarray(x) for x in (MODEL.C, MODEL.d, MODEL.R))

    def log_prob(state, observation):
        return jax.scipy.stats.multivariate_normal.logpdf(observation, c @ state + d, r)

    @jax.jit
    def both(paths):
        ssm = to_ssm(MODEL, jnp.float64)
        gaussian_terms = particle_observation_terms(ssm, paths, obs)
        custom_terms = particle_observation_terms(ssm, paths, obs, log_prob)
        return (
            particle_expected_log_joint(ssm, paths, obs, ACTIONS),
            particle_expected_log_joint(ssm, paths, obs, ACTIONS, observation_log_prob=log_prob),
            # Precomputed observation terms (what the M-steps reuse) give the same Q.
            particle_expected_log_joint(ssm, paths, obs, ACTIONS, observation_terms=gaussian_terms),
            particle_expected_log_joint(ssm, paths, obs, ACTIONS, observation_terms=custom_terms),
            gaussian_terms,
            custom_terms,
        )

    paths = np.random.default_rng(5).normal(size=(7, T + 1, 2))
    default, custom, from_gaussian, from_custom, gaussian_terms, custom_terms = both(jnp.asarray(paths))
    np.testing.assert_allclose(custom, default, rtol=1e-12)
    np.testing.assert_allclose(from_gaussian, default, rtol=1e-12)
    np.testing.assert_allclose(from_custom, default, rtol=1e-12)
    # The terms against NumPy: sum_t log N(o_t; C s_t + d, R) over each step's observed entries.
    expected = np.zeros(len(paths))
    for m, t in np.ndindex(len(paths), T + 1):
        seen = np.isfinite(obs[t])
        if seen.any():
            mean = (MODEL.C @ paths[m, t] + MODEL.d)[seen]
            expected[m] += stats.multivariate_normal.logpdf(obs[t][seen], mean, MODEL.R[np.ix_(seen, seen)])
    np.testing.assert_allclose(gaussian_terms, expected, rtol=1e-10)
    np.testing.assert_allclose(custom_terms, expected, rtol=1e-10)


def test_monte_carlo_q_gradient_matches_closed_form(x64):
    # dQ/dtheta for f_theta(s, a) = theta A s + B a + c at theta = 1: the Monte Carlo
    # gradient over exact posterior samples has standard error sd(per-sample grad) / sqrt(M).
    def model(theta):
        ssm = to_ssm(MODEL, jnp.float64)
        A, B, cc = (jnp.asarray(x) for x in (MODEL.A, MODEL.B, MODEL.c))
        return ssm._replace(transition_fn=lambda s, a: theta * (A @ s) + B @ a + cc)

    @jax.jit
    def grads(key):
        ssm = model(1.0)
        posterior, _ = _exact_posterior_q(ssm)
        samples = sample_gaussian_posterior(key, posterior, 2000)
        exact = jax.grad(lambda th: gaussian_expected_log_joint(model(th), posterior, OBSERVATIONS, ACTIONS))(1.0)
        mc = jax.grad(lambda th: particle_expected_log_joint(model(th), samples, OBSERVATIONS, ACTIONS))(1.0)
        per_sample = jax.vmap(
            jax.grad(lambda th, s: log_joint(model(th), s, OBSERVATIONS, ACTIONS)), in_axes=(None, 0)
        )(1.0, samples)
        return exact, mc, per_sample

    exact, mc, per_sample = jax.tree.map(np.asarray, grads(jax.random.PRNGKey(6)))
    assert np.isfinite(mc)
    assert abs(mc - exact) <= Z * per_sample.std(ddof=1) / np.sqrt(per_sample.shape[0])


def test_degenerate_samples_stay_finite():
    particles = jnp.asarray(np.random.default_rng(6).normal(size=(T + 1, 5, 2)), jnp.float32)
    paths = jnp.asarray(np.random.default_rng(7).normal(size=(3, T + 1, 2)), jnp.float32).at[0, 2].set(jnp.nan)

    @jax.jit
    def terms(particles, paths):
        ssm = to_ssm(MODEL, jnp.float32)
        one_hot = jnp.broadcast_to(jnp.where(jnp.arange(5) == 2, 0.0, -jnp.inf), (T + 1, 5))
        weights = jnp.array([-jnp.inf, 0.0, 0.0])
        return (
            # One trajectory (M = 1): the sample covariances are 0 and the robust
            # Cholesky floors them, so the entropy is very negative but finite.
            particle_entropy(paths[1:2]),
            particle_entropy(paths[1:2], "marginal"),
            weighted_particle_entropy(particles, one_hot),
            # A zero-weight sample whose log joint is NaN does not poison the weighted Q.
            particle_expected_log_joint(ssm, paths, OBS32, ACT32, log_weights=weights),
        )

    h_one, h_one_marginal, h_one_hot, q = map(float, terms(particles, paths))
    assert np.isfinite(h_one) and h_one < -100.0
    assert np.isfinite(h_one_marginal) and h_one_marginal < -100.0
    assert np.isfinite(h_one_hot) and h_one_hot < -100.0
    assert np.isfinite(q)


def test_bad_arguments_raise_naming_them():
    ssm = to_ssm(MODEL, jnp.float32)
    cases = [
        ("trajectories", lambda: particle_expected_log_joint(ssm, jnp.zeros((T + 1, 2)), OBS32, ACT32)),
        (
            "log_weights",
            lambda: particle_expected_log_joint(ssm, jnp.zeros((3, T + 1, 2)), OBS32, ACT32, log_weights=jnp.zeros(4)),
        ),
        (
            "observation_terms must have shape",
            lambda: particle_expected_log_joint(
                ssm, jnp.zeros((3, T + 1, 2)), OBS32, ACT32, observation_terms=jnp.zeros(4)
            ),
        ),
        (
            "not both",
            lambda: particle_expected_log_joint(
                ssm, jnp.zeros((3, T + 1, 2)), OBS32, ACT32, observation_log_prob=lambda s, o: 0.0,
                observation_terms=jnp.zeros(3),
            ),
        ),
        ("trajectories", lambda: particle_observation_terms(ssm, jnp.zeros((T + 1, 2)), OBS32)),
        ("trajectories", lambda: particle_entropy(jnp.zeros((T + 1, 2)))),
        ("estimator", lambda: particle_entropy(jnp.zeros((3, T + 1, 2)), "joint")),
        ("particles", lambda: weighted_particle_entropy(jnp.zeros((T + 1, 2)), jnp.zeros(T + 1))),
        ("log_weights", lambda: weighted_particle_entropy(jnp.zeros((T + 1, 4, 2)), jnp.zeros((T + 1, 3)))),
    ]
    for match, call in cases:
        with pytest.raises(ValueError, match=match):
            jax.eval_shape(call)  # the checks run at trace time

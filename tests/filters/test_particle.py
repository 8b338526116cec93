"""Bootstrap particle filter and smoothers against the exact Kalman/RTS answer.

Monte Carlo tolerances (used throughout): every key gives an independent
filter + smoother run, whose estimate of a posterior moment errs by the
particle filter's error (variance ``c P / N``, with ``c >= 1`` the filter's
variance inflation from weight degeneracy and resampling noise), the backward
sampling error (``P / M``) and a bias of order ``1 / N``. The sample standard
deviation over ``K`` keys measures exactly this per-run spread, the filter's
extra variance included, so the mean over keys is compared with the exact
value at ``Z = 4.5`` standard errors ``sd / sqrt(K)``: over the ~150 entries
compared in this file the chance of a false failure is below ``150 * 7e-6 =
1e-3`` (Bonferroni; the 9% error of an ``sd`` from ``K = 64`` runs is covered
by the margin). The ``O(1 / N)`` bias (~1e-3 P at N = 1000) is well below
``Z * se`` (~0.03 sqrt(P)). So that a loose ``se`` cannot hide a broken filter,
each test also bounds ``se`` by a fixed multiple of the standard error that
i.i.d. draws from the exact posterior would give: 4 for filtered moments
(observed ~2: the ESS falls to ~5% of N at the informative steps) and 2.5 for
smoothed ones (observed ~1.4).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from embrl_jax import GaussianSSM
from embrl_jax.filters.particle import (
    ParticleBelief,
    ParticleFilterResult,
    ancestral_paths,
    backward_simulation_smoother,
    bootstrap_particle_filter,
    particle_moments,
    pf_init,
    pf_step,
    trace_ancestors,
)
from tests.reference import kalman_reference, random_linear_model, simulate, to_ssm

Z = 4.5
NUM_KEYS = 64
T = 15

_rng = np.random.default_rng(7)
MODEL = random_linear_model(_rng, state_dim=2, obs_dim=2, action_dim=1)
ACTIONS = _rng.normal(size=(T, 1))
_, OBSERVATIONS = simulate(_rng, MODEL, ACTIONS)
OBSERVATIONS[4] = np.nan  # a missing row: prediction only
OBSERVATIONS[9, 0] = np.nan  # a missing entry: the observed sub-vector's density
REF = kalman_reference(MODEL, OBSERVATIONS, ACTIONS)


class Summary(NamedTuple):
    log_likelihood: jax.Array  # (K,)
    filter_means: jax.Array  # (K, T+1, D)
    filter_vars: jax.Array  # (K, T+1, D)
    smooth_means: jax.Array  # (K, T+1, D) exact backward kernel
    smooth_vars: jax.Array  # (K, T+1, D)
    smooth_cross: jax.Array  # (K, T, D, D) sample Cov(s_{t+1}, s_t)
    mcmc_means: jax.Array  # (K, T+1, D) mcmc backward kernel
    mcmc_vars: jax.Array  # (K, T+1, D)
    traced_final_means: jax.Array  # (K, D)
    ess: jax.Array  # (K, T+1)
    resampled: jax.Array  # (K, T)
    ancestors: jax.Array  # (K, T, N)


def _sample_moments(paths):
    """Means ``(T+1, D)``, variances ``(T+1, D)`` and lag-one covariances ``(T, D, D)`` of ``(M, T+1, D)``."""
    centered = paths - paths.mean(axis=0, keepdims=True)
    scale = 1.0 / (paths.shape[0] - 1)
    cross = jnp.einsum("mti,mtj->tij", centered[:, 1:], centered[:, :-1]) * scale
    return paths.mean(axis=0), jnp.sum(centered**2, axis=0) * scale, cross


@functools.partial(jax.jit, static_argnames=("num_particles", "num_samples", "resampling", "ess_threshold", "dtype"))
def _run(keys, num_particles, num_samples=None, resampling="systematic", ess_threshold=1.0, dtype=None):
    """Filter (and, with ``num_samples``, smoother) summaries for every key; smoothing fields are 0 without it."""
    ssm = to_ssm(MODEL, dtype)
    observations = jnp.asarray(OBSERVATIONS, dtype)
    actions = jnp.asarray(ACTIONS, dtype)

    def one(key):
        key_filter, key_smooth, key_mcmc, key_trace = jax.random.split(key, 4)
        # The exact smoother uses the filter's stored f(s_t^j, a_t), as the E-step runs it
        # (test_stored_transition_means_change_nothing checks them against evaluating f).
        result = bootstrap_particle_filter(
            key_filter, ssm, observations, actions, num_particles, resampling, ess_threshold,
            keep_transition_means=num_samples is not None,
        )
        mean, cov = particle_moments(result.particles, result.log_weights)
        if num_samples is None:
            # Filter-only runs skip compiling the smoothers.
            exact = mcmc = traced = jnp.zeros((2, T + 1, 2), dtype)
        else:
            exact = backward_simulation_smoother(key_smooth, ssm, result, actions, num_samples)
            # The mcmc kernel evaluates f itself, so both of the smoother's paths meet the RTS reference.
            without_means = result._replace(transition_means=None)
            mcmc = backward_simulation_smoother(key_mcmc, ssm, without_means, actions, num_samples, method="mcmc")
            traced = trace_ancestors(key_trace, result, num_samples)
        smooth_means, smooth_vars, smooth_cross = _sample_moments(exact)
        mcmc_means, mcmc_vars, _ = _sample_moments(mcmc)
        return Summary(
            result.log_likelihood,
            mean,
            jnp.diagonal(cov, axis1=-2, axis2=-1),
            smooth_means,
            smooth_vars,
            smooth_cross,
            mcmc_means,
            mcmc_vars,
            traced[:, -1].mean(axis=0),
            result.ess,
            result.resampled,
            result.ancestors,
        )

    return jax.vmap(one)(keys)


def _keys(seed, num=NUM_KEYS):
    return jax.random.split(jax.random.PRNGKey(seed), num)


def _summary64(seed, num_particles, **kwargs):
    with jax.enable_x64(True):
        return jax.tree.map(np.asarray, _run(_keys(seed), num_particles, dtype=jnp.float64, **kwargs))


@pytest.fixture(scope="module")
def systematic_1000():
    return _summary64(0, 1000, num_samples=100)


@pytest.fixture(scope="module")
def adaptive_1000():
    return _summary64(1, 1000, ess_threshold=0.5)


def assert_mc_close(estimates, exact, iid_sd, max_inflation, what):
    """Mean over keys within ``Z`` standard errors of ``exact``; the standard error itself bounded.

    Args:
      estimates: ``(K, ...)``, one per independent run.
      exact: ``(...)``.
      iid_sd: ``(...)`` standard error one run would have with i.i.d. draws from the exact posterior.
      max_inflation: bound on ``se / (iid_sd / sqrt(K))``: the filter's extra
        standard deviation, from its ESS (``sqrt(N / ESS)``) plus resampling noise.
    """
    k = estimates.shape[0]
    mean = estimates.mean(axis=0)
    se = estimates.std(axis=0, ddof=1) / np.sqrt(k)
    assert np.all(np.abs(mean - exact) <= Z * se), (
        f"{what}: worst |error| / se = {np.max(np.abs(mean - exact) / se):.2f} > {Z}"
    )
    inflation = se / (iid_sd / np.sqrt(k))
    assert np.all(inflation <= max_inflation), f"{what}: se is {inflation.max():.1f} x the i.i.d. one"


# ---------------------------------------------------------------------------
# Against the Kalman filter and RTS smoother


def test_reference_matches_direct_likelihood():
    from tests.reference import exact_log_likelihood

    assert REF.log_likelihood == pytest.approx(exact_log_likelihood(MODEL, OBSERVATIONS, ACTIONS), abs=1e-8)


def test_filtered_moments_match_kalman(systematic_1000):
    s = systematic_1000
    var = np.diagonal(REF.filt_covs, axis1=-2, axis2=-1)
    n = 1000
    assert_mc_close(s.filter_means, REF.filt_means, np.sqrt(var / n), 4.0, "filtered means")
    # Var of a sample variance of n Gaussian draws: 2 sigma^4 / n.
    assert_mc_close(s.filter_vars, var, np.sqrt(2 * var**2 / n), 4.0, "filtered variances")


def test_backward_simulation_matches_rts(systematic_1000):
    s = systematic_1000
    m = 100
    var = np.diagonal(REF.smooth_covs, axis1=-2, axis2=-1)
    assert_mc_close(s.smooth_means, REF.smooth_means, np.sqrt(var / m), 2.5, "smoothed means")
    assert_mc_close(s.smooth_vars, var, np.sqrt(2 * var**2 / m), 2.5, "smoothed variances")
    # The lag-one covariances test the backward kernel itself, not only the marginals;
    # Var of a sample covariance of m Gaussian pairs: (s_i^2 s_j^2 + c_ij^2) / m.
    iid = np.sqrt((var[1:, :, None] * var[:-1, None, :] + REF.smooth_cross**2) / m)
    assert_mc_close(s.smooth_cross, REF.smooth_cross, iid, 2.5, "smoothed lag-one covariances")


def test_traced_terminal_paths_match_final_filter(systematic_1000):
    var = np.diagonal(REF.filt_covs[-1])
    assert_mc_close(systematic_1000.traced_final_means, REF.filt_means[-1], np.sqrt(var / 100), 2.0, "traced s_T")


def test_mcmc_backward_kernel_matches_rts(systematic_1000):
    s = systematic_1000
    var = np.diagonal(REF.smooth_covs, axis1=-2, axis2=-1)
    assert_mc_close(s.mcmc_means, REF.smooth_means, np.sqrt(var / 100), 2.5, "mcmc smoothed means")
    assert_mc_close(s.mcmc_vars, var, np.sqrt(2 * var**2 / 100), 2.5, "mcmc smoothed variances")


def _bias_corrected_check(log_lik, exact):
    # log p^ is asymptotically N(log p - s^2 / 2, s^2) (Bérard, Del Moral & Doucet 2014), so
    # mean + var / 2 estimates log p; its standard error adds that of var / 2, s^2 / sqrt(2 (K-1)).
    k = log_lik.shape[0]
    var = log_lik.var(ddof=1)
    se = np.sqrt(var / k + var**2 / (2 * (k - 1)))
    corrected = log_lik.mean() + var / 2
    assert abs(corrected - exact) <= Z * se, f"bias-corrected log-likelihood off by {(corrected - exact) / se:.1f} se"


def test_log_likelihood_is_unbiased_and_converges(systematic_1000):
    exact = REF.log_likelihood
    _bias_corrected_check(systematic_1000.log_likelihood, exact)
    small = _summary64(3, 100)
    _bias_corrected_check(small.log_likelihood, exact)
    # RMSE shrinks like 1/sqrt(N): sqrt(10) ~ 3.2 from N = 100 to 1000; 2 leaves room for K = 64 noise.
    # The absolute bound is ~5 x the observed RMSE at N = 1000 (0.09).
    rmse_1000 = np.sqrt(np.mean((systematic_1000.log_likelihood - exact) ** 2))
    rmse_100 = np.sqrt(np.mean((small.log_likelihood - exact) ** 2))
    assert rmse_1000 < rmse_100 / 2
    assert rmse_1000 < 0.5


def _ratio_mean_and_se(log_lik, exact):
    r = np.exp(log_lik - exact)  # p^ / p, unbiased for 1
    return r.mean(), r.std(ddof=1) / np.sqrt(r.shape[0])


def test_adaptive_resampling_keeps_likelihood_unbiased(systematic_1000, adaptive_1000):
    exact = REF.log_likelihood
    fraction = adaptive_1000.resampled.mean()
    assert 0.1 < fraction < 0.9, "the test model must exercise both branches"
    # Where it did not resample, the ancestors are the identity.
    identity = np.all(adaptive_1000.ancestors == np.arange(1000), axis=-1)
    np.testing.assert_array_equal(identity, ~adaptive_1000.resampled)
    r_always, se_always = _ratio_mean_and_se(systematic_1000.log_likelihood, exact)
    r_adapt, se_adapt = _ratio_mean_and_se(adaptive_1000.log_likelihood, exact)
    assert abs(r_always - 1) <= Z * se_always
    assert abs(r_adapt - 1) <= Z * se_adapt
    assert abs(r_always - r_adapt) <= Z * np.hypot(se_always, se_adapt)
    _bias_corrected_check(adaptive_1000.log_likelihood, exact)
    var = np.diagonal(REF.filt_covs, axis1=-2, axis2=-1)
    assert_mc_close(adaptive_1000.filter_means, REF.filt_means, np.sqrt(var / 1000), 4.0, "adaptive means")


def test_multinomial_resampling_matches_kalman():
    # (Stratified resampling goes through the same dispatch; its unbiasedness is
    # tested in test_resampling.py. One scheme here keeps the compile count down.)
    s = _summary64(4, 1000, resampling="multinomial")
    _bias_corrected_check(s.log_likelihood, REF.log_likelihood)
    var = np.diagonal(REF.filt_covs, axis1=-2, axis2=-1)
    assert_mc_close(s.filter_means, REF.filt_means, np.sqrt(var / 1000), 4.0, "multinomial means")


def test_float32_matches_kalman():
    s = jax.tree.map(np.asarray, _run(_keys(5), 1000, num_samples=100, dtype=jnp.float32))
    assert s.filter_means.dtype == np.float32
    _bias_corrected_check(s.log_likelihood.astype(np.float64), REF.log_likelihood)
    var = np.diagonal(REF.smooth_covs, axis1=-2, axis2=-1)
    assert_mc_close(s.smooth_means, REF.smooth_means, np.sqrt(var / 100), 2.5, "float32 smoothed means")
    assert_mc_close(s.smooth_vars, var, np.sqrt(2 * var**2 / 100), 2.5, "float32 smoothed variances")
    assert_mc_close(s.mcmc_means, REF.smooth_means, np.sqrt(var / 100), 2.5, "float32 mcmc smoothed means")


def test_float64_dtypes(systematic_1000):
    assert systematic_1000.filter_means.dtype == np.float64
    assert systematic_1000.ancestors.dtype == np.int32


# ---------------------------------------------------------------------------
# Online filter, batching, custom observation densities


def _scalar_ssm(dtype=jnp.float32, obs_var=0.1):
    return GaussianSSM(
        lambda s, a: 0.9 * s + a,
        lambda s: s,
        0.2 * jnp.eye(1, dtype=dtype),
        obs_var * jnp.eye(1, dtype=dtype),
        jnp.zeros(1, dtype),
        jnp.eye(1, dtype=dtype),
    )


@jax.jit
def _offline_and_online(key, observations, actions):
    # Adaptive resampling exercises both branches of the resampling decision.
    ess_threshold = 0.5
    ssm = to_ssm(MODEL, jnp.float32)
    offline = bootstrap_particle_filter(key, ssm, observations, actions, 200, ess_threshold=ess_threshold)
    key_init, key_steps = jax.random.split(key)
    belief = pf_init(key_init, ssm, observations[0], 200)

    def _step(carry: ParticleBelief, inputs):
        """One online filter step."""
        key_t, action, observation = inputs
        carry = pf_step(key_t, ssm, carry, action, observation, ess_threshold=ess_threshold)
        return carry, carry

    step_keys = jax.random.split(key_steps, actions.shape[0])
    _, online = jax.lax.scan(_step, belief, (step_keys, actions, observations[1:]))
    return offline, belief, online


def test_online_steps_reproduce_offline_filter():
    obs, act = jnp.asarray(OBSERVATIONS, jnp.float32), jnp.asarray(ACTIONS, jnp.float32)
    offline, first, online = _offline_and_online(jax.random.PRNGKey(11), obs, act)
    assert 0 < int(offline.resampled.sum()) < T
    np.testing.assert_allclose(first.particles, offline.particles[0], rtol=1e-6)
    np.testing.assert_allclose(online.particles, offline.particles[1:], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(online.log_weights, offline.log_weights[1:], rtol=1e-5, atol=1e-5)


def test_vmap_over_trajectories_matches_one_by_one():
    ssm = to_ssm(MODEL, jnp.float32)
    rng = np.random.default_rng(0)
    obs = jnp.asarray(np.stack([simulate(rng, MODEL, ACTIONS)[1] for _ in range(3)]), jnp.float32)
    act = jnp.broadcast_to(jnp.asarray(ACTIONS, jnp.float32), (3,) + ACTIONS.shape)
    keys = _keys(12, 3)

    def one(key, o, a):
        key_filter, key_smooth = jax.random.split(key)
        result = bootstrap_particle_filter(key_filter, ssm, o, a, 64)
        return result.log_likelihood, backward_simulation_smoother(key_smooth, ssm, result, a, 5)

    batched = jax.jit(jax.vmap(one))(keys, obs, act)
    single = jax.jit(one)
    for b in range(3):
        ll, paths = single(keys[b], obs[b], act[b])
        np.testing.assert_allclose(batched[0][b], ll, rtol=1e-5)
        np.testing.assert_allclose(batched[1][b], paths, rtol=1e-5, atol=1e-5)
    assert batched[1].shape == (3, 5, T + 1, 2)


def _gaussian_log_prob(state, observation):
    c, d = jnp.asarray(MODEL.C, jnp.float32), jnp.asarray(MODEL.d, jnp.float32)
    return jax.scipy.stats.multivariate_normal.logpdf(observation, c @ state + d, jnp.asarray(MODEL.R, jnp.float32))


def test_custom_observation_log_prob_replaces_gaussian():
    ssm = to_ssm(MODEL, jnp.float32)
    obs = jnp.asarray(np.nan_to_num(OBSERVATIONS, nan=0.5), jnp.float32)
    obs = obs.at[4].set(jnp.nan)  # an all-NaN row also skips the custom update
    act = jnp.asarray(ACTIONS, jnp.float32)
    @jax.jit
    def run(key):
        default = bootstrap_particle_filter(key, ssm, obs, act, 300)
        custom = bootstrap_particle_filter(key, ssm, obs, act, 300, observation_log_prob=_gaussian_log_prob)
        return default, custom

    default, custom = run(jax.random.PRNGKey(13))
    np.testing.assert_allclose(custom.log_weights, default.log_weights, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(custom.log_likelihood, default.log_likelihood, rtol=1e-5)
    assert float(custom.log_likelihood_increments[4]) == 0.0
    np.testing.assert_allclose(custom.log_weights[4], -np.log(300.0), rtol=1e-6)


def test_custom_observations_of_any_shape():
    # A landmark-style observation: up to 3 detections (x, y) per step, NaN-padded.
    ssm = _scalar_ssm()._replace(observation_fn=None, observation_cov=jnp.zeros((0, 0)))
    rng = np.random.default_rng(1)
    detections = rng.normal(size=(T + 1, 3, 2)).astype(np.float32)
    detections[:, 2] = np.nan

    def log_prob(state, obs):
        present = ~jnp.isnan(obs[:, 0])
        lp = -0.5 * jnp.sum((jnp.nan_to_num(obs) - state[0]) ** 2, axis=-1) / 0.5
        return jnp.sum(jnp.where(present, lp, 0.0))

    @jax.jit
    def run(key):
        key_filter, key_init, key_step = jax.random.split(key, 3)
        result = bootstrap_particle_filter(
            key_filter, ssm, detections, jnp.zeros((T, 1)), 50, observation_log_prob=log_prob
        )
        belief = pf_init(key_init, ssm, detections[0], 50, observation_log_prob=log_prob)
        belief = pf_step(key_step, ssm, belief, jnp.zeros(1), detections[1], observation_log_prob=log_prob)
        return result, belief

    result, belief = run(jax.random.PRNGKey(0))
    assert result.particles.shape == (T + 1, 50, 1)
    assert np.all(np.isfinite(result.log_weights))
    assert belief.particles.shape == (50, 1)


# ---------------------------------------------------------------------------
# Degenerate weights


@functools.partial(jax.jit, static_argnames=("num_particles", "log_prob", "ess_threshold", "transition", "num_samples"))
def _scalar_run(observations, num_particles=100, log_prob=None, ess_threshold=1.0, transition=None, num_samples=None):
    """A 1-D filter run (and, with ``num_samples``, exact and mcmc smoothing and tracing)."""
    ssm = _scalar_ssm()
    if transition is not None:
        ssm = ssm._replace(transition_fn=transition)
    obs = jnp.asarray(observations, jnp.float32)[:, None]
    act = jnp.zeros((obs.shape[0] - 1, 1))
    key_filter, key_smooth, key_trace = jax.random.split(jax.random.PRNGKey(0), 3)
    result = bootstrap_particle_filter(
        key_filter, ssm, obs, act, num_particles, ess_threshold=ess_threshold, observation_log_prob=log_prob
    )
    if num_samples is None:
        return result
    return (
        result,
        backward_simulation_smoother(key_smooth, ssm, result, act, num_samples),
        backward_simulation_smoother(key_smooth, ssm, result, act, num_samples, method="mcmc"),
        trace_ancestors(key_trace, result, num_samples),
    )


def _assert_no_nan(result: ParticleFilterResult, skip=()):
    for name, value in result._asdict().items():
        if name not in skip and value is not None:  # transition_means is None unless kept
            assert not np.any(np.isnan(np.asarray(value, np.float64))), f"NaN in {name}"
    np.testing.assert_allclose(jax.nn.logsumexp(result.log_weights, axis=-1), 0.0, atol=1e-5)


def test_outlier_observation_keeps_finite_weights():
    # 3e4 observation standard deviations away: every density is tiny (log ~ -5e8)
    # but finite, so the max-subtracted weights pick the particle nearest to it.
    obs = np.zeros(6)
    obs[2] = 1e4
    result, smoothed, _, _ = _scalar_run(obs, ess_threshold=0.5, num_samples=10)  # compiled once with the next test
    assert np.all(np.isfinite(smoothed))
    _assert_no_nan(result)
    assert np.isfinite(float(result.log_likelihood)) and float(result.log_likelihood) < -1e6
    assert float(result.ess[2]) == pytest.approx(1.0, abs=1e-3)
    assert int(jnp.argmax(result.log_weights[2])) == int(jnp.argmax(result.particles[2, :, 0]))
    assert np.all(np.isfinite(result.log_likelihood_increments[3:]))


def _gated_log_prob(state, observation):
    # A data-association style gate: zero density beyond 3 units.
    inside = jnp.abs(observation[0] - state[0]) < 3.0
    return jnp.where(inside, -0.5 * (observation[0] - state[0]) ** 2 / 0.1, -jnp.inf)


def test_every_particle_rejected_skips_the_update():
    obs = np.zeros(6)
    obs[3] = 1e3
    result = _scalar_run(obs, log_prob=_gated_log_prob)
    _assert_no_nan(result)
    assert float(result.log_likelihood_increments[3]) == -np.inf
    assert float(result.log_likelihood) == -np.inf
    # Resampled before the step, so the kept weights are uniform.
    np.testing.assert_allclose(result.log_weights[3], -np.log(100.0), rtol=1e-6)
    assert np.all(np.isfinite(result.log_likelihood_increments[4:]))
    # Online, without resampling: the weights from before the update are kept.
    ssm = _scalar_ssm()
    belief = ParticleBelief(result.particles[2], result.log_weights[2])
    step = jax.jit(
        lambda b: pf_step(
            jax.random.PRNGKey(0), ssm, b, jnp.zeros(1), jnp.full(1, 1e3), ess_threshold=0.0,
            observation_log_prob=_gated_log_prob,
        )
    )
    after = step(belief)
    np.testing.assert_allclose(after.log_weights, result.log_weights[2], rtol=1e-6)


def test_nan_log_prob_gives_zero_weight():
    def log_prob(state, observation):
        return jnp.where(state[0] > 0.0, jnp.nan, -0.5 * (observation[0] - state[0]) ** 2)

    result = _scalar_run(np.zeros(6), log_prob=log_prob)
    _assert_no_nan(result)
    positive = np.asarray(result.particles[:, :, 0] > 0)
    assert np.all(np.asarray(result.log_weights)[positive] == -np.inf)
    # Zero-weight particles are never resampled.
    parents = np.take_along_axis(np.asarray(result.particles[:-1, :, 0]), np.asarray(result.ancestors), axis=1)
    assert np.all(parents <= 0.0)
    assert np.isfinite(float(result.log_likelihood))


def test_infinite_log_prob_particles_share_the_weight():
    def log_prob(state, observation):
        return jnp.where(state[0] > 1.0, jnp.inf, -0.5 * (observation[0] - state[0]) ** 2)

    result = _scalar_run(np.zeros(6), log_prob=log_prob, num_particles=200)
    _assert_no_nan(result)
    lw = np.asarray(result.log_weights[0])
    winners = np.asarray(result.particles[0, :, 0] > 1.0)
    assert 0 < winners.sum() < 200
    np.testing.assert_allclose(lw[winners], -np.log(winners.sum()), rtol=1e-6)
    assert np.all(lw[~winners] == -np.inf)
    assert float(result.log_likelihood_increments[0]) == np.inf


def _nan_above_one(s, a):
    return jnp.where(s[0] > 0.3, jnp.nan, 0.9 * s + a)


def test_nan_transition_is_excluded_from_filter_and_smoother():
    result, exact, mcmc, traced = _scalar_run(np.zeros(6), num_particles=200, transition=_nan_above_one, num_samples=20)
    _assert_no_nan(result, skip=("particles",))
    nan = np.isnan(np.asarray(result.particles[..., 0]))
    assert np.any(nan), "the test must produce NaN particles"
    assert np.all(np.asarray(result.log_weights)[nan] == -np.inf)
    for paths in (exact, mcmc, traced):
        assert np.all(np.isfinite(paths))


@functools.partial(jax.jit, static_argnames=("ess_threshold",))
def _stored_means_runs(ess_threshold):
    """The filter without and with kept means (f NaN above 0.3), and each smoother on both and on shifted means."""
    ssm = _scalar_ssm()._replace(transition_fn=_nan_above_one)
    obs = jnp.linspace(-0.5, 0.5, 6)[:, None]
    act = jnp.linspace(-0.2, 0.3, 5)[:, None]
    key_filter, key_smooth = jax.random.split(jax.random.PRNGKey(0))

    def run(keep):
        return bootstrap_particle_filter(key_filter, ssm, obs, act, 200, ess_threshold=ess_threshold,
                                         keep_transition_means=keep)

    plain, kept = run(False), run(True)
    shifted = kept._replace(transition_means=kept.transition_means + 0.5)
    paths = {
        method: [backward_simulation_smoother(key_smooth, ssm, run_, act, 20, method=method)
                 for run_ in (plain, kept, shifted)]
        for method in ("exact", "mcmc")
    }
    expected = jax.vmap(jax.vmap(_nan_above_one, in_axes=(0, None)))(kept.particles[:-1], act)
    return plain, kept, expected, paths


@pytest.mark.parametrize("ess_threshold", [0.5, 1.0])
def test_stored_transition_means_change_nothing(ess_threshold):
    """The kept means are f at the filter's particles, and both smoothers draw the same paths with them as without."""
    plain, kept, expected, paths = _stored_means_runs(ess_threshold)
    assert plain.transition_means is None
    np.testing.assert_allclose(kept.transition_means, expected, rtol=1e-6)  # NaN where f is NaN
    assert np.any(np.isnan(np.asarray(kept.transition_means))), "the test must store NaN means"
    np.testing.assert_allclose(plain.particles, kept.particles, rtol=1e-6, atol=1e-6)
    for method, (without, with_means, shifted) in paths.items():
        assert np.all(np.isfinite(with_means)), method
        np.testing.assert_allclose(without, with_means, rtol=1e-6, atol=1e-6, err_msg=method)
        # The smoother uses the stored means: shifted ones change its draws.
        assert not np.allclose(with_means, shifted), method


def test_single_particle():
    obs = np.array([0.3, -0.2, 0.5, 0.1])
    result, exact, mcmc, traced = _scalar_run(obs, num_particles=1, num_samples=4)
    _assert_no_nan(result)
    assert np.all(np.asarray(result.log_weights) == 0.0)
    assert np.all(np.asarray(result.ancestors) == 0)
    np.testing.assert_allclose(result.ess, 1.0)
    path = np.asarray(result.particles[:, 0, 0])
    expected = stats.norm.logpdf(obs, loc=path, scale=np.sqrt(0.1)).sum()
    assert float(result.log_likelihood) == pytest.approx(expected, rel=1e-5)
    for paths in (exact, mcmc, traced):
        np.testing.assert_array_equal(paths, jnp.broadcast_to(result.particles[:, 0], (4, 4, 1)))


def test_trace_ancestors_follows_the_genealogy():
    result, _, _, paths = _scalar_run(np.linspace(-1, 1, 6), ess_threshold=0.5, num_samples=10)
    paths = np.asarray(paths)
    particles, ancestors = np.asarray(result.particles[..., 0]), np.asarray(result.ancestors)
    for path in paths[..., 0]:
        (i,) = np.flatnonzero(particles[-1] == path[-1])
        for t in range(len(path) - 2, -1, -1):
            i = ancestors[t, i]
            assert particles[t, i] == path[t]
    every = np.asarray(jax.jit(ancestral_paths)(result))
    assert every.shape == (100, 6, 1)
    np.testing.assert_array_equal(every[:, -1], np.asarray(result.particles[-1]))


# ---------------------------------------------------------------------------
# Bad input


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"num_particles": 0}, "num_particles"),
        ({"num_particles": 2.5}, "num_particles"),
        ({"resampling": "residual"}, "resampling"),
        ({"ess_threshold": 1.5}, "ess_threshold"),
        ({"observations": np.zeros((T, 2))}, "observations"),
        ({"observations": np.zeros((T + 1, 3))}, "observations"),
        ({"actions": np.zeros(T)}, "actions"),
        ({"observations": np.full((T + 1, 2), -np.inf)}, r"observations\[0, 0\] is inf"),
        ({"actions": np.full((T, 1), np.nan)}, r"actions must be finite"),
        ({"observation_log_prob": 3}, "observation_log_prob"),
        ({"observation_log_prob": lambda s, o: s}, "observation_log_prob"),
        ({"keep_transition_means": 1}, "keep_transition_means must be a bool"),
    ],
)
def test_filter_bad_arguments_raise_naming_them(kwargs, match):
    args = {
        "observations": np.zeros((T + 1, 2)),
        "actions": np.zeros((T, 1)),
        "num_particles": 10,
    }
    args.update(kwargs)
    ssm = to_ssm(MODEL, jnp.float32)
    with pytest.raises(ValueError, match=match):
        # The checks run at trace time, so tracing alone (no compile) must raise.
        jax.eval_shape(lambda key: bootstrap_particle_filter(key, ssm, **args), jax.random.PRNGKey(0))


def test_smoother_and_online_bad_arguments_raise_naming_them():
    ssm = to_ssm(MODEL, jnp.float32)
    key = jax.random.PRNGKey(0)
    result = jax.eval_shape(
        lambda k: bootstrap_particle_filter(k, ssm, np.zeros((T + 1, 2)), np.zeros((T, 1)), 8), key
    )
    act = jnp.zeros((T, 1))
    belief = ParticleBelief(jnp.zeros((8, 2)), jnp.zeros(8))
    short = result._replace(ancestors=jax.ShapeDtypeStruct((T - 1, 8), jnp.int32))
    wrong_means = result._replace(transition_means=jax.ShapeDtypeStruct((T, 8, 3), jnp.float32))
    zero_action, nan_action, inf_reading = jnp.zeros(1), jnp.full(1, jnp.nan), jnp.array([jnp.inf, 0.0])
    wrong_belief = belief._replace(log_weights=jnp.zeros(3))
    cases = [
        ("num_samples", result, lambda r: backward_simulation_smoother(key, ssm, r, act, 0)),
        ("actions", result, lambda r: backward_simulation_smoother(key, ssm, r, jnp.zeros((T - 1, 1)), 4)),
        ("method", result, lambda r: backward_simulation_smoother(key, ssm, r, act, 4, method="fast")),
        (r"transition_means must have shape \(T, N, D\)", wrong_means,
         lambda r: backward_simulation_smoother(key, ssm, r, act, 4)),
        ("filter_result", short, lambda r: trace_ancestors(key, r, 4)),
        ("num_samples", result, lambda r: trace_ancestors(key, r, -1)),
        ("belief", None, lambda _: pf_step(key, ssm, wrong_belief, jnp.zeros(1), jnp.zeros(2))),
        ("observation", None, lambda _: pf_step(key, ssm, belief, jnp.zeros(1), jnp.zeros(3))),
        ("action", None, lambda _: pf_step(key, ssm, belief, jnp.zeros((1, 1)), jnp.zeros(2))),
        ("num_particles", None, lambda _: pf_init(key, ssm, jnp.zeros(2), 0)),
        ("ess_threshold", None, lambda _: pf_step(key, ssm, belief, jnp.zeros(1), jnp.zeros(2), ess_threshold=-0.1)),
        # Values are checked where they are known (arrays made outside the trace): an
        # infinite reading, a NaN action.
        (r"observation\[0\] is inf", None, lambda _: pf_step(key, ssm, belief, zero_action, inf_reading)),
        (r"action must be finite", None, lambda _: pf_step(key, ssm, belief, nan_action, jnp.zeros(2))),
    ]
    for match, arg, call in cases:
        with pytest.raises(ValueError, match=match):
            jax.eval_shape(call, arg)

"""Fault injection: glitched observations through the filters' outlier gate (``outlier_threshold``).

The glitches are those of issue 18 on the occluded cart-pole's true model
(``Q = 1e-6 I``, ``R = 1e-4 I``, so one reading of 100 is ``1e4`` standard
deviations off): one observation set to 100 and one coordinate of another set
to -50. References are independent: the same filter with the glitched rows
replaced by NaN (what the gate promises), a float64 NumPy Kalman filter that
skips the gated steps (``tests/reference.py``), a float64 run of the same
filter, and exact Kalman moments for the particle filter's Monte Carlo
checks.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import envs
from embrl_jax import (
    GaussianBelief,
    GaussianPosterior,
    backward_simulation_smoother,
    bootstrap_particle_filter,
    ekf_init,
    ekf_step,
    extended_kalman_filter,
    extended_kalman_smoother,
    pf_init,
    pf_step,
    rts_smoother,
    sample_trajectory,
)
from embrl_jax.filters import online
from embrl_jax.filters.particle import ParticleBelief, particle_moments
from tests import reference

GATE = 25.0  # d^2 ~ chi^2_2 on a clean cart-pole reading: P(d^2 > 25) = exp(-12.5) = 3.7e-6
CARTPOLE = envs.make("occluded_cartpole").true_ssm()
T = 40
NUM_TRAJ = 8
GLITCH_ALL, GLITCH_ONE = 5, 20  # o_5 = (100, 100); o_20[1] = -50


def _cartpole_batch():
    """``NUM_TRAJ`` zero-action trajectories of the true model: clean and glitched observations ``(B, T+1, 2)``."""
    actions = jnp.zeros((NUM_TRAJ, T, 1))
    keys = jax.random.split(jax.random.key(0), NUM_TRAJ)
    clean = jax.vmap(lambda k, a: sample_trajectory(k, CARTPOLE, a).observations)(keys, actions)
    glitched = clean.at[:, GLITCH_ALL].set(100.0).at[:, GLITCH_ONE, 1].set(-50.0)
    missing = clean.at[:, GLITCH_ALL].set(jnp.nan).at[:, GLITCH_ONE].set(jnp.nan)
    return actions, clean, glitched, missing


ACTIONS, CLEAN, GLITCHED, MISSING = _cartpole_batch()

_eks = jax.jit(jax.vmap(lambda o, a: extended_kalman_smoother(CARTPOLE, o, a)))
_eks_gated = jax.jit(jax.vmap(lambda o, a: extended_kalman_smoother(CARTPOLE, o, a, outlier_threshold=GATE)))
_ekf = jax.jit(jax.vmap(lambda o, a: extended_kalman_filter(CARTPOLE, o, a)))
_ekf_gated = jax.jit(jax.vmap(lambda o, a: extended_kalman_filter(CARTPOLE, o, a, outlier_threshold=GATE)))


def _all_finite(tree) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree.leaves(tree))


# ---------------------------------------------------------------------------
# EKF / EKS on the glitched cart-pole


def test_without_gate_an_early_glitch_makes_the_eks_nan_everywhere():
    # Today's documented behaviour (issue 18): with R = 1e-4 I the EKF trusts the
    # reading of 100 almost fully, its angular-velocity estimate jumps, the
    # cart-pole dynamics overflow a few steps later, and the smoother carries the
    # NaN back to t = 0. Measured on 64 of 64 trajectories for a glitch at step 5
    # of 30; a glitch in the last step leaves no time to overflow (64 of 64 finite).
    post = _eks(GLITCHED, ACTIONS)
    filt = _ekf(GLITCHED, ACTIONS)
    assert np.all(np.isfinite(np.asarray(filt.means[:, :GLITCH_ALL])))  # the filter before the glitch
    assert not np.any(np.isfinite(np.asarray(post.means)))  # every smoothed mean, before the glitch too
    assert not np.any(np.isfinite(np.asarray(post.covs)))


def test_gated_eks_on_glitches_equals_eks_with_the_glitches_missing():
    gated = _eks_gated(GLITCHED, ACTIONS)
    missing = _eks(MISSING, ACTIONS)
    assert _all_finite(gated)
    np.testing.assert_array_equal(gated.num_gated, 2)
    # A gated row goes through the NaN row's arithmetic, so the two agree to round-off.
    # They are two programs, which XLA:CPU may round differently: bit for bit with its
    # MLIR emitters, within 5.2e-7 absolute with the older ones the tests compile
    # with (tests/compiling.py), on means of O(0.01-1).
    for name in ("means", "covs", "cross_covs", "log_likelihood"):
        np.testing.assert_allclose(getattr(gated, name), getattr(missing, name), rtol=1e-5, atol=2e-6, err_msg=name)
    filt = _ekf_gated(GLITCHED, ACTIONS)
    expected = np.zeros((NUM_TRAJ, T + 1), bool)
    expected[:, [GLITCH_ALL, GLITCH_ONE]] = True
    np.testing.assert_array_equal(filt.gated, expected)


def test_gate_leaves_clean_cartpole_data_alone():
    # On the well-specified model no clean step of the 8 x 41 is gated (expected
    # false gates: 328 * 3.7e-6 = 1e-3), so the gated smoother is the textbook one.
    gated = _eks_gated(CLEAN, ACTIONS)
    plain = _eks(CLEAN, ACTIONS)
    np.testing.assert_array_equal(gated.num_gated, 0)
    for name in ("means", "covs", "cross_covs", "log_likelihood"):  # to round-off, as above
        np.testing.assert_allclose(getattr(gated, name), getattr(plain, name), rtol=1e-5, atol=2e-6, err_msg=name)
    np.testing.assert_array_equal(plain.num_gated, 0)


# ---------------------------------------------------------------------------
# Linear-Gaussian: against the float64 NumPy Kalman filter

T_LIN = 12
CHI2_9999 = float(stats.chi2.ppf(0.9999, df=2))


def _linear_problem(seed):
    rng = np.random.default_rng(seed)
    model = reference.random_linear_model(rng, state_dim=3, obs_dim=2, action_dim=1)
    actions = rng.normal(size=(T_LIN, 1))
    _, observations = reference.simulate(rng, model, actions)
    observations[7, 0] = np.nan  # a partly observed row: the gate measures the observed sub-vector
    return model, observations, actions


@functools.partial(jax.jit, static_argnames="threshold")
def _linear_filter_smoother(model: reference.LinearModel, observations, actions, threshold):
    """EKF and RTS on the linear model given as arrays (one compilation per threshold, not per model)."""
    filt = extended_kalman_filter(reference.to_ssm(model), observations, actions, outlier_threshold=threshold)
    return filt, rts_smoother(filt)


def _assert_matches_reference(model, observations, actions, expected_observations, threshold):
    ref = reference.kalman_reference(model, expected_observations, actions)
    filt, post = _linear_filter_smoother(model, observations, actions, threshold)
    reference.assert_matches_kalman(filt, post, ref)
    return filt, post


@pytest.mark.parametrize("seed", [0, 1])
def test_gate_without_outliers_is_the_textbook_filter(x64, seed):
    # The chi-square 99.99% quantile (18.4 for 2 entries): no clean step of these
    # two fixed trajectories comes near it, so the gate changes nothing.
    model, observations, actions = _linear_problem(seed)
    plain, _ = _linear_filter_smoother(model, observations, actions, None)
    filt, post = _assert_matches_reference(model, observations, actions, observations, CHI2_9999)
    assert int(filt.num_gated) == 0 and int(post.num_gated) == 0 and int(plain.num_gated) == 0
    for a, b in zip(filt[:7], plain[:7]):
        np.testing.assert_array_equal(a, b)  # the same arithmetic: bit for bit


@pytest.mark.parametrize("seed", [0, 1])
def test_gated_glitch_equals_numpy_kalman_skipping_it(x64, seed):
    model, observations, actions = _linear_problem(seed)
    glitched = observations.copy()
    glitched[3] += 1e3  # both entries
    glitched[7, 1] -= 1e3  # the observed entry of the partly observed row
    expected = glitched.copy()
    expected[[3, 7]] = np.nan
    filt, post = _assert_matches_reference(model, glitched, actions, expected, GATE)
    assert np.flatnonzero(np.asarray(filt.gated)).tolist() == [3, 7]
    assert int(post.num_gated) == 2


def test_gate_treats_an_infinite_reading_as_missing(x64):
    model, observations, actions = _linear_problem(0)
    glitched = observations.copy()
    glitched[5, 0] = np.inf  # d^2 = inf (or NaN): gated, not propagated
    expected = glitched.copy()
    expected[5] = np.nan
    filt, _ = _assert_matches_reference(model, glitched, actions, expected, GATE)
    assert np.flatnonzero(np.asarray(filt.gated)).tolist() == [5]


@pytest.mark.parametrize("seed", [0, 1])
def test_gate_decision_matches_numpy_mahalanobis_distance(x64, seed):
    # A threshold that gates clean steps too (P(chi^2_2 > 2) = 37%) tests the distance
    # itself at every step, including after earlier gated steps changed the predictions.
    model, observations, actions = _linear_problem(seed)
    expected, gated = reference.gated_observations(model, observations, actions, 2.0)
    assert 2 <= gated.sum() <= T_LIN - 2  # the test is not vacuous
    filt, _ = _assert_matches_reference(model, observations, actions, expected, 2.0)
    np.testing.assert_array_equal(filt.gated, gated)


# ---------------------------------------------------------------------------
# Long horizon, tiny noise, float32


def test_long_horizon_float32_cartpole_is_psd_and_close_to_float64():
    horizon = 5000
    with jax.enable_x64(True):
        ssm64 = envs.make("occluded_cartpole").true_ssm()
        actions64 = jnp.zeros((horizon, 1))
        observations = np.asarray(sample_trajectory(jax.random.key(3), ssm64, actions64).observations, np.float32)
        post64 = jax.jit(lambda o, a: extended_kalman_smoother(ssm64, o, a))(observations.astype(np.float64), actions64)
        means64 = np.asarray(post64.means)
    run = jax.jit(lambda o, a: extended_kalman_smoother(CARTPOLE, o, a, outlier_threshold=GATE))
    post = run(observations, jnp.zeros((horizon, 1)))
    assert post.means.dtype == jnp.float32
    assert _all_finite(post)
    covs = np.asarray(post.covs, np.float64)
    np.testing.assert_array_equal(covs, np.swapaxes(covs, -1, -2))
    # PSD up to float32 round-off of the largest entry (eps * |P|max ~ 1e-7 * |P|).
    assert np.min(np.linalg.eigvalsh(covs)) >= -1e-6 * np.max(np.abs(covs))
    # The issue measured 2e-4 between float32 and float64; 1e-3 leaves room for the platform.
    error = np.max(np.abs(np.asarray(post.means, np.float64) - means64))
    assert error <= 1e-3, error
    # The gate on clean data: 5001 * 3.7e-6 = 0.02 false gates expected.
    assert int(post.num_gated) == 0


# ---------------------------------------------------------------------------
# Particle filter under a 1e4-sigma outlier (linear model: exact moments)

N_PARTICLES = 512
N_KEYS = 32
N_SMOOTHED = 16
T_PF = 15
PF_GLITCH = 7
Z = 4.5  # as tests/filters/test_particle.py
_rng = np.random.default_rng(11)
PF_MODEL = reference.random_linear_model(_rng, state_dim=2, obs_dim=2, action_dim=1)
PF_ACTIONS = _rng.normal(size=(T_PF, 1))
_, PF_CLEAN = reference.simulate(_rng, PF_MODEL, PF_ACTIONS)
PF_GLITCHED = PF_CLEAN.copy()
PF_GLITCHED[PF_GLITCH] += 1e4 * np.sqrt(np.diag(PF_MODEL.R))
PF_MISSING = PF_CLEAN.copy()
PF_MISSING[PF_GLITCH] = np.nan
PF_SSM = reference.to_ssm(PF_MODEL, jnp.float32)


@jax.jit
def _pf_runs(keys, observations):
    """Without and with the gate, per key: the filter result, filtered means and smoothed paths."""

    def one(key, threshold):
        key_filter, key_smooth = jax.random.split(key)
        result = bootstrap_particle_filter(
            key_filter, PF_SSM, observations, PF_ACTIONS, N_PARTICLES, outlier_threshold=threshold
        )
        paths = backward_simulation_smoother(key_smooth, PF_SSM, result, PF_ACTIONS, N_SMOOTHED)
        return result, particle_moments(result.particles, result.log_weights)[0], paths

    return jax.vmap(lambda k: one(k, None))(keys), jax.vmap(lambda k: one(k, GATE))(keys)


@pytest.fixture(scope="module")
def pf_runs():
    keys = jax.random.split(jax.random.key(4), N_KEYS)
    data = {"glitched": PF_GLITCHED, "clean": PF_CLEAN}
    return {name: _pf_runs(keys, jnp.asarray(obs, jnp.float32)) for name, obs in data.items()}


@functools.partial(jax.jit, static_argnames="threshold")
def _pf_on_linear(key, model: reference.LinearModel, observations, actions, threshold):
    return bootstrap_particle_filter(key, reference.to_ssm(model), observations, actions, 256,
                                     ess_threshold=0.1, outlier_threshold=threshold)


@pytest.mark.parametrize("seed", [0, 1])
def test_particle_gate_decision_matches_numpy_mahalanobis_distance(x64, seed):
    # The particle gate (embrl_jax/filters/particle/filter.py) against NumPy on the filter's own
    # particles: at step t the predictive moments are the mixture's over g(s_t^i) with the weights
    # before the update (uniform at t = 0 and after a resampling, else w_{t-1}), S adds R, and the
    # reading is gated iff d^2 > threshold over its observed entries. The threshold of the Kalman
    # test above gates clean steps too; resampling only below ESS = N/10 leaves uneven weights
    # before most updates (with uniform ones the weights would not be tested).
    model, observations, actions = _linear_problem(seed)
    result = _pf_on_linear(jax.random.key(seed), model, jnp.asarray(observations), jnp.asarray(actions), 2.0)
    particles, log_w = np.asarray(result.particles), np.asarray(result.log_weights)
    resampled = np.asarray(result.resampled)
    expected = []
    for t in range(T_LIN + 1):
        n = particles.shape[1]
        v = np.full(n, 1.0 / n) if t == 0 or resampled[t - 1] else np.exp(log_w[t - 1])
        g = particles[t] @ model.C.T + model.d
        mean = v @ g
        observed = ~np.isnan(observations[t])
        centered = (g - mean)[:, observed]
        cov = (v[:, None] * centered).T @ centered + model.R[np.ix_(observed, observed)]
        innovation = observations[t][observed] - mean[observed]
        expected.append(innovation @ np.linalg.solve(cov, innovation) > 2.0)
    expected = np.array(expected)
    assert 2 <= expected.sum() <= T_LIN - 2 and not resampled.all()  # not vacuous
    np.testing.assert_array_equal(np.asarray(result.gated), expected)


@pytest.mark.parametrize("gate", [False, True])
def test_particle_filter_under_outlier_stays_finite_and_normalized(pf_runs, gate):
    result, means, paths = pf_runs["glitched"][int(gate)]
    assert _all_finite((result.particles, result.log_weights, means, paths, result.log_likelihood))
    # Normalized: logsumexp = 0 to float32 round-off over N = 512 terms.
    np.testing.assert_allclose(jax.nn.logsumexp(result.log_weights, axis=-1), 0.0, atol=1e-5)
    assert paths.shape == (N_KEYS, N_SMOOTHED, T_PF + 1, 2)
    increments = np.asarray(result.log_likelihood_increments[:, PF_GLITCH])
    if gate:
        np.testing.assert_array_equal(result.gated[:, PF_GLITCH], True)
        np.testing.assert_array_equal(result.num_gated, 1)  # no clean step gated
        np.testing.assert_array_equal(increments, 0.0)  # a missing step adds nothing
    else:
        assert not np.any(result.gated) and np.all(result.num_gated == 0)
        assert np.all(increments < -1e6)  # the outlier's (finite) log-density: -(1e4)^2 / 2 per entry


def test_gated_particle_filter_near_the_glitch_matches_the_missing_row_kalman_answer(pf_runs):
    ref_missing = reference.kalman_reference(PF_MODEL, PF_MISSING, PF_ACTIONS)
    ref_clean = reference.kalman_reference(PF_MODEL, PF_CLEAN, PF_ACTIONS)
    steps = slice(PF_GLITCH, PF_GLITCH + 3)
    _, gated_means, _ = pf_runs["glitched"][1]
    _, clean_means, _ = pf_runs["clean"][1]
    _, ungated_means, _ = pf_runs["glitched"][0]
    gated_means = np.asarray(gated_means[:, steps], np.float64)
    exact = ref_missing.filt_means[steps]
    sd = np.sqrt(np.diagonal(ref_missing.filt_covs[steps], axis1=-2, axis2=-1))
    # Monte Carlo tolerance (tests/filters/test_particle.py): the mean over keys within
    # Z standard errors of the exact filtered mean of the data with the glitch missing.
    se = gated_means.std(axis=0, ddof=1) / np.sqrt(N_KEYS)
    assert np.all(np.abs(gated_means.mean(axis=0) - exact) <= Z * se)
    assert np.all(se <= 4.0 * sd / np.sqrt(N_PARTICLES * N_KEYS))  # and se is not loose
    # Close to the clean-data run: within 3 posterior standard deviations (the
    # glitch's one observation is all that separates them) ...
    clean = np.asarray(clean_means[:, steps]).mean(axis=0)
    assert np.all(np.abs(gated_means.mean(axis=0) - clean) <= 3.0 * sd)
    np.testing.assert_allclose(clean, ref_clean.filt_means[steps], atol=float(3.0 * sd.max()))
    # ... per key too (measured: at most 0.15 sd at the glitch), where the ungated
    # filter puts all weight on the particle nearest the outlier (ESS 1) and its
    # mean is that particle, 2.0-4.0 sd from the answer on the 32 keys.
    def deviation(m):
        return np.max(np.abs(np.asarray(m[:, PF_GLITCH]) - exact[0]) / sd[0], axis=-1)

    assert np.all(deviation(pf_runs["glitched"][1][1]) <= 0.5)
    np.testing.assert_allclose(pf_runs["glitched"][0][0].ess[:, PF_GLITCH], 1.0, rtol=1e-3)
    assert np.all(deviation(ungated_means) >= 1.0)


# ---------------------------------------------------------------------------
# Online filters reproduce the offline gated filters


def _online_run(flt: online.OnlineFilter, keys, observations, actions):
    def _step(belief, inputs):
        """One online step."""
        key, action, observation = inputs
        belief = flt.step(key, belief, action, observation)
        return belief, belief

    first = flt.init(keys[0], observations[0])
    _, beliefs = jax.lax.scan(_step, first, (keys[1:], actions, observations[1:]))
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, beliefs)


_ekf_init = jax.jit(lambda o: ekf_init(CARTPOLE, o, outlier_threshold=GATE))
_ekf_step = jax.jit(lambda b, a, o: ekf_step(CARTPOLE, b, a, o, outlier_threshold=GATE))
_pf_init = jax.jit(lambda k, o: pf_init(k, PF_SSM, o, N_PARTICLES, outlier_threshold=GATE))
_pf_step = jax.jit(lambda k, b, a, o: pf_step(k, PF_SSM, b, a, o, outlier_threshold=GATE))


def test_online_ekf_reproduces_offline_gated_filter():
    flt = online.ekf(CARTPOLE, outlier_threshold=GATE)
    keys = jnp.zeros((T + 1, 2), jnp.uint32)  # unused by the EKF
    beliefs = jax.jit(lambda o, a: _online_run(flt, keys, o, a))(GLITCHED[0], ACTIONS[0])
    filt = _ekf_gated(GLITCHED, ACTIONS)
    # The same step function in the same order: float32 round-off.
    np.testing.assert_allclose(beliefs.mean, filt.means[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(beliefs.cov, filt.covs[0], rtol=1e-5, atol=1e-9)
    # ekf_init / ekf_step directly, at the glitch: the belief is the prediction.
    belief = _ekf_init(GLITCHED[0, 0])
    for t in range(GLITCH_ALL):
        belief = _ekf_step(belief, ACTIONS[0, t], GLITCHED[0, t + 1])
    np.testing.assert_allclose(belief.mean, filt.predicted_means[0, GLITCH_ALL - 1], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(belief.cov, filt.predicted_covs[0, GLITCH_ALL - 1], rtol=1e-5, atol=1e-9)


def test_online_particle_reproduces_offline_gated_filter():
    key = jax.random.key(6)
    key_init, key_steps = jax.random.split(key)  # the offline filter's key schedule (particle/filter.py)
    keys = jnp.concatenate([key_init[None], jax.random.split(key_steps, T_PF)])
    flt = online.particle(PF_SSM, N_PARTICLES, outlier_threshold=GATE)
    observations = jnp.asarray(PF_GLITCHED, jnp.float32)
    beliefs = jax.jit(lambda o: _online_run(flt, keys, o, PF_ACTIONS))(observations)
    result = jax.jit(
        lambda o: bootstrap_particle_filter(key, PF_SSM, o, PF_ACTIONS, N_PARTICLES, outlier_threshold=GATE)
    )(observations)
    assert bool(result.gated[PF_GLITCH])
    np.testing.assert_allclose(beliefs.particles, result.particles, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(beliefs.log_weights, result.log_weights, rtol=1e-5, atol=1e-5)
    # pf_init / pf_step directly: one step onto the glitch keeps the prior weights.
    belief = _pf_init(keys[0], observations[0])
    for t in range(PF_GLITCH):
        belief = _pf_step(keys[t + 1], belief, PF_ACTIONS[t], observations[t + 1])
    np.testing.assert_allclose(belief.log_weights, -np.log(N_PARTICLES), rtol=1e-6)  # resampled, not reweighted


# ---------------------------------------------------------------------------
# Results and bad options


def test_posterior_built_from_four_fields_counts_zero_and_mixes_with_a_smoothed_one():
    # The EM E-step builds the filtered candidate this way and selects with tree.map(where).
    post = _eks_gated(GLITCHED, ACTIONS)
    filt = GaussianPosterior(post.means, post.covs, post.cross_covs, post.log_likelihood)
    assert int(filt.num_gated) == 0
    mixed = jax.tree.map(lambda s, f: jnp.where(True, s, f), post, filt)
    np.testing.assert_array_equal(mixed.num_gated, 2)


BAD = [0.0, -1.0, float("nan"), float("inf"), True, "25", jnp.asarray(25.0)]


@pytest.mark.parametrize("value", BAD, ids=repr)
def test_bad_outlier_threshold_raises_naming_it(value):
    obs, acts = CLEAN[0], ACTIONS[0]
    belief = GaussianBelief(CARTPOLE.init_mean, CARTPOLE.init_cov)
    pf_obs = jnp.asarray(PF_CLEAN, jnp.float32)
    calls = [
        lambda: extended_kalman_filter(CARTPOLE, obs, acts, outlier_threshold=value),
        lambda: extended_kalman_smoother(CARTPOLE, obs, acts, outlier_threshold=value),
        lambda: ekf_init(CARTPOLE, obs[0], outlier_threshold=value),
        lambda: ekf_step(CARTPOLE, belief, acts[0], obs[1], outlier_threshold=value),
        lambda: online.ekf(CARTPOLE, outlier_threshold=value),
        lambda: bootstrap_particle_filter(jax.random.key(0), PF_SSM, pf_obs, PF_ACTIONS, 8, outlier_threshold=value),
        lambda: pf_init(jax.random.key(0), PF_SSM, pf_obs[0], 8, outlier_threshold=value),
        lambda: online.particle(PF_SSM, 8, outlier_threshold=value),
    ]
    for call in calls:
        with pytest.raises(ValueError, match="outlier_threshold must be None or a finite number > 0"):
            call()


def test_particle_gate_with_custom_density_raises():
    log_prob = lambda state, observation: -jnp.sum((observation - state) ** 2)
    pf_obs = jnp.asarray(PF_CLEAN, jnp.float32)
    belief = ParticleBelief(jnp.zeros((8, 2)), jnp.full(8, -np.log(8.0), jnp.float32))
    calls = [
        lambda: bootstrap_particle_filter(
            jax.random.key(0), PF_SSM, pf_obs, PF_ACTIONS, 8, observation_log_prob=log_prob, outlier_threshold=GATE
        ),
        lambda: pf_init(jax.random.key(0), PF_SSM, pf_obs[0], 8, observation_log_prob=log_prob, outlier_threshold=GATE),
        lambda: pf_step(
            jax.random.key(0), PF_SSM, belief, PF_ACTIONS[0], pf_obs[1], observation_log_prob=log_prob,
            outlier_threshold=GATE,
        ),
        lambda: online.particle(PF_SSM, 8, observation_log_prob=log_prob, outlier_threshold=GATE),
    ]
    for call in calls:
        with pytest.raises(ValueError, match="outlier_threshold .*not supported with a custom observation_log_prob"):
            call()


def test_threshold_under_jit_must_be_static():
    with pytest.raises(ValueError, match="outlier_threshold must be None or a finite number > 0"):
        jax.jit(lambda c: extended_kalman_filter(CARTPOLE, CLEAN[0], ACTIONS[0], outlier_threshold=c)).trace(25.0)

"""EKF / EKS against the float64 NumPy Kalman reference, online filter, robustness, bad input."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from embrl_jax import (
    GaussianBelief,
    GaussianSSM,
    ekf_init,
    ekf_step,
    extended_kalman_filter,
    extended_kalman_smoother,
    sample_trajectory,
)
from tests import reference

T = 12


def _linear_problem(seed, state_dim=3, obs_dim=2, action_dim=1, missing=True):
    rng = np.random.default_rng(seed)
    model = reference.random_linear_model(rng, state_dim, obs_dim, action_dim)
    actions = rng.normal(size=(T, action_dim))
    _, observations = reference.simulate(rng, model, actions)
    if missing:
        observations[4] = np.nan  # a whole row: prediction only
        observations[7, 0] = np.nan  # one entry: update with the observed sub-vector
    return model, observations, actions


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_filter_and_smoother_match_numpy_reference(x64, seed):
    model, observations, actions = _linear_problem(seed)
    ref = reference.kalman_reference(model, observations, actions)
    ssm = reference.to_ssm(model)
    filt = jax.jit(lambda o, a: extended_kalman_filter(ssm, o, a))(observations, actions)
    post = jax.jit(lambda o, a: extended_kalman_smoother(ssm, o, a))(observations, actions)
    reference.assert_matches_kalman(filt, post, ref)
    np.testing.assert_allclose(filt.log_likelihood, ref.log_likelihood, rtol=1e-6)


def test_log_likelihood_matches_joint_gaussian(x64):
    # Independent of any recursion: the stacked observations are jointly Gaussian.
    model, observations, actions = _linear_problem(3)
    exact = reference.exact_log_likelihood(model, observations, actions)
    filt = extended_kalman_filter(reference.to_ssm(model), observations, actions)
    np.testing.assert_allclose(filt.log_likelihood, exact, rtol=1e-6)


def test_larger_state_uses_the_loop_path(x64):
    # D = 10 > linalg.SMALL_DIM exercises the fori_loop branch of every factor and solve.
    model, observations, actions = _linear_problem(4, state_dim=10, obs_dim=3, action_dim=2)
    ref = reference.kalman_reference(model, observations, actions)
    post = extended_kalman_smoother(reference.to_ssm(model), observations, actions)
    np.testing.assert_allclose(post.means, ref.smooth_means, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(post.covs, ref.smooth_covs, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(post.cross_covs, ref.smooth_cross, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(post.log_likelihood, ref.log_likelihood, rtol=1e-6)


def _pendulum_ssm(dtype=jnp.float32, q=1e-2, r=1e-1):
    dt = 0.05

    def f(s, a):
        return jnp.stack([s[0] + dt * s[1], s[1] + dt * (9.8 * jnp.sin(s[0]) + a[0])])

    return GaussianSSM(
        transition_fn=f,
        observation_fn=lambda s: jnp.stack([jnp.sin(s[0]), jnp.cos(s[0])]),
        transition_cov=q * jnp.eye(2, dtype=dtype),
        observation_cov=r * jnp.eye(2, dtype=dtype),
        init_mean=jnp.array([0.3, 0.0], dtype),
        init_cov=0.1 * jnp.eye(2, dtype=dtype),
    )


def test_online_steps_reproduce_offline_filter():
    ssm = _pendulum_ssm()
    actions = 0.5 * jnp.sin(jnp.arange(T, dtype=jnp.float32))[:, None]
    traj = sample_trajectory(jax.random.key(0), ssm, actions)
    observations = traj.observations.at[5].set(jnp.nan)

    @jax.jit
    def online(observations, actions):
        def _step(belief, inputs):
            """One online filter step."""
            belief = ekf_step(ssm, belief, *inputs)
            return belief, belief

        b0 = ekf_init(ssm, observations[0])
        _, beliefs = jax.lax.scan(_step, b0, (actions, observations[1:]))
        return jnp.concatenate([b0.mean[None], beliefs.mean]), jnp.concatenate([b0.cov[None], beliefs.cov])

    means, covs = online(observations, actions)
    filt = jax.jit(lambda o, a: extended_kalman_filter(ssm, o, a))(observations, actions)
    # Same arithmetic in the same order: agreement to float32 round-off.
    np.testing.assert_allclose(means, filt.means, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(covs, filt.covs, rtol=1e-5, atol=1e-7)


def test_vmap_over_trajectories_matches_loop():
    ssm = _pendulum_ssm()
    actions = jnp.zeros((4, T, 1))
    keys = jax.random.split(jax.random.key(1), 4)
    obs = jax.vmap(lambda k, a: sample_trajectory(k, ssm, a).observations)(keys, actions)
    smooth = jax.jit(jax.vmap(lambda o, a: extended_kalman_smoother(ssm, o, a)))
    batched = smooth(obs, actions)
    single = extended_kalman_smoother(ssm, obs[2], actions[2])
    np.testing.assert_allclose(batched.means[2], single.means, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(batched.log_likelihood[2], single.log_likelihood, rtol=1e-5)


def _is_sym_psd(covs, tol):
    covs = np.asarray(covs, np.float64)
    sym = np.max(np.abs(covs - np.swapaxes(covs, -1, -2)))
    min_eig = np.min(np.linalg.eigvalsh(covs))
    scale = np.max(np.abs(covs))
    return sym == 0.0 and min_eig >= -tol * scale


def test_long_low_noise_float32_is_finite_and_psd():
    # The occluded cart-pole regime: Q = 1e-6 I, R = 1e-4 I, only positions observed.
    dt, horizon = 0.02, 5000

    def f(s, a):
        x, th, xd, thd = s
        thdd = 9.8 * jnp.sin(th) - 0.5 * jnp.cos(th) * a[0]
        return jnp.stack([x + dt * xd, th + dt * thd, xd + dt * a[0], thd + dt * thdd])

    ssm = GaussianSSM(
        transition_fn=f,
        observation_fn=lambda s: s[:2],
        transition_cov=1e-6 * jnp.eye(4),
        observation_cov=1e-4 * jnp.eye(2),
        init_mean=jnp.zeros(4),
        init_cov=1e-2 * jnp.eye(4),
    )
    key_traj, key_act = jax.random.split(jax.random.key(2))
    # A stabilizing feedback is not needed: small random forces and a short dt keep
    # the state bounded enough to exercise the numerics over many steps.
    actions = 0.1 * jax.random.normal(key_act, (horizon, 1))
    states = jnp.zeros((horizon + 1, 4)).at[:, 1].set(0.05 * jnp.sin(0.01 * jnp.arange(horizon + 1)))
    obs = states[:, :2] + 1e-2 * jax.random.normal(key_traj, (horizon + 1, 2))
    post = jax.jit(lambda o, a: extended_kalman_smoother(ssm, o, a))(obs, actions)
    filt = jax.jit(lambda o, a: extended_kalman_filter(ssm, o, a))(obs, actions)
    for arr in jax.tree.leaves((post, filt)):
        assert np.all(np.isfinite(np.asarray(arr))), "non-finite output"
    assert _is_sym_psd(filt.covs, 1e-5)
    assert _is_sym_psd(post.covs, 1e-5)
    assert filt.means.dtype == jnp.float32


@pytest.fixture(scope="module")
def lin_ssm():
    model, observations, actions = _linear_problem(0, missing=False)
    return reference.to_ssm(model, jnp.float32), observations, actions


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda s, o, a: (s, o[:, :1], a), r"observations must have shape \(T\+1, 2\).*got \(13, 1\)"),
        (lambda s, o, a: (s, o, a[:-1]), r"observations must have one more time step than actions"),
        (lambda s, o, a: (s, o, a[:, 0]), r"actions must have shape \(T, A\)"),
        (lambda s, o, a: (s._replace(transition_cov=jnp.eye(2)), o, a), r"transition_cov must have shape \(3, 3\)"),
        (lambda s, o, a: (s._replace(observation_cov=jnp.ones((2, 3))), o, a), "observation_cov must be a square"),
        (lambda s, o, a: (s._replace(init_cov=-jnp.eye(3)), o, a), "init_cov must be positive semi-definite"),
        (lambda s, o, a: (s._replace(init_mean=jnp.zeros((3, 1))), o, a), r"init_mean must have shape \(D,\)"),
        (lambda s, o, a: (s, o, jnp.zeros((T, 4))), r"transition_fn must map state \(3,\) and action \(4,\)"),
        (
            lambda s, o, a: (s._replace(observation_fn=lambda x: x), o, a),
            r"observation_fn must map state \(3,\) to \(2,\)",
        ),
    ],
)
def test_bad_input_raises_value_error_naming_the_argument(lin_ssm, change, message):
    ssm, observations, actions = change(*lin_ssm)
    for fn in (extended_kalman_filter, extended_kalman_smoother):
        with pytest.raises(ValueError, match=message):
            jax.jit(functools.partial(fn, ssm)).trace(observations, actions)


def test_online_bad_input(lin_ssm):
    ssm, observations, _ = lin_ssm
    belief = ekf_init(ssm, observations[0])
    with pytest.raises(ValueError, match=r"observation must have shape \(2,\)"):
        ekf_step(ssm, belief, jnp.zeros(1), jnp.zeros(3))
    with pytest.raises(ValueError, match="belief must have mean"):
        ekf_step(ssm, GaussianBelief(jnp.zeros(2), jnp.eye(2)), jnp.zeros(1), jnp.zeros(2))


def test_infinite_readings_and_non_finite_actions_are_errors_outside_jit(lin_ssm):
    # A NaN reading is "missing" (docs/design.md); an infinite one is a fault that would
    # turn every estimate into NaN, so the public functions refuse it unless an
    # outlier_threshold gates it (tests/filters/test_outliers.py runs that case).
    ssm, observations, actions = lin_ssm
    observations, actions = jnp.asarray(observations), jnp.asarray(actions)
    inf_reading = observations.at[4, 1].set(jnp.inf)
    nan_action = actions.at[2, 0].set(jnp.nan)
    belief = ekf_init(ssm, observations[0])
    cases = [
        (lambda: extended_kalman_filter(ssm, inf_reading, actions), r"observations\[4, 1\] is inf \(1 bad entry\)"),
        (lambda: extended_kalman_smoother(ssm, inf_reading.at[0, 0].set(-jnp.inf), actions), r"observations\[0, 0\] is inf \(2 bad"),
        (lambda: extended_kalman_smoother(ssm, observations, nan_action), r"actions must be finite: actions\[2, 0\] is NaN"),
        (lambda: ekf_init(ssm, inf_reading[4]), r"observation must be finite or NaN: observation\[1\] is inf"),
        (lambda: ekf_step(ssm, belief, nan_action[2], observations[1]), r"action must be finite: action\[0\] is NaN"),
    ]
    for call, message in cases:
        with pytest.raises(ValueError, match=message):
            call()
    # Under jit the values are unknown: nothing is checked (the outlier gate or the
    # EM batch guard handle what reaches a compiled program).
    jax.jit(functools.partial(extended_kalman_filter, ssm)).trace(inf_reading, actions)

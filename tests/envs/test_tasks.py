"""Every registered task: rollouts, sampling against ``true_ssm()``, and a reward a controller can earn.

One jitted function per task computes everything (batched rollouts of a
random and a hand-written policy through one scan, initial-state draws,
transition draws from one state, observation residuals), so each task
compiles once.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import envs
from embrl_jax.ssm import check_ssm
from embrl_jax.rollout import rollout
from embrl_jax.task import POMDP, check_task
from tests.envs import _controllers
from tests.envs._stats import assert_better, assert_gaussian_moments

NUM_SAMPLES = 4000  # Monte Carlo draws per moment check
NUM_EPISODES = 64  # rollouts per policy: random cart-pole returns are heavy-tailed (sd 73 over 64 episodes), and 16 left the 5-SE margin to chance


def cartpole_lqr_gain(env) -> np.ndarray:
    """Discrete LQR gain ``K`` (4,) for ``a = -K s``, from the cart-pole linearized by hand.

    At upright rest ``x_ddot = (F - m g theta) / M`` and ``theta_ddot = ((M + m)
    g theta - F) / (M l)`` with ``F = force_coef a``; the zero-order-hold
    discretization over ``dt`` comes from one matrix exponential.
    """
    cart, pole, length, g = env.cart_mass, env.pole_mass, env.pole_length, env.gravity
    a = np.zeros((4, 4))
    a[0, 2] = a[1, 3] = 1.0
    a[2, 1] = -pole * g / cart
    a[3, 1] = (cart + pole) * g / (cart * length)
    b = np.array([[0.0], [0.0], [env.force_coef / cart], [-env.force_coef / (cart * length)]])
    block = np.zeros((5, 5))
    block[:4, :4], block[:4, 4:] = a, b
    discrete = scipy.linalg.expm(block * env.dt)
    a_d, b_d = discrete[:4, :4], discrete[:4, 4:]
    cost_s, cost_a = np.diag([1.0, 10.0, 0.1, 0.1]), np.eye(1)
    p = scipy.linalg.solve_discrete_are(a_d, b_d, cost_s, cost_a)
    return np.linalg.solve(cost_a + b_d.T @ p @ b_d, b_d.T @ p @ a_d)[0]


def controller(name, env):
    if name == "occluded_cartpole":
        return _controllers.occluded_cartpole(env, cartpole_lqr_gain(env))
    return getattr(_controllers, name)(env)


def make_stats_fn(name):
    """The one jitted function of a task: ``key -> dict`` of arrays."""
    env = envs.make(name)
    policy = controller(name, env)
    low, high = jnp.asarray(env.action_low), jnp.asarray(env.action_high)
    landmarks = name == "landmark_nav"

    def random_policy(key, observation, t):
        del observation, t
        return jax.random.uniform(key, low.shape, minval=low, maxval=high)

    def stats(key):
        k_roll, k_init, k_act, k_trans, k_obs = jax.random.split(key, 5)

        def _episode(k, use_controller):
            """One rollout of the controller or of uniformly random actions (one compiled scan for both)."""

            def _act(k_act, state, t):
                return jnp.where(use_controller, policy(k_act, state, t), random_policy(k_act, state, t))

            return rollout(k, env, _act, state_feedback=True)

        is_controller = jnp.arange(2 * NUM_EPISODES) >= NUM_EPISODES
        both = jax.vmap(_episode)(jax.random.split(k_roll, 2 * NUM_EPISODES), is_controller)
        rand = jax.tree.map(lambda x: x[:NUM_EPISODES], both)
        ctrl_returns = both.rewards[NUM_EPISODES:].sum(-1)
        inits = jax.vmap(env.init)(jax.random.split(k_init, NUM_SAMPLES))
        # A typical state: midway along a random rollout.
        state = rand.states[0, env.horizon // 2]
        action = jax.random.uniform(k_act, low.shape, minval=low, maxval=high)
        nexts = jax.vmap(lambda k: env.transition(k, state, action))(jax.random.split(k_trans, NUM_SAMPLES))
        out = dict(
            rollout=rand,
            controller_returns=ctrl_returns,
            inits=inits,
            state=state,
            action=action,
            nexts=nexts,
            expected_next=env.true_ssm().transition_fn(state, action),
        )
        obs_keys = jax.random.split(k_obs, NUM_SAMPLES)
        if landmarks:
            # At the start pose several landmarks are in view.
            obs_state = env.init_mean
            obs, ids = jax.vmap(lambda k: env.detect(k, obs_state))(obs_keys)
            out.update(
                detections=obs, ids=ids, truth=env.landmarks_in_body_frame(obs_state), visible=env.visible(obs_state)
            )
        else:
            out["residuals"] = jax.vmap(lambda k: env.observe(k, state) - env.observation_fn(state))(obs_keys)
        return out

    return env, jax.jit(stats)


@pytest.fixture(scope="module", params=envs.names())
def task(request):
    """``(name, env, stats(key0), stats(key0) again, stats(key1))`` for one task."""
    name = request.param
    env, stats = make_stats_fn(name)
    key0, key1 = jax.random.PRNGKey(0), jax.random.PRNGKey(1)
    first = jax.tree.map(np.asarray, stats(key0))
    again = jax.tree.map(np.asarray, stats(key0))
    other = jax.tree.map(np.asarray, stats(key1))
    return name, env, first, again, other


def test_implements_protocol(task):
    name, env, *_ = task
    assert isinstance(env, POMDP)
    check_task(env)
    ssm = env.true_ssm()
    check_ssm(ssm, action_dim=env.action_dim)
    assert ssm.transition_fn == env.transition_mean
    np.testing.assert_array_equal(ssm.init_mean, env.init_mean)
    np.testing.assert_array_equal(ssm.init_cov, env.init_cov)
    np.testing.assert_array_equal(ssm.observation_cov, env.observation_cov)
    assert hash(env) == hash(envs.make(name)) and env == envs.make(name)


def test_rollouts_finite_shaped_and_deterministic(task):
    name, env, first, again, other = task
    traj = first["rollout"]
    horizon, batch = env.horizon, NUM_EPISODES
    assert traj.states.shape == (batch, horizon + 1, env.state_dim)
    assert traj.observations.shape == (batch, horizon + 1, *env.obs_shape)
    assert traj.actions.shape == (batch, horizon, env.action_dim)
    assert traj.rewards.shape == (batch, horizon)
    assert np.all(np.isfinite(traj.states)) and np.all(np.isfinite(traj.rewards))
    assert np.all(traj.actions >= env.action_low) and np.all(traj.actions <= env.action_high)
    if name == "landmark_nav":
        # Padding rows are all-NaN; detections are finite.
        rows_nan = np.isnan(traj.observations)
        assert np.all(rows_nan.all(-1) == rows_nan.any(-1))
        assert np.any(~rows_nan)
    else:
        assert np.all(np.isfinite(traj.observations))
    for a, b in zip(first["rollout"], again["rollout"]):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(first["rollout"].states, other["rollout"].states)


def test_initial_states_match_init_distribution(task):
    _, env, first, *_ = task
    assert_gaussian_moments(first["inits"], env.init_mean, env.init_cov, "init")


def test_transitions_match_true_ssm(task):
    _, env, first, *_ = task
    expected = first["expected_next"]
    assert_gaussian_moments(first["nexts"], expected, env.transition_cov, "transition")


def test_observation_noise_matches_observation_cov(task):
    name, env, first, *_ = task
    if name != "landmark_nav":
        residuals = first["residuals"]
        assert residuals.shape == (NUM_SAMPLES, env.obs_dim)
        assert_gaussian_moments(residuals, np.zeros(env.obs_dim), env.observation_cov, "observation")
        return
    # Landmark detections: each row is its (hidden) landmark's body-frame position plus N(0, obs_noise I).
    ids, detections = first["ids"], first["detections"]
    present = ids >= 0
    assert np.all(np.isnan(detections[~present])) and np.all(np.isfinite(detections[present]))
    residuals = detections[present] - first["truth"][ids[present]]
    assert_gaussian_moments(residuals, np.zeros(2), env.obs_noise * np.eye(2), "landmark detection")
    # Only visible landmarks are detected, at most once each, each with probability detection_prob.
    visible = first["visible"]
    assert visible[ids[present]].all()
    for row in ids:
        assert len(set(row[row >= 0])) == int(np.sum(row >= 0))
    num_visible = int(visible.sum())
    assert 1 <= num_visible <= env.max_detections
    trials = NUM_SAMPLES * num_visible
    rate = present.sum() / trials
    p = env.detection_prob
    assert abs(rate - p) <= 5 * np.sqrt(p * (1 - p) / trials)


def test_controller_beats_random(task):
    name, _, first, *_ = task
    assert_better(first["controller_returns"], first["rollout"].rewards.sum(-1), name)

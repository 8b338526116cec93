"""Running a policy on the true POMDP through an online filter (paper §V-E).

The policy acts on the filter's belief mean ``mu_t = E[s_t | o_{0:t},
a_{0:t-1}]``: an EKF (EK-EMBRL) or a bootstrap particle filter (P-EMBRL, TSR)
run on the learned model; the OR baseline acts on the raw observation.
Exploration during data collection adds Gaussian action noise (the paper's
``N(0, 0.2 I)``: a covariance, so a standard deviation of ``sqrt(0.2)``);
evaluation uses the deterministic policy.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from embrl_jax.filters.kalman import ekf_init, ekf_step
from embrl_jax.filters.particle import particle_moments, pf_init, pf_step
from embrl_jax.ssm import GaussianSSM

ESTIMATORS = ("ekf", "pf", "none")


class Execution(NamedTuple):
    """One episode on the true system."""

    states: jax.Array  # (T+1, D) true states
    observations: jax.Array  # (T+1, *obs_shape)
    actions: jax.Array  # (T, A) applied (clipped) actions
    rewards: jax.Array  # (T,) true rewards
    beliefs: jax.Array  # (T+1, X) what the policy saw: belief means (X = D) or observations (X = O)


def _belief_mean(estimator: str, belief, observation):
    if estimator == "ekf":
        return belief.mean
    if estimator == "pf":
        return particle_moments(belief.particles[None], belief.log_weights[None])[0][0]
    return observation


def run_policy(
    key: jax.Array,
    env,
    act_fn: Callable[[jax.Array], jax.Array],
    estimator: str,
    ssm: GaussianSSM | None = None,
    *,
    num_particles: int = 256,
    exploration_cov: float = 0.0,
    horizon: int | None = None,
) -> Execution:
    """Runs ``act_fn`` on ``env`` for one episode, through an online filter.

    Args:
      key: PRNG key.
      env: the true task (``init``, ``transition``, ``observe``, ``reward``,
        ``action_low``, ``action_high``, ``horizon``, optionally
        ``observation_log_prob``).
      act_fn: ``x (X,) -> a (A,)``, the (deterministic) policy.
      estimator: ``"ekf"``, ``"pf"`` or ``"none"`` (act on observations).
      ssm: the model the filter runs on (unused with ``"none"``).
      num_particles: particles of the online PF.
      exploration_cov: variance of the Gaussian action noise (0: none).
      horizon: episode length; default ``env.horizon``.

    Returns:
      ``Execution``.
    """
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    if estimator != "none" and ssm is None:
        raise ValueError(f"estimator {estimator!r} needs the ssm its filter runs on")
    horizon = int(env.horizon if horizon is None else horizon)
    obs_log_prob = getattr(env, "observation_log_prob", None)
    low, high = jnp.asarray(env.action_low), jnp.asarray(env.action_high)
    key_init, key_obs, key_filter, key_steps = jax.random.split(key, 4)
    state0 = env.init(key_init)
    obs0 = env.observe(key_obs, state0)
    if estimator == "ekf":
        belief0 = ekf_init(ssm, obs0)
    elif estimator == "pf":
        belief0 = pf_init(key_filter, ssm, obs0, num_particles, observation_log_prob=obs_log_prob)
    else:
        belief0 = obs0

    def _step(carry, key_t):
        """Acts on the belief mean, steps the true system, updates the belief."""
        state, belief, obs = carry
        key_noise, key_trans, key_observe, key_pf = jax.random.split(key_t, 4)
        x = _belief_mean(estimator, belief, obs)
        action = act_fn(x)
        noise = jnp.sqrt(exploration_cov) * jax.random.normal(key_noise, action.shape, action.dtype)
        action = jnp.clip(action + noise, low, high).astype(state.dtype)
        nxt = env.transition(key_trans, state, action)
        nxt_obs = env.observe(key_observe, nxt)
        reward = env.reward(state, action, nxt)
        if estimator == "ekf":
            belief = ekf_step(ssm, belief, action, nxt_obs)
        elif estimator == "pf":
            belief = pf_step(key_pf, ssm, belief, action, nxt_obs, observation_log_prob=obs_log_prob)
        else:
            belief = nxt_obs
        return (nxt, belief, nxt_obs), (nxt, nxt_obs, action, reward, _belief_mean(estimator, belief, nxt_obs))

    _, (states, observations, actions, rewards, beliefs) = jax.lax.scan(
        _step, (state0, belief0, obs0), jax.random.split(key_steps, horizon)
    )
    belief_mean0 = _belief_mean(estimator, belief0, obs0)
    return Execution(
        states=jnp.concatenate([state0[None], states]),
        observations=jnp.concatenate([obs0[None], observations]),
        actions=actions,
        rewards=rewards,
        beliefs=jnp.concatenate([belief_mean0[None], beliefs]),
    )

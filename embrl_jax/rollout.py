"""Running a policy on the true POMDP through an online filter (paper §V-E).

``run_policy`` is the one loop that runs a policy on a true system: every
data collection, evaluation and reference rollout in the library goes
through it. The policy acts on what an ``OnlineFilter`` makes of the
observations so far: the belief mean of an EKF (EK-EMBRL) or of a bootstrap
particle filter (P-EMBRL, TSR) run on the learned model, or the raw
observation (OR, and memoryless controllers). Exploration during data
collection adds Gaussian action noise (the paper's ``N(0, 0.2 I)``: a
covariance, so a standard deviation of ``sqrt(0.2)``; see ``explore``);
evaluation uses the deterministic policy.

A task whose episodes end early (``task.ends_early``) ends them: once
``terminal(s_{t+1})`` holds, the remaining steps are not simulated. The
arrays keep their length ``T`` and the execution carries a
``transition_mask`` (``embrl_jax.task``): after the end the state and the
belief stay where they were, observations are NaN, actions and rewards 0,
so an episode's return counts only the steps before it ended.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from embrl_jax.filters import online
from embrl_jax.ssm import where_step
from embrl_jax.task import POMDP, TaskTrajectory, check_task, ends_early

PolicyFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]
"""``policy_fn(key, x, t) -> action (A,)``: ``x`` is what the filter's
summary gives (or the true state ``s_t`` with ``state_feedback=True``), ``t``
the time index as an int32 scalar."""


class Execution(NamedTuple):
    """One episode on the true system: a ``TaskTrajectory`` plus what the policy saw."""

    states: jax.Array  # (T+1, D) true states
    observations: jax.Array  # (T+1, *obs_shape)
    actions: jax.Array  # (T, A) applied (clipped) actions
    rewards: jax.Array  # (T,) true rewards r(s_t, a_t, s_{t+1})
    beliefs: jax.Array  # (T+1, X) the filter's summary after each observation (belief means, or observations)
    transition_mask: jax.Array | None = None  # (T,) bool, the steps that happened (None: a task that never ends early)

    def trajectory(self) -> TaskTrajectory:
        """The episode without the beliefs."""
        return TaskTrajectory(self.states, self.observations, self.actions, self.rewards, self.transition_mask)


class _Carry(NamedTuple):
    """Carry of ``run_policy``'s scan."""

    state: jax.Array  # (D,) s_t
    belief: object  # the filter's belief after o_t
    running: jax.Array | None = None  # () bool, the episode has not ended (None: it never ends early)


def explore(act_fn: Callable[[jax.Array], jax.Array], exploration_cov: float) -> PolicyFn:
    """A ``PolicyFn`` that adds ``N(0, exploration_cov I)`` noise to a deterministic ``act_fn(x) -> (A,)``."""
    scale = jnp.sqrt(exploration_cov)

    def policy_fn(key, x, t):
        del t
        action = act_fn(x)
        return action + scale * jax.random.normal(key, action.shape, action.dtype)

    return policy_fn


def run_policy(
    key: jax.Array,
    env: POMDP,
    policy_fn: PolicyFn,
    online_filter: online.OnlineFilter | None = None,
    *,
    horizon: int | None = None,
    state_feedback: bool = False,
) -> Execution:
    """Runs ``policy_fn`` on ``env`` for one episode through ``online_filter`` (one ``lax.scan``).

    At each step ``t = 0..T-1``: ``a_t = clip(policy_fn(key_t, x_t, t))``
    with ``x_t = summary(b_t)`` (or ``s_t``), ``s_{t+1} = env.transition(.,
    s_t, a_t)``, ``o_{t+1} = env.observe(., s_{t+1})``, ``r_t =
    env.reward(s_t, a_t, s_{t+1})``, ``b_{t+1} = step(., b_t, a_t,
    o_{t+1})``. For a task whose episodes end early, the steps after
    ``terminal(s_{t+1})`` are not taken (module docstring). Pure and
    jittable; ``jax.vmap`` it over keys for a batch.

    Args:
      key: PRNG key.
      env: the true task.
      policy_fn: ``policy_fn(key, x, t) -> (A,)``.
      online_filter: the estimator the policy acts through; default
        ``online.observations()`` (act on the raw observation).
      horizon: ``T``; default ``env.horizon``.
      state_feedback: give ``policy_fn`` the true state instead of the
        filter's summary (oracle controllers, references, tests).

    Returns:
      ``Execution``; actions are recorded as applied (clipped); with a
      ``transition_mask`` where the task's episodes end early.

    Raises:
      ValueError: when ``env`` does not implement the protocol, ``horizon <
        1`` or ``policy_fn`` returns an action of the wrong shape (at trace time).

    >>> import jax, envs
    >>> env = envs.make("pendulum", horizon=5)
    >>> ex = run_policy(jax.random.key(0), env, lambda k, x, t: -x[:1], online.ekf(env.true_ssm()))
    >>> ex.states.shape, ex.actions.shape, ex.beliefs.shape  # beliefs: the EKF's means
    ((6, 2), (5, 1), (6, 2))
    """
    check_task(env)
    online_filter = online.observations() if online_filter is None else online_filter
    horizon = int(env.horizon if horizon is None else horizon)
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    act_dim = int(env.action_dim)
    low, high = jnp.asarray(env.action_low), jnp.asarray(env.action_high)
    key_init, key_obs, key_filter, key_steps = jax.random.split(key, 4)
    state0 = env.init(key_init)
    obs0 = env.observe(key_obs, state0)
    belief0 = online_filter.init(key_filter, obs0)

    def _step(carry: _Carry, inputs):
        """Acts on the belief summary, steps the true system, updates the belief."""
        key_t, t = inputs
        key_policy, key_trans, key_observe, key_update = jax.random.split(key_t, 4)
        x = carry.state if state_feedback else online_filter.summary(carry.belief)
        action = jnp.asarray(policy_fn(key_policy, x, t))
        if action.shape != (act_dim,):
            raise ValueError(
                f"policy_fn must return an action of shape (action_dim,) = ({act_dim},), got {action.shape}"
            )
        action = jnp.clip(action, low, high).astype(carry.state.dtype)
        nxt = env.transition(key_trans, carry.state, action)
        nxt_obs = env.observe(key_observe, nxt)
        reward = env.reward(carry.state, action, nxt)
        belief = online_filter.step(key_update, carry.belief, action, nxt_obs)
        if carry.running is None:
            return _Carry(nxt, belief), (nxt, nxt_obs, action, reward, online_filter.summary(belief), None)
        # After the end: nothing moves, nothing is observed, nothing is earned (the step's values are dropped).
        ran = carry.running
        nxt, belief = where_step(ran, (nxt, belief), (carry.state, carry.belief))
        missing = jnp.full_like(nxt_obs, jnp.nan) if jnp.issubdtype(nxt_obs.dtype, jnp.inexact) else nxt_obs
        nxt_obs = jnp.where(ran, nxt_obs, missing)
        action = jnp.where(ran, action, jnp.zeros_like(action))
        reward = jnp.where(ran, reward, jnp.zeros_like(reward))
        running = ran & ~jnp.asarray(env.terminal(nxt), bool)
        return _Carry(nxt, belief, running), (nxt, nxt_obs, action, reward, online_filter.summary(belief), ran)

    running0 = jnp.asarray(True) if ends_early(env) else None
    steps = (jax.random.split(key_steps, horizon), jnp.arange(horizon, dtype=jnp.int32))
    _, (states, observations, actions, rewards, beliefs, mask) = jax.lax.scan(
        _step, _Carry(state0, belief0, running0), steps
    )
    return Execution(
        states=jnp.concatenate([state0[None], states]),
        observations=jnp.concatenate([obs0[None], observations]),
        actions=actions,
        rewards=rewards,
        beliefs=jnp.concatenate([online_filter.summary(belief0)[None], beliefs]),
        transition_mask=mask,
    )


def rollout(
    key: jax.Array,
    env: POMDP,
    policy_fn: PolicyFn,
    *,
    horizon: int | None = None,
    state_feedback: bool = False,
) -> TaskTrajectory:
    """``run_policy`` without a filter, as a ``TaskTrajectory``: the policy sees ``o_t`` (or ``s_t``).

    >>> import jax, envs
    >>> env = envs.make("pendulum", horizon=5)
    >>> traj = rollout(jax.random.key(0), env, lambda k, o, t: -o[:1])
    >>> traj.states.shape, traj.actions.shape, traj.rewards.shape
    ((6, 2), (5, 1), (5,))
    """
    return run_policy(key, env, policy_fn, horizon=horizon, state_feedback=state_feedback).trajectory()


def random_rollouts(env: POMDP, key: jax.Array, num_episodes: int) -> TaskTrajectory:
    """``num_episodes`` episodes of uniformly random actions on the true system (a batched ``TaskTrajectory``)."""
    low, high = jnp.asarray(env.action_low), jnp.asarray(env.action_high)
    policy = lambda k, o, t: jax.random.uniform(k, low.shape, minval=low, maxval=high)
    return jax.vmap(lambda k: rollout(k, env, policy))(jax.random.split(key, num_episodes))


def random_return(env: POMDP, key: jax.Array, num_episodes: int = 32) -> jax.Array:
    """Mean return of uniformly random actions on the true system (the normalization's zero)."""
    return jnp.mean(jnp.sum(random_rollouts(env, key, num_episodes).rewards, axis=-1))

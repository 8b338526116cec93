"""The DreamerV3 training loop as one jittable function: ``make_dreamer_trainer(env, config)``.

Each outer step (one ``lax.scan`` iteration)::

    collect trajectories_per_step episodes on the true system with
        rollout.run_policy: the RSSM posterior is the online filter
        (rssm_filter), the actor samples from its distribution on the
        posterior state (exploration by the policy itself)
    add them to the replay buffer (whole episodes as arrays)
    make the updates the train ratio has accumulated: floor(env_steps *
        train_ratio / (batch_size * batch_length)) minus those already made
    evaluate the actor's mean action through the posterior for eval_episodes

Actions live in ``[-1, 1]`` for the networks and replay; the environment
receives them mapped affinely onto ``[action_low, action_high]``.

``Metrics`` (``embrl_jax.train.Metrics``) per outer step: ``env_steps`` real
steps so far; ``eval_return`` the mean evaluation return; ``model_error``
and ``estimation_error`` NaN (DreamerV3 has no state-space model or state
estimate to compare with the true state); ``elbo`` the negative world-model
loss (``rec + rew + con + dyn + 0.1 rep``, a scaled and free-nats-clipped
negative ELBO), averaged over the outer step's updates (NaN without
updates); ``accept_rate`` 1.0 (every update is applied); ``ppo_return`` the
mean imagined lambda-return ``R_0`` from the posterior states of the
replayed batches (value-bootstrapped after 15 imagined steps), averaged over
the updates; ``wm_rec``, ``wm_reward``, ``wm_continue``, ``wm_dyn``,
``wm_rep``, ``policy_entropy`` and ``action_std`` the world model's loss
terms and the policy's entropy and std on imagined states
(``agent.LossInfo``), averaged over the updates (NaN without updates); ``eval_abs_action`` and
``eval_saturation`` of the evaluation episodes' actions.

Replay (``DreamerConfig.replay``): ``sample_steps`` cuts ``batch_length``-step
chunks from random steps (v1's forced ``is_first``), ``sample_episodes``
replays whole episodes from their true start.
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from embrl_jax import buffer as replay
from embrl_jax.dreamer import agent as dreamer_agent
from embrl_jax.dreamer import networks as nets
from embrl_jax.dreamer.config import DreamerConfig
from embrl_jax.filters.online import OnlineFilter
from embrl_jax.metrics import Metrics, action_diagnostics
from embrl_jax.rollout import run_policy
from embrl_jax.task import check_task, ends_early, obs_shape


class Episode(NamedTuple):
    """One episode as stored in replay (``docs/design.md``'s layout)."""

    observations: jax.Array  # (T+1, O)
    actions: jax.Array  # (T, A) the actor's actions (sampled, then clipped to [-1, 1])
    rewards: jax.Array  # (T,) r(s_t, a_t, s_{t+1})
    # (T,) bool, the steps that happened, where the task's episodes end early (``embrl_jax.task``); else None
    transition_mask: jax.Array | None = None


class DreamerState(NamedTuple):
    """Everything carried between outer steps (a pytree of arrays)."""

    agent: dreamer_agent.AgentState
    buffer: replay.ReplayBuffer  # of Episode
    key: jax.Array
    env_steps: jax.Array  # () int32 real environment steps so far
    updates: jax.Array  # () int32 updates made so far
    outer_step: jax.Array  # () int32 outer steps taken (the run folders check checkpoints by it)


class DreamerTrainer(NamedTuple):
    """DreamerV3 for one task and config, as pure functions (integer arguments are static)."""

    init: Callable[[jax.Array], DreamerState]
    chunk: Callable[[DreamerState, int], tuple[DreamerState, Metrics]]
    train: Callable[[jax.Array], tuple[DreamerState, Metrics]]
    evaluate: Callable[[jax.Array, DreamerState, int], tuple[jax.Array, jax.Array]]


def _to_unit(action: jax.Array, low: jax.Array, high: jax.Array) -> jax.Array:
    """An environment action in ``[low, high]`` as the networks' action in ``[-1, 1]``."""
    return 2.0 * (action - low) / (high - low) - 1.0


def _from_unit(action: jax.Array, low: jax.Array, high: jax.Array) -> jax.Array:
    """The networks' actions ``(..., A)`` in ``[-1, 1]`` on the environment's scale ``[low, high]``."""
    low, high = jnp.broadcast_to(low, action.shape), jnp.broadcast_to(high, action.shape)
    return low + 0.5 * (action + 1.0) * (high - low)


def rssm_filter(params: nets.Params, env: Any, config: DreamerConfig) -> OnlineFilter:
    """The world model's posterior as an ``OnlineFilter``: the RSSM state after each observation.

    ``init`` encodes ``o_0`` from the initial latent (``is_first``); ``step``
    takes the applied environment action ``a_t``, maps it back to ``[-1, 1]``
    and updates the latent with ``o_{t+1}``; the summary is the actor's input,
    the latent's features (deterministic state and stochastic sample).
    """
    low, high = jnp.asarray(env.action_low), jnp.asarray(env.action_high)
    zero_action = jnp.zeros(int(env.action_dim))

    def init(key, observation):
        tokens = nets.encode(params, observation)
        first = nets.initial_latent(config)
        return nets.observe_step(key, params, first, zero_action, tokens, jnp.asarray(True), config)[0]

    def step(key, latent, action, observation):
        tokens = nets.encode(params, observation)
        unit = _to_unit(action, low, high).astype(zero_action.dtype)
        return nets.observe_step(key, params, latent, unit, tokens, jnp.asarray(False), config)[0]

    return OnlineFilter(init, step, nets.features)


def actor_policy(params: nets.Params, env: Any, config: DreamerConfig, stochastic: bool) -> Callable:
    """``policy_fn(key, features, t)``: the actor's sample (collection) or mean (evaluation), on the env's scale."""
    low, high = jnp.asarray(env.action_low), jnp.asarray(env.action_high)

    def policy_fn(key, features, t):
        del t
        mean, std = nets.policy_dist(params, features, config)
        action = mean + std * jax.random.normal(key, mean.shape, mean.dtype) if stochastic else mean
        return _from_unit(jnp.clip(action, -1.0, 1.0), low, high)

    return policy_fn


def run_episode(
    key: jax.Array, params: nets.Params, env: Any, config: DreamerConfig, stochastic: bool
) -> tuple[Episode, jax.Array]:
    """One episode of the actor on ``env``, acting on the RSSM posterior of the observations.

    ``rollout.run_policy`` with ``rssm_filter`` and ``actor_policy``: the
    one loop every method runs on the true system.

    Args:
      key: PRNG key.
      params: the networks.
      env: the task.
      config: settings.
      stochastic: sample actions (collection) or take the mean (evaluation).

    Returns:
      ``(Episode, states (T+1, D))``, the episode's actions in ``[-1, 1]``.
    """
    policy = actor_policy(params, env, config, stochastic)
    ex = run_policy(key, env, policy, rssm_filter(params, env, config))
    low, high = jnp.asarray(env.action_low), jnp.asarray(env.action_high)
    actions = jnp.clip(jax.vmap(lambda a: _to_unit(a, low, high))(ex.actions), -1.0, 1.0)
    return Episode(ex.observations, actions, ex.rewards, ex.transition_mask), ex.states


def sample_steps(
    key: jax.Array, buffer: replay.ReplayBuffer, batch_size: int, length: int
) -> dreamer_agent.Steps:
    """Draws ``batch_size`` sequences of ``length`` steps from the stored episodes.

    A sequence starts at a uniformly random step of a uniformly random
    filled slot and runs on through the next slots (``is_first`` marks each
    episode start inside it); its first step is flagged ``is_first`` too, so
    that the filter starts from the zero state. Episodes that ended early
    (a ``transition_mask``) are cut at their end: the steps after it are
    skipped, the last state is ``is_last`` and ``is_terminal``, and a
    sequence starts at a uniformly random step among the stored ones.

    Returns:
      ``Steps`` with leaves ``(batch_size, length, ...)``.
    """
    data: Episode = buffer.data
    if data.transition_mask is not None:
        return _sample_ended_steps(key, buffer, batch_size, length)
    per_episode = data.observations.shape[1]
    size = jnp.maximum(buffer.size, 1)
    key_episode, key_offset = jax.random.split(key)
    first_episode = jax.random.randint(key_episode, (batch_size,), 0, size)
    offset = jax.random.randint(key_offset, (batch_size,), 0, per_episode)
    flat = offset[:, None] + jnp.arange(length)[None, :]
    episode = (first_episode[:, None] + flat // per_episode) % size
    position = flat % per_episode
    return _steps_at(data, episode, position, position == per_episode - 1, jnp.zeros((batch_size, length), bool))


def _sample_ended_steps(key: jax.Array, buffer: replay.ReplayBuffer, batch_size: int, length: int):
    """``sample_steps`` over episodes that may have ended early: their stored steps laid end to end."""
    data: Episode = buffer.data
    capacity, horizon = data.transition_mask.shape
    filled = jnp.arange(capacity) < buffer.size
    states = jnp.where(filled, jnp.sum(data.transition_mask, axis=1, dtype=jnp.int32) + 1, 0)  # (C,) s_0..s_k
    ends = jnp.cumsum(states)  # the flat index one past each slot's last state
    total = jnp.maximum(ends[-1], 1)
    start = jax.random.randint(key, (batch_size,), 0, total)
    flat = (start[:, None] + jnp.arange(length)[None, :]) % total
    episode = jnp.minimum(jnp.searchsorted(ends, flat, side="right"), capacity - 1)
    position = flat - (ends[episode] - states[episode])
    last = position == states[episode] - 1
    # Ended by the task, not by the time limit (an end at step T reads as the time limit).
    return _steps_at(data, episode, position, last, last & (states[episode] - 1 < horizon))


def _steps_at(data: Episode, episode: jax.Array, position: jax.Array, is_last, is_terminal) -> dreamer_agent.Steps:
    """The replayed ``Steps`` at stored ``(episode, position)`` ``(B, L)``; each sequence's first is ``is_first``."""
    # Step t holds a_{t-1} and r_{t-1} (zero at an episode's start).
    before = jnp.maximum(position - 1, 0)
    started = position > 0
    prev_action = jnp.where(started[..., None], data.actions[episode, before], 0.0)
    reward = jnp.where(started, data.rewards[episode, before], 0.0)
    start = jnp.broadcast_to(jnp.asarray(np.arange(position.shape[1]) == 0)[None, :], position.shape)
    return dreamer_agent.Steps(
        observation=data.observations[episode, position],
        prev_action=prev_action,
        reward=reward,
        is_first=(position == 0) | start,
        is_last=is_last,
        is_terminal=is_terminal,
    )


def sample_episodes(key: jax.Array, buffer: replay.ReplayBuffer, count: int) -> dreamer_agent.Steps:
    """Draws ``count`` whole stored episodes (uniformly, with replacement) as sequences from their start.

    ``agent.steps_from_episodes``: ``is_first`` only at step 0, ``is_last``
    at step ``T``, the action and reward before each step (zero at step 0).

    Returns:
      ``Steps`` with leaves ``(count, T + 1, ...)``.
    """
    data: Episode = buffer.data
    index = jax.random.randint(key, (count,), 0, jnp.maximum(buffer.size, 1))
    return dreamer_agent.steps_from_episodes(data.observations[index], data.actions[index], data.rewards[index])


def sampler(config: DreamerConfig, horizon: int) -> Callable[[jax.Array, replay.ReplayBuffer], dreamer_agent.Steps]:
    """``sample(key, buffer) -> Steps``: the replayed batch of one update, as ``config.replay`` cuts it.

    ``"chunks"``: ``sample_steps`` of ``batch_size`` sequences of
    ``batch_length`` steps; ``"episodes"``: ``sample_episodes`` of
    ``max(1, round(batch_size * batch_length / (horizon + 1)))`` episodes.
    """
    if config.replay == "episodes":
        count = max(1, round(config.batch_size * config.batch_length / (horizon + 1)))
        return lambda key, buffer: sample_episodes(key, buffer, count)
    return lambda key, buffer: sample_steps(key, buffer, config.batch_size, config.batch_length)


def updates_bound(env_steps_per_outer_step: int, config: DreamerConfig) -> int:
    """The most updates one outer step can make: ``ceil(env steps * train_ratio / (B L))``."""
    rate = env_steps_per_outer_step * config.train_ratio / (config.batch_size * config.batch_length)
    return max(1, math.ceil(rate - 1e-9))


def _scheduled_updates(key, agent, buffer, count: jax.Array, max_updates: int, config: DreamerConfig, sample):
    """``count`` updates on batches from ``sample``, as a scan of ``max_updates`` (static) with the rest skipped.

    Returns:
      ``(agent, infos)``; the skipped updates' infos are NaN.
    """

    def _update(agent, inputs):
        """One scheduled update (skipped past ``count``)."""
        key_j, j = inputs
        key_sample, key_loss = jax.random.split(key_j)

        def _do(agent):
            steps = sample(key_sample, buffer)
            return dreamer_agent.update(key_loss, agent, steps, config)

        info_shape = jax.eval_shape(_do, agent)[1]

        def _skip(agent):
            return agent, jax.tree.map(lambda s: jnp.full(s.shape, jnp.nan, s.dtype), info_shape)

        return jax.lax.cond(j < count, _do, _skip, agent)

    inputs = (jax.random.split(key, max_updates), jnp.arange(max_updates))
    return jax.lax.scan(_update, agent, inputs)


def _outer_step_metrics(env, env_steps, infos: dreamer_agent.LossInfo, count, max_updates: int, evals) -> Metrics:
    """One outer step's ``Metrics`` from its ``count`` updates' infos and its evaluation ``Episode``."""
    done = jnp.arange(max_updates) < count

    def _mean(x):
        return jnp.where(count > 0, jnp.sum(jnp.where(done, x, 0.0)) / jnp.maximum(count, 1), jnp.nan)

    returns = evals.rewards.sum(-1)
    nan = jnp.full((), jnp.nan, returns.dtype)
    low, high = jnp.asarray(env.action_low), jnp.asarray(env.action_high)
    abs_action, saturation = action_diagnostics(env, _from_unit(evals.actions, low, high), evals.transition_mask)
    return Metrics(
        env_steps=env_steps,
        eval_return=returns.mean(),
        model_error=nan,
        estimation_error=nan,
        elbo=-_mean(infos.world_model_loss),
        accept_rate=jnp.where(count > 0, jnp.ones((), returns.dtype), nan),
        ppo_return=_mean(infos.imagined_return),
        action_std=_mean(infos.policy_std),
        eval_abs_action=abs_action,
        eval_saturation=saturation,
        wm_rec=_mean(infos.rec),
        wm_reward=_mean(infos.rew),
        wm_continue=_mean(infos.con),
        wm_dyn=_mean(infos.dyn),
        wm_rep=_mean(infos.rep),
        policy_entropy=_mean(infos.entropy),
    )


def make_dreamer_trainer(env: Any, config: DreamerConfig) -> DreamerTrainer:
    """DreamerV3 on ``env`` as pure, jittable, vmappable functions.

    Args:
      env: a task with vector observations ``(O,)`` (the task protocol of
        ``embrl_jax.task``).
      config: settings.

    Returns:
      ``DreamerTrainer(init, chunk, train, evaluate)``: ``init(key) ->
      state``; ``chunk(state, num_outer_steps) -> (state, Metrics)`` with
      leaves ``(num_outer_steps,)``; ``train(key) = chunk(init(key),
      config.num_outer_steps)``; ``evaluate(key, state, num_episodes) ->
      (returns (E,), estimation_error ())`` (NaN: no state estimate).

    Raises:
      ValueError: when ``env`` does not implement the task protocol, its
        observations are not vectors, its episodes end early with
        ``config.replay="episodes"`` (``"chunks"`` cuts them at their end),
        or ``config`` is not a ``DreamerConfig``.

    >>> import jax, envs
    >>> from embrl_jax.dreamer import make_dreamer_trainer, tiny_config
    >>> trainer = make_dreamer_trainer(envs.make("pendulum"), tiny_config())
    >>> state = jax.jit(trainer.init)(jax.random.key(0))
    >>> int(state.env_steps), state.buffer.capacity, state.buffer.data.observations.shape
    (0, 8, (8, 101, 2))

    ``jax.jit(jax.vmap(trainer.train))(jax.random.split(key, num_seeds))``
    runs seeds side by side (the metrics get a leading seed axis).
    """
    if not isinstance(config, DreamerConfig):
        raise ValueError(f"config must be a DreamerConfig, got {type(config).__name__}")
    check_task(env)
    shape = obs_shape(env)
    if len(shape) != 1:
        raise ValueError(f"DreamerV3 here needs vector observations (O,), got observation shape {shape}")
    ends = ends_early(env)
    if ends and config.replay == "episodes":
        raise ValueError(
            f"DreamerConfig.replay='episodes' needs episodes of the full horizon; {type(env).__name__}'s end "
            "early (its terminal depends on the state): use replay='chunks', which cuts them at their end"
        )
    obs_dim, action_dim, horizon = shape[0], int(env.action_dim), int(env.horizon)
    env_steps_per_outer_step = config.trajectories_per_step * horizon
    max_updates = updates_bound(env_steps_per_outer_step, config)
    updates_per_env_step = config.train_ratio / (config.batch_size * config.batch_length)
    sample = sampler(config, horizon)

    def init(key: jax.Array) -> DreamerState:
        key_agent, key_state = jax.random.split(key)
        agent = dreamer_agent.agent_init(key_agent, config, obs_dim, action_dim)
        dtype = jnp.zeros(()).dtype
        example = Episode(
            jax.ShapeDtypeStruct((horizon + 1, obs_dim), dtype),
            jax.ShapeDtypeStruct((horizon, action_dim), dtype),
            jax.ShapeDtypeStruct((horizon,), dtype),
            jax.ShapeDtypeStruct((horizon,), bool) if ends else None,
        )
        buffer = replay.buffer_init(example, config.buffer_capacity)
        zero = jnp.zeros((), jnp.int32)
        return DreamerState(agent, buffer, key_state, zero, zero, zero)

    def _evaluation(key: jax.Array, state: DreamerState, num_episodes: int) -> Episode:
        keys = jax.random.split(key, int(num_episodes))
        return jax.vmap(lambda k: run_episode(k, state.agent.params, env, config, False))(keys)[0]

    def evaluate(key: jax.Array, state: DreamerState, num_episodes: int) -> tuple[jax.Array, jax.Array]:
        returns = _evaluation(key, state, num_episodes).rewards.sum(-1)
        return returns, jnp.full((), jnp.nan, returns.dtype)

    def _outer_step(state: DreamerState, _) -> tuple[DreamerState, Metrics]:
        """Collect, store, update as scheduled, evaluate."""
        key, key_collect, key_update, key_eval = jax.random.split(state.key, 4)
        collect_keys = jax.random.split(key_collect, config.trajectories_per_step)
        episodes, _ = jax.vmap(lambda k: run_episode(k, state.agent.params, env, config, True))(collect_keys)
        buffer = replay.buffer_add(state.buffer, episodes)
        taken = jnp.sum(episodes.transition_mask, dtype=jnp.int32) if ends else env_steps_per_outer_step
        env_steps = state.env_steps + taken
        due = jnp.floor(env_steps.astype(jnp.float32) * updates_per_env_step + 1e-4).astype(jnp.int32)
        count = jnp.clip(due - state.updates, 0, max_updates)

        agent, infos = _scheduled_updates(key_update, state.agent, buffer, count, max_updates, config, sample)
        new_state = DreamerState(agent, buffer, key, env_steps, state.updates + count, state.outer_step + 1)
        evals = _evaluation(key_eval, new_state, config.eval_episodes)
        metrics = _outer_step_metrics(env, env_steps, infos, count, max_updates, evals)
        return new_state, metrics

    def chunk(state: DreamerState, num_outer_steps: int) -> tuple[DreamerState, Metrics]:
        return jax.lax.scan(_outer_step, state, None, length=int(num_outer_steps))

    def train(key: jax.Array) -> tuple[DreamerState, Metrics]:
        return chunk(init(key), config.num_outer_steps)

    return DreamerTrainer(init, chunk, train, evaluate)

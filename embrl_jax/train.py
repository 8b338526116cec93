"""Algorithm 1 as one jit-compiled loop: ``make_train(env, config) -> train(key)``.

Each outer step (one ``lax.scan`` iteration)::

    collect K trajectories on the true system with the current policy acting
        on its filter's belief mean, plus Gaussian exploration noise
    add them to the replay buffer
    model-learning steps on random batches from the buffer
        (EMBRL: gated EM; TSR: regression on true states; OR: on observations)
    PPO, warm-started, inside the learned MDP  s0 ~ N(mu0, Sigma0),
        s' ~ N(s + net(s, a), Q_phi), the task's reward (or the learned one)
    evaluate the deterministic policy through its filter on the true system

The methods differ only in their ``ModelLearner`` (``embrl_jax.learners``):
how the model learns, the MDP the policy trains in, and what the policy sees
on the true system (the belief mean of a particle filter for ``p-embrl`` and
``tsr``, of an EKF for ``ek-embrl``, the raw observation for ``or``). The
loop looks the method up once. ``train`` is pure: ``jax.jit(train)`` compiles
it once and ``jax.vmap(train)`` runs seeds side by side. ``Trainer.chunk``
advances a ``TrainState`` by a fixed number of outer steps with the same step
function, for drivers that checkpoint between chunks.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from embrl_jax import buffer as replay
from embrl_jax import ppo, task
from embrl_jax.config import EXECUTION_FILTERS, POLICY_UPDATES, PRIOR_STEPS, TrainConfig
from embrl_jax.em import keep_finite
from embrl_jax.learners import TRAINERS, ModelLearner, make_learner
from embrl_jax.learners.base import LearnInfo
from embrl_jax.metrics import Metrics, action_diagnostics, step_mean
from embrl_jax.rollout import Execution, explore, run_policy
from embrl_jax.ssm import reached


class TrainState(NamedTuple):
    """Everything carried between outer steps."""

    model: Any  # the learner's model state (em.EMState for the methods of the paper)
    policy: ppo.PPOState
    buffer: replay.ReplayBuffer
    key: jax.Array
    outer_step: jax.Array  # () int32
    # () int32 steps taken on the true system, where episodes end early (task.ends_early); None otherwise,
    # where it is outer_step * trajectories_per_step * horizon
    env_steps: jax.Array | None = None


class Trainer(NamedTuple):
    """Algorithm 1 for one task and config, as pure functions (``num_outer_steps`` arguments are static)."""

    init: Callable[[jax.Array], TrainState]  # key -> TrainState
    chunk: Callable[[TrainState, int], tuple[TrainState, Metrics]]  # advance by n outer steps
    train: Callable[[jax.Array], tuple[TrainState, Metrics]]  # key -> after config.num_outer_steps
    evaluate: Callable[[jax.Array, TrainState, int], tuple[jax.Array, jax.Array]]  # key, state, episodes


def policy_episodes(
    key, env, learner: ModelLearner, model, policy: ppo.PPOState, num: int, exploration_cov: float | None = None
) -> Execution:
    """``num`` episodes of ``policy`` on the true system ``env`` through ``learner.online_filter(model)``.

    Deterministic actions, or Gaussian exploration with ``exploration_cov``;
    the episodes' keys are ``jax.random.split(key, num)``.
    """
    act = lambda x: ppo.policy_action(policy, x)
    policy_fn = (lambda k, x, t: act(x)) if exploration_cov is None else explore(act, exploration_cov)
    online_filter = learner.online_filter(model)
    return jax.vmap(lambda k: run_policy(k, env, policy_fn, online_filter))(jax.random.split(key, num))


def estimation_error(learner: ModelLearner, evals: Execution) -> jax.Array:
    """Mean squared error of the filter's summary against the true state (NaN where it is no state estimate)."""
    if not learner.estimates_state:
        return jnp.asarray(jnp.nan, evals.rewards.dtype)
    return step_mean((evals.beliefs - evals.states) ** 2, reached(evals.transition_mask))


def policy_std(policy: ppo.PPOState) -> jax.Array:
    """The policy's mean standard deviation over action dimensions, ``mean(exp(log_std))``."""
    return jnp.mean(jnp.exp(policy.params.policy["params"]["log_std"]))


def heldout_reward_error(env, learner: ModelLearner, model, evals: Execution) -> jax.Array:
    """Mean squared error of the learned reward on ``evals``' true transitions (NaN: known reward or no state space).

    The evaluation episodes run after the model learned and never enter the
    replay buffer, so this is the reward model's held-out error.
    """
    if env.reward_known or not learner.estimates_state:
        return jnp.asarray(jnp.nan, evals.rewards.dtype)
    reward = jax.vmap(jax.vmap(learner.reward(model)))
    predicted = reward(evals.states[:, :-1], evals.actions, evals.states[:, 1:])
    return step_mean((predicted - evals.rewards) ** 2, evals.transition_mask)


class Learned(NamedTuple):
    """What ``learn_and_optimize`` returns."""

    model: Any  # the model state: the last, or with held-out data the best-scoring one
    policy: ppo.PPOState
    infos: LearnInfo  # (model_steps,) per model-learning step
    ppo_info: ppo.PPOInfo  # the last PPO call's
    selected: jax.Array  # () int32 model-learning steps behind the returned model (model_steps without held-out data)


def learn_and_optimize(
    key_model, key_ppo, learner: ModelLearner, config: TrainConfig, state: TrainState, buf, heldout=None
) -> Learned:
    """``model_steps`` model-learning steps on buffer batches and PPO in the learned model, as ``policy_updates`` says.

    One outer step's learning without its data collection (Algorithm 1 lines
    7-16): ``train``'s outer step and the offline protocol
    (``embrl_jax.offline``) share it.

    With ``heldout`` (a batched ``TaskTrajectory`` the buffer does not hold)
    the model is early-stopped: after each model-learning step the learner's
    ``heldout_score`` of the new model is compared with the best so far (the
    starting model's at first), the better one is kept, PPO trains in the
    kept one, and the kept one is returned. The model-learning steps go on
    from the latest model either way.

    Args:
      key_model, key_ppo: PRNG keys of the model steps and of PPO.
      learner: the method's ``ModelLearner``.
      config: ``model_steps``, ``batch_size``, ``policy_updates``, ``ppo``.
      state: the ``TrainState`` whose model and policy are trained.
      buf: the replay buffer the batches are drawn from.
      heldout: optional held-out trajectories for early stopping.

    Returns:
      ``Learned``.

    Raises:
      ValueError: with ``heldout`` for a learner without a ``heldout_score``.
    """
    if heldout is not None and learner.heldout_score is None:
        raise ValueError("early stopping on held-out data needs a learner with a heldout_score")

    def model_step(carry, key):
        """One model-learning step on a batch from the buffer; with held-out data, keep the better model."""
        model_state, best = carry
        batch = replay.buffer_sample(key, buf, config.batch_size)
        model_state, info = learner.step(jax.random.fold_in(key, 1), model_state, batch)
        if heldout is not None:
            score = learner.heldout_score(model_state, heldout)
            better = score > best.score
            best = _Best(keep_finite(better, model_state, best.model), jnp.where(better, score, best.score),
                         jnp.where(better, best.steps + 1, best.selected), best.steps + 1)  # fmt: skip
        else:
            best = best._replace(model=model_state, selected=best.steps + 1, steps=best.steps + 1)
        return (model_state, best), info

    start_score = learner.heldout_score(state.model, heldout) if heldout is not None else jnp.zeros(())
    zero = jnp.zeros((), jnp.int32)
    best = _Best(state.model, start_score, zero, zero)
    model_keys = jax.random.split(key_model, config.model_steps)
    if config.policy_updates == "outer_step":
        (_, best), infos = jax.lax.scan(model_step, (state.model, best), model_keys)
        policy_state, ppo_info = ppo.ppo_train(key_ppo, state.policy, learner.mdp(best.model), config.ppo)
        return Learned(best.model, policy_state, infos, ppo_info, best.selected)
    per_step = dataclasses.replace(config.ppo, num_updates=config.ppo.num_updates // config.model_steps)

    def _step(carry, keys):
        """Algorithm 1's inner loop: a model-learning step, then PPO in the model it produced (or kept)."""
        models_, policy_state = carry
        models_, info = model_step(models_, keys[0])
        policy_state, ppo_info = ppo.ppo_train(keys[1], policy_state, learner.mdp(models_[1].model), per_step)
        return (models_, policy_state), (info, ppo_info)

    keys = (model_keys, jax.random.split(key_ppo, config.model_steps))
    ((_, best), policy_state), (infos, ppo_infos) = jax.lax.scan(_step, ((state.model, best), state.policy), keys)
    return Learned(best.model, policy_state, infos, jax.tree.map(lambda x: x[-1], ppo_infos), best.selected)


class _Best(NamedTuple):
    """The early-stopping carry: the kept model, its held-out score, its step count, steps taken."""

    model: Any
    score: jax.Array  # ()
    selected: jax.Array  # () int32
    steps: jax.Array  # () int32


def make_trainer(env, config: TrainConfig) -> Trainer:
    """Builds Algorithm 1 for a task: the method's learner is looked up once, in ``learners.LEARNERS``.

    Args:
      env: a task implementing ``embrl_jax.task.POMDP``.
      config: settings.

    Returns:
      ``Trainer(init, chunk, train, evaluate)``: ``train(key) -> (TrainState,
      Metrics)`` runs ``num_outer_steps`` outer steps, ``init(key) ->
      TrainState`` and ``chunk(state, num_outer_steps) -> (TrainState,
      Metrics)`` share its step; ``evaluate(key, state, num_episodes)`` runs
      the deterministic policy through its filter on the true system.
    """
    if not isinstance(config, TrainConfig):
        raise ValueError(f"config must be a TrainConfig, got {type(config).__name__}")
    if config.method in TRAINERS:
        return Trainer(*TRAINERS[config.method](env, config))
    learner = make_learner(env, config)
    horizon = int(env.horizon)
    ends_early = task.ends_early(env)

    def episodes(key, state: TrainState, num: int, exploration_cov: float | None) -> Execution:
        return policy_episodes(key, env, learner, state.model, state.policy, num, exploration_cov)

    def init(key: jax.Array) -> TrainState:
        key_model, key_policy, key_state = jax.random.split(key, 3)
        model_state = learner.init(key_model)
        policy_state = ppo.ppo_init(key_policy, config.ppo, learner.policy_dim, env.action_dim, learner.policy_angle_dims)
        # Only the trajectory's shapes are needed: trace one episode, do not run it.
        shapes = jax.eval_shape(lambda: episodes(key, TrainState(model_state, policy_state, None, key, 0), 1, None))
        example = jax.tree.map(lambda x: jnp.zeros(x.shape[1:], x.dtype), shapes.trajectory())
        buf = replay.buffer_init(example, config.buffer_capacity)
        env_steps = jnp.zeros((), jnp.int32) if ends_early else None
        return TrainState(model_state, policy_state, buf, key_state, jnp.zeros((), jnp.int32), env_steps)

    def outer_step(state: TrainState, _) -> tuple[TrainState, Metrics]:
        """Collect, learn the model, optimize the policy in it, evaluate."""
        key, key_collect, key_model, key_ppo, key_eval = jax.random.split(state.key, 5)
        data = episodes(key_collect, state, config.trajectories_per_step, config.exploration_cov).trajectory()
        buf = replay.buffer_add(state.buffer, data)

        model_state, policy_state, infos, ppo_info, _ = learn_and_optimize(key_model, key_ppo, learner, config, state, buf)
        outer = state.outer_step + 1
        if ends_early:  # the steps before each episode ended
            env_steps = state.env_steps + jnp.sum(data.transition_mask, dtype=jnp.int32)
        else:
            env_steps = (outer * config.trajectories_per_step * horizon).astype(jnp.int32)
        new_state = TrainState(model_state, policy_state, buf, key, outer, env_steps if ends_early else None)
        evals = episodes(key_eval, new_state, config.eval_episodes, None)
        abs_action, saturation = action_diagnostics(env, evals.actions, evals.transition_mask)
        metrics = Metrics(
            env_steps=env_steps,
            eval_return=jnp.mean(jnp.sum(evals.rewards, axis=-1)),
            model_error=learner.model_error(model_state, data),
            estimation_error=estimation_error(learner, evals),
            elbo=infos.elbo[-1],
            accept_rate=jnp.mean(infos.accept_rate),
            ppo_return=jnp.nanmean(ppo_info.episode_return[-5:]),
            num_dropped=jnp.sum(infos.num_dropped),
            num_gated=jnp.sum(infos.num_gated),
            heldout_model_error=learner.model_error(model_state, evals.trajectory()),
            heldout_reward_error=heldout_reward_error(env, learner, model_state, evals),
            action_std=policy_std(policy_state),
            eval_abs_action=abs_action,
            eval_saturation=saturation,
            noise_variance=infos.noise_variance[-1],
        )
        return new_state, metrics

    def chunk(state: TrainState, num_outer_steps: int) -> tuple[TrainState, Metrics]:
        return jax.lax.scan(outer_step, state, None, length=num_outer_steps)

    def train(key: jax.Array) -> tuple[TrainState, Metrics]:
        return chunk(init(key), config.num_outer_steps)

    def evaluate(key: jax.Array, state: TrainState, num_episodes: int) -> tuple[jax.Array, jax.Array]:
        """Deterministic episodes of ``state``'s policy on the true system, through its filter.

        Returns:
          ``(returns (num_episodes,), estimation_error ())``: the episode
          returns and the mean squared error of the belief mean against the
          true state (NaN where the policy's input is not a state estimate).
        """
        evals = episodes(key, state, num_episodes, None)
        return jnp.sum(evals.rewards, axis=-1), estimation_error(learner, evals)

    return Trainer(init=init, chunk=chunk, train=train, evaluate=evaluate)


def make_train(env, config: TrainConfig) -> Callable[[jax.Array], tuple[TrainState, Metrics]]:
    """``make_trainer(env, config).train``: ``train(key) -> (TrainState, Metrics)``, jittable and vmappable.

    Args:
      env: a task implementing ``embrl_jax.task.POMDP``.
      config: settings.
    """
    return make_trainer(env, config).train


__all__ = [
    "EXECUTION_FILTERS",
    "Learned",
    "POLICY_UPDATES",
    "PRIOR_STEPS",
    "TrainConfig",
    "TrainState",
    "Trainer",
    "estimation_error",
    "learn_and_optimize",
    "make_train",
    "make_trainer",
    "policy_episodes",
]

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

The methods differ only in their model step and in what the policy sees: the
belief mean of a particle filter (``p-embrl``, ``tsr``) or an EKF
(``ek-embrl``) run on the learned model, or the raw observation (``or``).
``train`` is pure: ``jax.jit(train)`` compiles it once and ``jax.vmap(train)``
runs seeds side by side. ``train_chunk`` advances a ``TrainState`` by a fixed
number of outer steps with the same step function, for drivers that
checkpoint between chunks.
"""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace
from typing import NamedTuple

import jax
import jax.numpy as jnp

from embrl_jax import buffer as replay
from embrl_jax import em, models, ppo
from embrl_jax.rollout import run_policy

METHODS = ("p-embrl", "ek-embrl", "tsr", "or")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Settings of one EMBRL run. Defaults are our choices, sized for a CPU.

    Attributes:
      method: ``"p-embrl"``, ``"ek-embrl"``, ``"tsr"`` or ``"or"``.
      num_outer_steps: outer iterations of Algorithm 1.
      trajectories_per_step: real episodes collected per outer step.
      buffer_capacity: trajectories kept (oldest overwritten).
      batch_size: trajectories per model-learning batch.
      model_steps: model-learning steps per outer step.
      exploration_cov: variance of the action noise while collecting (the
        paper's 0.2).
      eval_episodes: deterministic episodes per evaluation.
      execution_particles: particles of the online PF that runs the policy.
      em: model-learning settings (its ``estimator`` is set from ``method``).
      ppo: PPO settings per outer step (warm-started each time).
    """

    method: str = "p-embrl"
    num_outer_steps: int = 10
    trajectories_per_step: int = 8
    buffer_capacity: int = 128
    batch_size: int = 16
    model_steps: int = 5
    exploration_cov: float = 0.2
    eval_episodes: int = 8
    execution_particles: int = 256
    # EM defaults, except:
    # - a gate tolerance of 1 nat per trajectory: Adam's steps oscillate by
    #   about that much near a fit, and a strict gate would reject them and
    #   stall learning (paper §V-B suggests such a tolerance);
    # - weight decay 3 on the dynamics network (all methods, so the model class
    #   and optimizer stay the same): without it EK-EMBRL on diff_drive
    #   overfits the smoothed states and 2 of 5 seeds never left the random
    #   policy's return (see EMConfig.weight_decay and the README's results).
    em: em.EMConfig = dataclasses.field(default_factory=lambda: em.EMConfig(gate_tolerance=1.0, weight_decay=3.0))
    # 20 PPO updates (82k model steps) per outer step, warm-started: 10 outer
    # steps give PPO about as many updates as it needs on the true pendulum.
    ppo: ppo.PPOConfig = dataclasses.field(default_factory=lambda: ppo.PPOConfig(num_updates=20))

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"TrainConfig.method must be one of {METHODS}, got {self.method!r}")
        for name in (
            "num_outer_steps",
            "trajectories_per_step",
            "buffer_capacity",
            "batch_size",
            "model_steps",
            "eval_episodes",
            "execution_particles",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"TrainConfig.{name} must be a positive int, got {value!r}")
        if self.exploration_cov < 0:
            raise ValueError(f"TrainConfig.exploration_cov must be >= 0, got {self.exploration_cov!r}")
        if self.batch_size > self.buffer_capacity:
            raise ValueError(
                f"TrainConfig.batch_size ({self.batch_size}) must not exceed buffer_capacity ({self.buffer_capacity})"
            )
        if not isinstance(self.em, em.EMConfig):
            raise ValueError(f"TrainConfig.em must be an EMConfig, got {type(self.em).__name__}")
        if not isinstance(self.ppo, ppo.PPOConfig):
            raise ValueError(f"TrainConfig.ppo must be a PPOConfig, got {type(self.ppo).__name__}")

    @property
    def em_config(self) -> em.EMConfig:
        """The model-learning settings with the estimator the method implies."""
        return dataclasses.replace(self.em, estimator="ekf" if self.method == "ek-embrl" else "pf")

    @property
    def execution_estimator(self) -> str:
        """The online filter that runs the policy."""
        return {"p-embrl": "pf", "tsr": "pf", "ek-embrl": "ekf", "or": "none"}[self.method]


class Stored(NamedTuple):
    """What the buffer keeps of a trajectory."""

    states: jax.Array  # (T+1, D) true states (TSR trains on them; metrics use them)
    observations: jax.Array  # (T+1, *obs_shape)
    actions: jax.Array  # (T, A)
    rewards: jax.Array  # (T,)


class TrainState(NamedTuple):
    """Everything carried between outer steps."""

    model: em.EMState
    policy: ppo.PPOState
    buffer: replay.ReplayBuffer
    key: jax.Array
    outer_step: jax.Array  # () int32


class Metrics(NamedTuple):
    """Per-outer-step scalars (stacked to ``(num_outer_steps,)`` by ``train``)."""

    env_steps: jax.Array  # real environment steps so far
    eval_return: jax.Array  # mean deterministic return on the true system
    model_error: jax.Array  # one-step squared error of the learned mean map on the new trajectories' true states
    estimation_error: jax.Array  # squared error of the executing filter's belief mean vs the true state
    elbo: jax.Array  # batch-mean ELBO after the last model-learning step (0 for TSR/OR)
    accept_rate: jax.Array  # mean accepted-update fraction over the outer step's model steps
    ppo_return: jax.Array  # mean episode return inside the learned model in the last PPO update


def _model_dim(env, config: TrainConfig) -> int:
    return env.obs_dim if config.method == "or" else env.state_dim


def _or_known_parts(env):
    """The OR model's 'state' is the observation: its initial distribution and identity observation."""
    ssm = env.true_ssm()
    mean0 = ssm.observation_fn(jnp.asarray(env.init_mean))
    jac = jax.jacfwd(ssm.observation_fn)(jnp.asarray(env.init_mean))
    cov0 = jac @ jnp.asarray(env.init_cov) @ jac.T + jnp.asarray(env.observation_cov)
    obs_dim = mean0.shape[-1]
    return SimpleNamespace(
        observation_fn=lambda s: s,
        observation_cov=jnp.eye(obs_dim),
        init_mean=mean0,
        init_cov=cov0,
    )


def make_train(env, config: TrainConfig):
    """Builds Algorithm 1 for a task.

    Args:
      env: a task implementing ``embrl_jax.task.POMDP``.
      config: settings.

    Returns:
      ``train(key) -> (TrainState, Metrics)``, running ``num_outer_steps``
      outer steps; its attributes ``train.init(key) -> TrainState`` and
      ``train.chunk(state, num_outer_steps) -> (TrainState, Metrics)`` share
      the same step (``num_outer_steps`` static).
    """
    if not isinstance(config, TrainConfig):
        raise ValueError(f"config must be a TrainConfig, got {type(config).__name__}")
    if config.method == "or" and tuple(getattr(env, "obs_shape", (env.obs_dim,))) != (env.obs_dim,):
        raise ValueError(
            f"method 'or' models observations as states and needs a flat observation of shape ({env.obs_dim},); "
            f"this task's observations have shape {tuple(env.obs_shape)}"
        )
    em_config = config.em_config
    estimator = config.execution_estimator
    model_dim = _model_dim(env, config)
    known = _or_known_parts(env) if config.method == "or" else env
    learn_reward = (not env.reward_known) or (config.method == "or" and env.obs_dim != env.state_dim)
    horizon = int(env.horizon)

    def reward_of(model_state: em.EMState):
        if learn_reward:
            return models.reward_fn(model_state.reward)
        return env.reward

    def execution_ssm(model_state: em.EMState):
        noise = em.filter_noise(model_state.dynamics, em_config, model_state.step)
        return models.dynamics_ssm(model_state.dynamics, known, noise=noise)

    def act(policy_state):
        return lambda x: ppo.policy_action(policy_state, x)

    def episodes(key, state: TrainState, num, exploration_cov):
        ssm = execution_ssm(state.model) if estimator != "none" else None
        keys = jax.random.split(key, num)
        return jax.vmap(
            lambda k: run_policy(
                k,
                env,
                act(state.policy),
                estimator,
                ssm,
                num_particles=config.execution_particles,
                exploration_cov=exploration_cov,
            )
        )(keys)

    def init(key: jax.Array) -> TrainState:
        key_model, key_policy, key_state = jax.random.split(key, 3)
        model_state = em.em_init(key_model, env, em_config, state_dim=model_dim)
        policy_state = ppo.ppo_init(key_policy, config.ppo, model_dim, env.action_dim)
        # Only the trajectory's shapes are needed: trace one episode, do not run it.
        shapes = jax.eval_shape(lambda: episodes(key, TrainState(model_state, policy_state, None, key, 0), 1, 0.0))
        example = Stored(*(jnp.zeros(x.shape[1:], x.dtype) for x in shapes[:4]))
        buf = replay.buffer_init(example, config.buffer_capacity)
        return TrainState(model_state, policy_state, buf, key_state, jnp.zeros((), jnp.int32))

    def model_step(key, model_state, buf):
        batch = replay.buffer_sample(key, buf, config.batch_size)
        key_step = jax.random.fold_in(key, 1)
        if config.method == "tsr":
            return em.regression_step(
                key_step, model_state, batch.states, batch.actions, batch.rewards, em_config, learn_reward
            )
        if config.method == "or":
            return em.regression_step(
                key_step, model_state, batch.observations, batch.actions, batch.rewards, em_config, learn_reward
            )
        return em.model_learning_step(
            key_step, model_state, em.Batch(batch.observations, batch.actions, batch.rewards), env, em_config
        )

    def outer_step(state: TrainState, _) -> tuple[TrainState, Metrics]:
        """Collect, learn the model, optimize the policy in it, evaluate."""
        key, key_collect, key_model, key_ppo, key_eval = jax.random.split(state.key, 5)
        data = episodes(key_collect, state, config.trajectories_per_step, config.exploration_cov)
        buf = replay.buffer_add(state.buffer, Stored(data.states, data.observations, data.actions, data.rewards))

        def _model(model_state, k):
            """One model-learning step on a batch from the buffer."""
            return model_step(k, model_state, buf)

        model_state, infos = jax.lax.scan(_model, state.model, jax.random.split(key_model, config.model_steps))

        ssm = models.dynamics_ssm(model_state.dynamics, known)
        mdp = ppo.mdp_from_ssm(ssm, reward_of(model_state), horizon, env.action_low, env.action_high)
        policy_state, ppo_info = ppo.ppo_train(key_ppo, state.policy, mdp, config.ppo)

        new_state = TrainState(model_state, policy_state, buf, key, state.outer_step + 1)
        evals = episodes(key_eval, new_state, config.eval_episodes, 0.0)
        if config.method == "or" and env.obs_dim != env.state_dim:
            # An observation-space model has no state-space error to report.
            model_error = estimation_error = jnp.asarray(jnp.nan, evals.rewards.dtype)
        else:
            model_error = em.one_step_error(model_state.dynamics, data.states, data.actions)
            estimation_error = jnp.mean((evals.beliefs - evals.states) ** 2)
        metrics = Metrics(
            env_steps=(new_state.outer_step * config.trajectories_per_step * horizon).astype(jnp.int32),
            eval_return=jnp.mean(jnp.sum(evals.rewards, axis=-1)),
            model_error=model_error,
            estimation_error=estimation_error,
            elbo=infos.elbo_after[-1],
            accept_rate=jnp.mean(infos.accept_rate),
            ppo_return=jnp.nanmean(ppo_info.episode_return[-5:]),
        )
        return new_state, metrics

    def chunk(state: TrainState, num_outer_steps: int) -> tuple[TrainState, Metrics]:
        return jax.lax.scan(outer_step, state, None, length=num_outer_steps)

    def train(key: jax.Array) -> tuple[TrainState, Metrics]:
        return chunk(init(key), config.num_outer_steps)

    def evaluate(key: jax.Array, state: TrainState, num_episodes: int) -> tuple[jax.Array, jax.Array]:
        """Deterministic episodes of ``state``'s policy on the true system, through its filter.

        Args:
          key: PRNG key.
          state: a ``TrainState`` (e.g. restored from a checkpoint).
          num_episodes: episodes to run (static).

        Returns:
          ``(returns, estimation_error)``: the episode returns ``(num_episodes,)``
          and the mean squared error of the belief mean against the true state
          ``()`` (NaN for OR on a task whose observations are not states).
        """
        evals = episodes(key, state, num_episodes, 0.0)
        returns = jnp.sum(evals.rewards, axis=-1)
        if config.method == "or" and env.obs_dim != env.state_dim:
            return returns, jnp.asarray(jnp.nan, returns.dtype)
        return returns, jnp.mean((evals.beliefs - evals.states) ** 2)

    train.evaluate = evaluate
    train.init = init
    train.chunk = chunk
    return train


def random_rollouts(env, key: jax.Array, num_episodes: int):
    """``num_episodes`` episodes of uniformly random actions on the true system (a batched ``Trajectory``)."""
    from embrl_jax.task import rollout

    low, high = jnp.asarray(env.action_low), jnp.asarray(env.action_high)
    policy = lambda k, o, t: jax.random.uniform(k, low.shape, minval=low, maxval=high)
    return jax.vmap(lambda k: rollout(k, env, policy))(jax.random.split(key, num_episodes))


def random_return(env, key: jax.Array, num_episodes: int = 32) -> jax.Array:
    """Mean return of uniformly random actions on the true system (the normalization's zero)."""
    return jnp.mean(jnp.sum(random_rollouts(env, key, num_episodes).rewards, axis=-1))

"""Model-based RL from a fixed dataset (the paper's real-robot protocol, §VII-C, Table 3).

The robot experiment collects its data once, with a fixed policy, and every
method learns from that dataset alone::

    dataset: n trajectories of a fixed policy (pink-noise perturbed) on the true system
    model-learning steps on random batches of the dataset (the method's learner)
        each followed by PPO in the model it produced (Algorithm 1, line 16)
    the final policy on the true system, through the method's online filter

``make_offline(env, config) -> learn_offline(key, dataset)`` is that
protocol as one pure function built from the method table
(``embrl_jax.learners``): the same learner ``step``, ``mdp`` and
``online_filter`` as ``make_train``'s loop, and the same inner loop
(``train``'s model-learning and PPO steps), without data collection. It
jit-compiles once and vmaps (``jax.vmap``) over keys (runs) and datasets.

``pink_noise`` draws the ``1/f`` action noise of the data-collection policy
and ``collect_dataset`` runs an open-loop policy ``base + noise`` on the true
system.

Five runs of one method on one dataset, the runs vmapped::

    env = envs.make("pendulum")
    data = collect_dataset(jax.random.key(0), env, 50, base_action=[0.0], noise_cov=0.2)
    learn = jax.jit(jax.vmap(make_offline(env, offline_config("tsr")), in_axes=(0, None)))
    state, metrics = learn(jax.random.split(jax.random.key(1), 5), data)
    metrics.returns  # (5, eval_episodes) total rewards on the true system
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.custom_batching
import jax.numpy as jnp
from jax.typing import ArrayLike

from embrl_jax import buffer as replay
from embrl_jax import checks, ppo
from embrl_jax.config import TRAIN_PPO, TrainConfig
from embrl_jax.learners import make_learner
from embrl_jax.rollout import run_policy
from embrl_jax.task import TaskTrajectory
from embrl_jax.train import TrainState, learn_and_optimize, estimation_error, policy_episodes

OFFLINE_MODEL_STEPS = 50
"""Model-learning steps of an offline run: a default ``TrainConfig`` run's total (10 outer steps x 5)."""

OFFLINE_PPO_UPDATES = 200
"""PPO updates of an offline run (4 after each model-learning step): a default run's total (10 x 20)."""


def pink_noise(key: jax.Array, num_steps: int, dim: int, exponent: float = 1.0, dtype=None) -> jax.Array:
    """Stationary Gaussian noise with power spectral density ``S(f) ~ f^(-exponent)``; ``(num_steps, dim)``.

    Pink (``1/f``, ``exponent = 1``) noise, each column independent, time on
    axis 0. Drawn in the frequency domain: complex Gaussian coefficients at
    the ``num_steps // 2 + 1`` frequencies ``f_k = k / T``, scaled by
    ``f_k^(-exponent / 2)`` (the zero frequency takes ``f_1``'s scale, so the
    mean wanders as much as the slowest oscillation), then an inverse real
    FFT. The result is divided by its exact standard deviation, so every
    entry has variance 1: with scales ``c_k`` and ``T`` even,
    ``Var x_t = (c_0^2 + 4 sum_{0<k<T/2} c_k^2 + c_{T/2}^2) / T^2`` (``x =
    irfft(X)``; the zero and Nyquist coefficients are real). ``exponent = 0``
    is white noise.

    Args:
      key: PRNG key.
      num_steps: ``T >= 2``.
      dim: number of independent columns.
      exponent: the spectral slope ``beta`` (1: pink, 2: brown).
      dtype: float dtype (default: the default float).

    >>> x = pink_noise(jax.random.key(0), 64, 3)
    >>> x.shape
    (64, 3)
    """
    checks.int_at_least("pink_noise: num_steps", num_steps, 2)
    checks.positive_int("pink_noise: dim", dim)
    dtype = jnp.result_type(float) if dtype is None else dtype
    freqs = jnp.fft.rfftfreq(num_steps).astype(dtype)
    freqs = freqs.at[0].set(freqs[1])
    scale = freqs ** (-0.5 * exponent)
    key_real, key_imag = jax.random.split(key)
    shape = (freqs.shape[0], dim)
    real = jax.random.normal(key_real, shape, dtype)
    imag = jax.random.normal(key_imag, shape, dtype)
    # The zero frequency (and the Nyquist one for even T) of a real signal has no imaginary part.
    real_only = jnp.zeros(freqs.shape[0], bool).at[0].set(True)
    if num_steps % 2 == 0:
        real_only = real_only.at[-1].set(True)
    imag = jnp.where(real_only[:, None], 0.0, imag)
    noise = jnp.fft.irfft((real + 1j * imag) * scale[:, None], n=num_steps, axis=0)
    weights = jnp.where(real_only, 1.0, 4.0)
    std = jnp.sqrt(jnp.sum(weights * scale**2)) / num_steps
    return (noise / std).astype(dtype)


def collect_dataset(
    key: jax.Array,
    env,
    num_trajectories: int,
    base_action: ArrayLike,
    noise_cov: float,
    exponent: float = 1.0,
) -> TaskTrajectory:
    """``num_trajectories`` episodes of the open-loop policy ``a_t = base_action + sqrt(noise_cov) n_t`` on ``env``.

    ``n`` is unit-variance ``pink_noise`` (``exponent``), one draw per
    episode; actions are clipped to the task's bounds. The policy ignores the
    observations: the dataset depends on no learner.

    Args:
      key: PRNG key.
      env: the true task.
      num_trajectories: ``n``.
      base_action: ``(A,)`` the unperturbed command (e.g. walk forward).
      noise_cov: variance of each action coordinate's noise.
      exponent: the noise's spectral slope (1: pink).

    Returns:
      a batched ``TaskTrajectory``: ``states (n, T+1, D)``, ``observations
      (n, T+1, *obs_shape)``, ``actions (n, T, A)``, ``rewards (n, T)``.
    """
    checks.positive_int("collect_dataset: num_trajectories", num_trajectories)
    horizon, dim = int(env.horizon), int(env.action_dim)
    base = jnp.asarray(base_action, jnp.result_type(float))
    if base.shape != (dim,):
        raise ValueError(f"collect_dataset: base_action must have shape (action_dim,) = ({dim},), got {base.shape}")
    scale = jnp.sqrt(jnp.asarray(noise_cov, base.dtype))

    def episode(key):
        key_noise, key_run = jax.random.split(key)
        noise = scale * pink_noise(key_noise, max(horizon, 2), dim, exponent, base.dtype)
        return run_policy(key_run, env, lambda k, x, t: base + noise[t]).trajectory()

    return jax.vmap(episode)(jax.random.split(key, num_trajectories))


def offline_config(method: str, model_steps: int = OFFLINE_MODEL_STEPS, ppo_updates: int = OFFLINE_PPO_UPDATES,
                   **overrides) -> TrainConfig:
    """The ``TrainConfig`` of an offline run: ``model_steps`` model-learning steps, ``ppo_updates`` PPO updates.

    PPO runs after each model-learning step (``policy_updates="model_step"``,
    ``ppo_updates / model_steps`` updates each). Every other setting is
    ``TrainConfig``'s default, the same for every method, unless
    ``overrides`` (``TrainConfig`` fields; a ``ppo`` override keeps
    ``ppo_updates``) change it. The online fields (outer steps, trajectories
    per step, exploration) are unused.
    """
    ppo_config = overrides.pop("ppo", TRAIN_PPO)
    return TrainConfig(
        method=method,
        model_steps=model_steps,
        policy_updates="model_step",
        ppo=dataclasses.replace(ppo_config, num_updates=ppo_updates),
        **overrides,
    )


class OfflineState(NamedTuple):
    """What an offline run learned."""

    model: Any  # the learner's model state
    policy: ppo.PPOState


class OfflineMetrics(NamedTuple):
    """Diagnostics of an offline run; ``S`` model-learning steps, ``E`` evaluation episodes."""

    returns: jax.Array  # (E,) total reward of deterministic episodes on the true system, through the filter
    estimation_error: jax.Array  # () squared error of the filter's belief mean vs the true state (NaN: n/a)
    model_error: jax.Array  # () one-step error of the learned mean map on the dataset's true states (NaN: n/a)
    elbo: jax.Array  # (S,) batch-mean ELBO after each model-learning step (NaN for methods without one)
    accept_rate: jax.Array  # (S,) accepted-update fraction of each model-learning step
    smoothed_fraction: jax.Array  # (S,) fraction of batch trajectories whose M-step used the smoothed posterior
    ppo_return: jax.Array  # () mean episode return inside the learned model in the last PPO updates
    selected_step: jax.Array  # () int32 model-learning steps behind the kept model (all of them without holdout)


def _first(dataset: TaskTrajectory) -> TaskTrajectory:
    return jax.tree.map(lambda x: x[0], dataset)


def make_offline(
    env, config: TrainConfig, learn_env=None, holdout: int = 0
) -> Callable[[jax.Array, TaskTrajectory], tuple[OfflineState, OfflineMetrics]]:
    """Offline learning of ``config.method`` on a fixed dataset, then evaluation on ``env``.

    ``learn_offline(key, dataset)`` initializes the method's model and
    policy, runs ``config.model_steps`` model-learning steps on batches of
    ``config.batch_size`` trajectories drawn from ``dataset`` (without
    replacement within a batch), each followed by ``config.ppo.num_updates /
    model_steps`` PPO updates in the learned MDP (``learner.mdp``), and runs
    ``config.eval_episodes`` deterministic episodes of the final policy on
    ``env`` through the learner's online filter. Nothing else is collected.
    Pure: jit it, vmap it over keys (``in_axes=(0, None)`` shares a dataset).

    Args:
      env: the true task the policy runs on.
      config: settings (``offline_config``); ``policy_updates`` must be
        ``"model_step"`` or ``"outer_step"`` as in ``make_train``.
      learn_env: the task the model learns from, when its observations carry
        more than ``env``'s (e.g. landmark detections pre-aligned with the
        localized state, ``envs.landmark_aligned``); its learner must have
        the same model state as ``env``'s. Default ``env``.
      holdout: the dataset's last ``holdout`` trajectories are not learned
        from but held out for early stopping (``train.learn_and_optimize``'s
        ``heldout``: the model-learning step whose model scores best on them
        by the learner's ``heldout_score`` is the one PPO trains in and the
        policy runs through); 0, the default, learns from all of them.

    Returns:
      ``learn_offline(key, dataset) -> (OfflineState, OfflineMetrics)`` for
      a batched ``TaskTrajectory`` ``dataset`` of ``learn_env``'s shapes
      (``states`` only used by learners that regress on them, TSR, and for
      ``model_error``).
    """
    if not isinstance(config, TrainConfig):
        raise ValueError(f"config must be a TrainConfig, got {type(config).__name__}")
    if not (isinstance(holdout, int) and not isinstance(holdout, bool) and holdout >= 0):
        raise ValueError(f"holdout must be an int >= 0, got {holdout!r}")
    learn_env = env if learn_env is None else learn_env
    learner = make_learner(learn_env, config)
    if holdout and learner.heldout_score is None:
        raise ValueError(f"holdout: {config.method} defines no held-out score to early-stop on")
    executor = make_learner(env, config) if learn_env is not env else learner

    def learn_offline(key: jax.Array, dataset: TaskTrajectory) -> tuple[OfflineState, OfflineMetrics]:
        key_model, key_policy, key_learn, key_ppo, key_eval = jax.random.split(key, 5)
        size = int(dataset.actions.shape[0]) - holdout
        if size < config.batch_size:
            raise ValueError(f"holdout={holdout} leaves {size} of {size + holdout} trajectories to learn from, "
                             f"fewer than batch_size={config.batch_size}")
        heldout = jax.tree.map(lambda x: x[size:], dataset) if holdout else None
        train_set = jax.tree.map(lambda x: x[:size], dataset)
        buf = replay.buffer_add(replay.buffer_init(_first(train_set), size), train_set)
        # Under vmap the runs are initialized one after another: flax's orthogonal initializer (ROR's LSTM) runs
        # LAPACK's QR, whose batched CPU kernel deadlocked XLA's 2-thread pool with 5 runs vmapped.
        model = jax.custom_batching.sequential_vmap(learner.init)(key_model)
        policy = ppo.ppo_init(key_policy, config.ppo, learner.policy_dim, env.action_dim, learner.policy_angle_dims)
        start = TrainState(model, policy, buf, key, jnp.zeros((), jnp.int32))
        model, policy, infos, ppo_info, selected = learn_and_optimize(
            key_learn, key_ppo, learner, config, start, buf, heldout
        )
        evals = policy_episodes(key_eval, env, executor, model, policy, config.eval_episodes)
        metrics = OfflineMetrics(
            returns=jnp.sum(evals.rewards, axis=-1),
            estimation_error=estimation_error(executor, evals),
            model_error=learner.model_error(model, dataset),
            elbo=infos.elbo,
            accept_rate=infos.accept_rate,
            smoothed_fraction=jnp.broadcast_to(infos.smoothed_fraction, infos.elbo.shape),
            ppo_return=jnp.nanmean(ppo_info.episode_return[-5:]),
            selected_step=selected,
        )
        return OfflineState(model, policy), metrics

    return learn_offline


__all__ = [
    "OFFLINE_MODEL_STEPS",
    "OFFLINE_PPO_UPDATES",
    "OfflineMetrics",
    "OfflineState",
    "collect_dataset",
    "make_offline",
    "offline_config",
    "pink_noise",
]

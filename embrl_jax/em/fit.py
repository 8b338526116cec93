"""Fitting the transition model: its state, initialization, optimizer, noise floor and decoupled noise.

What every model-learning step shares (the EM step, the regression baselines,
ROR): ``EMState`` and ``Batch``, the initial state of a network or a parametric
transition, the clipped Adam that updates it, the noise floor of a learned
``Q_phi``, the inflated noise the E-step filters with (§V-A), and the finiteness
guards that keep a non-finite update out of the parameters.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from embrl_jax import linalg, models
from embrl_jax.config import EMConfig


class EMState(NamedTuple):
    """Carried model-learning state."""

    dynamics: models.DynamicsParams
    opt_state: Any  # optax state of the dynamics optimizer
    reward: Any  # flax variables of the reward model (unused when the reward is known)
    reward_opt_state: Any
    step: jax.Array  # () int32, model-learning steps taken
    step_scale: jax.Array  # () multiplier of the M-step update, halved on each rejection


class Batch(NamedTuple):
    """A batch of B trajectories."""

    observations: jax.Array  # (B, T+1, O) (or (B, T+1, ...) with a custom observation density)
    actions: jax.Array  # (B, T, A)
    rewards: jax.Array | None = None  # (B, T); needed only where the reward is learned (env.reward_known False)
    # (B, T) bool, the steps that happened (episodes that ended early, ``embrl_jax.ssm``); None: all did
    transition_mask: jax.Array | None = None


def dynamics_optimizer(config: EMConfig) -> optax.GradientTransformation:
    """Clipped Adam, with its own step size for the noise factor ``chol_raw``."""

    def labels(params: models.DynamicsParams) -> models.DynamicsParams:
        return params.replace(net=jax.tree.map(lambda _: "net", params.net), chol_raw="noise")

    # A known noise gets zero updates: its Cholesky factor stays what em_init set.
    noise = optax.set_to_zero() if config.known_noise else optax.adam(config.noise_learning_rate)
    adam = optax.multi_transform(
        {"net": optax.adamw(config.learning_rate, weight_decay=config.weight_decay), "noise": noise}, labels
    )
    return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), adam)


def em_init(
    key: jax.Array, env, config: EMConfig, state_dim: int | None = None, angle_dims: tuple[int, ...] | None = None
) -> EMState:
    """Initial model-learning state for a task.

    Args:
      key: PRNG key.
      env: the task (``state_dim``, ``action_dim``).
      config: settings.
      state_dim: model state size; default ``env.state_dim`` (OR passes the
        observation size).
      angle_dims: the model state's angle coordinates, which the network sees
        as ``(sin, cos)`` under ``config.angle_features``; default the task's
        ``angle_dims`` (OR passes its observations'). Ignored without
        ``config.angle_features``.

    With ``config.known_noise`` the noise factor is the Cholesky factor of
    the task's ``transition_cov`` (``(state_dim, state_dim)``).

    Returns:
      ``EMState``.
    """
    key_dyn, key_rew = jax.random.split(key)
    dim = env.state_dim if state_dim is None else state_dim
    angles = model_angle_dims(env, config, angle_dims)
    dynamics = models.init_dynamics(key_dyn, dim, env.action_dim, config.hidden, config.init_noise, angles)
    return _em_state(key_rew, dynamics, dim, env, config)


def _em_state(key, dynamics: models.DynamicsParams, dim: int, env, config: EMConfig) -> EMState:
    """The state of fresh dynamics: known noise if asked, a reward model from ``key``, fresh optimizers."""
    if config.known_noise:
        dynamics = dynamics.replace(chol_raw=_known_chol_raw(env, dim, dynamics.chol_raw.dtype))
    reward = models.init_reward(key, dim, env.action_dim, config.hidden)
    opt = dynamics_optimizer(config)
    rew_opt = optax.adam(config.reward_learning_rate)
    return EMState(
        dynamics, opt.init(dynamics), reward, rew_opt.init(reward), jnp.zeros((), jnp.int32), jnp.ones((), dynamics.chol_raw.dtype)
    )


def em_init_parametric(
    key: jax.Array, params, mean_fn, env, config: EMConfig, state_dim: int | None = None
) -> EMState:
    """Initial model-learning state of a parametric transition ``f(s, a) = mean_fn(params, s, a)``.

    The same EM as the network's (``model_learning_step``: the E-step of
    ``config.estimator``, gated M-steps on ``params`` and on ``Q_phi``, the
    noise floor and inflation), on any pytree of float parameters and a pure
    ``mean_fn(params, state (D,), action (A,)) -> (D,)``: a physical model's
    constants, for instance. ``config.learning_rate`` is the parameters' Adam
    step size and ``config.weight_decay`` pulls them to zero (keep it 0 for
    physical constants); ``config.hidden`` and ``angle_features`` do not apply.
    With ``config.known_noise`` the noise is the task's ``transition_cov``.

    Args:
      key: PRNG key (for the reward model, learned where ``env.reward_known``
        is False).
      params: initial parameters.
      mean_fn: the mean map.
      env: the task's known parts (``action_dim``, ``state_dim`` unless given).
      config: settings.
      state_dim: the model's state size; default ``env.state_dim``.

    Returns:
      ``EMState``, for ``model_learning_step``.
    """
    dim = env.state_dim if state_dim is None else state_dim
    dynamics = models.parametric_dynamics(params, mean_fn, dim, config.init_noise)
    out = jax.eval_shape(models.transition_fn(dynamics), jnp.zeros(dim), jnp.zeros(env.action_dim))
    if tuple(out.shape) != (dim,):
        raise ValueError(f"mean_fn(params, state, action) must return shape ({dim},), got {tuple(out.shape)}")
    return _em_state(key, dynamics, dim, env, config)


def model_angle_dims(env, config: EMConfig, angle_dims: tuple[int, ...] | None = None) -> tuple[int, ...]:
    """The coordinates a learned network embeds as ``(sin, cos)``: none unless ``config.angle_features``.

    ``angle_dims`` overrides the task's state ``angle_dims`` (a model of the
    observations passes the task's ``obs_angle_dims``).
    """
    if not config.angle_features:
        return ()
    return tuple(getattr(env, "angle_dims", ())) if angle_dims is None else tuple(angle_dims)


def _known_chol_raw(env, dim: int, dtype) -> jax.Array:
    """``chol_raw`` (strict lower part of L, log of its diagonal) of the task's transition noise."""
    cov = getattr(env, "transition_cov", None)
    if cov is None and hasattr(env, "true_ssm"):
        cov = env.true_ssm().transition_cov
    if cov is None:
        raise ValueError("EMConfig.known_noise needs a task with transition_cov (or true_ssm())")
    cov = jnp.asarray(cov, dtype)
    if cov.shape != (dim, dim):
        raise ValueError(f"EMConfig.known_noise: the task's transition_cov must be ({dim}, {dim}), got {cov.shape}")
    chol = linalg.cholesky(cov)
    return jnp.tril(chol, -1) + jnp.diag(jnp.log(jnp.diagonal(chol)))


def noise_floor(params: models.DynamicsParams, config: EMConfig) -> models.DynamicsParams:
    """``params`` with a learned ``Q_phi``'s diagonal raised to ``config.min_noise`` (a known one is left as it is)."""
    return params if config.known_noise else _floored(params, config.min_noise)


def _floored(params: models.DynamicsParams, min_noise: float) -> models.DynamicsParams:
    raw = params.chol_raw
    diag = jnp.maximum(jnp.diagonal(raw), 0.5 * jnp.log(min_noise))
    return params.replace(chol_raw=jnp.tril(raw, -1) + jnp.diag(diag))


def filter_noise(params: models.DynamicsParams, config: EMConfig, step: jax.Array) -> jax.Array:
    """The decoupled, inflated transition noise ``Q_hat`` used only by the E-step (§V-A)."""
    q = models.noise_cov(params)
    if config.inflation == "offset":
        offset = config.noise_offset * config.noise_offset_decay ** step.astype(q.dtype)
        return q + offset * jnp.eye(q.shape[-1], dtype=q.dtype)
    scale = 1.0 + (config.noise_scale - 1.0) * config.noise_scale_decay ** step.astype(q.dtype)
    return scale * q


def all_finite(tree) -> jax.Array:
    """``()`` bool: every floating-point entry of ``tree`` is finite."""
    flags = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree) if jnp.issubdtype(jnp.result_type(x), jnp.inexact)]
    return functools.reduce(jnp.logical_and, flags, jnp.asarray(True))


def finite_trajectories(tree) -> jax.Array:
    """``(B,)`` bool: trajectory ``b``'s floating-point entries of ``tree`` (leaves batched on axis 0) are finite."""
    leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(jnp.result_type(x), jnp.inexact)]
    flags = [jnp.all(jnp.isfinite(x.reshape(x.shape[0], -1)), axis=-1) for x in leaves]
    return functools.reduce(jnp.logical_and, flags[1:], flags[0])


def keep_finite(ok: jax.Array, new, old):
    """``new`` where ``ok`` (``()`` bool), else ``old``, leaf by leaf."""
    return jax.tree.map(lambda x, y: jnp.where(ok, x, y), new, old)

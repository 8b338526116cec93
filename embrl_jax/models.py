"""Learned models (flax.linen): residual dynamics with Cholesky noise, reward model.

The learned transition (paper §V-D) is ``s' = s + net_phi(s, a) + v``,
``v ~ N(0, Q_phi)``, with ``Q_phi = L L^T`` and ``L`` lower triangular with a
positive diagonal (``exp`` of a free parameter). Together with a task's known
parts (``observation_fn``, ``observation_cov``, ``init_mean``, ``init_cov``)
it is a ``GaussianSSM`` (``dynamics_ssm``).

Sizes and initialization are our choices (the paper does not publish them):
two hidden layers of 64 tanh units — enough for the paper's low-dimensional
tasks, small enough for CPU training; the output layer starts at zero so the
initial model is the identity map ``s' = s`` (a neutral start for the first
E-step, where a random residual would drag the filter away from the data);
``Q_phi`` starts at ``init_noise * I`` (``EMConfig.init_noise``).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from embrl_jax.ssm import GaussianSSM


class ResidualMLP(nn.Module):
    """``net(s, a)``: the predicted change of state; ``(D,), (A,) -> (D,)``."""

    state_dim: int
    hidden: Sequence[int] = (64, 64)

    @nn.compact
    def __call__(self, state: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([state, action], axis=-1)
        for width in self.hidden:
            x = jnp.tanh(nn.Dense(width)(x))
        return nn.Dense(self.state_dim, kernel_init=nn.initializers.zeros)(x)


class RewardMLP(nn.Module):
    """``r(s, a, s')`` for tasks whose reward the learner must learn; ``-> ()``."""

    hidden: Sequence[int] = (64, 64)

    @nn.compact
    def __call__(self, state: jax.Array, action: jax.Array, next_state: jax.Array) -> jax.Array:
        x = jnp.concatenate([state, action, next_state], axis=-1)
        for width in self.hidden:
            x = jnp.tanh(nn.Dense(width)(x))
        return nn.Dense(1)(x)[..., 0]


class DynamicsParams(NamedTuple):
    """Parameters of the learned transition."""

    net: Any  # flax variables of ResidualMLP
    chol_raw: jax.Array  # (D, D): strict lower part is L's, diagonal is log diag(L)


def init_dynamics(
    key: jax.Array,
    state_dim: int,
    action_dim: int,
    hidden: Sequence[int] = (64, 64),
    init_noise: float = 0.1,
) -> DynamicsParams:
    """Initial dynamics parameters: identity mean map, ``Q_phi = init_noise * I``.

    Args:
      key: PRNG key.
      state_dim: ``D``.
      action_dim: ``A``.
      hidden: hidden layer widths.
      init_noise: the initial ``Q_phi`` diagonal (a variance).

    Returns:
      ``DynamicsParams``.
    """
    if init_noise <= 0:
        raise ValueError(f"init_noise must be positive, got {init_noise}")
    net = ResidualMLP(state_dim, tuple(hidden)).init(key, jnp.zeros(state_dim), jnp.zeros(action_dim))
    chol_raw = 0.5 * jnp.log(init_noise) * jnp.eye(state_dim)
    return DynamicsParams(net, chol_raw)


def noise_chol(params: DynamicsParams) -> jax.Array:
    """``L`` with ``Q_phi = L L^T``; ``(D, D)`` lower triangular, positive diagonal."""
    raw = params.chol_raw
    return jnp.tril(raw, -1) + jnp.diag(jnp.exp(jnp.diagonal(raw)))


def noise_cov(params: DynamicsParams) -> jax.Array:
    """``Q_phi``; ``(D, D)``."""
    chol = noise_chol(params)
    return chol @ chol.T


def _hidden_widths(variables) -> tuple[int, ...]:
    """The hidden widths of an MLP, read off its (static) parameter shapes."""
    layers = variables["params"]
    return tuple(int(layers[f"Dense_{i}"]["kernel"].shape[-1]) for i in range(len(layers) - 1))


def transition_fn(params: DynamicsParams) -> Callable:
    """The mean map ``f_phi(s, a) = s + net_phi(s, a)``; ``(D,), (A,) -> (D,)``."""
    state_dim = params.chol_raw.shape[-1]
    module = ResidualMLP(state_dim, _hidden_widths(params.net))

    def f(state, action):
        return state + module.apply(params.net, state, action)

    return f


def dynamics_ssm(
    params: DynamicsParams,
    env,
    noise: jax.Array | None = None,
) -> GaussianSSM:
    """The learned model as a ``GaussianSSM`` with a task's known parts.

    Args:
      params: dynamics parameters.
      env: any object with ``observation_fn``, ``observation_cov``,
        ``init_mean``, ``init_cov`` (a task of the suite, or its
        ``true_ssm()``).
      noise: the transition covariance to use; default ``Q_phi`` (the
        filter's inflated ``Q_hat`` is passed here by the E-step).
      hidden: hidden layer widths (must match ``init_dynamics``).

    Returns:
      ``GaussianSSM``.
    """
    dtype = jnp.result_type(params.chol_raw)
    return GaussianSSM(
        transition_fn=transition_fn(params),
        observation_fn=env.observation_fn,
        transition_cov=noise_cov(params) if noise is None else noise,
        observation_cov=jnp.asarray(env.observation_cov, dtype),
        init_mean=jnp.asarray(env.init_mean, dtype),
        init_cov=jnp.asarray(env.init_cov, dtype),
    )


def init_reward(key: jax.Array, state_dim: int, action_dim: int, hidden: Sequence[int] = (64, 64)):
    """Initial reward-model variables for ``RewardMLP``."""
    s, a = jnp.zeros(state_dim), jnp.zeros(action_dim)
    return RewardMLP(tuple(hidden)).init(key, s, a, s)


def reward_fn(params) -> Callable:
    """The learned reward ``r(s, a, s') -> ()``."""
    module = RewardMLP(_hidden_widths(params))
    return lambda s, a, s_next: module.apply(params, s, a, s_next)

"""The model MDP: an MDP as pure functions, the one PPO trains its policy in (paper §V-E).

EMBRL optimizes its policy in the learned MDP ``s_0 ~ N(mu0, Sigma0)``,
``s' ~ N(s + net_phi(s, a), Q_phi)``. PPO (``embrl_jax.ppo``) sees an MDP
only as pure functions (``ModelMDP``), so the same code trains in a learned
model, in a true-state simulator, or in a test's toy system.
``mdp_from_ssm`` builds the MDP of a ``GaussianSSM``; ``check_mdp`` says, at
trace time, whether an MDP fits a policy's shapes; ``env_reset`` starts
parallel episodes (``EnvState``) in it.

``step_fn`` and ``reward_fn`` see actions clipped to ``[action_low,
action_high]``: whoever runs a policy in the MDP clips with ``clip_action``
first. The clip belongs to the environment, not to the policy
(``embrl_jax.ppo`` explains why that keeps PPO's likelihood ratio exact).

Learned MDPs. ``ModelMDP`` holds callables, so, like ``GaussianSSM``, it
travels into jitted code by closure, not as a jit argument. A learned model
builds it *inside* the jitted function from its parameter pytree::

    def train_policy(key, model_params, ppo_state):
        ssm = make_ssm(model_params)            # GaussianSSM of f_phi, Q_phi, mu0, Sigma0
        mdp = mdp_from_ssm(ssm, reward_fn, horizon, low, high)
        return ppo.ppo_train(key, ppo_state, mdp, config)

    jax.jit(train_policy)(key, model_params, ppo_state)
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from embrl_jax import checks, linalg
from embrl_jax.ssm import GaussianSSM


class ModelMDP(NamedTuple):
    """An MDP as pure functions (holds callables: pass it by closure into jitted code).

    ``D`` is the state dimension, ``A`` the action dimension. ``step_fn`` and
    ``reward_fn`` receive actions already clipped to ``[action_low,
    action_high]``. ``terminal_fn`` is evaluated on the state an action leads
    to; return ``False`` for tasks that only end at the horizon.
    """

    init_fn: Callable[[jax.Array], jax.Array]  # key -> s_0 (D,)
    step_fn: Callable[[jax.Array, jax.Array, jax.Array], jax.Array]  # key, s (D,), a (A,) -> s' (D,)
    reward_fn: Callable[[jax.Array, jax.Array, jax.Array], jax.Array]  # s (D,), a (A,), s' (D,) -> ()
    terminal_fn: Callable[[jax.Array], jax.Array]  # s' (D,) -> () bool
    horizon: int  # episode length limit (a Python int)
    action_low: jax.Array  # (A,)
    action_high: jax.Array  # (A,)


def _never_terminal(state: jax.Array) -> jax.Array:
    del state
    return jnp.asarray(False)


def mdp_from_ssm(
    ssm: GaussianSSM,
    reward_fn: Callable[[jax.Array, jax.Array, jax.Array], jax.Array],
    horizon: int,
    action_low: ArrayLike,
    action_high: ArrayLike,
    terminal_fn: Callable[[jax.Array], jax.Array] | None = None,
) -> ModelMDP:
    """The MDP of a Gaussian state-space model: ``s_0 ~ N(mu0, Sigma0)``, ``s' ~ N(f(s, a), Q)``.

    This is the MDP EMBRL optimizes its policy in (Algorithm 1, line 16) when
    ``ssm`` is the learned model (``f(s, a) = s + net_phi(s, a)``, ``Q =
    Q_phi``). Observations play no part. Call it inside the jitted function
    that builds ``ssm`` from the model parameters.

    Args:
      ssm: the model; ``transition_fn``, ``transition_cov``, ``init_mean`` and
        ``init_cov`` are used.
      reward_fn: ``r(s (D,), a (A,), s' (D,)) -> ()``, the known or learned reward.
      horizon: episode length.
      action_low: ``(A,)`` lower action bounds.
      action_high: ``(A,)`` upper action bounds.
      terminal_fn: ``(D,) -> ()`` bool; ``None`` for episodes that only end at
        the horizon.

    Returns:
      a ``ModelMDP``.

    >>> import jax, jax.numpy as jnp
    >>> from embrl_jax import GaussianSSM
    >>> ssm = GaussianSSM(lambda s, a: s + a, lambda s: s, 0.01 * jnp.eye(1), jnp.eye(1),
    ...                   jnp.zeros(1), jnp.eye(1))
    >>> mdp = mdp_from_ssm(ssm, lambda s, a, s2: -s2[0] ** 2, 10, -jnp.ones(1), jnp.ones(1))
    >>> mdp.step_fn(jax.random.key(0), jnp.zeros(1), jnp.ones(1)).shape
    (1,)
    """
    init_chol = linalg.cholesky(jnp.asarray(ssm.init_cov))
    noise_chol = linalg.cholesky(jnp.asarray(ssm.transition_cov))
    init_mean = jnp.asarray(ssm.init_mean)

    def init_fn(key: jax.Array) -> jax.Array:
        noise = jax.random.normal(key, init_mean.shape, init_mean.dtype)
        return init_mean + linalg.mv(init_chol, noise)

    def step_fn(key: jax.Array, state: jax.Array, action: jax.Array) -> jax.Array:
        mean = ssm.transition_fn(state, action)
        noise = jax.random.normal(key, mean.shape, mean.dtype)
        return mean + linalg.mv(noise_chol, noise)

    return ModelMDP(
        init_fn=init_fn,
        step_fn=step_fn,
        reward_fn=reward_fn,
        terminal_fn=_never_terminal if terminal_fn is None else terminal_fn,
        horizon=int(horizon),
        action_low=jnp.asarray(action_low),
        action_high=jnp.asarray(action_high),
    )


def clip_action(action: jax.Array, low: ArrayLike, high: ArrayLike) -> jax.Array:
    """``clip(action (..., A), low (A,), high (A,))`` with explicit broadcasting."""
    low = jnp.broadcast_to(jnp.asarray(low, action.dtype), action.shape)
    high = jnp.broadcast_to(jnp.asarray(high, action.dtype), action.shape)
    return jnp.clip(action, low, high)


def check_mdp(mdp: ModelMDP, state_dim: int, action_dim: int) -> None:
    """Raises ``ValueError`` when ``mdp`` does not fit a policy for ``(D,) -> (A,)`` (at trace time)."""
    checks.positive_int("mdp.horizon", mdp.horizon)
    for name in ("action_low", "action_high"):
        shape = tuple(np.shape(getattr(mdp, name)))
        if shape != (action_dim,):
            raise ValueError(f"mdp.{name} must have shape (A,) = ({action_dim},) to match the policy, got {shape}")
    if checks.is_concrete(mdp.action_low) and checks.is_concrete(mdp.action_high):
        if np.any(np.asarray(mdp.action_low) > np.asarray(mdp.action_high)):
            raise ValueError("mdp.action_low must be <= mdp.action_high elementwise")
    key = jax.eval_shape(lambda: jax.random.key(0))
    state = jax.eval_shape(mdp.init_fn, key)
    if tuple(state.shape) != (state_dim,):
        raise ValueError(
            f"mdp.init_fn must return a state of shape (D,) = ({state_dim},) to match the policy, "
            f"got {tuple(state.shape)}"
        )
    action = jax.ShapeDtypeStruct((action_dim,), state.dtype)
    nxt = jax.eval_shape(mdp.step_fn, key, state, action)
    if tuple(nxt.shape) != (state_dim,):
        raise ValueError(f"mdp.step_fn must return a state of shape ({state_dim},), got {tuple(nxt.shape)}")
    reward = jax.eval_shape(mdp.reward_fn, state, action, state)
    if tuple(reward.shape) != ():
        raise ValueError(f"mdp.reward_fn must return a scalar, got shape {tuple(reward.shape)}")
    done = jax.eval_shape(mdp.terminal_fn, state)
    if tuple(done.shape) != ():
        raise ValueError(f"mdp.terminal_fn must return a scalar, got shape {tuple(done.shape)}")


# ---------------------------------------------------------------------------
# Parallel episodes
# ---------------------------------------------------------------------------


class EnvState(NamedTuple):
    """The ``N`` parallel episodes of a rollout."""

    states: jax.Array  # (N, D) current MDP states
    steps: jax.Array  # (N,) int32 steps taken in the current episode
    returns: jax.Array  # (N,) undiscounted return of the current episode so far


def env_reset(key: jax.Array, mdp: ModelMDP, num_envs: int) -> EnvState:
    """Starts ``num_envs`` episodes from ``mdp.init_fn``.

    Returns:
      ``EnvState(states (N, D), steps (N,) zeros, returns (N,) zeros)``.
    """
    states = jax.vmap(mdp.init_fn)(jax.random.split(key, num_envs))
    zeros = jnp.zeros(num_envs, states.dtype)
    return EnvState(states, jnp.zeros(num_envs, jnp.int32), zeros)

"""Shared machinery of the built-in tasks: noise, clipping, validation, ``true_ssm``.

Every built-in task is a frozen dataclass whose fields are its constants and
which implements ``_dynamics(s, a)`` (the noise-free transition, ``a``
already clipped), ``observation_fn(s)`` and ``reward(s, a, s')``. This base
class turns those into the simulator of the ``embrl_jax.task.POMDP``
protocol with diagonal Gaussian noise::

    s_0     = mu0 + sqrt(diag Sigma0) * e0
    s_{t+1} = f(s_t, clip(a_t)) + sqrt(diag Q) * e
    o_t     = g(s_t) + sqrt(diag R) * e'          e0, e, e' ~ N(0, I)

and ``true_ssm()`` returns exactly ``(f(., clip(.)), g, Q, R, mu0, Sigma0)``.
All covariances are diagonal, so their Cholesky factors are the elementwise
square roots (exact, also for zero variances).
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from embrl_jax import checks
from embrl_jax.ssm import GaussianSSM


def default_float(x) -> jax.Array:
    """``x`` as a JAX array of the default float dtype (float32, or float64 under x64)."""
    return jnp.asarray(x, dtype=jnp.result_type(float))


def wrap_angle(angle: jax.Array) -> jax.Array:
    """Maps an angle to ``(-pi, pi]`` smoothly in the sense of ``atan2(sin, cos)``."""
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def rk4(deriv, state: jax.Array, action: jax.Array, dt: float, substeps: int) -> jax.Array:
    """Integrates ``ds/dt = deriv(s, a)`` over ``dt`` with ``substeps`` classical RK4 steps.

    The substeps are unrolled in Python (a static count), so the result is a
    smooth, jittable function of ``(s, a)``.
    """
    h = dt / substeps
    for _ in range(substeps):
        k1 = deriv(state, action)
        k2 = deriv(state + 0.5 * h * k1, action)
        k3 = deriv(state + 0.5 * h * k2, action)
        k4 = deriv(state + h * k3, action)
        state = state + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return state


def body_velocity_step(state: jax.Array, forward, lateral, turn_rate, dt: float) -> jax.Array:
    """Exact pose update for constant body-frame velocities over ``dt``.

    A planar body at pose ``[x, y, theta]`` moving with forward speed ``v_x``,
    lateral speed ``v_y`` (both in its own frame) and turn rate ``omega``
    follows a circular arc; integrating the rotated velocity in closed form::

        [x', y'] = [x, y] + dt sinc(omega dt / 2) R(theta + omega dt / 2) [v_x, v_y]
        theta'   = theta + omega dt

    with ``sinc(u) = sin(u) / u`` (smooth at ``u = 0``, where it is the Euler
    step). The heading stays unwrapped.

    Args:
      state: ``(3,)`` pose ``[x, y, theta]``.
      forward, lateral, turn_rate: ``()`` body-frame velocities.
      dt: the time step.

    Returns:
      ``(3,)`` the pose after ``dt``.
    """
    x, y, theta = state[0], state[1], state[2]
    half = 0.5 * turn_rate * dt
    scale = dt * jnp.sinc(half / jnp.pi)  # jnp.sinc(u) = sin(pi u) / (pi u)
    heading = theta + half
    cos, sin = jnp.cos(heading), jnp.sin(heading)
    dx = scale * (forward * cos - lateral * sin)
    dy = scale * (forward * sin + lateral * cos)
    return jnp.stack([x + dx, y + dy, theta + 2.0 * half])


@dataclasses.dataclass(frozen=True)
class GaussianTask:
    """Base of the built-in tasks (not registered itself).

    Subclasses are frozen dataclasses; they set the class constants below and
    implement ``_dynamics``, ``observation_fn``, ``reward``, ``_init_mean`` and
    ``_init_var``. Fields named in ``_positive``/``_nonnegative`` are validated
    as finite scalars, ``_counts`` as positive ints, and ``_vectors`` maps a
    tuple-valued field to its required length.
    """

    state_dim: ClassVar[int]
    obs_dim: ClassVar[int]
    action_dim: ClassVar[int]
    reward_known: ClassVar[bool] = True
    # The state coordinates that are (unwrapped) angles, and the observation coordinates that are an angle
    # plus noise: the learned networks see them as (sin, cos) under EMConfig.angle_features.
    angle_dims: ClassVar[tuple[int, ...]] = ()
    obs_angle_dims: ClassVar[tuple[int, ...]] = ()
    observation_log_prob: ClassVar[None] = None
    # A task whose reward depends only on observed coordinates defines
    # observation_reward(o, a, o') -> (); the observation-space baselines then
    # use it instead of learning a reward model.
    observation_reward: ClassVar[None] = None
    _positive: ClassVar[tuple[str, ...]] = ()
    _nonnegative: ClassVar[tuple[str, ...]] = ()
    _vectors: ClassVar[dict[str, int]] = {}
    _counts: ClassVar[tuple[str, ...]] = ("horizon",)

    def __post_init__(self):
        for name in self._counts:
            checks.positive_int(f"{type(self).__name__}: {name}", getattr(self, name))
        for name in self._positive + self._nonnegative:
            value = getattr(self, name)
            if not checks.is_number(value) or not math.isfinite(value):
                raise ValueError(f"{type(self).__name__}: {name} must be a finite number, got {value!r}")
            if name in self._positive and value <= 0:
                raise ValueError(f"{type(self).__name__}: {name} must be > 0, got {value!r}")
            if name in self._nonnegative and value < 0:
                raise ValueError(f"{type(self).__name__}: {name} must be >= 0, got {value!r}")
        for name, length in self._vectors.items():
            value = getattr(self, name)
            ok = isinstance(value, tuple) and len(value) == length and all(checks.is_number(v) for v in value)
            if not ok or not all(math.isfinite(v) for v in value):
                raise ValueError(
                    f"{type(self).__name__}: {name} must be a tuple of {length} finite numbers, got {value!r}"
                )

    # -- declared structure -------------------------------------------------

    @property
    def obs_shape(self) -> tuple[int, ...]:
        """Shape of one observation."""
        return (self.obs_dim,)

    @property
    def action_low(self) -> np.ndarray:
        """``(A,)`` lower action bounds (normalized actions: -1)."""
        return -np.ones(self.action_dim, np.float32)

    @property
    def action_high(self) -> np.ndarray:
        """``(A,)`` upper action bounds (normalized actions: +1)."""
        return np.ones(self.action_dim, np.float32)

    def _transition_var(self) -> np.ndarray:
        """``(D,)`` diagonal of ``Q``: ``transition_noise`` in every coordinate."""
        return np.full(self.state_dim, self.transition_noise, np.float64)

    def _observation_var(self) -> np.ndarray:
        """``(O,)`` diagonal of ``R``: ``obs_noise`` in every coordinate."""
        return np.full(self.obs_dim, self.obs_noise, np.float64)

    def _init_mean(self) -> np.ndarray:
        raise NotImplementedError

    def _init_var(self) -> np.ndarray:
        raise NotImplementedError

    def _dynamics(self, state: jax.Array, action: jax.Array) -> jax.Array:
        raise NotImplementedError

    @property
    def init_mean(self) -> jax.Array:
        """``(D,)`` mean of ``s_0``."""
        return default_float(self._init_mean())

    @property
    def init_cov(self) -> jax.Array:
        """``(D, D)`` covariance of ``s_0`` (diagonal)."""
        return default_float(np.diag(self._init_var()))

    @property
    def transition_cov(self) -> jax.Array:
        """``(D, D)`` transition noise covariance ``Q`` (diagonal)."""
        return default_float(np.diag(self._transition_var()))

    @property
    def observation_cov(self) -> jax.Array:
        """``(O, O)`` observation noise covariance ``R`` (diagonal)."""
        return default_float(np.diag(self._observation_var()))

    # -- checks ---------------------------------------------------------------

    def _check_state(self, state) -> jax.Array:
        state = jnp.asarray(state)
        if state.shape != (self.state_dim,):
            raise ValueError(
                f"{type(self).__name__}: state must have shape (state_dim,) = ({self.state_dim},), "
                f"got {state.shape}"
            )
        return state

    def _check_action(self, action) -> jax.Array:
        action = jnp.asarray(action)
        if action.shape != (self.action_dim,):
            raise ValueError(
                f"{type(self).__name__}: action must have shape (action_dim,) = ({self.action_dim},), "
                f"got {action.shape}"
            )
        return action

    # -- the simulator --------------------------------------------------------

    def clip_action(self, action: jax.Array) -> jax.Array:
        """Clips ``(A,)`` to ``[action_low, action_high]``."""
        action = self._check_action(action)
        return jnp.clip(action, self.action_low, self.action_high)

    def transition_mean(self, state: jax.Array, action: jax.Array) -> jax.Array:
        """``f(s, clip(a))``, the noise-free transition; ``(D,), (A,) -> (D,)``.

        This is ``true_ssm().transition_fn``.
        """
        state = self._check_state(state)
        action = self.clip_action(action)
        dtype = jnp.result_type(state, action, float)
        return self._dynamics(state.astype(dtype), action.astype(dtype))

    def init(self, key: jax.Array) -> jax.Array:
        """Samples ``s_0 ~ N(init_mean, init_cov)``; ``(D,)``."""
        mean = self.init_mean
        noise = jax.random.normal(key, mean.shape, mean.dtype)
        return mean + default_float(np.sqrt(self._init_var())) * noise

    def transition(self, key: jax.Array, state: jax.Array, action: jax.Array) -> jax.Array:
        """Samples ``s' = f(s, clip(a)) + v``, ``v ~ N(0, Q)``; ``(D,), (A,) -> (D,)``.

        Raises:
          ValueError: when ``state`` or ``action`` has the wrong shape (at trace time).
        """
        mean = self.transition_mean(state, action)
        noise = jax.random.normal(key, mean.shape, mean.dtype)
        return mean + jnp.asarray(np.sqrt(self._transition_var()), mean.dtype) * noise

    def observe(self, key: jax.Array, state: jax.Array) -> jax.Array:
        """Samples ``o = g(s) + w``, ``w ~ N(0, R)``; ``(D,) -> (O,)``."""
        mean = self.observation_fn(self._check_state(state))
        noise = jax.random.normal(key, mean.shape, mean.dtype)
        return mean + jnp.asarray(np.sqrt(self._observation_var()), mean.dtype) * noise

    def terminal(self, state: jax.Array) -> jax.Array:
        """Built-in tasks never terminate early: fixed-horizon episodes; ``()`` bool."""
        del state
        return jnp.zeros((), bool)

    def observation_fn(self, state: jax.Array) -> jax.Array:
        raise NotImplementedError

    def reward(self, state: jax.Array, action: jax.Array, next_state: jax.Array) -> jax.Array:
        raise NotImplementedError

    def true_ssm(self) -> GaussianSSM:
        """The exact ``GaussianSSM`` of the simulator: ``(f(., clip(.)), g, Q, R, mu0, Sigma0)``."""
        return GaussianSSM(
            transition_fn=self.transition_mean,
            observation_fn=self.observation_fn,
            transition_cov=self.transition_cov,
            observation_cov=self.observation_cov,
            init_mean=self.init_mean,
            init_cov=self.init_cov,
        )

"""Adapters between ``embrl_jax`` tasks and brax environments.

Two directions:

* ``BraxEnv(task)`` exposes any ``embrl_jax.task.POMDP`` under brax's
  ``brax.envs.base.Env`` API, so brax wrappers (``EpisodeWrapper``,
  ``VmapWrapper``, ``AutoResetWrapper``) and brax-style training loops apply.
  The brax ``State`` carries the latent state in ``pipeline_state`` (a
  ``(D,)`` array, not a physics state), the flattened observation in ``obs``
  and the PRNG key of the next step in ``info["rng"]``; ``done`` is
  ``task.terminal(s')`` (wrap in ``EpisodeWrapper(env, task.horizon, 1)`` for
  the time limit).
* ``BraxPOMDP`` / ``from_brax(name)`` turns a brax environment into a POMDP
  whose latent state is its generalized coordinates and velocities ``s = [q,
  qd]``. The transition is one brax environment step from ``(q, qd)`` plus
  additive Gaussian noise: ``f(s, a) = step(init(q, qd), ctrl(a))`` with the
  pipeline re-initialized from ``(q, qd)`` each step (so ``f`` is a function
  of ``s`` alone; brax's own chained rollout carries an iteratively refined
  mass-matrix inverse that agrees to its solver tolerance). Actions are
  normalized to ``[-1, 1]`` and mapped linearly to the actuators' control
  range, as brax's ``inverted_pendulum`` does. The observation is a subset of
  the coordinates (``observed``; e.g. occluding velocities) plus ``N(0,
  obs_noise I)``. ``true_ssm()`` is exact in the same sense as for the native
  tasks.

Built-in reward, termination and initial distribution (our choices, written
after brax's environments; other brax environments need ``reward_fn``):

* ``inverted_pendulum`` (``q = [cart x, hinge angle]``): reward 1 while the
  pole is within 0.2 rad of upright (brax's alive bonus), ``terminal`` when it
  is not (brax's termination); ``s_0 ~ N(0, 0.01^2 I)``.
* ``reacher`` (``q = [joint 0, joint 1, target x, target y]``): reward ``-||tip
  - target|| - ||a||^2`` as in brax; ``s_0`` around brax's ``init_q`` with
  std 0.1 on the four coordinates and 0.005 on the joint velocities; the
  target coordinates get no transition noise (it does not move).

Default noise: ``transition_noise = 1e-4`` (variance per coordinate),
``obs_noise = 1e-2``, ``horizon = 100``; brax's own ``dt`` (0.04 s and 0.02 s).
Only fixed-base systems are supported (``nq == nv``: additive noise on a
quaternion would leave the rotation group). Importing this module imports
brax.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from brax import base as brax_base
from brax import envs as brax_envs
from brax.envs import base as brax_env_base

from embrl_jax import checks
from embrl_jax.ssm import GaussianSSM
from embrl_jax.task import POMDP, check_task, obs_shape

# --------------------------------------------------------------------------
# POMDP -> brax Env


class BraxEnv(brax_env_base.Env):
    """A POMDP under brax's ``Env`` API (see the module docstring).

    >>> import jax, envs
    >>> from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper
    >>> task = envs.make("pendulum")
    >>> env = VmapWrapper(EpisodeWrapper(BraxEnv(task), task.horizon, 1))
    >>> state = env.reset(jax.random.split(jax.random.key(0), 4))
    >>> env.step(state, jax.numpy.zeros((4, 1))).obs.shape
    (4, 2)
    """

    def __init__(self, task: POMDP):
        check_task(task)
        self._task = task

    @property
    def task(self) -> POMDP:
        """The wrapped POMDP."""
        return self._task

    def reset(self, rng: jax.Array) -> brax_env_base.State:
        """Samples ``s_0`` and ``o_0``; ``rng`` is a raw ``(2,)`` uint32 key, as in brax."""
        key_init, key_obs, key_next = jax.random.split(rng, 3)
        state = self._task.init(key_init)
        obs = self._task.observe(key_obs, state).reshape(-1)
        zero = jnp.zeros((), state.dtype)
        return brax_env_base.State(
            pipeline_state=state, obs=obs, reward=zero, done=zero, metrics={}, info={"rng": key_next}
        )

    def step(self, state: brax_env_base.State, action: jax.Array) -> brax_env_base.State:
        """Samples ``s'``, ``o'``, ``r(s, a, s')`` and ``done = terminal(s')``."""
        key_next, key_trans, key_obs = jax.random.split(state.info["rng"], 3)
        task = self._task
        latent = state.pipeline_state
        action = jnp.clip(jnp.asarray(action), task.action_low, task.action_high).astype(latent.dtype)
        nxt = task.transition(key_trans, latent, action)
        obs = task.observe(key_obs, nxt).reshape(-1)
        reward = task.reward(latent, action, nxt).astype(latent.dtype)
        done = task.terminal(nxt).astype(latent.dtype)
        info = {**state.info, "rng": key_next}
        return state.replace(pipeline_state=nxt, obs=obs, reward=reward, done=done, info=info)

    @property
    def observation_size(self) -> int:
        return int(np.prod(obs_shape(self._task)))

    @property
    def action_size(self) -> int:
        return int(self._task.action_dim)

    @property
    def backend(self) -> str:
        return "embrl_jax"


# --------------------------------------------------------------------------
# brax Env -> POMDP


@functools.lru_cache(maxsize=None)
def load_brax_env(name: str, backend: str):
    """Builds (once per name and backend) a brax environment."""
    return brax_envs.get_environment(name, backend=backend)


class _Spec(NamedTuple):
    """Per-environment defaults of the brax -> POMDP adapter."""

    reward: Callable[..., jax.Array]  # (env, s, a, s') -> ()
    terminal: Callable[..., jax.Array] | None  # (env, s) -> () bool
    init_std: tuple[float, ...]  # (D,)
    static: tuple[int, ...]  # coordinates without transition noise


def _pendulum_reward(env, state, action, next_state):
    del env, state, action
    return (jnp.abs(next_state[1]) <= 0.2).astype(next_state.dtype)


def _pendulum_terminal(env, state):
    del env
    return jnp.abs(state[1]) > 0.2


def _reacher_reward(env, state, action, next_state):
    del state
    nq = env.sys.q_size()
    pipeline_state = env.pipeline_init(next_state[:nq], next_state[nq:])
    # Fingertip: 0.11 m along the second link's x axis, as in brax's reacher.
    offset = brax_base.Transform.create(pos=jnp.array([0.11, 0.0, 0.0], next_state.dtype))
    tip = pipeline_state.x.take(1).do(offset).pos
    target = pipeline_state.x.pos[2]
    return -jnp.linalg.norm(tip - target) - jnp.sum(action**2)


_SPECS: dict[str, _Spec] = {
    "inverted_pendulum": _Spec(_pendulum_reward, _pendulum_terminal, (0.01,) * 4, ()),
    "reacher": _Spec(_reacher_reward, None, (0.1, 0.1, 0.1, 0.1, 0.005, 0.005, 0.0, 0.0), (2, 3, 6, 7)),
}


def supported() -> tuple[str, ...]:
    """brax environments with built-in reward and initial distribution."""
    return tuple(_SPECS)


def _as_vector(name: str, value, size: int) -> np.ndarray:
    vector = np.broadcast_to(np.asarray(value, np.float64), (size,)) if np.ndim(value) == 0 else np.asarray(value)
    if vector.shape != (size,):
        raise ValueError(f"{name} must be a scalar or have shape ({size},), got shape {np.shape(value)}")
    if not np.all(np.isfinite(vector)) or np.any(vector < 0):
        raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    return np.asarray(vector, np.float64)


@dataclasses.dataclass(frozen=True)
class BraxPOMDP:
    """A brax environment as a POMDP with latent state ``[q, qd]`` (see the module docstring).

    Attributes:
      env_name: the brax environment (``brax.envs.get_environment`` name).
      backend: brax physics backend.
      horizon: ``T``.
      transition_noise: variance of the additive transition noise, a scalar or
        ``(D,)``; coordinates listed as static by the built-in spec get none.
      obs_noise: observation noise variance (scalar).
      observed: indices of ``s`` that are observed (``None``: all).
      init_std: ``(D,)`` (or scalar) standard deviations of ``s_0`` around
        ``[init_q, 0]``; ``None`` uses the built-in spec.
      reward_fn: ``(s, a, s') -> ()``; required for environments without a
        built-in spec.
      terminal_fn: ``(s) -> bool``; default: the spec's, or never.
    """

    env_name: str
    backend: str = "generalized"
    horizon: int = 100
    transition_noise: Any = 1e-4
    obs_noise: float = 1e-2
    observed: tuple[int, ...] | None = None
    init_std: Any = None
    reward_fn: Callable[[jax.Array, jax.Array, jax.Array], jax.Array] | None = None
    terminal_fn: Callable[[jax.Array], jax.Array] | None = None

    reward_known = True
    observation_log_prob = None

    def __post_init__(self):
        checks.positive_int("BraxPOMDP: horizon", self.horizon)
        if not (isinstance(self.obs_noise, (int, float)) and math.isfinite(self.obs_noise) and self.obs_noise > 0):
            raise ValueError(f"BraxPOMDP: obs_noise must be a finite number > 0, got {self.obs_noise!r}")
        spec = _SPECS.get(self.env_name)
        if spec is None and self.reward_fn is None:
            raise ValueError(
                f"BraxPOMDP: no built-in reward for brax environment {self.env_name!r} "
                f"(built-in: {', '.join(_SPECS)}); pass reward_fn"
            )
        try:
            env = load_brax_env(self.env_name, self.backend)
        except KeyError as err:
            raise ValueError(f"BraxPOMDP: unknown brax environment {self.env_name!r}") from err
        nq, nv = env.sys.q_size(), env.sys.qd_size()
        if nq != nv:
            raise ValueError(
                f"BraxPOMDP: {self.env_name!r} has nq = {nq} != nv = {nv} (free or ball joints); "
                "additive Gaussian noise on [q, qd] needs a fixed-base system"
            )
        dim = nq + nv
        if self.observed is not None:
            observed = tuple(self.observed)
            if not observed or any(not isinstance(i, int) or not 0 <= i < dim for i in observed):
                raise ValueError(
                    f"BraxPOMDP: observed must be a non-empty tuple of indices in [0, {dim}), got {observed!r}"
                )
        init_std = spec.init_std if self.init_std is None and spec is not None else self.init_std
        init_std = _as_vector("init_std", 0.0 if init_std is None else init_std, dim)
        noise = _as_vector("transition_noise", self.transition_noise, dim).copy()
        if spec is not None:
            noise[list(spec.static)] = 0.0
        low, high = np.asarray(env.sys.actuator.ctrl_range, np.float64).T
        # Cached derived constants (not fields: they follow from the fields).
        object.__setattr__(self, "_env", env)
        object.__setattr__(self, "_spec", spec)
        object.__setattr__(self, "_nq", nq)
        object.__setattr__(self, "_init_std", init_std)
        object.__setattr__(self, "_noise", noise)
        object.__setattr__(self, "_ctrl", (low, high))

    # -- structure --------------------------------------------------------

    @property
    def brax_env(self):
        """The underlying brax ``PipelineEnv``."""
        return self._env

    @property
    def dt(self) -> float:
        return float(self._env.dt)

    @property
    def state_dim(self) -> int:
        return 2 * self._nq

    @property
    def obs_dim(self) -> int:
        return self.state_dim if self.observed is None else len(self.observed)

    @property
    def obs_shape(self) -> tuple[int, ...]:
        return (self.obs_dim,)

    @property
    def action_dim(self) -> int:
        return int(self._env.action_size)

    @property
    def action_low(self) -> np.ndarray:
        return -np.ones(self.action_dim, np.float32)

    @property
    def action_high(self) -> np.ndarray:
        return np.ones(self.action_dim, np.float32)

    @property
    def init_mean(self) -> jax.Array:
        mean = np.concatenate([np.asarray(self._env.sys.init_q, np.float64), np.zeros(self._nq)])
        return jnp.asarray(mean, jnp.result_type(float))

    @property
    def init_cov(self) -> jax.Array:
        return jnp.asarray(np.diag(self._init_std**2), jnp.result_type(float))

    @property
    def transition_cov(self) -> jax.Array:
        return jnp.asarray(np.diag(self._noise), jnp.result_type(float))

    @property
    def observation_cov(self) -> jax.Array:
        return jnp.asarray(self.obs_noise * np.eye(self.obs_dim), jnp.result_type(float))

    # -- simulator --------------------------------------------------------

    def _check(self, name: str, value, size: int) -> jax.Array:
        value = jnp.asarray(value)
        if value.shape != (size,):
            raise ValueError(f"BraxPOMDP({self.env_name!r}): {name} must have shape ({size},), got {value.shape}")
        return value

    def _brax_step(self, state: jax.Array, action: jax.Array) -> jax.Array:
        """One brax step from ``(q, qd)`` as brax computes it (non-finite where its physics fails)."""
        state = self._check("state", state, self.state_dim)
        action = jnp.clip(self._check("action", action, self.action_dim), -1.0, 1.0)
        low, high = self._ctrl
        ctrl = jnp.asarray(low, action.dtype) + 0.5 * (action + 1.0) * jnp.asarray(high - low, action.dtype)
        pipeline_state = self._env.pipeline_init(state[: self._nq], state[self._nq :])
        pipeline_state = self._env.pipeline_step(pipeline_state, ctrl)
        return jnp.concatenate([pipeline_state.q, pipeline_state.qd]).astype(state.dtype)

    def physics_valid(self, state: jax.Array, action: jax.Array) -> jax.Array:
        """Whether one brax step from ``state`` stays in brax's valid regime (a finite result); ``()`` bool.

        brax's physics fails far outside the states its environments end
        episodes in: driven for long after the pole fell, four episodes of
        ``inverted_pendulum`` under uniformly random actions (termination
        off) reached ``|angle|`` up to 4e13 and then NaN. ``transition_mean``
        keeps the state where this is False.
        """
        return jnp.all(jnp.isfinite(self._brax_step(state, action)))

    def transition_mean(self, state: jax.Array, action: jax.Array) -> jax.Array:
        """``f(s, clip(a))``: one brax step from ``(q, qd)``; ``(D,), (A,) -> (D,)``.

        Where brax's step is not finite (``physics_valid`` False) the state
        stays as it was: the adapter never makes a non-finite state from a
        finite one. Episodes that end (``terminal``) are not stepped past their
        end, so a task's own runs do not meet this.
        """
        state = self._check("state", state, self.state_dim)
        nxt = self._brax_step(state, action)
        return jnp.where(jnp.all(jnp.isfinite(nxt)), nxt, state)

    def init(self, key: jax.Array) -> jax.Array:
        """``s_0 ~ N(init_mean, init_cov)``; ``(D,)``."""
        mean = self.init_mean
        return mean + jnp.asarray(self._init_std, mean.dtype) * jax.random.normal(key, mean.shape, mean.dtype)

    def transition(self, key: jax.Array, state: jax.Array, action: jax.Array) -> jax.Array:
        """``s' = f(s, clip(a)) + N(0, Q)``; ``(D,), (A,) -> (D,)``."""
        mean = self.transition_mean(state, action)
        noise = jax.random.normal(key, mean.shape, mean.dtype)
        return mean + jnp.asarray(np.sqrt(self._noise), mean.dtype) * noise

    def observation_fn(self, state: jax.Array) -> jax.Array:
        """The observed coordinates of ``s``; ``(D,) -> (O,)``."""
        state = self._check("state", state, self.state_dim)
        return state if self.observed is None else state[jnp.asarray(self.observed)]

    def observe(self, key: jax.Array, state: jax.Array) -> jax.Array:
        """``o = s[observed] + N(0, obs_noise I)``; ``(D,) -> (O,)``."""
        mean = self.observation_fn(state)
        return mean + math.sqrt(self.obs_noise) * jax.random.normal(key, mean.shape, mean.dtype)

    def reward(self, state: jax.Array, action: jax.Array, next_state: jax.Array) -> jax.Array:
        """``r(s, a, s')``: ``reward_fn`` if given, else the built-in one; ``()``."""
        if self.reward_fn is not None:
            return jnp.asarray(self.reward_fn(state, action, next_state))
        return self._spec.reward(self._env, state, action, next_state)

    def terminal(self, state: jax.Array) -> jax.Array:
        """``terminal_fn`` if given, else the built-in criterion, else never; ``()`` bool."""
        if self.terminal_fn is not None:
            return jnp.asarray(self.terminal_fn(state), bool)
        if self._spec is not None and self._spec.terminal is not None:
            return self._spec.terminal(self._env, state)
        return jnp.zeros((), bool)

    def true_ssm(self) -> GaussianSSM:
        """The exact ``GaussianSSM``: ``(f(., clip(.)), g, Q, R, mu0, Sigma0)``."""
        return GaussianSSM(
            transition_fn=self.transition_mean,
            observation_fn=self.observation_fn,
            transition_cov=self.transition_cov,
            observation_cov=self.observation_cov,
            init_mean=self.init_mean,
            init_cov=self.init_cov,
        )


@dataclasses.dataclass(frozen=True)
class BraxInvertedPendulum(BraxPOMDP):
    """brax's ``inverted_pendulum`` with its velocities hidden: the suite's brax task (``brax_inverted_pendulum``).

    ``BraxPOMDP("inverted_pendulum", observed=(0, 1))``: the cart position
    and the hinge angle are observed with ``N(0, 1e-2)`` noise, the two
    velocities not. The episode ends when the pole leans more than 0.2 rad
    (brax's termination), and the reward is 1 per step before that, so the
    return counts the steps the pole stayed up (of ``horizon = 100``).
    ``observation_terminal`` is the same criterion on the observed angle,
    for the observation-space baselines.
    """

    env_name: str = "inverted_pendulum"
    observed: tuple[int, ...] | None = (0, 1)

    def __post_init__(self):
        super().__post_init__()
        if self.env_name != "inverted_pendulum" or self.observed is None or 1 not in self.observed:
            raise ValueError(
                "BraxInvertedPendulum is brax's inverted_pendulum with the hinge angle (coordinate 1) observed; "
                f"got env_name={self.env_name!r}, observed={self.observed!r}"
            )

    def observation_terminal(self, observation: jax.Array) -> jax.Array:
        """brax's termination on the observed hinge angle; ``(O,) -> ()`` bool."""
        return jnp.abs(observation[self.observed.index(1)]) > 0.2


def from_brax(env_name: str, **options) -> BraxPOMDP:
    """Builds ``BraxPOMDP(env_name, **options)``; see ``BraxPOMDP`` for the options.

    >>> task = from_brax("inverted_pendulum", observed=(0, 1))
    >>> task.state_dim, task.obs_dim
    (4, 2)
    """
    fields = {f.name for f in dataclasses.fields(BraxPOMDP)} - {"env_name"}
    unknown = sorted(set(options) - fields)
    if unknown:
        raise ValueError(f"unknown option(s) {unknown} for from_brax; valid: {', '.join(sorted(fields))}")
    return BraxPOMDP(env_name, **options)

"""The task protocol: a POMDP with a known Gaussian structure, and the trajectory it produces.

A task is the true environment an EMBRL learner interacts with. It is an
immutable object (its constants are the fields of a frozen dataclass, so it is
hashable and static under ``jax.jit``) with two faces:

* the **simulator**, used to collect data: ``init(key) -> s_0``,
  ``transition(key, s, a) -> s'``, ``observe(key, s) -> o``,
  ``reward(s, a, s') -> ()`` and ``terminal(s) -> bool`` (a task whose
  ``terminal`` depends on the state has episodes that end early:
  ``ends_early``);
* the **parts a learner may know**: ``observation_fn``, ``observation_cov``,
  ``init_mean``, ``init_cov``, ``reward_known``, ``observation_log_prob``,
  optionally ``observation_reward(o, a, o') -> ()`` (the reward of a task
  whose reward depends only on observed coordinates, for the
  observation-space baselines), and ``true_ssm()``, the exact ``GaussianSSM``
  of the simulator (used by TSR, by tests and for reference filtering).

In the ``docs/design.md`` convention ``s_{t+1} = f(s_t, clip(a_t)) + v``, ``v ~ N(0,
Q)``; ``o_t = g(s_t) + w``, ``w ~ N(0, R)``; ``s_0 ~ N(mu0, Sigma0)``, and
``true_ssm().transition_fn`` is ``f(s, clip(a))`` exactly, so filtering with
``true_ssm()`` is filtering with the true model. A trajectory of length ``T``
has ``states (T+1, D)``, ``observations (T+1, *obs_shape)``, ``actions (T,
A)`` and ``rewards (T,)`` with ``r_t = r(s_t, a_t, s_{t+1})``. An episode
that ended at ``s_k`` (``terminal(s_k)``, ``k < T``) keeps these shapes and
adds ``transition_mask (T,)``, ``True`` for ``t < k``: after the end the
state stays ``s_k``, observations are NaN (missing), actions and rewards 0,
and nothing downstream counts those steps (``embrl_jax.ssm``).

The built-in tasks live in the top-level ``envs`` package
(``envs.make("pendulum")``); any object with these attributes works with
``embrl_jax.rollout`` and the rest of the library.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.core import Literal

from embrl_jax.ssm import GaussianSSM

@runtime_checkable
class POMDP(Protocol):
    """A partially observable task with additive Gaussian transition noise.

    Shapes: ``D = state_dim``, ``A = action_dim``; one observation has shape
    ``obs_shape`` (``(O,)`` with ``O = obs_dim`` for Gaussian observation
    models; any array when ``observation_log_prob`` is given).
    """

    state_dim: int
    obs_dim: int
    action_dim: int
    horizon: int
    # (A,) bounds; the transition clips actions to them.
    action_low: np.ndarray
    action_high: np.ndarray
    # Whether the learner may use ``reward``; False where it must learn a reward model.
    reward_known: bool
    # The shape of one observation, ``(obs_dim,)`` unless the task says otherwise.
    obs_shape: tuple[int, ...]
    # (D,), (D, D), (O, O): the known initial distribution and observation noise.
    init_mean: jax.Array
    init_cov: jax.Array
    observation_cov: jax.Array
    # None for a Gaussian observation model, else ``(state (D,), observation) -> ()``,
    # the density a particle filter must use instead of ``observation_fn``/``observation_cov``.
    observation_log_prob: Callable[[jax.Array, jax.Array], jax.Array] | None

    def init(self, key: jax.Array) -> jax.Array:
        """Samples ``s_0 ~ N(init_mean, init_cov)``; ``(D,)``."""
        ...

    def transition(self, key: jax.Array, state: jax.Array, action: jax.Array) -> jax.Array:
        """Samples ``s' = f(s, clip(a)) + v``; ``(D,), (A,) -> (D,)``."""
        ...

    def observe(self, key: jax.Array, state: jax.Array) -> jax.Array:
        """Samples an observation of ``state``; ``(D,) -> obs_shape``."""
        ...

    def reward(self, state: jax.Array, action: jax.Array, next_state: jax.Array) -> jax.Array:
        """``r(s, a, s')``; ``()``."""
        ...

    def terminal(self, state: jax.Array) -> jax.Array:
        """Whether ``state`` ends an episode (``()`` bool), evaluated on the state an action leads to."""
        ...

    def observation_fn(self, state: jax.Array) -> jax.Array:
        """The noise-free observation ``g(s)``; ``(D,) -> (O,)``."""
        ...

    def true_ssm(self) -> GaussianSSM:
        """The exact ``GaussianSSM`` of the simulator."""
        ...


def _protocol_members(protocol: type) -> tuple[str, ...]:
    """Every attribute (annotation) and method a protocol class declares."""
    names = set(protocol.__annotations__)
    names |= {name for name, value in vars(protocol).items() if callable(value) and not name.startswith("_")}
    return tuple(sorted(names))


# Members the library reads with a default (``obs_shape(env)``: ``(obs_dim,)``).
_DEFAULTED = ("obs_shape",)
# What check_task requires: the protocol itself, so the two cannot disagree.
_REQUIRED = tuple(name for name in _protocol_members(POMDP) if name not in _DEFAULTED)


class TaskTrajectory(NamedTuple):
    """One rollout of a policy on a task, in the ``docs/design.md`` convention."""

    states: jax.Array  # (T+1, D) true states (simulation only)
    observations: jax.Array  # (T+1, *obs_shape)
    actions: jax.Array  # (T, A) actions as applied (clipped to the bounds)
    rewards: jax.Array  # (T,) r(s_t, a_t, s_{t+1})
    # (T,) bool, the steps that happened: True until the episode ended (module docstring). None for a task
    # whose episodes never end early (ends_early), which keeps their programs and buffers as they were.
    transition_mask: jax.Array | None = None


def _depends_on_input(fn: Callable, example) -> bool:
    """Whether ``fn(example)``'s output depends on its input, by a walk over its jaxpr (nothing is computed).

    Conservative: an equation with any dependent input makes all its outputs dependent.
    """
    jaxpr = jax.make_jaxpr(fn)(example).jaxpr
    dependent = set(jaxpr.invars)
    for eqn in jaxpr.eqns:
        if any(not isinstance(v, Literal) and v in dependent for v in eqn.invars):
            dependent.update(eqn.outvars)
    return any(not isinstance(v, Literal) and v in dependent for v in jaxpr.outvars)


def state_terminal(env: POMDP) -> Callable[[jax.Array], jax.Array] | None:
    """``env.terminal`` where episodes end early (``ends_early``), else ``None``: what a state-space MDP ends with."""
    return env.terminal if ends_early(env) else None


def ends_early(env: POMDP) -> bool:
    """Whether ``env``'s episodes can end before the horizon (static).

    ``env.terminates`` (a bool) when the task says; otherwise True exactly
    when ``terminal`` depends on the state or is constantly True, which is
    decided from its traced program (False for an object without a
    ``terminal``). The built-in tasks' ``terminal`` is constantly False:
    their episodes run the full horizon and their data carry no
    ``transition_mask``.
    """
    declared = getattr(env, "terminates", None)
    if declared is not None:
        if not isinstance(declared, (bool, np.bool_)):
            raise ValueError(f"{type(env).__name__}.terminates must be a bool, got {declared!r}")
        return bool(declared)
    if not hasattr(env, "terminal"):  # a learner's view of a task's known parts, without a simulator
        return False
    state = jax.ShapeDtypeStruct((int(env.state_dim),), jnp.result_type(float))
    if _depends_on_input(env.terminal, state):
        return True
    with jax.ensure_compile_time_eval():  # a constant, also when called while tracing
        return bool(env.terminal(jnp.zeros(state.shape, state.dtype)))


def obs_shape(env: POMDP) -> tuple[int, ...]:
    """The shape of one observation of ``env``: ``env.obs_shape``, else ``(obs_dim,)``."""
    return tuple(getattr(env, "obs_shape", (env.obs_dim,)))


def check_task(env: POMDP) -> None:
    """Raises ``ValueError`` naming the problem when ``env`` does not implement ``POMDP``.

    Checks that every attribute and method ``POMDP`` declares exists (all
    missing ones are named; ``obs_shape`` may be left out for ``(obs_dim,)``), that the action bounds have shape ``(A,)`` with
    ``low <= high``, that ``init_mean`` is ``(D,)`` and ``init_cov`` ``(D,
    D)`` (and, for a Gaussian observation model, ``observation_cov`` ``(O,
    O)``), and, by ``jax.eval_shape`` (nothing is computed), that ``init``,
    ``transition``, ``observe``, ``reward`` and ``observation_fn`` return the
    declared shapes (``observation_fn`` ``(O,)`` for a Gaussian observation
    model) and ``true_ssm()`` a ``GaussianSSM``.

    Args:
      env: the task.
    """
    missing = [name for name in _REQUIRED if not hasattr(env, name)]
    if missing:
        raise ValueError(f"{type(env).__name__} does not implement the POMDP protocol: missing {missing}")
    dim, act_dim = int(env.state_dim), int(env.action_dim)
    for name in ("action_low", "action_high"):
        shape = tuple(np.shape(getattr(env, name)))
        if shape != (act_dim,):
            raise ValueError(f"{name} must have shape (action_dim,) = ({act_dim},), got {shape}")
    if np.any(np.asarray(env.action_low) > np.asarray(env.action_high)):
        raise ValueError("action_low must be <= action_high elementwise")
    if int(env.horizon) < 1:
        raise ValueError(f"horizon must be >= 1, got {env.horizon}")
    covs = [("init_mean", (dim,)), ("init_cov", (dim, dim))]
    if env.observation_log_prob is None:
        covs.append(("observation_cov", (int(env.obs_dim),) * 2))
    for name, want in covs:
        shape = tuple(np.shape(getattr(env, name)))
        if shape != want:
            raise ValueError(f"{type(env).__name__}.{name} must have shape {want}, got {shape}")
    if not isinstance(env.true_ssm(), GaussianSSM):
        raise ValueError(f"{type(env).__name__}.true_ssm() must return a GaussianSSM, got {type(env.true_ssm()).__name__}")
    key = jax.eval_shape(lambda: jax.random.key(0))
    dtype = jnp.result_type(float)
    state = jax.ShapeDtypeStruct((dim,), dtype)
    action = jax.ShapeDtypeStruct((act_dim,), dtype)
    checks = (
        ("init(key)", jax.eval_shape(env.init, key), (dim,)),
        ("transition(key, s, a)", jax.eval_shape(env.transition, key, state, action), (dim,)),
        ("observe(key, s)", jax.eval_shape(env.observe, key, state), obs_shape(env)),
        ("reward(s, a, s')", jax.eval_shape(env.reward, state, action, state), ()),
        ("terminal(s)", jax.eval_shape(env.terminal, state), ()),
    )
    if env.observation_log_prob is None:  # a custom density's observation_fn may be anything
        checks += (("observation_fn(s)", jax.eval_shape(env.observation_fn, state), (int(env.obs_dim),)),)
    for what, out, want in checks:
        if tuple(out.shape) != want:
            raise ValueError(f"{type(env).__name__}.{what} must return shape {want}, got {tuple(out.shape)}")

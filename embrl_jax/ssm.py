"""Nonlinear Gaussian state-space models.

The model (``docs/design.md`` conventions)::

    s_0     ~ N(mu0, Sigma0)
    s_{t+1} = f(s_t, a_t) + v_t,   v_t ~ N(0, Q)
    o_t     = g(s_t) + w_t,        w_t ~ N(0, R)

A trajectory of length T has ``observations (T+1, O)``, ``actions (T, A)``
and ``states (T+1, D)``. A NaN entry of ``observations`` means "not
observed"; a row of NaN is a time step with prediction only.

Episodes that end early (a task's ``terminal``) keep the fixed shapes and
carry a ``transition_mask (T,)`` bool: ``False`` at step ``t`` means the
transition ``s_t -> s_{t+1}`` (and the observation ``o_{t+1}``) did not
happen. The filters, smoothers and ELBO terms that take a
``transition_mask`` treat such a step as no step at all: the state stays
where it is (``s_{t+1} = s_t``), ``o_{t+1}`` is ignored, and the step adds
nothing to a log-likelihood, a ``Q`` or an entropy. An episode that ended
at ``s_k`` (mask ``True`` for ``t < k`` only) therefore gives the same
posterior over ``s_{0:k}`` and the same ELBO as the same data cut to length
``k``. ``None`` (the default everywhere) means every step happened.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from embrl_jax import checks, linalg

TransitionFn = Callable[[jax.Array, jax.Array], jax.Array]
ObservationFn = Callable[[jax.Array], jax.Array]


class GaussianSSM(NamedTuple):
    """A nonlinear state-space model with additive Gaussian noise.

    Holds callables, so it travels into jitted code by closure, not as an
    argument: ``jax.jit(lambda o, a: extended_kalman_smoother(ssm, o, a))``.
    """

    transition_fn: TransitionFn  # (D,), (A,) -> (D,)
    observation_fn: ObservationFn  # (D,) -> (O,)
    transition_cov: jax.Array  # (D, D) Q
    observation_cov: jax.Array  # (O, O) R
    init_mean: jax.Array  # (D,) mu0
    init_cov: jax.Array  # (D, D) Sigma0

    @property
    def state_dim(self) -> int:
        return int(np.shape(self.init_mean)[-1])

    @property
    def obs_dim(self) -> int:
        return int(np.shape(self.observation_cov)[-1])


def _shape(x) -> tuple[int, ...]:
    return tuple(np.shape(x))


def check_ssm(ssm: GaussianSSM, action_dim: int | None = None, check_observation: bool = True) -> None:
    """Raises ``ValueError`` naming the argument when ``ssm`` is inconsistent.

    Checks at trace time: ``init_mean`` is ``(D,)``; ``init_cov`` and
    ``transition_cov`` are ``(D, D)`` PSD; ``observation_cov`` is square PSD;
    ``transition_fn`` maps ``(D,), (A,)`` to ``(D,)`` and ``observation_fn``
    maps ``(D,)`` to ``(O,)`` (by ``jax.eval_shape``, nothing is computed).

    Args:
      ssm: the model.
      action_dim: ``A``; when given, the transition function is shape-checked.
      check_observation: whether to check ``observation_fn``/``observation_cov``
        (a particle filter with a custom observation density needs neither).
    """
    mean_shape = _shape(ssm.init_mean)
    if len(mean_shape) != 1:
        raise ValueError(f"init_mean must have shape (D,), got {mean_shape}")
    dim = mean_shape[0]
    linalg.check_covariance("init_cov", ssm.init_cov, dim)
    linalg.check_covariance("transition_cov", ssm.transition_cov, dim)
    dtype = jnp.result_type(ssm.init_mean)
    state = jax.ShapeDtypeStruct((dim,), dtype)
    if action_dim is not None:
        action = jax.ShapeDtypeStruct((action_dim,), dtype)
        try:
            out = jax.eval_shape(ssm.transition_fn, state, action)
        except (TypeError, ValueError, IndexError) as err:
            raise ValueError(
                f"transition_fn must map state ({dim},) and action ({action_dim},) to ({dim},), "
                f"but calling it with those shapes failed: {err}"
            ) from err
        if _shape(out) != (dim,):
            raise ValueError(
                f"transition_fn must map state ({dim},) and action ({action_dim},) to ({dim},), "
                f"got {_shape(out)}"
            )
    if check_observation:
        linalg.check_covariance("observation_cov", ssm.observation_cov)
        obs_dim = _shape(ssm.observation_cov)[0]
        try:
            out = jax.eval_shape(ssm.observation_fn, state)
        except (TypeError, ValueError, IndexError) as err:
            raise ValueError(
                f"observation_fn must map state ({dim},) to ({obs_dim},), but calling it failed: {err}"
            ) from err
        if _shape(out) != (obs_dim,):
            raise ValueError(
                f"observation_fn must map state ({dim},) to ({obs_dim},) to match observation_cov "
                f"{_shape(ssm.observation_cov)}, got {_shape(out)}"
            )


def check_values(name: str, values, allow_infinite: bool = False, allow_nan: bool = True) -> None:
    """``ValueError`` naming the first entry of ``values`` that is infinite (or NaN, unless allowed).

    Only arrays with a value now are checked (a tracer inside ``jit`` passes):
    the public functions catch a bad array a user hands them, at no cost to a
    compiled program. A NaN observation means "not observed" (``docs/design.md``); an
    infinite one is a sensor fault, which the filters' ``outlier_threshold``
    treats as missing and which otherwise turns every estimate into NaN.
    """
    if not checks.is_concrete(values):
        return
    x = np.asarray(values)
    if not np.issubdtype(x.dtype, np.floating):
        return
    bad = ~np.isfinite(x) if not allow_nan else np.isinf(x)
    if allow_infinite:
        bad = bad & ~np.isinf(x)
    if not np.any(bad):
        return
    where = tuple(int(i) for i in np.argwhere(bad)[0])
    kind = "inf" if np.isinf(x[where]) else "NaN"
    hint = ""
    if kind == "inf" and allow_nan:
        hint = "; mark a missing reading NaN, or gate faulty ones with outlier_threshold"
    count = int(np.sum(bad))
    raise ValueError(f"{name} must be finite{' or NaN' if allow_nan else ''}: {name}{list(where)} is {kind} "
                     f"({count} bad {'entry' if count == 1 else 'entries'}){hint}")


def check_trajectory(
    ssm: GaussianSSM,
    observations,
    actions,
    check_observation: bool = True,
    allow_infinite: bool = False,
) -> None:
    """Checks model and data together; raises ``ValueError`` naming the problem.

    Shapes always; values where the arrays have them (outside ``jit``): an
    infinite observation is an error unless ``allow_infinite`` (a filter with
    an ``outlier_threshold`` gates it), and actions must be finite.

    Args:
      ssm: the model.
      observations: ``(T+1, O)`` (with ``check_observation=False`` any
        ``(T+1, ...)``, whose values are not checked).
      actions: ``(T, A)``.
      check_observation: see ``check_ssm``.
      allow_infinite: accept infinite observations.
    """
    obs_shape = _shape(observations)
    act_shape = _shape(actions)
    if len(act_shape) != 2:
        raise ValueError(f"actions must have shape (T, A), got {act_shape}")
    if len(obs_shape) < 1:
        raise ValueError(f"observations must have shape (T+1, O), got {obs_shape}")
    if obs_shape[0] != act_shape[0] + 1:
        raise ValueError(
            f"observations must have one more time step than actions: observations {obs_shape}, "
            f"actions {act_shape} (expected observations ({act_shape[0] + 1}, O))"
        )
    check_ssm(ssm, action_dim=act_shape[1], check_observation=check_observation)
    if check_observation:
        obs_dim = ssm.obs_dim
        if len(obs_shape) != 2 or obs_shape[1] != obs_dim:
            raise ValueError(
                f"observations must have shape (T+1, {obs_dim}) to match observation_cov "
                f"{_shape(ssm.observation_cov)}, got {obs_shape}"
            )
        check_values("observations", observations, allow_infinite=allow_infinite)
    check_values("actions", actions, allow_nan=False)


class Trajectory(NamedTuple):
    """A sampled trajectory in the ``docs/design.md`` convention."""

    states: jax.Array  # (T+1, D)
    observations: jax.Array  # (T+1, O)


def sample_trajectory(key: jax.Array, ssm: GaussianSSM, actions: ArrayLike) -> Trajectory:
    """Samples states and observations from ``ssm`` under a fixed action sequence.

    Args:
      key: PRNG key.
      ssm: the model.
      actions: ``(T, A)``.

    Returns:
      ``Trajectory(states (T+1, D), observations (T+1, O))``.
    """
    actions = jnp.asarray(actions)
    check_ssm(ssm, action_dim=actions.shape[-1])
    key_init, key_trans, key_obs = jax.random.split(key, 3)
    chol_q = linalg.cholesky(ssm.transition_cov)
    chol_r = linalg.cholesky(ssm.observation_cov)
    chol_0 = linalg.cholesky(ssm.init_cov)
    dim = ssm.state_dim
    s0 = ssm.init_mean + chol_0 @ jax.random.normal(key_init, (dim,), chol_0.dtype)

    def _step(state, inputs):
        """Draws s_{t+1} given s_t."""
        action, noise = inputs
        nxt = ssm.transition_fn(state, action) + chol_q @ noise
        return nxt, nxt

    noise = jax.random.normal(key_trans, (actions.shape[0], dim), chol_q.dtype)
    _, rest = jax.lax.scan(_step, s0, (actions, noise))
    states = jnp.concatenate([s0[None], rest], axis=0)
    obs_noise = jax.random.normal(key_obs, (states.shape[0], ssm.obs_dim), chol_r.dtype)
    observations = jax.vmap(ssm.observation_fn)(states) + obs_noise @ chol_r.T
    return Trajectory(states, observations)


def check_transition_mask(transition_mask, num_steps: int) -> jax.Array | None:
    """``transition_mask`` as a ``(T,)`` bool array (``None`` stays ``None``).

    Raises:
      ValueError: when it is not ``(num_steps,)``, or not boolean (a float
        mask would silently be read as "nonzero").
    """
    if transition_mask is None:
        return None
    shape = _shape(transition_mask)
    if shape != (int(num_steps),):
        raise ValueError(f"transition_mask must have shape (T,) = ({int(num_steps)},), one entry per action, got {shape}")
    mask = jnp.asarray(transition_mask)
    if mask.dtype != jnp.bool_:
        raise ValueError(f"transition_mask must be boolean (True: the step happened), got dtype {mask.dtype}")
    return mask


def where_step(happened: jax.Array, new, old):
    """``new`` where a step ``happened`` (a ``()`` bool), else ``old``: a pytree select for masked steps."""
    return jax.tree.map(lambda n, o: jnp.where(happened, n, o), new, old)


def reached(transition_mask: jax.Array | None) -> jax.Array | None:
    """``(..., T+1)`` bool, the states an episode reached: ``s_0`` and each ``s_{t+1}`` whose step happened."""
    if transition_mask is None:
        return None
    return jnp.concatenate([jnp.ones(transition_mask.shape[:-1] + (1,), bool), transition_mask], axis=-1)


def masked_observations(observations: jax.Array, transition_mask: jax.Array | None) -> jax.Array:
    """``observations (T+1, ...)`` with ``o_{t+1}`` set to NaN (missing) where step ``t`` did not happen."""
    if transition_mask is None:
        return observations
    seen = reached(transition_mask)
    return jnp.where(seen.reshape((-1,) + (1,) * (observations.ndim - 1)), observations, jnp.nan)


def observation_mask(observation: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Splits an observation into its finite part and a mask of observed entries.

    Args:
      observation: ``(O,)``, NaN where not observed.

    Returns:
      ``(filled (O,), mask (O,))``: NaN replaced by 0, and 1.0 where observed.
    """
    observed = ~jnp.isnan(observation)
    return jnp.where(observed, observation, 0.0), observed.astype(observation.dtype)


def masked_observation_cov(cov: jax.Array, mask: jax.Array) -> jax.Array:
    """``R`` restricted to observed entries, padded with an identity elsewhere.

    Zeroing the rows and columns of unobserved entries and putting 1 on their
    diagonal decouples them exactly: with the matching rows of the observation
    Jacobian set to 0 and the innovation set to 0, they get zero Kalman gain and
    contribute ``-log(2 pi) / 2`` each to a Gaussian log-density, which
    ``missing_log_norm`` removes.
    """
    return cov * (mask[:, None] * mask[None, :]) + jnp.diag(1.0 - mask)


def missing_log_norm(mask: jax.Array) -> jax.Array:
    """The ``-log(2 pi) / 2`` per unobserved entry added by the padded ``R``."""
    return -0.5 * jnp.log(2.0 * jnp.pi) * jnp.sum(1.0 - mask)


def log_joint(
    ssm: GaussianSSM,
    states: ArrayLike,
    observations: ArrayLike,
    actions: ArrayLike,
    transition_mask: ArrayLike | None = None,
) -> jax.Array:
    """Complete-data log-likelihood ``log p(s_{0:T}, o_{0:T} | a_{0:T-1})``.

    The negative of the paper's Eq. (4) up to its ``(2 pi)`` constants, which
    are included here. Unobserved (NaN) observation entries are marginalized.

    Args:
      ssm: the model.
      states: ``(T+1, D)``.
      observations: ``(T+1, O)``.
      actions: ``(T, A)``.
      transition_mask: optional ``(T,)`` bool; a step that did not happen
        adds neither its transition nor its observation term (module docstring).

    Returns:
      ``()``.
    """
    states = jnp.asarray(states)
    observations = jnp.asarray(observations)
    actions = jnp.asarray(actions)
    transition_mask = check_transition_mask(transition_mask, actions.shape[0])
    chol_0 = linalg.cholesky(ssm.init_cov)
    chol_q = linalg.cholesky(ssm.transition_cov)
    init = linalg.mvn_log_prob(states[0], ssm.init_mean, chol_0)
    predicted = jax.vmap(ssm.transition_fn)(states[:-1], actions)
    trans = linalg.mvn_log_prob(states[1:], predicted, chol_q)
    if transition_mask is not None:
        trans = jnp.where(transition_mask, trans, 0.0)
        observations = masked_observations(observations, transition_mask)
    return init + jnp.sum(trans) + log_observation_path(ssm, states, observations)


def log_observation_path(ssm: GaussianSSM, states: ArrayLike, observations: ArrayLike) -> jax.Array:
    """The observation part of ``log_joint``: ``sum_t log p(o_t | s_t)``, NaN entries marginalized.

    It involves only the observation model (``observation_fn``,
    ``observation_cov``), which the learners know: an M-step that changes the
    dynamics leaves it unchanged.

    Args:
      ssm: the model (only its observation model is used).
      states: ``(T+1, D)``.
      observations: ``(T+1, O)``.

    Returns:
      ``()``.
    """
    states = jnp.asarray(states)
    observations = jnp.asarray(observations)

    def _obs(state, observation):
        filled, mask = observation_mask(observation)
        cov = masked_observation_cov(ssm.observation_cov, mask)
        pred = ssm.observation_fn(state) * mask
        return linalg.mvn_log_prob(filled, pred, linalg.cholesky(cov)) - missing_log_norm(mask)

    return jnp.sum(jax.vmap(_obs)(states, observations))

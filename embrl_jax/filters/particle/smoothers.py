"""Smoothers on a bootstrap particle filter's output: backward simulation and ancestor tracing.

Smoothing: ``backward_simulation_smoother`` draws ``s_T ~ w_T`` and then, for
``t = T-1..0``, ``s_t = s_t^j`` with ``j ~ w_t^j N(s_{t+1}; f(s_t^j, a_t), Q)``
(the exact backward kernel, ``O(N M)`` per step); the ``f(s_t^j, a_t)`` it
needs are the filter's own propagation means, which the filter returns with
``keep_transition_means=True`` so that the smoother does not evaluate ``f``
on every particle a second time. ``trace_ancestors`` follows the genealogy of
``M`` terminal particles drawn by weight.
"""


from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from embrl_jax import checks, linalg
from embrl_jax.filters import resampling as resampling_lib
from embrl_jax.filters.particle.filter import ParticleFilterResult
from embrl_jax.ssm import (
    GaussianSSM,
    check_ssm,
)

BACKWARD_METHODS = ("exact", "mcmc")
"""Backward kernels of ``backward_simulation_smoother``."""

def _check_filter_result(filter_result, actions=None) -> tuple[int, int, int]:
    p_shape = tuple(np.shape(filter_result.particles))
    w_shape = tuple(np.shape(filter_result.log_weights))
    a_shape = tuple(np.shape(filter_result.ancestors))
    if len(p_shape) != 3 or w_shape != p_shape[:2] or a_shape != (p_shape[0] - 1, p_shape[1]):
        raise ValueError(
            "filter_result must have particles (T+1, N, D), log_weights (T+1, N) and ancestors (T, N), got "
            f"particles {p_shape}, log_weights {w_shape}, ancestors {a_shape}"
        )
    means = getattr(filter_result, "transition_means", None)
    if means is not None and tuple(np.shape(means)) != (p_shape[0] - 1,) + p_shape[1:]:
        raise ValueError(
            f"filter_result.transition_means must have shape (T, N, D) = {(p_shape[0] - 1,) + p_shape[1:]} to match "
            f"its particles {p_shape}, got {tuple(np.shape(means))}"
        )
    if actions is not None:
        act_shape = tuple(np.shape(actions))
        if len(act_shape) != 2 or act_shape[0] != p_shape[0] - 1:
            raise ValueError(
                f"actions must have shape ({p_shape[0] - 1}, A) to match filter_result with T+1 = "
                f"{p_shape[0]} time steps, got {act_shape}"
            )
    return p_shape


def _sample_rows(key, logits, fallback_log_weights) -> jax.Array:
    """One index per row of ``logits (M, N)``, drawn with probability ``softmax(row)``.

    A row with no finite entry (every transition density zero or NaN) falls
    back to ``fallback_log_weights (N,)``.
    """
    logits = resampling_lib.sanitize_log_weights(logits)
    row_ok = jnp.isfinite(jnp.max(logits, axis=-1, keepdims=True))
    logits = jnp.where(row_ok, logits, fallback_log_weights[None, :])
    return resampling_lib.categorical_rows(key, logits)


def _whiten(chol, x) -> jax.Array:
    """``L^{-1} x`` for the rows of ``x (K, D)``."""
    return linalg.solve_lower(chol, x.T).T


def _log_kernel(chol_q, next_states, pred) -> jax.Array:
    """``log N(s_{t+1}^m; pred^j, Q)`` up to a constant per row, ``(M, N)``, for ``pred = f(s_t^j, a_t) (N, D)``."""
    pred = _whiten(chol_q, pred)
    target = _whiten(chol_q, next_states)
    # -|x - y|^2 / 2 = x.y - |y|^2 / 2 - |x|^2 / 2; the last term is constant in a row,
    # where only differences matter, so the kernel is one matrix product. Centering on
    # the cloud keeps its rounding relative to the cloud's spread, not the states' size.
    finite = jnp.all(jnp.isfinite(pred), axis=-1, keepdims=True)
    count = jnp.maximum(jnp.sum(finite), 1)
    center = jnp.sum(jnp.where(finite, pred, 0.0), axis=0, keepdims=True) / count
    pred, target = pred - center, target - center
    return target @ pred.T - 0.5 * jnp.sum(pred**2, axis=-1)[None, :]


def _diag_log_kernel(chol_q, next_states, pred) -> jax.Array:
    """``log N(s_{t+1}^m; pred^m, Q)`` up to a constant, ``(M,)``, for ``pred^m = f(parent^m, a_t)``."""
    diff = _whiten(chol_q, next_states - pred)
    return resampling_lib.sanitize_log_weights(-0.5 * jnp.sum(diff**2, axis=-1))


def _mcmc_parents(key, chol_q, next_states, idx, log_weights_t, means: Callable, num_steps: int) -> jax.Array:
    """Independent Metropolis-Hastings moves of the parents ``idx (M,)`` with proposals ``j' ~ w_t``.

    ``means(idx)`` gives ``f(s_t^idx, a_t)``; each move leaves the exact backward kernel invariant.
    """
    num_samples = next_states.shape[0]
    current = _diag_log_kernel(chol_q, next_states, means(idx))
    cdf = resampling_lib.normalized_cdf(log_weights_t)
    for key_mh in jax.random.split(key, num_steps):
        key_prop, key_accept = jax.random.split(key_mh)
        proposal = resampling_lib.inverse_cdf(cdf, jax.random.uniform(key_prop, (num_samples,), next_states.dtype))
        proposed = _diag_log_kernel(chol_q, next_states, means(proposal))
        log_u = jnp.log(jax.random.uniform(key_accept, (num_samples,), next_states.dtype))
        accept = log_u < resampling_lib.sanitize_log_weights(proposed - current)
        # A current parent with NaN/-inf density is always left.
        accept = accept | ~jnp.isfinite(current)
        idx = jnp.where(accept, proposal, idx)
        current = jnp.where(accept, proposed, current)
    return idx


class _BackwardCarry(NamedTuple):
    states: jax.Array  # (M, D) smoothed s_{t+1}
    indices: jax.Array  # (M,) their indices among particles[t+1]


def backward_simulation_smoother(
    key: jax.Array,
    ssm: GaussianSSM,
    filter_result: ParticleFilterResult,
    actions: ArrayLike,
    num_samples: int,
    method: str = "exact",
    num_mcmc_steps: int = 1,
) -> jax.Array:
    """Backward-simulation particle smoother (FFBSi): trajectories from ``p(s_{0:T} | o_{0:T})``.

    Draws ``s_T^m ~ w_T`` i.i.d., then for ``t = T-1, ..., 0`` and every
    sample ``m`` (vectorized over ``m``)::

        s_t^m = s_t^j,   P(j) ∝ w_t^j N(s_{t+1}^m; f(s_t^j, a_t), Q)

    ``method="exact"`` evaluates that kernel over all ``N`` particles:
    ``O(N M)`` per step, with ``f`` evaluated once per particle and shared by
    the ``M`` samples. A ``filter_result`` from
    ``bootstrap_particle_filter(..., keep_transition_means=True)`` carries
    the ``f(s_t^j, a_t)`` the filter computed, and both methods use them
    instead of evaluating ``f`` again; they are the filter's model's, so
    smooth with the model the filter ran on. ``method="mcmc"`` is a cheaper
    approximation for large ``N``: it starts ``j`` at the ancestor of the
    sample's particle at ``t+1`` and takes ``num_mcmc_steps`` independent
    Metropolis-Hastings steps with proposal ``j' ~ w_t``, accepted with
    probability ``min(1, N(s_{t+1}; f(s_t^{j'}), Q) / N(s_{t+1}; f(s_t^j),
    Q))`` (Bunch & Godsill 2013; Dau & Chopin 2022). Each step leaves the
    exact kernel invariant, so more steps approach it; cost ``O(M
    num_mcmc_steps + N)`` per step. If a sample's transition density is zero
    (or NaN) for every particle, its kernel falls back to the filter weights
    ``w_t``.

    Args:
      key: PRNG key.
      ssm: the model: its transition covariance, and its transition
        function unless ``filter_result`` carries ``transition_means``.
      filter_result: output of ``bootstrap_particle_filter``; its
        ``transition_means``, when not None, replace ``ssm.transition_fn``.
      actions: ``(T, A)``, the filter's actions (with stored means only
        their shape is used).
      num_samples: ``M`` (static).
      method: ``"exact"`` or ``"mcmc"``.
      num_mcmc_steps: Metropolis-Hastings steps per time step for ``"mcmc"``.

    Returns:
      ``(M, T+1, D)`` trajectories.

    Raises:
      ValueError: naming the argument, for ``num_samples < 1``, an unknown
        ``method``, ``num_mcmc_steps < 1`` or shapes inconsistent with
        ``filter_result``.
    """
    num_samples = checks.positive_int("num_samples", num_samples)
    num_mcmc_steps = checks.positive_int("num_mcmc_steps", num_mcmc_steps)
    if method not in BACKWARD_METHODS:
        raise ValueError(f"method must be one of {BACKWARD_METHODS}, got {method!r}")
    _, _, dim = _check_filter_result(filter_result, actions)
    check_ssm(ssm, action_dim=np.shape(actions)[1], check_observation=False)
    if dim != ssm.state_dim:
        raise ValueError(f"filter_result particles have state dimension {dim}, ssm has {ssm.state_dim}")
    particles = jnp.asarray(filter_result.particles)
    log_weights = jnp.asarray(filter_result.log_weights, particles.dtype)
    ancestors = jnp.asarray(filter_result.ancestors)
    actions = jnp.asarray(actions)
    chol_q = linalg.cholesky(jnp.asarray(ssm.transition_cov, particles.dtype))
    transition = jax.vmap(ssm.transition_fn, in_axes=(0, None))
    stored = getattr(filter_result, "transition_means", None)
    if stored is not None:
        stored = jnp.asarray(stored, particles.dtype)
    key_final, key_steps = jax.random.split(key)
    final_idx = resampling_lib.multinomial(key_final, log_weights[-1], num_samples)
    final = _BackwardCarry(particles[-1][final_idx], final_idx)

    def _step(carry: _BackwardCarry, inputs):
        """Draws every sample's s_t given its s_{t+1} from the backward kernel."""
        key_t, particles_t, log_weights_t, ancestors_t, action, means_t, happened = inputs

        def means(idx=None):
            """``f(s_t^j, a_t)`` of the particles ``idx`` (all when None): the filter's, or evaluated here."""
            if means_t is not None:
                return means_t if idx is None else means_t[idx]
            return transition(particles_t if idx is None else particles_t[idx], action)

        if method == "exact":
            logits = log_weights_t[None, :] + _log_kernel(chol_q, carry.states, means())
            idx = _sample_rows(key_t, logits, log_weights_t)
        else:
            idx = _mcmc_parents(key_t, chol_q, carry.states, ancestors_t[carry.indices], log_weights_t, means,
                                num_mcmc_steps)
        if happened is not None:  # no step: the filter's particles stayed, so does every sample
            idx = jnp.where(happened, idx, carry.indices)
        states = particles_t[idx]
        return _BackwardCarry(states, idx), states

    step_keys = jax.random.split(key_steps, actions.shape[0])
    mask = getattr(filter_result, "transition_mask", None)
    inputs = (step_keys, particles[:-1], log_weights[:-1], ancestors, actions, stored, mask)
    _, states = jax.lax.scan(_step, final, inputs, reverse=True)
    trajectories = jnp.concatenate([states, final.states[None]], axis=0)  # (T+1, M, D)
    return jnp.swapaxes(trajectories, 0, 1)


class _TraceCarry(NamedTuple):
    indices: jax.Array  # (M,) indices among particles[t+1]


def _trace(filter_result, final_indices) -> jax.Array:
    """Follows ``final_indices`` among ``particles[T]`` back through the ancestors; ``(M, T+1, D)``."""
    particles = jnp.asarray(filter_result.particles)

    def _step(carry: _TraceCarry, ancestors_t):
        """Moves every path from its particle at t+1 to that particle's parent at t."""
        indices = ancestors_t[carry.indices]
        return _TraceCarry(indices), indices

    _, indices = jax.lax.scan(_step, _TraceCarry(final_indices), jnp.asarray(filter_result.ancestors), reverse=True)
    indices = jnp.concatenate([indices, final_indices[None]], axis=0)  # (T+1, M)
    paths = jnp.take_along_axis(particles, indices[:, :, None], axis=1)  # (T+1, M, D)
    return jnp.swapaxes(paths, 0, 1)


def trace_ancestors(key: jax.Array, filter_result: ParticleFilterResult, num_samples: int) -> jax.Array:
    """Genealogy-traced paths: ``M`` terminal particles drawn by weight, followed back through their ancestors.

    Draws ``i_T^m ~ w_T`` i.i.d. and sets ``i_t^m = ancestors[t, i_{t+1}^m]``;
    the paths ``particles[t, i_t^m]`` approximate ``p(s_{0:T} | o_{0:T})``
    (paper §VI-B), collapsing onto few distinct early states when the filter
    resampled often (path degeneracy).

    Args:
      key: PRNG key.
      filter_result: output of ``bootstrap_particle_filter``.
      num_samples: ``M`` (static).

    Returns:
      ``(M, T+1, D)`` paths.
    """
    num_samples = checks.positive_int("num_samples", num_samples)
    _check_filter_result(filter_result)
    final = resampling_lib.multinomial(key, filter_result.log_weights[-1], num_samples)
    return _trace(filter_result, final)


def ancestral_paths(filter_result: ParticleFilterResult) -> jax.Array:
    """The genealogy of every terminal particle, ``(N, T+1, D)``.

    With the terminal weights ``filter_result.log_weights[-1]`` these paths
    are the filter's weighted approximation of ``p(s_{0:T} | o_{0:T})``, the
    Rao-Blackwellized version of ``trace_ancestors`` (no sampling).
    """
    _, num, _ = _check_filter_result(filter_result)
    return _trace(filter_result, jnp.arange(num, dtype=jnp.int32))


__all__ = ["BACKWARD_METHODS", "ancestral_paths", "backward_simulation_smoother", "trace_ancestors"]

"""The gated M-step (§V-B): one optax update kept iff the evidence does not fall, and the loop of them."""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax

from embrl_jax import models
from embrl_jax.config import EMConfig
from embrl_jax.em.fit import all_finite, keep_finite, noise_floor


class MStepState(NamedTuple):
    """Carried state of the gated M-steps on one posterior."""

    dynamics: models.DynamicsParams
    opt_state: Any  # optax state of the dynamics optimizer
    step_scale: jax.Array  # () multiplier of the update, halved on each rejection
    running: jax.Array  # () bool, this EM iteration's M-steps continue
    loss: jax.Array  # () -Q(q, phi) per trajectory per time step at the current phi
    grads: Any = None  # its gradient at phi (None: not computed yet; gated_update computes both)


class MStepInfo(NamedTuple):
    """Diagnostics of one gated update (stacked to ``(m_steps,)`` by ``gated_m_steps``)."""

    attempted: jax.Array  # () bool, the update was tried (its iteration had not stopped)
    accepted: jax.Array  # () bool
    improvement: jax.Array  # () the gated gain F or Q, nats per trajectory (0 when not attempted)
    non_finite: jax.Array  # () bool, rejected because the candidate or its loss was not finite


def gated_update(
    state: MStepState,
    loss_fn: Callable,
    optimizer: optax.GradientTransformation,
    config: EMConfig,
    gate_on: jax.Array,
    horizon: int,
    reference: jax.Array | None = None,
    use_reference: jax.Array | bool = True,
    carry_grads: bool = True,
) -> tuple[MStepState, MStepInfo]:
    """One optax step on ``loss_fn``, kept iff the evidence did not fall by more than eps.

    With ``loss_fn(phi) = -Q(q, phi) / (T+1)`` the gain is ``Q(q, phi') - Q(q,
    phi)`` (nats per trajectory); with ``reference = F(q_old, phi) - H(q)``
    it is ``Q(q, phi') + H(q) - F(q_old, phi) = F(q, phi') - F(q_old, phi)``,
    the gate of the first M-step after an E-step. Accepted iff ``gain >= -eps``
    (or the gate is off) and the candidate and its loss are finite.

    Args:
      state: ``MStepState``.
      loss_fn: ``DynamicsParams -> ()``, ``-Q`` per trajectory per time step.
      optimizer: the dynamics optimizer.
      config: ``gate_tolerance``, ``min_noise``, ``known_noise``.
      gate_on: ``()`` bool.
      horizon: T (the loss is per time step: ``T+1`` of them).
      reference: optional ``()``, see above (None: the Q gate).
      use_reference: ``()`` bool, gate on ``reference`` (else on Q).
      carry_grads: with True the loss and gradient at the candidate come from
        one ``value_and_grad`` pass and are carried in the state, so the next
        update starts from them: an accepted update costs one forward-backward
        pass, not a forward-backward at ``phi`` plus a forward at ``phi'``.
        With False (a stochastic ``loss_fn`` drawn anew for each update) the
        gradient is taken at ``phi`` and the candidate gets a forward pass
        only, both on this update's draw; nothing is carried.

    Returns:
      ``(MStepState, MStepInfo)``; a rejected update leaves the parameters and
      optimizer state as they were and stops the loop (``running`` False).
    """
    if state.grads is None or not carry_grads:
        loss, grads = jax.value_and_grad(loss_fn)(state.dynamics)
    else:
        loss, grads = state.loss, state.grads
    updates, opt_state = optimizer.update(grads, state.opt_state, state.dynamics)
    updates = jax.tree.map(lambda u: state.step_scale * u, updates)
    candidate = noise_floor(optax.apply_updates(state.dynamics, updates), config)
    if carry_grads:
        new_loss, new_grads = jax.value_and_grad(loss_fn)(candidate)
    else:
        new_loss, new_grads = loss_fn(candidate), None
    improvement = (loss - new_loss) * (horizon + 1)  # Q(q, phi') - Q(q, phi)
    if reference is not None:
        improvement = jnp.where(use_reference, -new_loss * (horizon + 1) - reference, improvement)
    # A non-finite candidate (or loss there) is rejected even when the gate is off.
    finite = jnp.isfinite(new_loss) & all_finite(candidate)
    accept = finite & (~gate_on | (improvement >= -config.gate_tolerance))
    pick = functools.partial(keep_finite, accept)
    # Not in the paper: a rejected update halves the step for the next attempt
    # (accepted ones grow it back), so a batch retried later does not repeat
    # the rejected step forever.
    scale = jnp.where(accept, jnp.minimum(1.0, 1.25 * state.step_scale), jnp.maximum(0.5 * state.step_scale, 1e-3))
    new_state = MStepState(
        dynamics=pick(candidate, state.dynamics),
        opt_state=pick(opt_state, state.opt_state),
        step_scale=scale,
        running=accept,
        loss=jnp.where(accept, new_loss, loss),
        grads=pick(new_grads, grads) if carry_grads else None,
    )
    return new_state, MStepInfo(jnp.asarray(True), accept, improvement, ~finite)


def gated_m_steps(
    state: MStepState,
    loss_fn: Callable,
    optimizer: optax.GradientTransformation,
    config: EMConfig,
    gate_on: jax.Array,
    horizon: int,
    reference: jax.Array,
    use_reference: jax.Array,
    key: jax.Array | None = None,
) -> tuple[MStepState, MStepInfo]:
    """Up to ``config.m_steps`` gated updates on one posterior, stopping at the first rejection.

    The first update is gated on ``F`` against ``reference`` where
    ``use_reference`` (``gated_update``), on ``Q`` otherwise; the later ones
    on ``Q``.

    Args:
      state: ``MStepState`` with ``running`` True.
      loss_fn: ``DynamicsParams -> ()``, or with ``key`` a stochastic loss
        ``(DynamicsParams, key) -> ()``: each update draws its own key and
        gates on the same draw (common random numbers).
      optimizer, config, gate_on, horizon: as for ``gated_update``.
      reference: ``()`` ``F(q_old, phi) - H(q)``.
      use_reference: ``()`` bool.
      key: PRNG key of the stochastic loss (None: ``loss_fn`` is deterministic).

    Returns:
      ``(MStepState, MStepInfo)`` with ``(m_steps,)`` info fields.
    """
    if key is None and state.grads is None:  # the scan carries the loss and gradient at the current phi
        loss, grads = jax.value_and_grad(loss_fn)(state.dynamics)
        state = state._replace(loss=loss, grads=grads)
    skipped = MStepInfo(jnp.asarray(False), jnp.asarray(False), jnp.zeros((), state.loss.dtype), jnp.asarray(False))
    update = functools.partial(gated_update, optimizer=optimizer, config=config, gate_on=gate_on, horizon=horizon)
    keys = None if key is None else jax.random.split(key, config.m_steps)  # None: no draws to scan over

    def _m_step(carry: MStepState, inputs):
        """One gated update (skipped once the iteration has stopped)."""
        index, key_draw = inputs
        first = jnp.logical_and(use_reference, index == 0)
        draw = loss_fn if key is None else functools.partial(loss_fn, key=key_draw)
        run = functools.partial(update, loss_fn=draw, reference=reference, use_reference=first,
                                carry_grads=key is None)
        return jax.lax.cond(carry.running, run, lambda c: (c, skipped), carry)

    return jax.lax.scan(_m_step, state, (jnp.arange(config.m_steps), keys))

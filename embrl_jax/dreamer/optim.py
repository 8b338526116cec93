"""DreamerV3's optimizer as an ``optax.GradientTransformation``.

Per step ``n = 1, 2, ...`` and per parameter tensor ``w`` with gradient ``g``:

1. adaptive gradient clipping: ``g <- g / max(1, |g| / (agc max(pmin, |w|)))``
   (Frobenius norms of the whole tensor, ``pmin = 1e-3``);
2. RMS scaling (LaProp: normalize *before* momentum):
   ``nu <- beta2 nu + (1 - beta2) g^2``, ``u = g / (sqrt(nu / (1 - beta2^n)) + eps)``;
3. momentum on the normalized gradient:
   ``mu <- beta1 mu + (1 - beta1) u``, ``u = mu / (1 - beta1^n)``;
4. learning rate with linear warm-up: ``update = -lr min(1, (n - 1) / warmup) u``
   (the first step has rate 0, as optax's ``linear_schedule`` from 0 gives).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax


class DreamerOptState(NamedTuple):
    """State of ``dreamer_optimizer``."""

    count: jax.Array  # () int32 steps taken
    nu: optax.Params  # like params: EMA of squared (clipped) gradients
    mu: optax.Params  # like params: EMA of RMS-normalized gradients


def dreamer_optimizer(
    learning_rate: float = 4e-5,
    agc: float = 0.3,
    eps: float = 1e-20,
    beta1: float = 0.9,
    beta2: float = 0.999,
    warmup: int = 1000,
    pmin: float = 1e-3,
) -> optax.GradientTransformation:
    """The official DreamerV3 optimizer (defaults: the official values).

    Args:
      learning_rate: the rate after warm-up.
      agc: the adaptive clipping ratio (0 disables clipping).
      eps: added to the RMS denominator.
      beta1: momentum decay.
      beta2: decay of the squared-gradient EMA.
      warmup: steps of linear warm-up from 0 (0 disables it).
      pmin: the parameter norm floor of the clipping.

    Returns:
      an ``optax.GradientTransformation``; ``update`` needs ``params`` (for
      the clipping).

    >>> import jax.numpy as jnp, optax
    >>> opt = dreamer_optimizer(learning_rate=0.1, warmup=0)
    >>> params = {"w": jnp.ones(3)}
    >>> updates, state = opt.update({"w": jnp.array([1.0, -2.0, 0.5])}, opt.init(params), params)
    >>> [round(float(u), 4) for u in updates["w"]]
    [-0.1, 0.1, -0.1]
    """

    def init_fn(params):
        zeros = lambda p: jnp.zeros_like(p)  # noqa: E731
        return DreamerOptState(jnp.zeros((), jnp.int32), jax.tree.map(zeros, params), jax.tree.map(zeros, params))

    def update_fn(updates, state, params=None):
        if params is None and agc:
            raise ValueError("dreamer_optimizer needs params for adaptive gradient clipping")
        count = optax.safe_int32_increment(state.count)
        step = count.astype(jnp.zeros(()).dtype)  # float64 under x64

        def _clip(grad, param):
            grad_norm = jnp.linalg.norm(grad.ravel())
            upper = agc * jnp.maximum(pmin, jnp.linalg.norm(param.ravel()))
            return grad / jnp.maximum(1.0, grad_norm / upper)

        grads = jax.tree.map(_clip, updates, params) if agc else updates
        nu = jax.tree.map(lambda v, g: beta2 * v + (1.0 - beta2) * g * g, state.nu, grads)
        nu_correction = 1.0 - beta2**step
        normed = jax.tree.map(lambda g, v: g / (jnp.sqrt(v / nu_correction) + eps), grads, nu)
        mu = jax.tree.map(lambda m, u: beta1 * m + (1.0 - beta1) * u, state.mu, normed)
        mu_correction = 1.0 - beta1**step
        if warmup:
            rate = learning_rate * jnp.minimum(1.0, (step - 1.0) / warmup)
        else:
            rate = learning_rate
        new_updates = jax.tree.map(lambda m: (-rate * m / mu_correction).astype(m.dtype), mu)
        return new_updates, DreamerOptState(count, nu, mu)

    return optax.GradientTransformation(init_fn, update_fn)

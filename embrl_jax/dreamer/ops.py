"""DreamerV3's numerical building blocks, each a pure function testable alone.

* ``symlog``/``symexp``: the squashing ``sign(x) log(1 + |x|)`` and its inverse.
* Twohot discretization over ``symexp``-spaced bins (reward head and critic):
  ``symexp_bins``, ``twohot_encode``, ``twohot_mean``, ``twohot_loss``.
* Categorical latents with a uniform mixture (``unimix``) and straight-through
  one-hot samples: ``unimix_logits``, ``sample_onehot``, ``categorical_kl``,
  ``categorical_entropy``.
* KL balancing with free nats: ``kl_balance_losses``.
* The continuous policy head's distribution: ``bounded_normal``,
  ``normal_log_prob``, ``normal_entropy``.
* ``lambda_return`` and the percentile return normalizer
  (``PercentileNorm``, ``percentile_norm_update``, ``percentile_norm_stats``).

Shapes: ``B`` batch, ``T`` time, ``S`` stochastic latents of ``C`` classes,
``K`` bins, ``A`` action dimensions.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

sg = jax.lax.stop_gradient


def _lead(v: jax.Array, ndim: int) -> jax.Array:
    """``v`` with leading unit axes up to ``ndim`` (explicit broadcasting under strict rank promotion)."""
    return v.reshape((1,) * (ndim - v.ndim) + v.shape)


def symlog(x: jax.typing.ArrayLike) -> jax.Array:
    """``sign(x) log(1 + |x|)``, elementwise.

    >>> float(symlog(symexp(3.0)))
    3.0
    """
    x = jnp.asarray(x)
    return jnp.sign(x) * jnp.log1p(jnp.abs(x))


def symexp(x: jax.typing.ArrayLike) -> jax.Array:
    """``sign(x) (exp(|x|) - 1)``, the inverse of ``symlog``, elementwise."""
    x = jnp.asarray(x)
    return jnp.sign(x) * jnp.expm1(jnp.abs(x))


def symexp_bins(num_bins: int, limit: float = 20.0) -> np.ndarray:
    """``K`` bin locations ``symexp(linspace(-limit, limit, K))``, symmetric about 0.

    With an odd ``K`` the middle bin is exactly 0; with an even ``K`` the grid
    is ``symexp`` of ``K`` points spaced ``limit / (K - 1)`` apart on each side
    of 0 (as the official head builds them, so that both halves mirror
    exactly). Float32 NumPy, so it is a constant under ``jit``.

    >>> [round(float(b), 3) for b in symexp_bins(5, 2.0)]
    [-6.389, -1.718, 0.0, 1.718, 6.389]
    """
    if num_bins < 2:
        raise ValueError(f"num_bins must be >= 2, got {num_bins}")
    if num_bins % 2 == 1:
        half = np.linspace(-limit, 0.0, (num_bins - 1) // 2 + 1)
        half = np.sign(half) * np.expm1(np.abs(half))
        bins = np.concatenate([half, -half[:-1][::-1]])
    else:
        half = np.linspace(-limit, -limit / (num_bins - 1), num_bins // 2)
        half = np.sign(half) * np.expm1(np.abs(half))
        bins = np.concatenate([half, -half[::-1]])
    return bins.astype(np.float32)


def twohot_encode(x: jax.typing.ArrayLike, bins: jax.typing.ArrayLike) -> jax.Array:
    """The twohot target of ``x``: weight on the two bins around ``x``, linear in the distance.

    For ``bins[k] <= x < bins[k+1]`` the weights are ``(bins[k+1] - x) / w`` on
    ``k`` and ``(x - bins[k]) / w`` on ``k + 1`` (``w`` the gap), so the
    expected bin equals ``x``. Values outside ``[bins[0], bins[-1]]`` put all
    weight on the nearest end bin.

    Args:
      x: values, any shape ``(...)``.
      bins: ``(K,)`` increasing bin locations.

    Returns:
      ``(..., K)`` nonnegative weights summing to 1.
    """
    x = jnp.asarray(x)
    bins = jnp.asarray(bins, x.dtype)
    num = bins.shape[0]
    grid = _lead(bins, x.ndim + 1)
    below = jnp.sum((grid <= x[..., None]).astype(jnp.int32), -1) - 1
    above = num - jnp.sum((grid > x[..., None]).astype(jnp.int32), -1)
    below = jnp.clip(below, 0, num - 1)
    above = jnp.clip(above, 0, num - 1)
    equal = below == above
    to_below = jnp.where(equal, 1.0, jnp.abs(bins[below] - x))
    to_above = jnp.where(equal, 1.0, jnp.abs(bins[above] - x))
    total = to_below + to_above
    weight_below = to_above / total
    weight_above = to_below / total
    return (
        jax.nn.one_hot(below, num, dtype=x.dtype) * weight_below[..., None]
        + jax.nn.one_hot(above, num, dtype=x.dtype) * weight_above[..., None]
    )


def twohot_mean(logits: jax.Array, bins: jax.typing.ArrayLike) -> jax.Array:
    """The expected bin ``sum_k softmax(logits)_k bins[k]``; ``(..., K) -> (...)``.

    The sum pairs each bin with its mirror image before adding, so that a
    uniform distribution over symmetric bins gives exactly 0 (a left-to-right
    sum leaves a rounding error of the size of the outer bins, ~5e8 * eps).
    """
    probs = jax.nn.softmax(logits, -1)
    bins = jnp.asarray(bins, probs.dtype)
    num = bins.shape[0]
    half = num // 2
    grid = _lead(bins, probs.ndim)
    lower = (probs[..., :half] * grid[..., :half])[..., ::-1]
    upper = probs[..., num - half :] * grid[..., num - half :]
    total = jnp.sum(lower + upper, -1)
    if num % 2 == 1:
        total = total + probs[..., half] * bins[half]
    return total


def twohot_loss(logits: jax.Array, target: jax.Array, bins: jax.typing.ArrayLike) -> jax.Array:
    """Cross-entropy of ``softmax(logits)`` against the twohot encoding of ``sg(target)``.

    Args:
      logits: ``(..., K)``.
      target: ``(...)`` real values (not squashed: the bins are ``symexp``-spaced).
      bins: ``(K,)``.

    Returns:
      ``(...)`` the loss ``-sum_k twohot(target)_k log softmax(logits)_k``.
    """
    weights = twohot_encode(sg(target), bins)
    return -jnp.sum(weights * jax.nn.log_softmax(logits, -1), -1)


def unimix_logits(logits: jax.Array, unimix: float) -> jax.Array:
    """Log-probabilities of ``(1 - unimix) softmax(logits) + unimix / C``; ``(..., C)``."""
    if not unimix:
        return jax.nn.log_softmax(logits, -1)
    probs = jax.nn.softmax(logits, -1)
    probs = (1.0 - unimix) * probs + unimix / logits.shape[-1]
    return jnp.log(probs)


def sample_onehot(key: jax.Array, logits: jax.Array) -> jax.Array:
    """A one-hot categorical sample with straight-through gradients; ``(..., C)``.

    The forward value is the one-hot sample; its gradient is that of
    ``softmax(logits)``.
    """
    index = jax.random.categorical(key, logits, -1)
    onehot = jax.nn.one_hot(index, logits.shape[-1], dtype=logits.dtype)
    probs = jax.nn.softmax(logits, -1)
    return sg(onehot) + probs - sg(probs)


def categorical_kl(logits_p: jax.Array, logits_q: jax.Array) -> jax.Array:
    """``KL(p || q) = sum_c p_c (log p_c - log q_c)``; ``(..., C) -> (...)``."""
    logp = jax.nn.log_softmax(logits_p, -1)
    logq = jax.nn.log_softmax(logits_q, -1)
    return jnp.sum(jnp.exp(logp) * (logp - logq), -1)


def categorical_entropy(logits: jax.Array) -> jax.Array:
    """``-sum_c p_c log p_c``; ``(..., C) -> (...)``."""
    logp = jax.nn.log_softmax(logits, -1)
    return -jnp.sum(jnp.exp(logp) * logp, -1)


def kl_balance_losses(
    post_logits: jax.Array, prior_logits: jax.Array, free_nats: float = 1.0, unimix: float = 0.01
) -> tuple[jax.Array, jax.Array]:
    """The dynamics and representation losses of KL balancing, with free nats.

    With ``q`` the posterior and ``p`` the prior, both over ``S`` independent
    categoricals of ``C`` classes (after the uniform mixture ``unimix``)::

        dyn = max(free_nats, sum_s KL(sg(q_s) || p_s))   # trains the prior
        rep = max(free_nats, sum_s KL(q_s || sg(p_s)))   # trains the posterior

    Each term is clipped on its own, after summing over the latents; below
    ``free_nats`` its gradient is zero. The world model weighs them by the
    ``dyn`` (1.0) and ``rep`` (0.1) scales.

    Args:
      post_logits: ``(..., S, C)``.
      prior_logits: ``(..., S, C)``.
      free_nats: the floor (nats); 0 disables it.
      unimix: the uniform mixture applied to both distributions.

    Returns:
      ``(dyn, rep)``, each ``(...)``.
    """
    post = unimix_logits(post_logits, unimix)
    prior = unimix_logits(prior_logits, unimix)
    dyn = jnp.sum(categorical_kl(sg(post), prior), -1)
    rep = jnp.sum(categorical_kl(post, sg(prior)), -1)
    if free_nats:
        dyn = jnp.maximum(dyn, free_nats)
        rep = jnp.maximum(rep, free_nats)
    return dyn, rep


def bounded_normal(
    mean_raw: jax.Array, std_raw: jax.Array, min_std: float = 0.1, max_std: float = 1.0
) -> tuple[jax.Array, jax.Array]:
    """The official continuous policy head: ``N(tanh(m), (max-min) sigmoid(s + 2) + min)``.

    Returns:
      ``(mean, std)``, both shaped like the inputs ``(..., A)``.
    """
    mean = jnp.tanh(mean_raw)
    std = (max_std - min_std) * jax.nn.sigmoid(std_raw + 2.0) + min_std
    return mean, std


def normal_log_prob(x: jax.Array, mean: jax.Array, std: jax.Array) -> jax.Array:
    """``sum_a log N(x_a; mean_a, std_a^2)``; ``(..., A) -> (...)``."""
    z = (x - mean) / std
    return jnp.sum(-0.5 * z**2 - jnp.log(std) - 0.5 * np.log(2.0 * np.pi), -1)


def normal_entropy(std: jax.Array) -> jax.Array:
    """``sum_a (log std_a + log(2 pi) / 2 + 1/2)``; ``(..., A) -> (...)``."""
    return jnp.sum(jnp.log(std) + 0.5 * np.log(2.0 * np.pi) + 0.5, -1)


def lambda_return(
    last: jax.Array, term: jax.Array, reward: jax.Array, boot: jax.Array, discount: float, lam: float
) -> jax.Array:
    """TD(lambda) returns along the time axis, bootstrapped from ``boot``.

    With ``g_t = discount (1 - term_t)`` and ``l_t = lam (1 - last_t)``, for
    ``t = 0..T-2``::

        R_t = r_{t+1} + g_{t+1} ((1 - l_{t+1}) v_{t+1} + l_{t+1} R_{t+1}),   R_{T-1} = v_{T-1},

    where ``v = boot``: a terminal step stops both the bootstrap and the
    recursion, a last (truncated) step only the recursion. Step ``t`` holds
    the reward received on arriving there (``reward[:, 0]`` is unused).

    Args:
      last: ``(B, T)`` whether step ``t`` ends its episode (truncation).
      term: ``(B, T)`` whether step ``t`` is terminal (may be a probability).
      reward: ``(B, T)``.
      boot: ``(B, T)`` values to bootstrap from.
      discount: ``gamma``.
      lam: ``lambda``.

    Returns:
      ``(B, T - 1)`` the returns ``R_0..R_{T-2}``.
    """
    live = (1.0 - jnp.asarray(term, reward.dtype))[:, 1:] * discount
    cont = (1.0 - jnp.asarray(last, reward.dtype))[:, 1:] * lam
    interm = reward[:, 1:] + (1.0 - cont) * live * boot[:, 1:]

    def _step(ret_next, inputs):
        """R_t from R_{t+1}, backwards in time."""
        interm_t, live_t, cont_t = inputs
        ret = interm_t + live_t * cont_t * ret_next
        return ret, ret

    xs = (interm.T, live.T, cont.T)
    _, rets = jax.lax.scan(_step, boot[:, -1], xs, reverse=True)
    return rets.T


class PercentileNorm(NamedTuple):
    """EMAs of low and high percentiles of the returns (both start at 0)."""

    low: jax.Array  # () EMA of the perc_low-th percentile
    high: jax.Array  # () EMA of the perc_high-th percentile


def percentile_norm_init() -> PercentileNorm:
    """Both EMAs at zero (the official normalizer does not debias)."""
    return PercentileNorm(jnp.zeros(()), jnp.zeros(()))


def percentile_norm_update(
    state: PercentileNorm, x: jax.Array, rate: float = 0.01, perc_low: float = 5.0, perc_high: float = 95.0
) -> PercentileNorm:
    """One EMA step ``e <- (1 - rate) e + rate percentile(sg(x), q)`` for both percentiles."""
    x = sg(x)
    low = (1.0 - rate) * state.low + rate * jnp.percentile(x, perc_low)
    high = (1.0 - rate) * state.high + rate * jnp.percentile(x, perc_high)
    return PercentileNorm(low.astype(state.low.dtype), high.astype(state.high.dtype))


def percentile_norm_stats(state: PercentileNorm, limit: float = 1.0) -> tuple[jax.Array, jax.Array]:
    """``(offset, scale) = (low, max(limit, high - low))``: advantages are divided by ``scale``."""
    return sg(state.low), sg(jnp.maximum(limit, state.high - state.low))

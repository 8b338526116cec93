"""Resampling schemes and weight utilities for particle filters.

A resampling scheme maps log-weights ``log w (N,)`` (normalized or not) to
``K`` ancestor indices ``a (K,)`` whose offspring counts ``n_i = #{k: a_k =
i}`` are unbiased, ``E[n_i] = K w_i``. All three schemes here are inverse-CDF
transforms of ``K`` uniforms through the weights' cumulative sum
``c_i = sum_{j <= i} w_j``; they differ only in the uniforms::

    multinomial  u_k = U_k                   (K i.i.d. uniforms)
    stratified   u_k = (k + U_k) / K         (one uniform per stratum)
    systematic   u_k = (k + U) / K           (one uniform for all)

and ``a_k = min{i : c_i > u_k}``. Multinomial draws are i.i.d. (indices come
out in random order); stratified and systematic have lower variance of the
counts (``Var n_i <= K w_i (1 - w_i)``, Douc & Cappé 2005), systematic keeps
every ``n_i`` within ``{floor(K w_i), ceil(K w_i)}``, and their indices come
out sorted.

Weights are handled in log space with the maximum subtracted, so no weight
underflows for being small relative to the others. A NaN log-weight counts as
``-inf`` (weight zero), a particle of weight zero is never selected, and if
every weight is zero (all ``-inf``/NaN) the weights fall back to uniform.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from embrl_jax import checks

SCHEMES = ("systematic", "stratified", "multinomial")
"""Names accepted by ``resample`` (and the particle filter's ``resampling``)."""


def _check_num_samples(num_samples) -> int:
    return checks.positive_int("num_samples", num_samples)


def _check_log_weights(log_weights) -> jax.Array:
    log_weights = jnp.asarray(log_weights)
    if log_weights.ndim != 1 or log_weights.shape[0] < 1:
        raise ValueError(f"log_weights must have shape (N,) with N >= 1, got {log_weights.shape}")
    if not jnp.issubdtype(log_weights.dtype, jnp.floating):
        log_weights = log_weights.astype(jnp.result_type(float))
    return log_weights


def sanitize_log_weights(log_weights: ArrayLike) -> jax.Array:
    """Replaces NaN log-weights by ``-inf`` (weight zero); shape unchanged."""
    log_weights = jnp.asarray(log_weights)
    return jnp.where(jnp.isnan(log_weights), -jnp.inf, log_weights)


def normalize_log_weights(log_weights: ArrayLike) -> tuple[jax.Array, jax.Array]:
    """Normalizes log-weights in log space with the maximum subtracted.

    Args:
      log_weights: ``(..., N)``; NaN counts as ``-inf``; at least one finite
        entry per row (``+inf`` entries are not handled here: see the particle
        filter's reweighting).

    Returns:
      ``(normalized (..., N), log_sum (...))`` with ``log_sum = log sum_i
      exp(log_weights_i)`` and ``logsumexp(normalized) = 0``.
    """
    log_weights = sanitize_log_weights(log_weights)
    top = jnp.max(log_weights, axis=-1, keepdims=True)
    top = jnp.where(jnp.isfinite(top), top, 0.0)
    # Subtracting the max before the log-sum (not adding it back first) keeps the
    # normalized values exact to rounding even for log-weights of size 1e3 in float32.
    shifted = log_weights - top
    log_sum_shifted = jnp.log(jnp.sum(jnp.exp(shifted), axis=-1, keepdims=True))
    return shifted - log_sum_shifted, (top + log_sum_shifted)[..., 0]


def effective_sample_size(log_weights: ArrayLike) -> jax.Array:
    """Kish's effective sample size ``(sum_i w_i)^2 / sum_i w_i^2``.

    Args:
      log_weights: ``(..., N)``, normalized or not.

    Returns:
      ``(...)``, between 1 (one particle holds all the weight) and ``N``
      (uniform weights).
    """
    normalized, _ = normalize_log_weights(log_weights)
    return jnp.exp(-jax.nn.logsumexp(2.0 * normalized, axis=-1))


def normalized_cdf(log_weights: ArrayLike) -> jax.Array:
    """Cumulative normalized weights ``c_i = sum_{j <= i} w_j / sum_j w_j``.

    The entry of the last particle with positive weight is exactly 1 (``x / x``
    rounds to 1), so a uniform in ``[0, 1)`` never lands past it. If every
    weight is zero the weights are taken as uniform.

    Args:
      log_weights: ``(N,)``.

    Returns:
      ``(N,)`` non-decreasing, ending at 1.
    """
    log_weights = sanitize_log_weights(log_weights)
    top = jnp.max(log_weights)
    weights = jnp.exp(log_weights - jnp.where(jnp.isfinite(top), top, 0.0))
    weights = jnp.where(jnp.isfinite(top), weights, jnp.ones_like(weights))
    cumulative = jnp.cumsum(weights)
    return cumulative / cumulative[-1]


def inverse_cdf(cdf: ArrayLike, uniforms: ArrayLike) -> jax.Array:
    """Indices ``a_k = min{i : c_i > u_k}`` for ``u_k`` in ``[0, 1)``.

    ``side="right"`` skips particles of zero weight (``c_i = c_{i-1}``).

    Args:
      cdf: ``(N,)`` from ``normalized_cdf``.
      uniforms: ``(K,)`` in ``[0, 1)``, sorted or not.

    Returns:
      ``(K,)`` int32 indices in ``[0, N)``.
    """
    cdf = jnp.asarray(cdf)
    idx = jnp.searchsorted(cdf, jnp.asarray(uniforms, cdf.dtype), side="right")
    return jnp.clip(idx, 0, cdf.shape[0] - 1).astype(jnp.int32)


def _below_one(u: jax.Array) -> jax.Array:
    # (k + U) / K can round up to exactly 1 in float32; keep it inside [0, 1).
    return jnp.minimum(u, jnp.asarray(1.0 - jnp.finfo(u.dtype).epsneg, u.dtype))


def systematic(key: jax.Array, log_weights: ArrayLike, num_samples: int) -> jax.Array:
    """Systematic resampling: ``u_k = (k + U) / K`` with a single ``U ~ U[0, 1)``.

    Args:
      key: PRNG key.
      log_weights: ``(N,)``, normalized or not.
      num_samples: ``K``.

    Returns:
      ``(K,)`` int32 ancestor indices, sorted.

    >>> import jax, jax.numpy as jnp
    >>> from embrl_jax.filters.resampling import systematic
    >>> systematic(jax.random.key(0), jnp.log(jnp.array([0.5, 0.25, 0.25])), 4).tolist()
    [0, 0, 1, 2]
    """
    num_samples = _check_num_samples(num_samples)
    log_weights = _check_log_weights(log_weights)
    dtype = log_weights.dtype
    u = (jnp.arange(num_samples, dtype=dtype) + jax.random.uniform(key, (), dtype)) / num_samples
    return inverse_cdf(normalized_cdf(log_weights), _below_one(u))


def stratified(key: jax.Array, log_weights: ArrayLike, num_samples: int) -> jax.Array:
    """Stratified resampling: ``u_k = (k + U_k) / K`` with i.i.d. ``U_k ~ U[0, 1)``.

    Args:
      key: PRNG key.
      log_weights: ``(N,)``, normalized or not.
      num_samples: ``K``.

    Returns:
      ``(K,)`` int32 ancestor indices, sorted.
    """
    num_samples = _check_num_samples(num_samples)
    log_weights = _check_log_weights(log_weights)
    dtype = log_weights.dtype
    u = (jnp.arange(num_samples, dtype=dtype) + jax.random.uniform(key, (num_samples,), dtype)) / num_samples
    return inverse_cdf(normalized_cdf(log_weights), _below_one(u))


def multinomial(key: jax.Array, log_weights: ArrayLike, num_samples: int) -> jax.Array:
    """Multinomial resampling: ``K`` i.i.d. draws from the weights.

    Args:
      key: PRNG key.
      log_weights: ``(N,)``, normalized or not.
      num_samples: ``K``.

    Returns:
      ``(K,)`` int32 ancestor indices, i.i.d. (in random order).
    """
    num_samples = _check_num_samples(num_samples)
    log_weights = _check_log_weights(log_weights)
    u = jax.random.uniform(key, (num_samples,), log_weights.dtype)
    return inverse_cdf(normalized_cdf(log_weights), u)


def _block_size(num: int) -> int:
    """A block length near ``sqrt(num)``, preferring a divisor of ``num`` (no padding)."""
    root = math.isqrt(num)
    for size in range(root, max(1, root // 2) - 1, -1):
        if num % size == 0:
            return size
    return root + 1


def categorical_rows(key: jax.Array, logits: ArrayLike) -> jax.Array:
    """One draw per row of ``logits (R, N)`` with probabilities ``softmax(row)``.

    A two-level inverse CDF: the row is cut into blocks of about ``sqrt(N)``
    entries, a block is drawn from the block sums of ``exp(logits - max)``
    and an entry from the drawn block's cumulative sum. The full rows are read
    twice (max, then the fused exp-and-sum) and never materialized as weights;
    the cumulative sums cover only ``O(sqrt(N))`` entries, which on CPU is
    several times faster than a full-length cumulative sum, and each row uses
    one uniform instead of ``N`` Gumbel variates. NaN counts as ``-inf``; a
    row with no finite entry is drawn uniformly; an entry of zero probability
    is never drawn.

    Args:
      key: PRNG key.
      logits: ``(R, N)``.

    Returns:
      ``(R,)`` int32 indices.
    """
    logits = sanitize_log_weights(logits)
    rows, num = logits.shape
    block = _block_size(num)
    num_blocks = -(-num // block)
    if num_blocks * block > num:
        logits = jnp.pad(logits, ((0, 0), (0, num_blocks * block - num)), constant_values=-jnp.inf)
    blocks = logits.reshape(rows, num_blocks, block)
    top = jnp.max(logits, axis=-1)
    ok = jnp.isfinite(top)
    shift = jnp.where(ok, top, 0.0)
    block_sums = jnp.sum(jnp.exp(blocks - shift[:, None, None]), axis=-1)  # (R, num_blocks)
    # A row with nothing finite is drawn uniformly over the real (unpadded) entries.
    real = (jnp.arange(num_blocks * block) < num).reshape(num_blocks, block).astype(logits.dtype)
    block_sums = jnp.where(ok[:, None], block_sums, jnp.sum(real, axis=-1)[None, :])
    block_cdf = jnp.cumsum(block_sums, axis=-1)
    total = block_cdf[:, -1]
    block_cdf = block_cdf / total[:, None]
    u = jax.random.uniform(key, (rows,), logits.dtype)
    j = jnp.minimum(jnp.sum(block_cdf <= u[:, None], axis=-1), num_blocks - 1)
    below = jnp.where(j > 0, jnp.take_along_axis(block_cdf, jnp.maximum(j - 1, 0)[:, None], axis=1)[:, 0], 0.0)
    chosen = jnp.exp(blocks[jnp.arange(rows), j] - shift[:, None])  # (R, block)
    chosen = jnp.where(ok[:, None], chosen, real[j])
    chosen_sum = jnp.take_along_axis(block_sums, j[:, None], axis=1)[:, 0]
    # Where u falls inside the chosen block, as a fraction of the block's mass.
    frac = _below_one(jnp.maximum((u - below) * total / chosen_sum, 0.0))
    inner_cdf = jnp.cumsum(chosen, axis=-1)
    inner_cdf = inner_cdf / inner_cdf[:, -1:]
    k = jnp.minimum(jnp.sum(inner_cdf <= frac[:, None], axis=-1), block - 1)
    return (j * block + k).astype(jnp.int32)


_SCHEME_FNS = {"systematic": systematic, "stratified": stratified, "multinomial": multinomial}


def check_scheme(name: str, scheme) -> None:
    """Raises ``ValueError`` naming the argument ``name`` unless ``scheme`` is in ``SCHEMES``."""
    if not isinstance(scheme, str) or scheme not in _SCHEME_FNS:
        raise ValueError(f"{name} must be one of {SCHEMES}, got {scheme!r}")


def resample(key: jax.Array, log_weights: ArrayLike, num_samples: int, scheme: str = "systematic") -> jax.Array:
    """Draws ancestor indices with the named scheme.

    Args:
      key: PRNG key.
      log_weights: ``(N,)``, normalized or not.
      num_samples: ``K``.
      scheme: one of ``SCHEMES``.

    Returns:
      ``(K,)`` int32 indices with ``E[#{k: a_k = i}] = K w_i``.

    Raises:
      ValueError: for an unknown ``scheme``, a non-positive ``num_samples`` or
        ``log_weights`` not of shape ``(N,)``.
    """
    check_scheme("scheme", scheme)
    return _SCHEME_FNS[scheme](key, log_weights, num_samples)


def uniform_log_weights(num_particles: int, dtype) -> jax.Array:
    """``(N,)`` normalized uniform log-weights ``-log N``."""
    return jnp.full((num_particles,), -math.log(num_particles), dtype)

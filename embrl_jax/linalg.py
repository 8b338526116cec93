"""Small dense linear algebra for filters and ELBO terms.

Everything here works on the trailing two axes and broadcasts over leading
ones, so it runs unchanged inside ``jax.vmap``.

Two numerical choices are made once, here, for the whole library:

* **Robust Cholesky.** ``cholesky`` never returns NaN for a symmetric input.
  Pivots that fall below ``floor = eps * scale`` (``scale`` the mean absolute
  diagonal) are clamped to ``floor``; for a positive-definite input that is
  well conditioned this changes nothing, for a near-singular one it is a
  jitter of relative size ``eps``, and for an indefinite one it yields the
  factor of a nearby PSD matrix instead of NaN. This is what keeps the EKF
  finite at transition noise 1e-6 in float32.
* **Unrolled small matrices.** For ``D <= SMALL_DIM`` the factorization and
  the triangular solves are written as unrolled element-wise arithmetic.
  Batched LAPACK calls on 2x2..8x8 matrices are dominated by per-call
  overhead on CPU; the unrolled form fuses into a few XLA kernels and
  vectorizes over the batch. Larger matrices run the same column-by-column
  arithmetic (the same pivot clamp) in a ``lax.fori_loop`` over columns,
  vectorized over the batch. They do not call LAPACK: on CPU, jaxlib's
  batched LAPACK kernels (``syevd``, ``potrf``, ``geqrf``) split the batch
  over XLA's thread pool and wait for it from a pool thread, and two such
  kernels running at once on a 2-core machine deadlocked a vmapped-seed
  training run (P-EMBRL on ``lidar_nav``, 5 seeds: no progress, both pool
  threads waiting inside ``ParallelBatchMap`` under ``lapack_ssyevd_ffi``).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

SMALL_DIM = 8
"""Largest matrix size handled by the unrolled code path."""

_LOG_2PI = math.log(2.0 * math.pi)


def _floor_eps(dtype) -> float:
    # ~1e-6 in float32, ~2e-15 in float64: above the rounding error of the
    # Schur complements, invisible at the 1e-6 relative accuracy we test.
    return float(10.0 * jnp.finfo(dtype).eps)


def mm(a: ArrayLike, b: ArrayLike) -> jax.Array:
    """Matrix product ``A @ B`` over the trailing two axes.

    For small operands it is written as a broadcast multiply and a sum, which
    XLA fuses with the surrounding element-wise work; a batched ``dot`` on
    4x4 matrices costs more in dispatch than in arithmetic on CPU.
    """
    a = jnp.asarray(a)
    b = jnp.asarray(b)
    if max(a.shape[-2:] + b.shape[-1:]) <= SMALL_DIM and a.ndim == b.ndim:
        return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)
    return a @ b


def mv(a: ArrayLike, x: ArrayLike) -> jax.Array:
    """Matrix-vector product ``A @ x`` (``(..., M, N)``, ``(..., N)``), fused for small sizes."""
    a = jnp.asarray(a)
    x = jnp.asarray(x)
    if max(a.shape[-2:]) <= SMALL_DIM and a.ndim == x.ndim + 1:
        return jnp.sum(a * x[..., None, :], axis=-1)
    return a @ x


def symmetrize(a: ArrayLike) -> jax.Array:
    """Returns ``(A + A^T) / 2`` over the trailing two axes."""
    a = jnp.asarray(a)
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def _scale(a: jax.Array) -> jax.Array:
    diag = jnp.abs(jnp.diagonal(a, axis1=-2, axis2=-1))
    tiny = jnp.finfo(a.dtype).tiny
    return jnp.maximum(jnp.mean(diag, axis=-1), 1e6 * tiny)


def _cholesky_unrolled(a: jax.Array, floor: jax.Array) -> jax.Array:
    n = a.shape[-1]
    cols: list[list[jax.Array]] = [[None] * n for _ in range(n)]  # cols[i][j] = L[i, j]
    for j in range(n):
        pivot = a[..., j, j]
        for k in range(j):
            pivot = pivot - cols[j][k] ** 2
        d = jnp.sqrt(jnp.maximum(pivot, floor))
        cols[j][j] = d
        for i in range(j + 1, n):
            v = a[..., i, j]
            for k in range(j):
                v = v - cols[i][k] * cols[j][k]
            cols[i][j] = v / d
    zero = jnp.zeros_like(a[..., 0, 0])
    rows = [jnp.stack([cols[i][j] if j <= i else zero for j in range(n)], -1) for i in range(n)]
    return jnp.stack(rows, -2)


def _column(a: jax.Array, j, axis: int) -> jax.Array:
    """``a[..., :, j]`` (``axis=-1``) or ``a[..., j, :]`` (``axis=-2``) for a traced ``j``."""
    return jax.lax.dynamic_index_in_dim(a, j, axis=axis, keepdims=False)


def _cholesky_loop(a: jax.Array, floor: jax.Array) -> jax.Array:
    # Right-looking: column j is the clamped pivot and the scaled column j of
    # the trailing matrix, which then loses its outer product. Each entry gets
    # the subtractions of the element loop above in the same order. One
    # difference: below a clamped pivot the column is zero. Dividing by the
    # clamped pivot's root, an indefinite input's entries grow with every
    # column and overflow by D = 10 (float32); with the zero column the
    # factor is that of a PSD matrix equal to the input on the leading block
    # before the first clamped pivot. For a PSD input a clamped pivot is
    # rounding, and its column is rounding too.
    n = a.shape[-1]
    rows = jnp.arange(n)

    def column(j, carry):
        work, chol = carry
        pivot = _column(_column(work, j, -1), j, -1)
        d = jnp.sqrt(jnp.maximum(pivot, floor))
        col = jnp.where(rows > j, _column(work, j, -1) / d[..., None], 0.0)
        col = jnp.where((pivot >= floor)[..., None], col, 0.0)
        work = work - col[..., :, None] * col[..., None, :]
        col = jnp.where(rows == j, d[..., None], col)
        return work, jnp.where(rows == j, col[..., :, None], chol)

    return jax.lax.fori_loop(0, n, column, (a, jnp.zeros_like(a)))[1]


def cholesky(a: ArrayLike) -> jax.Array:
    """Lower Cholesky factor of a symmetric matrix, never NaN.

    Args:
      a: ``(..., D, D)`` symmetric (it is symmetrized first).

    Returns:
      ``(..., D, D)`` lower-triangular ``L`` with ``L L^T ~= A``; pivots are
      clamped to ``10 * eps * mean|diag(A)|`` (see the module docstring).
    """
    a = symmetrize(a)
    floor = _floor_eps(a.dtype) * _scale(a)
    if a.shape[-1] <= SMALL_DIM:
        return _cholesky_unrolled(a, floor)
    return _cholesky_loop(a, floor)


def _forward_unrolled(chol: jax.Array, b: jax.Array) -> jax.Array:
    n = chol.shape[-1]
    xs = []
    for i in range(n):
        v = b[..., i, :]
        for k in range(i):
            v = v - chol[..., i, k, None] * xs[k]
        xs.append(v / chol[..., i, i, None])
    return jnp.stack(xs, -2)


def _backward_unrolled(chol: jax.Array, b: jax.Array) -> jax.Array:
    # Solves L^T x = b.
    n = chol.shape[-1]
    xs = [None] * n
    for i in reversed(range(n)):
        v = b[..., i, :]
        for k in range(i + 1, n):
            v = v - chol[..., k, i, None] * xs[k]
        xs[i] = v / chol[..., i, i, None]
    return jnp.stack(xs, -2)


def _forward_loop(chol: jax.Array, b: jax.Array) -> jax.Array:
    # Column-oriented forward substitution: x_i is final once the columns
    # before it have been subtracted (in the order of the loop above).
    n = chol.shape[-1]
    rows = jnp.arange(n)[:, None]

    def row(i, carry):
        b, x = carry
        xi = _column(b, i, -2) / _column(_column(chol, i, -1), i, -1)[..., None]
        b = b - jnp.where(rows > i, _column(chol, i, -1)[..., :, None], 0.0) * xi[..., None, :]
        return b, jnp.where(rows == i, xi[..., None, :], x)

    return jax.lax.fori_loop(0, n, row, (b, jnp.zeros_like(b)))[1]


def _backward_loop(chol: jax.Array, b: jax.Array) -> jax.Array:
    # Solves L^T x = b from the last row up; row i of L^T is column i of L.
    n = chol.shape[-1]
    rows = jnp.arange(n)[:, None]

    def row(k, carry):
        b, x = carry
        i = n - 1 - k
        xi = _column(b, i, -2) / _column(_column(chol, i, -1), i, -1)[..., None]
        b = b - jnp.where(rows < i, _column(chol, i, -2)[..., :, None], 0.0) * xi[..., None, :]
        return b, jnp.where(rows == i, xi[..., None, :], x)

    return jax.lax.fori_loop(0, n, row, (b, jnp.zeros_like(b)))[1]


def _broadcast(chol: jax.Array, b: jax.Array) -> tuple[jax.Array, jax.Array]:
    # Explicit broadcasting of the batch axes (the test suite forbids implicit
    # rank promotion, and the unrolled code indexes both arrays the same way).
    batch = jnp.broadcast_shapes(chol.shape[:-2], b.shape[:-2])
    return jnp.broadcast_to(chol, batch + chol.shape[-2:]), jnp.broadcast_to(b, batch + b.shape[-2:])


def solve_lower(chol: ArrayLike, b: ArrayLike) -> jax.Array:
    """Solves ``L X = B`` for lower-triangular ``L`` and a matrix right-hand side.

    Args:
      chol: ``(..., D, D)`` lower-triangular.
      b: ``(..., D, K)``; batch axes broadcast against ``chol``'s.

    Returns:
      ``(..., D, K)``.
    """
    chol, b = _broadcast(jnp.asarray(chol), jnp.asarray(b))
    if chol.shape[-1] <= SMALL_DIM:
        return _forward_unrolled(chol, b)
    return _forward_loop(chol, b)


def solve_lower_vec(chol: ArrayLike, x: ArrayLike) -> jax.Array:
    """Solves ``L y = x`` for vectors: ``chol (..., D, D)``, ``x (..., D)`` -> ``(..., D)``."""
    return solve_lower(chol, jnp.asarray(x)[..., None])[..., 0]


def cho_solve(chol: ArrayLike, b: ArrayLike) -> jax.Array:
    """Solves ``A X = B`` given the Cholesky factor ``L`` of ``A``.

    Args:
      chol: ``(..., D, D)`` lower factor of ``A``.
      b: ``(..., D, K)``; batch axes broadcast against ``chol``'s.

    Returns:
      ``(..., D, K)``.
    """
    chol, b = _broadcast(jnp.asarray(chol), jnp.asarray(b))
    if chol.shape[-1] <= SMALL_DIM:
        return _backward_unrolled(chol, _forward_unrolled(chol, b))
    return _backward_loop(chol, _forward_loop(chol, b))


def cho_solve_vec(chol: ArrayLike, x: ArrayLike) -> jax.Array:
    """``A^{-1} x`` for vectors: ``chol (..., D, D)``, ``x (..., D)`` -> ``(..., D)``."""
    return cho_solve(chol, jnp.asarray(x)[..., None])[..., 0]


def psd_solve(a: ArrayLike, b: ArrayLike) -> jax.Array:
    """Solves ``A x = b`` for symmetric PSD ``A`` through its robust Cholesky."""
    return cho_solve(cholesky(a), b)


def chol_log_det(chol: ArrayLike) -> jax.Array:
    """``log|A|`` from the Cholesky factor of ``A``; shape ``(...)``."""
    chol = jnp.asarray(chol)
    return 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)


def log_det(a: ArrayLike) -> jax.Array:
    """``log|A|`` of a symmetric PSD matrix via its robust Cholesky."""
    return chol_log_det(cholesky(a))


def chol_trace_solve(chol: ArrayLike, b: ArrayLike) -> jax.Array:
    """``tr(A^{-1} B)`` given the Cholesky factor of ``A``; ``B`` is ``(..., D, D)``."""
    return jnp.trace(cho_solve(chol, b), axis1=-2, axis2=-1)


def mvn_log_prob(x: ArrayLike, mean: ArrayLike, chol: ArrayLike) -> jax.Array:
    """Log-density of ``N(mean, L L^T)`` at ``x``.

    Args:
      x: ``(..., D)``.
      mean: ``(..., D)``.
      chol: ``(..., D, D)`` lower Cholesky factor of the covariance; batch
        axes broadcast against ``x``'s.

    Returns:
      ``(...)`` log-densities.
    """
    chol = jnp.asarray(chol)
    z = solve_lower_vec(chol, jnp.asarray(x) - jnp.asarray(mean))
    dim = chol.shape[-1]
    return -0.5 * jnp.sum(z**2, axis=-1) - 0.5 * chol_log_det(chol) - 0.5 * dim * _LOG_2PI


def check_covariance(name: str, cov, dim: int | None = None) -> None:
    """Raises ``ValueError`` unless ``cov`` is a square, symmetric PSD matrix.

    The shape is checked always (it is static); symmetry and positive
    semi-definiteness only when the values are concrete (not traced), so the
    check runs at trace time when a covariance is closed over by a jitted
    function, and costs nothing inside one.

    Args:
      name: argument name used in the error message.
      cov: the matrix to check.
      dim: the required size, if known.
    """
    shape = tuple(np.shape(cov))
    if len(shape) != 2 or shape[0] != shape[1]:
        raise ValueError(f"{name} must be a square matrix, got shape {shape}")
    if dim is not None and shape[0] != dim:
        raise ValueError(f"{name} must have shape ({dim}, {dim}), got {shape}")
    if isinstance(cov, jax.core.Tracer):
        return
    value = np.asarray(cov, dtype=np.float64)
    if not np.all(np.isfinite(value)):
        raise ValueError(f"{name} has non-finite entries")
    scale = max(float(np.max(np.abs(value))), 1e-300)
    if np.max(np.abs(value - value.T)) > 1e-6 * scale:
        raise ValueError(f"{name} must be symmetric")
    min_eig = float(np.min(np.linalg.eigvalsh(value)))
    if min_eig < -1e-6 * scale:
        raise ValueError(
            f"{name} must be positive semi-definite, its smallest eigenvalue is {min_eig:.3g}"
        )

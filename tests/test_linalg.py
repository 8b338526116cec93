"""Robust Cholesky and solves against NumPy, on both the unrolled (D <= SMALL_DIM) and loop paths."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from embrl_jax import linalg


def _spd(rng, batch, n):
    m = rng.normal(size=(batch, n, n))
    return m @ np.swapaxes(m, -1, -2) + 0.1 * np.eye(n)


@pytest.mark.parametrize("n", [1, 3, linalg.SMALL_DIM + 2])
def test_factor_and_solves_match_numpy(x64, n):
    rng = np.random.default_rng(n)
    a = _spd(rng, 5, n)
    b = rng.normal(size=(5, n, 2))
    x = rng.normal(size=(5, n))
    chol = linalg.cholesky(a)
    np.testing.assert_allclose(chol, np.linalg.cholesky(a), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(linalg.cho_solve(chol, b), np.linalg.solve(a, b), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(
        linalg.cho_solve_vec(chol, x), np.linalg.solve(a, x[..., None])[..., 0], rtol=1e-8, atol=1e-10
    )
    np.testing.assert_allclose(linalg.log_det(a), np.linalg.slogdet(a)[1], rtol=1e-10)
    mean = rng.normal(size=n)
    expected = [
        -0.5 * ((x[i] - mean) @ np.linalg.solve(a[i], x[i] - mean) + np.linalg.slogdet(2 * np.pi * a[i])[1])
        for i in range(5)
    ]
    np.testing.assert_allclose(linalg.mvn_log_prob(x, mean[None], chol), expected, rtol=1e-10)


def test_unbatched_factor_broadcasts_over_batched_vectors(x64):
    # One covariance, many points: the shape pattern of a transition log-density.
    rng = np.random.default_rng(0)
    a = _spd(rng, 1, 3)[0]
    x = rng.normal(size=(7, 3))
    got = linalg.mvn_log_prob(x, jnp.zeros((7, 3)), linalg.cholesky(a))
    expected = [-0.5 * (xi @ np.linalg.solve(a, xi) + np.linalg.slogdet(2 * np.pi * a)[1]) for xi in x]
    np.testing.assert_allclose(got, expected, rtol=1e-10)


@pytest.mark.parametrize("n", [3, linalg.SMALL_DIM + 2])
def test_singular_and_indefinite_inputs_give_finite_factors(n):
    rng = np.random.default_rng(1)
    v = rng.normal(size=(n, 1)).astype(np.float32)
    singular = v @ v.T  # rank one
    indefinite = singular - 0.5 * np.eye(n, dtype=np.float32)
    for a in (singular, indefinite, np.zeros((n, n), np.float32)):
        chol = linalg.cholesky(a)
        assert np.all(np.isfinite(np.asarray(chol)))
        assert np.all(np.diag(np.asarray(chol)) > 0)
    # Rank one: the factor still reproduces the matrix to float32 accuracy.
    chol = np.asarray(linalg.cholesky(singular), np.float64)
    np.testing.assert_allclose(chol @ chol.T, singular, atol=1e-4 * np.abs(singular).max())


def test_check_covariance_messages():
    with pytest.raises(ValueError, match="Q must be a square matrix"):
        linalg.check_covariance("Q", np.ones((2, 3)))
    with pytest.raises(ValueError, match=r"Q must have shape \(3, 3\)"):
        linalg.check_covariance("Q", np.eye(2), 3)
    with pytest.raises(ValueError, match="Q must be symmetric"):
        linalg.check_covariance("Q", np.array([[1.0, 0.5], [0.0, 1.0]]))
    with pytest.raises(ValueError, match="Q must be positive semi-definite"):
        linalg.check_covariance("Q", np.diag([1.0, -1.0]))
    with pytest.raises(ValueError, match="Q has non-finite"):
        linalg.check_covariance("Q", np.diag([1.0, np.nan]))
    linalg.check_covariance("Q", np.eye(2), 2)
    # Traced values: only the shape can be checked, and it is.
    jax.jit(lambda q: linalg.check_covariance("Q", q, 2) or q).trace(jnp.eye(2))


@pytest.mark.parametrize("shape_a, shape_b", [((5, 2, 4), (5, 4, 3)), ((4, 4), (4, 4)), ((3, 9), (9, 2))])
def test_mm_and_mv_match_matmul(x64, shape_a, shape_b):
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=shape_a), rng.normal(size=shape_b)
    np.testing.assert_allclose(linalg.mm(a, b), a @ b, rtol=1e-12, atol=1e-12)
    x = rng.normal(size=shape_a[:-2] + shape_a[-1:])
    np.testing.assert_allclose(linalg.mv(a, x), (a @ x[..., None])[..., 0], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("n", [3, linalg.SMALL_DIM + 2])
def test_no_lapack_kernel_in_the_factor_or_the_solves(n):
    # jaxlib's batched LAPACK kernels on CPU wait for XLA's thread pool from a pool
    # thread; two at once deadlocked a vmapped-seed run on 2 cores (linalg's docstring).
    a = jnp.asarray(_spd(np.random.default_rng(0), 5, n), jnp.float32)
    b = jnp.ones((5, n, 2), jnp.float32)
    text = jax.jit(lambda a, b: linalg.cho_solve(linalg.cholesky(a), b)).lower(a, b).as_text()
    assert "custom_call" not in text

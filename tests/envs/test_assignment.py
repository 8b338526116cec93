"""The JAX assignment solver against ``scipy.optimize.linear_sum_assignment``.

Random Gaussian costs have a unique optimum almost surely, so the assignment
itself must match; small-integer costs have ties, so only the optimal cost
must match. One jitted, vmapped solve per shape; masks are arguments, so the
unmasked and masked problems share it.
"""

from __future__ import annotations

import functools

import jax
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment as scipy_lsa

from envs.assignment import linear_sum_assignment

BATCH = 64


@functools.lru_cache(maxsize=None)
def _solver():
    return jax.jit(jax.vmap(linear_sum_assignment))


def _reference(cost, row_mask, col_mask):
    """scipy on the present submatrix, mapped back: ``(row_to_col (n,), cost)``."""
    rows, cols = np.flatnonzero(row_mask), np.flatnonzero(col_mask)
    row_to_col = np.full(cost.shape[0], -1)
    if rows.size == 0 or cols.size == 0:
        return row_to_col, 0.0
    sub = cost[np.ix_(rows, cols)]
    r, c = scipy_lsa(sub)
    row_to_col[rows[r]] = cols[c]
    return row_to_col, float(sub[r, c].sum())


def _check(cost, row_mask, col_mask, unique):
    out = jax.tree.map(np.asarray, _solver()(cost, row_mask, col_mask))
    n, m = cost.shape[1:]
    for b in range(cost.shape[0]):
        row_to_col, total = _reference(cost[b], row_mask[b], col_mask[b])
        # float32 sums of n terms of size ~3: a few ulps of the total.
        np.testing.assert_allclose(out.cost[b], total, rtol=1e-5, atol=1e-4 * n)
        assigned = out.row_to_col[b]
        # The reported pairs are consistent and cost what is reported.
        ok = assigned >= 0
        assert np.all(row_mask[b][ok]) and np.all(col_mask[b][assigned[ok]])
        assert len(set(assigned[ok])) == ok.sum() == min(row_mask[b].sum(), col_mask[b].sum())
        np.testing.assert_array_equal(out.col_to_row[b][assigned[ok]], np.flatnonzero(ok))
        assert np.sum(out.col_to_row[b] >= 0) == ok.sum()
        np.testing.assert_allclose(cost[b][np.flatnonzero(ok), assigned[ok]].sum(), out.cost[b], rtol=1e-5, atol=1e-5)
        if unique:
            np.testing.assert_array_equal(assigned, row_to_col)
    del m


@pytest.mark.parametrize("shape", [(5, 5), (3, 7), (7, 3)])
def test_matches_scipy(shape):
    rng = np.random.default_rng(sum(shape))
    full = np.ones((BATCH, *shape[:1]), bool), np.ones((BATCH, shape[1]), bool)
    gaussian = rng.normal(size=(BATCH, *shape)).astype(np.float32)
    _check(gaussian, *full, unique=True)
    ties = rng.integers(0, 3, size=(BATCH, *shape)).astype(np.float32)
    _check(ties, *full, unique=False)
    # Padded problems: absent rows and columns (some all-absent), incl. more present rows than columns.
    row_mask = rng.random((BATCH, shape[0])) < 0.7
    col_mask = rng.random((BATCH, shape[1])) < 0.6
    row_mask[0], col_mask[1] = False, False
    _check(gaussian, row_mask, col_mask, unique=True)
    _check(ties, row_mask, col_mask, unique=False)


def test_bad_arguments_name_the_problem():
    with pytest.raises(ValueError, match="cost must be a non-empty"):
        linear_sum_assignment(np.zeros(3))
    with pytest.raises(ValueError, match="row_mask must have shape"):
        linear_sum_assignment(np.zeros((2, 3)), row_mask=np.ones(3, bool))
    with pytest.raises(ValueError, match="col_mask must have shape"):
        linear_sum_assignment(np.zeros((2, 3)), col_mask=np.ones(2, bool))

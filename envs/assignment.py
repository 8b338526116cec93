"""Exact linear sum assignment in JAX (Hungarian method with potentials).

Solves ``min_sigma sum_i C[i, sigma(i)]`` over injective assignments of the
rows of an ``(n, m)`` cost matrix to its columns, with the semantics of
``scipy.optimize.linear_sum_assignment``: ``min(n, m)`` pairs are formed. The
algorithm is the shortest-augmenting-path form of the Hungarian method
(Kuhn-Munkres with dual potentials ``u``, ``v``; the ``O(n^2 m)`` variant of
Jonker and Volgenant's analysis): rows are inserted one at a time, and each
insertion runs a Dijkstra-like search over reduced costs ``C[i, j] - u[i] -
v[j] >= 0`` until it reaches a free column, then flips the alternating path.

Everything is ``lax.fori_loop``/``lax.while_loop`` over fixed-shape arrays,
so it is jittable and vmappable (under ``vmap`` each batch element runs until
its own search ends). The work per solve is ``O(n m^2)`` elementwise
operations in ``O(n m)`` sequential steps, which suits the small problems of
data association (a handful of detections against a few dozen landmarks).

Masks give padded problems: entries with ``row_mask[i] = False`` or
``col_mask[j] = False`` are treated as absent, and the result equals scipy's
on the submatrix of present rows and columns. Absent rows are never
inserted (their searches take no step), and present rows pay a constant
``big > min(n, m) * (max - min)`` for an absent column, so a solution never
uses more absent columns than it must (only when present rows outnumber
present columns, which scipy resolves the same way: those rows stay
unassigned).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike


class Assignment(NamedTuple):
    """An optimal assignment; ``-1`` marks an unassigned (or absent) row or column."""

    row_to_col: jax.Array  # (n,) int32 column of each row, or -1
    col_to_row: jax.Array  # (m,) int32 row of each column, or -1
    cost: jax.Array  # () total cost of the assigned pairs


class _Search(NamedTuple):
    """Carry of one augmenting-path search (column 0 is the virtual start)."""

    u: jax.Array  # (n+1,) row potentials
    v: jax.Array  # (m+1,) column potentials
    match: jax.Array  # (m+1,) int32 row matched to each column, 0 = free
    way: jax.Array  # (m+1,) int32 predecessor column on the alternating tree
    min_slack: jax.Array  # (m+1,) smallest reduced cost reaching each column
    used: jax.Array  # (m+1,) bool columns in the tree
    col: jax.Array  # () int32 column reached last


def _hungarian(cost: jax.Array, row_mask: jax.Array) -> jax.Array:
    """Matches every present row of a finite ``(n, m)`` cost, ``n <= m``; returns ``match (m+1,)``.

    ``match[j]`` (``j = 1..m``) is the 1-based row assigned to column ``j - 1``,
    or 0. Indices are shifted by one so that row 0 and column 0 can serve as
    the virtual source of each search, as in the classical formulation. A row
    with ``row_mask`` False is not inserted (its search takes no step), so
    under ``vmap`` a batch whose problems share their absent rows (e.g. the
    particles of one observation) skips those rows' searches altogether.
    """
    n, m = cost.shape
    dtype = cost.dtype
    padded = jnp.zeros((n + 1, m + 1), dtype).at[1:, 1:].set(cost)
    inf = jnp.asarray(jnp.inf, dtype)

    def _insert_row(row, carry):
        """Adds ``row`` to the matching by one shortest augmenting path."""
        u, v, match, way = carry
        present = row_mask[row - 1]
        match = match.at[0].set(row)
        start = _Search(
            u,
            v,
            match,
            way,
            jnp.full((m + 1,), inf),
            jnp.zeros((m + 1,), bool),
            jnp.zeros((), jnp.int32),
        )

        def _grow(s: _Search) -> _Search:
            """Adds the column of least slack to the tree and updates the potentials."""
            used = s.used.at[s.col].set(True)
            src = s.match[s.col]
            slack = padded[src] - s.u[src] - s.v
            better = (~used) & (slack < s.min_slack)
            min_slack = jnp.where(better, slack, s.min_slack)
            way = jnp.where(better, s.col, s.way)
            candidates = jnp.where(used, inf, min_slack)
            nxt = jnp.argmin(candidates).astype(jnp.int32)
            delta = candidates[nxt]
            # Tree rows rise by delta and tree columns fall by it: reduced costs
            # inside the tree are unchanged, and the slack outside shrinks.
            u = s.u.at[s.match].add(jnp.where(used, delta, 0.0))
            v = jnp.where(used, s.v - delta, s.v)
            min_slack = jnp.where(used, min_slack, min_slack - delta)
            return _Search(u, v, s.match, way, min_slack, used, nxt)

        # Until the tree reaches a free column; the start (column 0, matched to ``row``) always grows once.
        found = jax.lax.while_loop(lambda s: present & (s.match[s.col] != 0), _grow, start)

        def _flip(state):
            """Moves one step back along the alternating path, re-matching its column."""
            match, col = state
            prev = found.way[col]
            return match.at[col].set(match[prev]), prev

        match, _ = jax.lax.while_loop(lambda state: state[1] != 0, _flip, (found.match, found.col))
        return found.u, found.v, match, found.way

    init = (
        jnp.zeros((n + 1,), dtype),
        jnp.zeros((m + 1,), dtype),
        jnp.zeros((m + 1,), jnp.int32),
        jnp.zeros((m + 1,), jnp.int32),
    )
    _, _, match, _ = jax.lax.fori_loop(1, n + 1, _insert_row, init)
    return match


def linear_sum_assignment(
    cost: ArrayLike,
    row_mask: ArrayLike | None = None,
    col_mask: ArrayLike | None = None,
) -> Assignment:
    """Minimum-cost assignment of rows to columns, like ``scipy.optimize.linear_sum_assignment``.

    Args:
      cost: ``(n, m)`` finite costs (any ``n``, ``m >= 1``).
      row_mask: ``(n,)`` bool, False for absent rows (padding); default all present.
      col_mask: ``(m,)`` bool, False for absent columns; default all present.

    Returns:
      ``Assignment(row_to_col (n,), col_to_row (m,), cost ())``: the optimal
      pairs among present rows and columns (``min(#rows, #cols)`` of them),
      ``-1`` elsewhere, and their total cost (0 when there are none).

    Raises:
      ValueError: when ``cost`` is not a non-empty matrix or a mask has the
        wrong shape.

    >>> import jax, jax.numpy as jnp
    >>> from envs.assignment import linear_sum_assignment
    >>> result = jax.jit(linear_sum_assignment)(jnp.array([[4.0, 1.0, 3.0], [2.0, 0.0, 5.0], [3.0, 2.0, 2.0]]))
    >>> result.row_to_col.tolist(), float(result.cost)
    ([1, 0, 2], 5.0)
    """
    cost = jnp.asarray(cost)
    if cost.ndim != 2 or 0 in cost.shape:
        raise ValueError(f"cost must be a non-empty (n, m) matrix, got shape {cost.shape}")
    if not jnp.issubdtype(cost.dtype, jnp.floating):
        cost = cost.astype(jnp.result_type(float))
    n, m = cost.shape
    row_mask = jnp.ones((n,), bool) if row_mask is None else jnp.asarray(row_mask, bool)
    col_mask = jnp.ones((m,), bool) if col_mask is None else jnp.asarray(col_mask, bool)
    if row_mask.shape != (n,):
        raise ValueError(f"row_mask must have shape (n,) = ({n},) to match cost {cost.shape}, got {row_mask.shape}")
    if col_mask.shape != (m,):
        raise ValueError(f"col_mask must have shape (m,) = ({m},) to match cost {cost.shape}, got {col_mask.shape}")
    if n > m:
        flipped = linear_sum_assignment(cost.T, col_mask, row_mask)
        return Assignment(flipped.col_to_row, flipped.row_to_col, flipped.cost)

    present = row_mask[:, None] & col_mask[None, :]
    lowest = jnp.min(jnp.where(present, cost, jnp.inf))
    highest = jnp.max(jnp.where(present, cost, -jnp.inf))
    any_present = jnp.any(present)
    lowest = jnp.where(any_present, lowest, 0.0)
    spread = jnp.where(any_present, highest - lowest, 0.0)
    big = (min(n, m) + 1) * spread + 1.0
    reduced = jnp.where(present, cost - lowest, big)  # absent rows are never read: _hungarian skips them
    match = _hungarian(reduced, row_mask)

    rows = match[1:] - 1  # (m,) row of each column, -1 if free
    valid = (rows >= 0) & col_mask & row_mask[jnp.maximum(rows, 0)]
    col_to_row = jnp.where(valid, rows, -1).astype(jnp.int32)
    row_to_col = (
        jnp.full((n,), -1, jnp.int32)
        .at[jnp.where(valid, rows, n)]
        .set(jnp.arange(m, dtype=jnp.int32), mode="drop")
    )
    pair_costs = cost[jnp.maximum(rows, 0), jnp.arange(m)]
    total = jnp.sum(jnp.where(valid, pair_costs, 0.0))
    return Assignment(row_to_col, col_to_row, total)


"""Student-t summaries against scipy and hand-computed values."""

import math

import numpy as np
import pytest

from embrl_jax import stats


def test_t_quantile_matches_scipy_and_the_table():
    scipy_stats = pytest.importorskip("scipy.stats")
    for df in (1, 2, 5, 10, 30, 200):
        assert stats.t_quantile(df) == pytest.approx(scipy_stats.t.ppf(0.975, df), rel=1e-9)
    for df in range(1, 31):  # the fallback used without scipy is rounded to 3 decimals
        assert stats._T975[df - 1] == pytest.approx(scipy_stats.t.ppf(0.975, df), abs=5e-4)


def test_mean_interval():
    values = np.array([[1.0, 2.0], [3.0, 2.0], [5.0, 2.0]])
    mean, half = stats.mean_interval(values)
    np.testing.assert_allclose(mean, [3.0, 2.0])
    np.testing.assert_allclose(half, [stats.t_quantile(2) * 2.0 / math.sqrt(3), 0.0])
    np.testing.assert_array_equal(stats.mean_interval(values[:1])[1], [0.0, 0.0])
    assert stats.describe([1.0, 3.0, 5.0]) == f"3.00 +- {stats.t_quantile(2) * 2 / math.sqrt(3):.2f} (mean, 95% t-interval over 3 seeds)"
    assert stats.describe([2.5]) == "2.50 (1 seed)"

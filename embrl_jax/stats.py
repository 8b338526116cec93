"""Summary statistics of runs over seeds: means and 95% Student-t intervals (pure NumPy).

Used by the ``embrl`` command's plots and summaries and by ``experiments/``.

>>> mean, half = mean_interval([[1.0], [3.0], [5.0]])
>>> float(mean[0]), round(float(half[0]), 3)
(3.0, 4.968)
>>> round(t_quantile(4), 3), round(t_quantile(1000), 2)
(2.776, 1.96)
"""

from __future__ import annotations

import math

import numpy as np

# t_{0.975, df} for df = 1..30, used without scipy; beyond, 1.96 (the normal quantile; t_{0.975, 31} = 2.04).
_T975 = (
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228,
    2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086,
    2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
)  # fmt: skip


def t_quantile(df: int) -> float:
    """The 0.975 quantile of Student's t with ``df`` degrees of freedom (scipy if present)."""
    try:
        from scipy import stats
    except ImportError:
        return _T975[df - 1] if df <= len(_T975) else 1.96
    return float(stats.t.ppf(0.975, df))


def mean_interval(values):
    """Mean over axis 0 and the half-width of its 95% Student-t interval (0 for one sample)."""
    values = np.asarray(values, dtype=np.float64)
    n = values.shape[0]
    mean = values.mean(axis=0)
    if n < 2:
        return mean, np.zeros_like(mean)
    return mean, t_quantile(n - 1) * values.std(axis=0, ddof=1) / math.sqrt(n)


def describe(values) -> str:
    """``mean +- half-width (mean, 95% t-interval over n seeds)`` of per-seed values, or the value of one seed."""
    values = np.asarray(values, dtype=np.float64)
    if values.shape[0] == 1:
        return f"{values[0]:.2f} (1 seed)"
    mean, half = mean_interval(values)
    return f"{mean:.2f} +- {half:.2f} (mean, 95% t-interval over {values.shape[0]} seeds)"

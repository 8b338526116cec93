"""Monte Carlo checks with tolerances derived from the sample size.

For ``n`` i.i.d. draws of a Gaussian with covariance ``S``, the sample mean
has standard error ``sqrt(S_ii / n)`` and the sample covariance entry ``(i,
j)`` has standard error ``sqrt((S_ii S_jj + S_ij^2) / n)`` (Wishart
moments). We allow 5 standard errors, a two-sided false-alarm probability of
about 6e-7 per entry, plus a float32 round-off allowance that is negligible
next to the statistical one.
"""

from __future__ import annotations

import numpy as np

NUM_SE = 5.0


def assert_gaussian_moments(samples, mean, cov, what: str) -> None:
    """Asserts that ``samples (n, D)`` have mean ``mean (D,)`` and covariance ``cov (D, D)``."""
    samples = np.asarray(samples, np.float64)
    mean = np.asarray(mean, np.float64)
    cov = np.asarray(cov, np.float64)
    n = samples.shape[0]
    diag = np.diag(cov)
    # float32 residuals carry ~1e-7 relative error of the values they came from.
    roundoff = 1e-6 * (np.max(np.abs(mean)) + np.sqrt(np.max(diag))) + 1e-12
    sample_mean = samples.mean(axis=0)
    mean_tol = NUM_SE * np.sqrt(diag / n) + roundoff
    bad = np.abs(sample_mean - mean) > mean_tol
    assert not bad.any(), f"{what}: sample mean {sample_mean} vs {mean} (tolerance {mean_tol})"
    centered = samples - sample_mean
    sample_cov = centered.T @ centered / (n - 1)
    cov_tol = NUM_SE * np.sqrt((np.outer(diag, diag) + cov**2) / n) + roundoff**2 + 2 * roundoff * np.sqrt(
        np.add.outer(diag, diag)
    )
    bad = np.abs(sample_cov - cov) > cov_tol
    assert not bad.any(), f"{what}: sample covariance\n{sample_cov}\nvs\n{cov}\n(tolerance\n{cov_tol})"


def assert_better(better, worse, what: str) -> None:
    """Asserts ``mean(better) - mean(worse)`` exceeds 5 standard errors of the difference."""
    better = np.asarray(better, np.float64)
    worse = np.asarray(worse, np.float64)
    se = np.sqrt(better.var(ddof=1) / better.size + worse.var(ddof=1) / worse.size)
    gap = better.mean() - worse.mean()
    assert gap > NUM_SE * se, (
        f"{what}: mean {better.mean():.3f} vs {worse.mean():.3f}, gap {gap:.3f} <= {NUM_SE} SE ({se:.3f})"
    )

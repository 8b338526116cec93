"""``experiments.lqr_reference``: the LQR gain against SciPy's discrete Riccati solution."""

import numpy as np
import scipy.linalg

from experiments.lqr_reference import lqr_gain


def test_lqr_gain_matches_scipys_discrete_riccati_solution():
    rng = np.random.default_rng(0)
    a = np.eye(4) + 0.05 * rng.normal(size=(4, 4))  # an unstable system, as an inverted pendulum's
    b = 0.1 * rng.normal(size=(4, 1))
    cost = np.array([0.1, 10.0, 0.1, 1.0])
    p = scipy.linalg.solve_discrete_are(a, b, np.diag(cost), 0.5 * np.eye(1))
    expected = np.linalg.solve(0.5 * np.eye(1) + b.T @ p @ b, b.T @ p @ a)
    np.testing.assert_allclose(lqr_gain(a, b, cost, 0.5), expected, rtol=1e-6)
    # The closed loop it gives is stable.
    assert np.max(np.abs(np.linalg.eigvals(a - b @ expected))) < 1.0

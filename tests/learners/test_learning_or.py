"""Algorithm 1 with OR on pendulum (R = I): regression on raw observations does not learn to balance.

The other half of P-EMBRL's comparison with OR (``tests/learners/test_learning.py``):
P-EMBRL must end above ``NO_BALANCE + MARGIN`` and OR below ``NO_BALANCE`` on
the same budget, seed and task, so P-EMBRL beats OR by more than ``MARGIN``.
The two runs are separate files so that they train on separate workers.
"""

import pytest

from tests.pendulum_learning import NO_BALANCE, late, learning_curve

pytestmark = pytest.mark.slow


def test_observation_regression_does_not_balance():
    curve = learning_curve("or")
    # Measured on this budget: -36.5, -8.0, -17.8, -5.3 (late mean -11.6).
    assert late(curve) < NO_BALANCE, curve

"""Algorithm 1 learns: on pendulum (R = I), P-EMBRL balances through its filter.

The default ``TrainConfig`` for 4 of its 10 outer steps, one seed, so the
default suite proves learning in a few minutes; the full 5-seed numbers are in
the README (``experiments/compare.py``). Reference points on this task:
uniformly random actions return about 12, a PD controller on the true model's
EKF belief about 89 (of 100).

A smaller budget (128 particles, 8 smoothed trajectories, 3 model steps per
outer step) learned on one initialization and not on another that differed by
1e-6, so the test uses the defaults, with one exception: the weight decay of 3
on the dynamics network that was ``TRAIN_EM``'s when the bars were set. At
today's default (no decay) this budget measured P-EMBRL -29.9, 47.2, 30.9, 74.0
(late mean 52.4, 2.4 above its bar) and OR -40.5, -39.1, 6.3, 13.7 (late mean
10.02, at the random policy's 11.0 but 0.02 above ``NO_BALANCE``): the gap of
42.4 still exceeds ``MARGIN``, but both sit on their bars, too close for a
test that must pass on other CPUs' rounding. The default's learning is
measured over 5 seeds and 10 outer steps in the README's Fig. 1a (P-EMBRL 0.97
of TSR's normalized return, OR -0.30).
"""


import jax
import pytest

import envs
from embrl_jax.rollout import random_return
from tests.pendulum_learning import MARGIN, NO_BALANCE, late, learning_curve

pytestmark = pytest.mark.slow


def test_p_embrl_learns_to_balance_through_its_filter():
    random = float(random_return(envs.make("pendulum"), jax.random.key(123), 64))
    curve = learning_curve("p-embrl")
    # Measured (this scan, at 4e24d71): -15.9, 44.8, 71.9, 73.8 (late mean 72.9)
    # against random 11.0; three outer steps would end at 58.4, too close to the
    # bar for a test. The bar is half way from random to the true-model filter's
    # PD controller (about 50), and at least MARGIN above the level OR must stay
    # under.
    assert late(curve) > max(random + 0.5 * (89.0 - random), NO_BALANCE + MARGIN), (curve, random)

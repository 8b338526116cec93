"""Algorithm 1 learns: on pendulum (R = I), P-EMBRL balances through its filter.

The default ``TrainConfig`` for 4 of its 10 outer steps, one seed, so the
default suite proves learning in a few minutes; the full 5-seed numbers are in
the README (``experiments/compare.py``). Reference points on this task:
uniformly random actions return about 12, a PD controller on the true model's
EKF belief about 89 (of 100).

A smaller budget (128 particles, 8 smoothed trajectories, 3 model steps per
outer step) learned on one initialization and not on another that differed by
1e-6, so the test uses the defaults.
"""

import dataclasses

import jax
import numpy as np
import pytest

import envs
from embrl_jax.rollout import random_return
from embrl_jax.train import TrainConfig, make_train
from tests.compiling import optimized_jit

BUDGET = TrainConfig(num_outer_steps=4, eval_episodes=16)
# P-EMBRL must end above BALANCES and OR below NO_BALANCE (tests/test_learning_or.py,
# run on another worker), so P-EMBRL beats OR by more than 40 on this budget.
NO_BALANCE = 10.0
MARGIN = 40.0

pytestmark = pytest.mark.slow


def learning_curve(method: str) -> np.ndarray:
    """Evaluation returns of ``method`` on pendulum over BUDGET's outer steps (seed 0)."""
    env = envs.make("pendulum")
    _, metrics = optimized_jit(make_train(env, dataclasses.replace(BUDGET, method=method)))(jax.random.key(0))
    return np.asarray(metrics.eval_return)


def late(curve) -> float:
    """Mean evaluation return of the last two outer steps (one evaluation is 16 noisy episodes)."""
    return float(np.mean(curve[-2:]))


def test_p_embrl_learns_to_balance_through_its_filter():
    random = float(random_return(envs.make("pendulum"), jax.random.key(123), 64))
    curve = learning_curve("p-embrl")
    # Measured (this scan, at 4e24d71): -15.9, 44.8, 71.9, 73.8 (late mean 72.9)
    # against random 11.0; three outer steps would end at 58.4, too close to the
    # bar for a test. The bar is half way from random to the true-model filter's
    # PD controller (about 50), and at least MARGIN above the level OR must stay
    # under.
    assert late(curve) > max(random + 0.5 * (89.0 - random), NO_BALANCE + MARGIN), (curve, random)

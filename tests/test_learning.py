"""Algorithm 1 learns: on pendulum (R = I), P-EMBRL balances through its filter and OR does not.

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


@pytest.fixture(scope="module")
def curves():
    env = envs.make("pendulum")
    out = {"random": float(random_return(env, jax.random.key(123), 64))}
    for method in ("p-embrl", "or"):
        config = dataclasses.replace(BUDGET, method=method)
        _, metrics = optimized_jit(make_train(env, config))(jax.random.key(0))
        out[method] = np.asarray(metrics.eval_return)
    return out


def _late(curve):
    """Mean evaluation return of the last two outer steps (one evaluation is 16 noisy episodes)."""
    return float(np.mean(curve[-2:]))


def test_p_embrl_learns_to_balance_through_its_filter(curves):
    # Measured in a 5-outer-step run, whose first 4 steps are this scan: 23.0,
    # 76.9, 80.9, 80.0 (late mean 80.5) against random 12.0. The bar is half
    # way from random to the true-model filter's PD controller.
    assert _late(curves["p-embrl"]) > curves["random"] + 0.5 * (89.0 - curves["random"]), curves


def test_p_embrl_clearly_beats_observation_regression(curves):
    # Measured the same way: OR -36.5, -8.0, -17.8, -5.3 (late mean -11.6).
    assert _late(curves["p-embrl"]) > _late(curves["or"]) + 40.0, curves

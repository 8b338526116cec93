"""The learning tests' shared budget on pendulum (R = I) and how they read a learning curve.

``tests/learners/test_learning.py`` (P-EMBRL balances) and ``tests/learners/test_learning_or.py``
(OR does not) train on this budget, seed and task in separate files, so that
the two runs take separate pytest-xdist workers; the first's docstring says
how the budget and the bars were chosen.
"""

import dataclasses

import jax
import numpy as np

import envs
from embrl_jax.train import TrainConfig, make_train
from tests.compiling import optimized_jit

_DEFAULTS = TrainConfig()
BUDGET = dataclasses.replace(_DEFAULTS, num_outer_steps=4, eval_episodes=16,
                             em=dataclasses.replace(_DEFAULTS.em, weight_decay=3.0))  # the bars' setting
# P-EMBRL must end above NO_BALANCE + MARGIN and OR below NO_BALANCE, so P-EMBRL beats OR by more than
# MARGIN on this budget.
NO_BALANCE = 10.0
MARGIN = 40.0


def learning_curve(method: str) -> np.ndarray:
    """Evaluation returns of ``method`` on pendulum over BUDGET's outer steps (seed 0)."""
    env = envs.make("pendulum")
    _, metrics = optimized_jit(make_train(env, dataclasses.replace(BUDGET, method=method)))(jax.random.key(0))
    return np.asarray(metrics.eval_return)


def late(curve) -> float:
    """Mean evaluation return of the last two outer steps (one evaluation is 16 noisy episodes)."""
    return float(np.mean(curve[-2:]))

"""Algorithm 1 learns: on pendulum (R = I), P-EMBRL balances through its filter and OR does not.

Small budgets so the default suite proves learning in about a minute per
method; the full 5-seed numbers are in the README (``experiments/compare.py``).
Reference points on this task: uniformly random actions return about 12, a
PD controller on the true model's EKF belief about 89 (of 100).
"""

import dataclasses

import jax
import numpy as np
import pytest

import envs
from embrl_jax import em, ppo
from embrl_jax.train import TrainConfig, make_train, random_return

SMALL = TrainConfig(
    num_outer_steps=6,
    trajectories_per_step=8,
    buffer_capacity=32,
    batch_size=8,
    model_steps=3,
    eval_episodes=16,
    execution_particles=128,
    em=em.EMConfig(gate_tolerance=1.0, num_particles=128, num_smoothed=8, em_iterations=2),
    ppo=ppo.PPOConfig(num_updates=20),
)


@pytest.fixture(scope="module")
def finals():
    env = envs.make("pendulum")
    out = {"random": float(random_return(env, jax.random.key(123), 64))}
    for method in ("p-embrl", "or"):
        config = dataclasses.replace(SMALL, method=method)
        _, metrics = jax.jit(make_train(env, config))(jax.random.key(0))
        out[method] = np.asarray(metrics.eval_return)
    return out


def _late(curve):
    """Mean evaluation return of the last two outer steps (one evaluation is 16 noisy episodes)."""
    return float(np.mean(curve[-2:]))


def test_p_embrl_learns_to_balance_through_its_filter(finals):
    # Measured: returns 12.9, 26.7, -1.7, 46.7, 33.7, 59.4 over the 6 outer
    # steps (late mean 46.6) against random 12.0. The bar, 30% of the way from
    # random to the true-model filter's PD controller, is 35.
    assert _late(finals["p-embrl"]) > finals["random"] + 0.3 * (89.0 - finals["random"]), finals


def test_p_embrl_clearly_beats_observation_regression(finals):
    # Measured: OR's late mean 10.6, P-EMBRL's 46.6.
    assert _late(finals["p-embrl"]) > _late(finals["or"]) + 25.0, finals

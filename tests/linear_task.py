"""A 2-state linear-Gaussian system for the EM tests: the model, a task around it and simulated batches.

``reference.py``'s float64 Kalman filter and smoother are exact on it, so
the EM tests can compare what EM learns and how it scores against them.
"""

import types

import jax.numpy as jnp
import numpy as np

from embrl_jax import em
from tests import reference

ROT = 0.3
A_TRUE = 0.95 * np.array([[np.cos(ROT), -np.sin(ROT)], [np.sin(ROT), np.cos(ROT)]])
B_TRUE = np.array([[0.0], [0.5]])
LINEAR = reference.LinearModel(
    A=A_TRUE, B=B_TRUE, c=np.zeros(2), C=np.eye(2), d=np.zeros(2),
    Q=0.01 * np.eye(2), R=0.1 * np.eye(2), m0=np.zeros(2), P0=np.eye(2),
)  # fmt: skip


def linear_env(model):
    """The members of a task that EM reads, for the linear-Gaussian ``model`` (its reward is known)."""
    return types.SimpleNamespace(
        state_dim=2,
        action_dim=1,
        observation_fn=lambda s: jnp.asarray(model.C, jnp.float32) @ s,
        observation_cov=jnp.asarray(model.R, jnp.float32),
        init_mean=jnp.asarray(model.m0, jnp.float32),
        init_cov=jnp.asarray(model.P0, jnp.float32),
        reward_known=True,
        observation_log_prob=None,
    )


def linear_data(seed, num, horizon):
    """``num`` trajectories of ``LINEAR`` under standard-normal actions: their states and an ``em.Batch``."""
    rng = np.random.default_rng(seed)
    actions = rng.normal(size=(num, horizon, 1))
    sims = [reference.simulate(rng, LINEAR, actions[i]) for i in range(num)]
    states = np.stack([s for s, _ in sims])
    observations = np.stack([o for _, o in sims])
    batch = em.Batch(jnp.asarray(observations, jnp.float32), jnp.asarray(actions, jnp.float32), jnp.zeros((num, horizon)))
    return states, batch

"""Under ``jax_enable_x64`` every network, its optimizer state and the whole training state are float64."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from embrl_jax.models import GaussianPolicy, LSTMCarry, RecurrentObservationModel, ResidualMLP, RewardMLP, ValueNetwork
from embrl_jax.train import make_trainer
from tests.configs import TINY


def _float_dtypes(tree):
    return {np.dtype(x.dtype) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)}


@pytest.mark.parametrize("x64", [False, True])
def test_networks_follow_the_default_float_type(x64):
    want = np.dtype(np.float64 if x64 else np.float32)
    with jax.enable_x64(x64):
        key = jax.random.key(0)
        s, a, o = jnp.zeros(3), jnp.zeros(1), jnp.zeros(2)
        nets = {
            "dynamics": ResidualMLP(3, (4,)).init(key, s, a),
            "reward": RewardMLP((4,)).init(key, s, a, s),
            "policy": GaussianPolicy(1, (4,)).init(key, o),
            "value": ValueNetwork((4,)).init(key, o),
        }
        zero = jnp.zeros(4)
        nets["lstm"] = RecurrentObservationModel(2, cell_size=4, hidden=(4,)).init(key, LSTMCarry(zero, zero), o, a)
        for name, params in nets.items():
            assert _float_dtypes(params) == {want}, name


@pytest.mark.parametrize("method", ["p-embrl", "tsr", "ror"])
def test_training_state_is_float64_under_x64(method):
    with jax.enable_x64(True):
        trainer = make_trainer(envs.make("pendulum", horizon=5), dataclasses.replace(TINY, method=method))
        state = jax.eval_shape(trainer.init, jax.random.key(0))
    assert _float_dtypes(state) == {np.dtype(np.float64)}

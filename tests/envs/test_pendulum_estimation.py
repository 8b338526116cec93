"""The pendulum's constants make state estimation decide the return (why max_torque is 10 N m)."""

import jax
import jax.numpy as jnp
import numpy as np

import envs
from embrl_jax.filters import online
from embrl_jax.rollout import run_policy
from tests.envs._controllers import pendulum as pd_controller


def test_filtered_pd_balances_and_raw_observation_pd_does_not():
    env = envs.make("pendulum")
    controller = pd_controller(env)
    act = lambda k, x, t: controller(None, x, 0)
    keys = jax.random.split(jax.random.key(0), 32)

    @jax.jit
    def returns():
        out = {}
        for name, online_filter in (("ekf", online.ekf(env.true_ssm())), ("none", online.observations())):
            ex = jax.vmap(lambda k: run_policy(k, env, act, online_filter))(keys)
            out[name] = jnp.sum(ex.rewards, axis=-1)
        return out

    r = {name: np.asarray(v) for name, v in returns().items()}
    # Measured 89.5 (sd 12) through the EKF and 18.1 (sd 20) on the raw observation (the maximum is 100).
    # A 2.5 SE margin on 32 episodes keeps the test stable under float noise.
    assert r["ekf"].mean() > 80.0, r["ekf"].mean()
    assert r["none"].mean() < 40.0, r["none"].mean()
    assert r["ekf"].mean() - r["none"].mean() > 2.5 * np.hypot(r["ekf"].std(), r["none"].std()) / np.sqrt(32)

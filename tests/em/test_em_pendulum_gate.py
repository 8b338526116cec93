"""Evidence-gated smoothing on pendulum: does the particle E-step pick the posterior the EKF picks?

The test runs a small case. The measurement quoted in ``experiments/README.md`` (entropy_estimator)
(32 trajectories of 100 steps, the true model and drifted ones) is this module's
main: ``python -m tests.em.test_em_pendulum_gate``.
"""

import sys

import jax
import pytest
import jax.numpy as jnp
import numpy as np

import envs
from embrl_jax import em
from embrl_jax.rollout import rollout

CONFIGS = {
    "ekf": em.EMConfig(estimator="ekf"),
    "markov": em.EMConfig(estimator="pf", entropy_estimator="markov"),
    "marginal": em.EMConfig(estimator="pf", entropy_estimator="marginal"),
}

pytestmark = pytest.mark.slow  # the full suite runs it; the fast tier (-m 'not slow') does not


def _random_policy(key, obs, t):
    del obs, t
    return jax.random.uniform(key, (1,), minval=-1.0, maxval=1.0)


def dataset(env, num):
    """``num`` random-action episodes."""
    return jax.jit(jax.vmap(lambda k: rollout(k, env, _random_policy)))(jax.random.split(jax.random.key(0), num))


def smoothed_choices(env, data, drift, config, filter_offset=0.0):
    """``(B,)`` bool: the E-step picked the smoothed posterior, with the true model plus a constant drift.

    The filter runs with ``Q + filter_offset I`` (as the E-step's ``Q_hat``), the ELBO uses ``Q``.
    """
    true = env.true_ssm()
    model = true._replace(transition_fn=lambda s, a: true.transition_fn(s, a) + drift)
    noise = model.transition_cov + filter_offset * jnp.eye(model.transition_cov.shape[-1])
    keys = jax.random.split(jax.random.key(7), data.actions.shape[0])
    run = lambda k, o, a: em.e_step(k, model._replace(transition_cov=noise), model, o, a, config, jnp.asarray(True))
    return jax.vmap(run)(keys, data.observations, data.actions).used_smoothed


_choices = jax.jit(smoothed_choices, static_argnums=(0, 3))


def test_markov_entropy_agrees_with_the_ekf_on_pendulum_with_the_true_model():
    env = envs.make("pendulum", horizon=50)
    data = dataset(env, 8)
    ekf = np.asarray(_choices(env, data, jnp.float32(0.0), CONFIGS["ekf"]))
    markov = np.asarray(_choices(env, data, jnp.float32(0.0), CONFIGS["markov"]))
    marginal = np.asarray(_choices(env, data, jnp.float32(0.0), CONFIGS["marginal"]))
    assert np.all(ekf), "with the true model the EKS is the better posterior"
    assert np.sum(markov == ekf) >= 7, markov
    assert np.sum(marginal) <= 1, "the paper's plug-in picks the filter (as measured)"


def main(num=32, drifts=(0.0, 0.01, 0.03, 0.1, 0.3, 1.0), filter_offsets=(0.0, 0.01)):
    env = envs.make("pendulum")
    data = dataset(env, num)
    for offset in filter_offsets:
        for drift in drifts:
            picked = {k: np.asarray(_choices(env, data, jnp.float32(drift), c, offset)) for k, c in CONFIGS.items()}
            agree = {k: int(np.sum(picked[k] == picked["ekf"])) for k in ("markov", "marginal")}
            counts = ", ".join(f"{k} {int(v.sum())}/{num}" for k, v in picked.items())
            print(f"filter offset {offset}, drift {drift}: smoothed picked by {counts}; agree with ekf: {agree}")


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:2]))

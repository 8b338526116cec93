"""Early stopping on held-out data: the learners' ``heldout_score`` and ``train.learn_and_optimize``'s selection.

The scores are checked against independent computations (the EKF's against
``reference.exact_log_likelihood`` on a linear-Gaussian model, TSR's against
NumPy Gaussian densities), and the selection on a learner built so that the
answer is known: its model is a counter, its score peaks at step 3.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from embrl_jax import em, models
from embrl_jax import buffer as replay
from embrl_jax.learners import base, embrl, make_learner
from embrl_jax.mdp import mdp_from_ssm
from embrl_jax.task import TaskTrajectory
from embrl_jax.train import TrainState, learn_and_optimize
from tests import reference
from tests.configs import TINY
from tests.em_learning import dataset
from tests.linear_task import LINEAR, linear_data, linear_env


def _linear(params, state, action):
    return params["A"] @ state + params["B"] @ action


def test_ek_embrl_score_is_the_exact_held_out_log_likelihood():
    # EK-EMBRL's score: the EKF's log-likelihood under the learned model and its own Q_phi, exact here.
    env = linear_env(LINEAR)  # with what a learner reads besides EM's parts
    env.reward, env.horizon, env.action_low, env.action_high = (lambda s, a, s2: 0.0), 20, -jnp.ones(1), jnp.ones(1)
    config = em.EMConfig(estimator="ekf", init_noise=0.02)
    learner = embrl.learner(env, config, execution=None)
    _, batch = linear_data(5, 6, 20)
    data = TaskTrajectory(None, batch.observations, batch.actions, batch.rewards)
    for scale in (1.0, 0.7):  # the true mean map, and a wrong one
        params = {"A": jnp.asarray(scale * LINEAR.A, jnp.float32), "B": jnp.asarray(LINEAR.B, jnp.float32)}
        state = em.em_init_parametric(jax.random.key(0), params, _linear, env, config)
        got = float(jax.jit(learner.heldout_score)(state, data))
        model = LINEAR._replace(A=scale * LINEAR.A, Q=0.02 * np.eye(2))
        obs, act = np.asarray(batch.observations, np.float64), np.asarray(batch.actions, np.float64)
        want = np.mean([reference.exact_log_likelihood(model, o, a) for o, a in zip(obs, act)])
        assert got == pytest.approx(want, rel=2e-5), scale


def test_tsr_score_is_the_gaussian_log_density_of_the_held_out_transitions():
    env = envs.make("pendulum", horizon=6)
    learner = make_learner(env, dataclasses.replace(TINY, method="tsr"))
    state = learner.init(jax.random.key(0))
    data = dataset(env, 3, 4)
    got = float(learner.heldout_score(state, data))
    f = models.transition_fn(state.dynamics)
    pred = np.asarray(jax.vmap(jax.vmap(f))(data.states[:, :-1], data.actions), np.float64)
    resid = np.asarray(data.states[:, 1:], np.float64) - pred
    cov = np.asarray(models.noise_cov(state.dynamics), np.float64)
    _, logdet = np.linalg.slogdet(2 * np.pi * cov)
    terms = -0.5 * (logdet + np.einsum("btd,de,bte->bt", resid, np.linalg.inv(cov), resid))
    assert got == pytest.approx(np.mean(np.sum(terms, axis=1)), rel=1e-5)


def _counter_learner():
    """A learner whose model is a step counter ``x`` and whose held-out score ``-(x - 3)^2`` peaks at step 3."""
    ssm = reference.to_ssm(LINEAR, jnp.float32)
    counter = lambda state: state.dynamics  # a () float: the steps taken

    def step(key, state, batch):
        del key, batch
        new = state._replace(dynamics=state.dynamics + 1.0)
        return new, base.no_faults(jnp.zeros(()), jnp.ones(()))

    return base.ModelLearner(
        init=None,
        step=step,
        reward=None,
        mdp=lambda state: mdp_from_ssm(ssm, lambda s, a, s2: -jnp.sum(s2**2) + 0.0 * counter(state), 8,
                                          -jnp.ones(1), jnp.ones(1)),
        online_filter=None,
        model_error=None,
        policy_dim=2,
        estimates_state=True,
        heldout_score=lambda state, data: -((counter(state) - 3.0) ** 2),
    )


@pytest.mark.parametrize("policy_updates", ["model_step", "outer_step"])
def test_selection_keeps_the_model_with_the_best_held_out_score(policy_updates):
    from embrl_jax import ppo

    learner = _counter_learner()
    config = dataclasses.replace(TINY, model_steps=6, policy_updates=policy_updates,
                                 ppo=dataclasses.replace(TINY.ppo, num_updates=6))  # fmt: skip
    model = em.EMState(jnp.zeros(()), None, None, None, jnp.zeros((), jnp.int32), jnp.ones(()))
    policy = ppo.ppo_init(jax.random.key(0), config.ppo, 2, 1)
    example = TaskTrajectory(jnp.zeros((9, 2)), jnp.zeros((9, 2)), jnp.zeros((8, 1)), jnp.zeros(8))
    buf = replay.buffer_add(replay.buffer_init(example, 2), jax.tree.map(lambda x: jnp.stack([x, x]), example))
    state = TrainState(model, policy, buf, jax.random.key(1), jnp.zeros((), jnp.int32))
    run = jax.jit(lambda held: learn_and_optimize(jax.random.key(2), jax.random.key(3), learner, config, state, buf,
                                                  held))  # fmt: skip
    kept = run(example)
    assert float(kept.model.dynamics) == 3.0 and int(kept.selected) == 3
    last = jax.jit(lambda: learn_and_optimize(jax.random.key(2), jax.random.key(3), learner, config, state, buf))()
    assert float(last.model.dynamics) == 6.0 and int(last.selected) == 6


def test_holdout_is_refused_where_it_cannot_work():
    from embrl_jax.offline import make_offline, offline_config

    env = envs.make("pendulum", horizon=5)
    with pytest.raises(ValueError, match="holdout must be an int >= 0"):
        make_offline(env, offline_config("tsr"), holdout=-1)
    learn = make_offline(env, dataclasses.replace(offline_config("tsr"), batch_size=4), holdout=3)
    with pytest.raises(ValueError, match="holdout=3 leaves 3 of 6 trajectories to learn from, fewer than batch_size=4"):
        jax.eval_shape(lambda k, d: learn(k, d), jax.random.key(0), dataset(env, 6, 0))

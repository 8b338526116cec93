"""The method table: every method runs in the loop and does what it must; prior and PO methods use the prior."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from embrl_jax import em, linalg, models
from embrl_jax.filters.kalman import ekf_init, ekf_step
from embrl_jax.config import METHOD_FACTS
from embrl_jax.learners import LEARNERS, METHODS, TRAINERS, make_learner
from embrl_jax.train import TrainConfig, make_trainer
from tests.em_learning import dataset
from tests.configs import TINY

PAPER_METHODS = ("p-embrl", "ek-embrl", "ek-embrl-1", "ek-embrl-2", "po-1", "po-2", "tsr", "or", "ror", "dreamerv3")
PRIOR = ("ek-embrl-1", "ek-embrl-2", "po-1", "po-2")  # need a task with prior models
FIXED = ("po-1", "po-2", "true-model")  # never learn


def test_table_has_the_papers_methods():
    assert set(PAPER_METHODS) <= set(METHODS) == set(LEARNERS) | set(TRAINERS)
    assert not set(LEARNERS) & set(TRAINERS)


def _env(method):
    return envs.make("occluded_cartpole", horizon=10) if method in PRIOR else envs.make("pendulum", horizon=10)


def _changed(a, b) -> bool:
    return any(not np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


# p-embrl's loop is exercised by tests/test_train.py (fast tier); the other
# methods' runs are part of the full suite only (one compilation each, 10-25 s).
# ek-embrl-2 and po-2 are ek-embrl-1's and po-1's programs with the other prior
# model (that they use prior_ssm(2) is checked below), and true-model is the
# same fixed-model learner on the task's true model (checked below): none needs
# a loop of its own.
SAME_PROGRAM = ("ek-embrl-2", "po-2", "true-model")


@pytest.mark.parametrize(
    "method",
    [pytest.param(m, marks=pytest.mark.slow) for m in LEARNERS if m != "p-embrl" and m not in SAME_PROGRAM],
)
def test_every_method_runs_and_does_its_part(method):
    env = _env(method)
    config = dataclasses.replace(TINY, method=method, num_outer_steps=1)
    trainer = make_trainer(env, config)
    learner = make_learner(env, config)
    start = trainer.init(jax.random.key(1))
    state, metrics = jax.jit(lambda s: trainer.chunk(s, 1))(start)
    assert np.all(np.isfinite(np.asarray(metrics.eval_return)))
    assert int(metrics.env_steps[0]) == config.trajectories_per_step * env.horizon
    assert int(state.buffer.size) == config.trajectories_per_step
    assert _changed(start.policy.params, state.policy.params)  # PPO trained the policy in the model
    # A learning method changes its model; a fixed one (true model, PO) must not.
    assert _changed(start.model, state.model) == (method not in FIXED)
    # Estimation error exists exactly where the filter summarizes a state.
    assert bool(np.isfinite(metrics.estimation_error[0])) == learner.estimates_state
    rate = float(metrics.accept_rate[0])
    if METHOD_FACTS[method].kind == "embrl":  # accepted / attempted of TINY's at most 2 gated M-steps (one model step)
        assert rate in (0.0, 0.5, 1.0), rate
    else:  # nothing gated: a regression's finite updates are all taken, a fixed model counts as accepted
        assert rate == 1.0, rate
    # The learned Q_phi's mean diagonal where the step learns one (EM, TSR, OR); NaN for the others.
    noise = float(metrics.noise_variance[0])
    if METHOD_FACTS[method].kind in ("embrl", "tsr", "or"):
        q = np.mean(np.diagonal(np.asarray(models.noise_cov(state.model.dynamics))))
        assert noise == pytest.approx(q, rel=1e-6)
    else:
        assert np.isnan(noise), noise


@pytest.mark.parametrize("method, learns_from", [("or", "observations"), ("tsr", "states")])
def test_regression_learns_from_what_its_name_says(method, learns_from):
    # OR regresses on the observations and never reads the true states; TSR the reverse. One learner
    # step on a batch, then on the same batch with the other field replaced by noise: bit for bit the
    # same model; with its own field replaced, another model.
    env = envs.make("pendulum", horizon=5)
    learner = make_learner(env, dataclasses.replace(TINY, method=method))
    batch = dataset(env, 2, 0)
    other = "states" if learns_from == "observations" else "observations"
    noise = lambda x: x + jax.random.normal(jax.random.key(9), x.shape, x.dtype)
    step = jax.jit(lambda b: learner.step(jax.random.key(1), learner.init(jax.random.key(0)), b)[0])
    base = step(batch)
    assert not _changed(base, step(batch._replace(**{other: noise(getattr(batch, other))})))
    assert _changed(base, step(batch._replace(**{learns_from: noise(getattr(batch, learns_from))})))


@pytest.fixture(scope="module")
def cartpole():
    env = envs.make("occluded_cartpole", horizon=10)
    return env, dataset(env, 2, 0)


@pytest.mark.slow
def test_ek_embrl_k_first_e_step_uses_the_prior(cartpole, monkeypatch):
    env, data = cartpole
    config = dataclasses.replace(TINY, method="ek-embrl-1")
    assert config.em_config.estimator == "ekf" and config.em_config.prior_steps > 0
    learner = make_learner(env, config)
    state = learner.init(jax.random.key(0))
    batch = em.Batch(data.observations, data.actions, data.rewards)

    @jax.jit
    def steps(key):
        via_learner, _ = learner.step(key, state, data)
        with_prior, _ = em.model_learning_step(key, state, batch, env, config.em_config, prior_ssm=env.prior_ssm(1))
        without = dataclasses.replace(config.em_config, prior_steps=0)
        no_prior, _ = em.model_learning_step(key, state, batch, env, without)
        return via_learner.dynamics, with_prior.dynamics, no_prior.dynamics

    via_learner, with_prior, no_prior = steps(jax.random.key(3))
    chex.assert_trees_all_equal(via_learner, with_prior)
    assert _changed(via_learner, no_prior)
    # ek-embrl-k (and po-k) build their learner from prior_ssm(k): the same program with the other prior.
    requested = []
    real = type(env).prior_ssm
    monkeypatch.setattr(type(env), "prior_ssm", lambda self, k: requested.append(k) or real(self, k))
    for method in ("ek-embrl-1", "ek-embrl-2", "po-1", "po-2"):
        make_learner(env, dataclasses.replace(TINY, method=method))
    assert requested == [1, 2, 1, 2]


def test_po_trains_in_and_filters_with_the_prior_model(cartpole):
    """PO-k trains in and filters with prior_ssm(k), true-model with true_ssm() (here through an EKF, as PO)."""
    env, data = cartpole
    for index in (1, 2, None):
        method = "true-model" if index is None else f"po-{index}"
        config = dataclasses.replace(TINY, method=method, execution_filter="ekf" if index is None else "default")
        learner = make_learner(env, config)
        prior = env.true_ssm() if index is None else env.prior_ssm(index)
        state = learner.init(jax.random.key(0))
        assert jax.tree.leaves(state) == []  # nothing learned
        s, a, key = data.states[0, 3], data.actions[0, 3], jax.random.key(7)
        noise = linalg.mv(linalg.cholesky(prior.transition_cov), jax.random.normal(key, s.shape, s.dtype))
        np.testing.assert_allclose(learner.mdp(state).step_fn(key, s, a), prior.transition_fn(s, a) + noise, rtol=1e-5, atol=1e-6)
        online = learner.online_filter(state)
        belief = online.step(None, online.init(None, data.observations[0, 0]), a, data.observations[0, 1])
        want = ekf_step(prior, ekf_init(prior, data.observations[0, 0]), a, data.observations[0, 1])
        np.testing.assert_allclose(online.summary(belief), want.mean, rtol=1e-5, atol=1e-6)


def test_tsr_runs_through_the_chosen_filter(cartpole):
    env, data = cartpole
    learner = make_learner(env, dataclasses.replace(TINY, method="tsr", execution_filter="ekf"))
    state = learner.init(jax.random.key(0))
    belief = learner.online_filter(state).init(None, data.observations[0, 0])
    assert hasattr(belief, "cov") and not hasattr(belief, "particles")
    particles = make_learner(env, dataclasses.replace(TINY, method="tsr")).online_filter(state).init(
        jax.random.key(0), data.observations[0, 0]
    )
    assert particles.particles.shape == (TINY.execution_particles, env.state_dim)


@pytest.mark.parametrize("execution_filter", ["ekf", "pf"])
def test_policy_filter_gates_outliers_with_the_e_steps_threshold(cartpole, execution_filter):
    """With EMConfig.outlier_threshold the online filter treats a glitch as a missing reading; without it, not."""
    env, data = cartpole
    o0, a, o1 = data.observations[0, 0], data.actions[0, 0], data.observations[0, 1]
    summaries = {}
    for threshold, reading in ((None, o1), (None, o1 + 100.0), (25.0, o1 + 100.0), (25.0, jnp.full_like(o1, jnp.nan))):
        em_config = dataclasses.replace(TINY.em, outlier_threshold=threshold)
        config = dataclasses.replace(TINY, method="po-1", execution_filter=execution_filter, em=em_config)
        online = make_learner(env, config).online_filter(())
        belief = online.step(jax.random.key(1), online.init(jax.random.key(0), o0), a, reading)
        summaries[threshold, "glitch" if np.all(reading > 50) else "nan" if np.all(np.isnan(reading)) else "clean"] = (
            np.asarray(online.summary(belief)))
    # Gated, the glitch is the missing reading (same keys, so the same particles); ungated it moves the belief:
    # the EKF's by more than 0.1, the particles' by about 2e-3 (measured; the weights collapse onto the
    # particle nearest the glitch).
    np.testing.assert_allclose(summaries[25.0, "glitch"], summaries[25.0, "nan"], rtol=1e-6, atol=1e-6)
    moved = np.max(np.abs(summaries[None, "glitch"] - summaries[None, "clean"]))
    assert moved > (0.1 if execution_filter == "ekf" else 1e-4), moved


@pytest.mark.parametrize(
    "env_name, changes, message",
    [
        ("pendulum", {"method": "or", "execution_filter": "ekf"}, "method 'or' acts on observations"),
        ("pendulum", {"method": "ror", "em": em.EMConfig(known_noise=True)}, "method 'ror' models observations"),
        ("pendulum", {"method": "po-1"}, r"method 'po-1' needs a task with prior models"),
        ("pendulum", {"method": "ek-embrl-2"}, r"method 'ek-embrl-2' needs a task with prior models"),
        ("lidar_nav", {"method": "true-model"}, "needs a task whose reward is known"),
    ],
)
def test_method_errors_name_the_problem(env_name, changes, message):
    with pytest.raises(ValueError, match=message):
        make_trainer(envs.make(env_name), dataclasses.replace(TINY, **changes))


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"execution_filter": "kalman"}, "TrainConfig.execution_filter must be one of"),
        ({"method": "ek-embrl", "em": em.EMConfig(prior_steps=3)}, r"EMConfig.prior_steps > 0 needs a method with a prior"),
    ],
)
def test_config_errors(changes, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(**changes)


@pytest.mark.slow
def test_ppo_after_every_model_step_splits_the_updates(monkeypatch):
    """Algorithm 1's placement: model_steps PPO calls of num_updates / model_steps updates each, same total."""
    from embrl_jax import ppo

    calls = []
    real = ppo.ppo_train

    def counting(key, state, mdp, config):
        calls.append(config.num_updates)
        return real(key, state, mdp, config)

    monkeypatch.setattr(ppo, "ppo_train", counting)
    env = envs.make("pendulum", horizon=10)
    base = dataclasses.replace(TINY, method="tsr", model_steps=2, ppo=dataclasses.replace(TINY.ppo, num_updates=4))
    for placement, want in (("outer_step", [4]), ("model_step", [2])):  # traced once; the scan repeats it model_steps times
        calls.clear()
        trainer = make_trainer(env, dataclasses.replace(base, policy_updates=placement))
        _, metrics = jax.eval_shape(lambda k: trainer.chunk(trainer.init(k), 1), jax.random.key(0))
        assert calls == want, (placement, calls)
    with pytest.raises(ValueError, match="policy_updates='model_step' splits ppo.num_updates"):
        dataclasses.replace(base, policy_updates="model_step", model_steps=3)
    with pytest.raises(ValueError, match="TrainConfig.policy_updates must be one of"):
        dataclasses.replace(base, policy_updates="sometimes")


@pytest.mark.parametrize(
    "env_name, method, known",
    [("two_link_arm", "or", True), ("occluded_cartpole", "ror", True), ("lidar_nav", "or", False), ("pendulum", "or", True)],
)
def test_observation_methods_use_a_known_observation_reward(env_name, method, known):
    """OR/ROR use the task's reward of observations where it exists, and learn one only where it does not."""
    env = envs.make(env_name)
    learner = make_learner(env, dataclasses.replace(TINY, method=method))
    state = learner.init(jax.random.key(0))
    x, x_next = jax.random.normal(jax.random.key(1), (2, learner.policy_dim))
    a = jnp.full((env.action_dim,), 0.3)
    got = learner.reward(state)(x, a, x_next)
    if not known:  # the reward model's output: it moves with the model's parameters
        shifted = state._replace(reward=jax.tree.map(lambda p: p + 0.5, state.reward))
        assert float(learner.reward(shifted)(x, a, x_next)) != float(got)
        return
    o, o_next = x[-env.obs_dim :], x_next[-env.obs_dim :]  # ROR's state ends with the observation
    want = env.reward(o, a, o_next) if env.obs_dim == env.state_dim else env.observation_reward(o, a, o_next)
    np.testing.assert_allclose(got, want, rtol=1e-6)

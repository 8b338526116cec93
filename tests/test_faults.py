"""Fault injection in model learning (issue 18): glitched observations, non-finite posteriors, a glitched run.

The E-step's outlier gate (``EMConfig.outlier_threshold``) must make a glitch
count as a missing observation; a trajectory whose posterior or ``Q`` is not
finite must be left out of the batch means (and counted) instead of poisoning
them; no model step may write a non-finite parameter. The tests that compile
model-learning steps or training runs are in the full suite only (``slow``).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from embrl_jax import em, metrics, sample_trajectory
from embrl_jax.metrics import DREAMER_FIELDS
from embrl_jax.config import TRAIN_EM
from embrl_jax.learners import regression
from tests.compiling import optimized_jit
from tests.configs import TINY

GATE = 25.0  # d^2 ~ chi^2_2 on a clean reading: P(d^2 > 25) = exp(-12.5) = 3.7e-6
CARTPOLE = envs.make("occluded_cartpole")  # R = 1e-4 I, Q = 1e-6 I
B, T = 4, 20
SMALL = em.EMConfig(estimator="ekf", em_iterations=2, m_steps=3, hidden=(8, 8))


def _random_action_batch(key, num, horizon):
    """``num`` random-action trajectories of the true cart-pole: ``(states (B, T+1, 4), em.Batch)``."""
    ssm = CARTPOLE.true_ssm()

    def one(k):
        key_a, key_t = jax.random.split(k)
        actions = jax.random.uniform(key_a, (horizon, CARTPOLE.action_dim), minval=-1.0, maxval=1.0)
        sim = sample_trajectory(key_t, ssm, actions)
        return sim.states, sim.observations, actions

    states, observations, actions = jax.vmap(one)(jax.random.split(key, num))
    return states, em.Batch(observations, actions, jnp.zeros((num, horizon)))


STATES, CLEAN = _random_action_batch(jax.random.key(0), B, T)
GLITCHED = CLEAN._replace(observations=CLEAN.observations.at[0, 5].set(100.0).at[2, 12, 1].set(-50.0))
MISSING = CLEAN._replace(observations=CLEAN.observations.at[0, 5].set(jnp.nan).at[2, 12].set(jnp.nan))


def _learning_step(config):
    return jax.jit(lambda key, state, batch: em.model_learning_step(key, state, batch, CARTPOLE, config))


def _all_finite(tree) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree.leaves(tree))


def test_outlier_threshold_is_validated():
    for bad in (0.0, -1.0, float("inf"), "25"):
        with pytest.raises(ValueError, match="EMConfig.outlier_threshold must be None or a finite number > 0"):
            em.EMConfig(outlier_threshold=bad)
    assert em.EMConfig().outlier_threshold is None


@pytest.mark.slow
@pytest.mark.parametrize("estimator", ["ekf", "pf"])
def test_gated_e_step_treats_a_glitch_as_missing(estimator):
    # With the gate, a glitched reading is a missing row: the step on the glitched
    # batch is the step on the batch with those rows NaN (same gate), and the info
    # counts the two glitches.
    config = dataclasses.replace(SMALL, estimator=estimator, outlier_threshold=GATE, num_particles=64, num_smoothed=8)
    step = _learning_step(config)
    state = em.em_init(jax.random.key(1), CARTPOLE, config)
    got, info = step(jax.random.key(2), state, GLITCHED)
    want, info_missing = step(jax.random.key(2), state, MISSING)
    assert _all_finite(got)
    assert int(info.num_gated) == int(info_missing.num_gated) + 2
    for a, b in zip(jax.tree.leaves(got.dynamics), jax.tree.leaves(want.dynamics)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------------------
# The glitched cart-pole batch of issue 18: the gate makes the learned model ignore two readings

LEARN_STEPS = 5


def _held_out_errors(config, batches, jit=jax.jit):
    """One-step error on held-out true states after ``LEARN_STEPS`` model-learning steps on each batch.

    ``jit``: ``jax.jit`` (XLA's quick level) where compiling dominates, as for
    EK-EMBRL (41 s for its test against 57 s with ``optimized_jit``);
    ``optimized_jit`` where running does, as for P-EMBRL at the training
    settings (one run of 5 steps: 18.7 s at the quick level, 3.4 s optimized,
    for 10 s more compiling; its test 55 s against about 70 s, ``-n 0``).
    """
    held_states, held = _random_action_batch(jax.random.key(1), 16, CARTPOLE.horizon)

    @jit
    def learn(batch):
        def _step(state, key):
            """One model-learning step on the batch."""
            return em.model_learning_step(key, state, batch, CARTPOLE, config)

        state, infos = jax.lax.scan(_step, em.em_init(jax.random.key(2), CARTPOLE, config),
                                    jax.random.split(jax.random.key(3), LEARN_STEPS))
        return metrics.one_step_error(state.dynamics, held_states, held.actions), infos

    return [learn(batch) for batch in batches]


def _glitched_cartpole():
    """Issue 18's batch at half its size: 8 random-action trajectories, o[3, 40] = 100 and o[5, 70, 1] = -50."""
    _, clean = _random_action_batch(jax.random.key(0), 8, CARTPOLE.horizon)
    return clean, clean._replace(observations=clean.observations.at[3, 40].set(100.0).at[5, 70, 1].set(-50.0))


@pytest.mark.slow
def test_gate_keeps_ek_embrl_learning_through_glitches():
    # Issue 18's case at half its size: 8 random-action trajectories (808 readings,
    # R = 1e-4 I), o[3, 40] = 100 and o[5, 70, 1] = -50, EMConfig(estimator="ekf").
    # Measured (held-out one-step error on true states after 5 steps, at XLA's quick
    # level, as the test compiles): clean 0.2387, glitched 8.889 without the gate
    # (7.579 at XLA's default level); with it, clean 0.2190 and glitched 0.2204
    # (gated per step: 31, 2, 2, 2, 2). The gate moves the clean error by 8.3%
    # because the untrained model's first E-step gates about 30 clean readings (its
    # predictive S is too small) and the model then fits a little better; the issue's
    # bound is 10% (the run is deterministic on a CPU, so the 1.7-point margin covers
    # rounding, not seeds); the glitched/clean ratio bound is 1.5 (measured 0.92).
    clean, glitched = _glitched_cartpole()
    plain = em.EMConfig(estimator="ekf")
    (clean_plain, _), (glitched_plain, _) = _held_out_errors(plain, [clean, glitched])
    gated = dataclasses.replace(plain, outlier_threshold=GATE)
    (clean_gated, _), (glitched_gated, infos) = _held_out_errors(gated, [clean, glitched])
    assert float(glitched_plain) > 10 * float(clean_plain)  # the failure the gate is for
    assert float(glitched_gated) < 1.5 * float(clean_plain)
    assert float(clean_gated) < 1.1 * float(clean_plain)
    assert int(infos.num_gated[-1]) >= 2 and int(np.sum(infos.num_dropped)) == 0


@pytest.mark.slow
def test_gate_keeps_p_embrl_learning_through_glitches():
    # The same batch and bounds with the training loop's P-EMBRL settings
    # (TRAIN_EM: N = 256, M = 32, M-steps on 8 of the 32) and the weight decay of 3
    # that TRAIN_EM had when these were measured. Without it (TRAIN_EM now) the
    # ungated clean model is worse, 0.2460, and the gate improves it by 12% (gated
    # 0.2171), outside the two-sided 10% bound: the gate changes how this untrained
    # model learns (see the gated counts below), which the decay had masked. Measured at XLA's default
    # level, as the test compiled then (jax 0.10.2): clean 0.2120 without the gate; with
    # it, clean 0.2096 (-1.1%) and glitched 0.2158. (At the quick level, jax 0.10.2:
    # clean 0.2306, gated 0.2145 (-7%); an earlier jax: 0.2164, 0.2149 (-0.7%), so
    # the clean change is sensitive to rounding. With EMConfig(estimator="pf"), every
    # M-step on all 32: clean 0.2189, gated 0.2020 (-7.7%), glitched gated 0.2018.)
    # P-EMBRL without the gate is hurt far less than EK-EMBRL on this batch (0.2127
    # against 0.2073 with EMConfig(estimator="pf") at XLA's default level; not
    # asserted): a reading far from every particle collapses the weights for one
    # step, and the other smoothed trajectories carry the fit. With TRAIN_EM's
    # angle features (its default since these were measured; XLA's default level,
    # jax 0.10.2) the ungated clean model is 0.2530 and the gated one
    # 0.2213 (-12.5%): the gate helps this untrained model on clean data too, so
    # the bound is one-sided, no worse by more than 10%. The particle gate,
    # which trusts the cloud's spread (``embrl_jax/filters/particle/filter.py``), gates
    # most clean readings of the untrained model: 569 of the 808 in the first
    # step's last E-step, 160 in the fifth (the EKF's gate: 31, then 2). The
    # learned model is no worse for it on this batch, which is what is asserted. As the test
    # compiles now (optimized_jit's level, tests/compiling.py; jax 0.10.2, TRAIN_EM with its noise
    # search): clean 0.2371 without the gate; with it, clean 0.2054 (-13.4%) and glitched 0.2054, the
    # gate taking 616-622 of the 808 readings in each of the five steps' last E-steps.
    clean, glitched = _glitched_cartpole()
    plain = dataclasses.replace(TRAIN_EM, weight_decay=3.0)
    ((clean_plain, _),) = _held_out_errors(plain, [clean], optimized_jit)
    gated = dataclasses.replace(plain, outlier_threshold=GATE)
    (clean_gated, clean_infos), (glitched_gated, infos) = _held_out_errors(gated, [clean, glitched], optimized_jit)
    assert float(glitched_gated) < 1.5 * float(clean_plain)
    assert float(clean_gated) < 1.1 * float(clean_plain)
    assert int(infos.num_gated[-1]) >= 2
    assert int(np.sum(infos.num_dropped)) == 0 and int(np.sum(clean_infos.num_dropped)) == 0


# ---------------------------------------------------------------------------
# A guarded batch: non-finite trajectories are left out and counted


def _without(batch, index):
    keep = np.arange(batch.actions.shape[0]) != index
    return jax.tree.map(lambda x: x[keep], batch)


INF_BATCH = CLEAN._replace(observations=CLEAN.observations.at[1, 7, 0].set(jnp.inf))


@pytest.mark.slow
@pytest.mark.parametrize("gate_updates", [True, False])
def test_a_non_finite_posterior_is_dropped_not_averaged(gate_updates):
    # An inf reading without the outlier gate makes trajectory 1's posterior NaN. The
    # step must leave it out of every batch mean: all finite, counted, and (compared
    # with gating on; the batch means are the same code either way) the same
    # parameters, to float32 rounding, as the step on the other three trajectories.
    config = dataclasses.replace(SMALL, gate_updates=gate_updates)
    step = _learning_step(config)
    state = em.em_init(jax.random.key(1), CARTPOLE, config)
    got, info = step(jax.random.key(2), state, INF_BATCH)
    assert _all_finite(got) and _all_finite(info)
    assert int(info.num_dropped) == 1 and float(info.accept_rate) > 0.0
    if not gate_updates:
        return
    want, info_rest = step(jax.random.key(2), state, _without(INF_BATCH, 1))
    assert int(info_rest.num_dropped) == 0
    np.testing.assert_allclose(info.elbo_after, info_rest.elbo_after, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(got.dynamics), jax.tree.leaves(want.dynamics)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_an_all_non_finite_batch_changes_nothing():
    config = SMALL
    state = em.em_init(jax.random.key(1), CARTPOLE, config)
    bad = CLEAN._replace(observations=CLEAN.observations.at[:, 3].set(jnp.inf))
    got, info = _learning_step(config)(jax.random.key(2), state, bad)
    assert int(info.num_dropped) == B and int(info.em_iterations_run) == 1
    for a, b in zip(jax.tree.leaves(got.dynamics), jax.tree.leaves(state.dynamics)):
        np.testing.assert_array_equal(a, b)


def test_regression_step_drops_faulty_trajectories_and_missing_rows():
    # TSR/OR: a trajectory with an inf is left out whole (counted); a NaN row is a
    # missing observation, left out of the loss silently. Both keep every parameter finite.
    config = dataclasses.replace(SMALL, m_steps=4)
    state = em.em_init(jax.random.key(1), CARTPOLE, config)
    rewards = jnp.zeros((B, T))
    step = jax.jit(lambda s, x, a, r: regression.regression_step(jax.random.key(3), s, x, a, r, config, True))
    faulty = STATES.at[2, 4, 1].set(jnp.inf).at[0, 9].set(jnp.nan)
    got, info = step(state, faulty, CLEAN.actions, rewards)
    keep = np.array([True, True, False, True])
    want, _ = step(state, STATES.at[0, 9].set(jnp.nan)[keep], CLEAN.actions[keep], rewards[keep])
    assert _all_finite(got) and int(info.num_dropped) == 1 and float(info.accept_rate) == 1.0
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


def test_guarded_steps_reject_a_non_finite_update():
    # A loss finite at the start and NaN in its gradient after the first step: the
    # first update is taken, every later one rejected; nothing non-finite is written.
    config = SMALL
    dynamics = em.em_init(jax.random.key(4), CARTPOLE, config).dynamics
    optimizer = em.dynamics_optimizer(config)
    start = dynamics.chol_raw[0, 0]
    loss_fn = lambda d: jnp.sum(d.chol_raw**2) * jnp.where(d.chol_raw[0, 0] == start, 1.0, jnp.nan)
    run = jax.jit(lambda d: regression.guarded_adam_steps(loss_fn, optimizer, (d, optimizer.init(d)), 3))
    (params, _), accepted = run(dynamics)
    assert np.asarray(accepted).tolist() == [True, False, False]
    assert _all_finite(params) and not np.array_equal(params.chol_raw, dynamics.chol_raw)


def test_a_non_finite_candidate_is_counted():
    dynamics = em.em_init(jax.random.key(6), CARTPOLE, SMALL).dynamics
    optimizer = em.dynamics_optimizer(SMALL)
    start = dynamics.chol_raw[0, 0]
    loss_fn = lambda d: jnp.sum(d.chol_raw**2) + jnp.where(d.chol_raw[0, 0] == start, 0.0, jnp.nan)
    m0 = em.MStepState(dynamics, optimizer.init(dynamics), jnp.ones(()), jnp.asarray(True), jnp.zeros(()))
    for gate_on in (True, False):
        new, info = em.gated_m_steps(m0, loss_fn, optimizer, SMALL, jnp.asarray(gate_on), T, jnp.zeros(()), False)
        assert np.asarray(info.non_finite).tolist() == [True, False, False]
        np.testing.assert_array_equal(new.dynamics.chol_raw, dynamics.chol_raw)


# ---------------------------------------------------------------------------
# A whole training run with a glitched sensor


@pytest.mark.slow
@pytest.mark.parametrize("outlier_threshold", [GATE, None])
def test_a_run_with_glitched_episodes_finishes_finite(outlier_threshold):
    from embrl_jax.train import Metrics, make_train
    from experiments.faults import glitching

    env = glitching(envs.make("pendulum", horizon=10), 0.02)  # every entry of a reading set to 100
    em_config = dataclasses.replace(TINY.em, outlier_threshold=outlier_threshold)
    config = dataclasses.replace(TINY, method="ek-embrl", num_outer_steps=3, buffer_capacity=8, em=em_config)
    state, metrics = jax.jit(make_train(env, config))(jax.random.key(0))
    glitches = int(np.sum(np.all(np.asarray(state.buffer.data.observations) == 100.0, axis=-1)))
    assert glitches >= 1, "the key must glitch at least one collected reading"
    for name in Metrics._fields:
        if name == "heldout_reward_error":  # undefined (NaN) where the reward is known, as on pendulum
            assert np.all(np.isnan(np.asarray(metrics.heldout_reward_error)))
            continue
        if name in DREAMER_FIELDS:  # DreamerV3's loss terms: NaN for every other method
            assert np.all(np.isnan(np.asarray(getattr(metrics, name)))), name
            continue
        assert np.all(np.isfinite(np.asarray(getattr(metrics, name)))), name
    assert metrics.num_gated.shape == (3,) and metrics.num_dropped.shape == (3,)
    if outlier_threshold is not None:
        assert int(np.sum(metrics.num_gated)) >= 1

"""Evidence-gated optimization (§V-B): the F gate after an E-step, the Q gate after it, step sizes, gate_steps."""

import dataclasses

import chex
import jax
import pytest
import jax.numpy as jnp
import numpy as np

from embrl_jax import em, models
from embrl_jax.elbo import gaussian_entropy
from embrl_jax.filters.kalman import extended_kalman_smoother
from tests import reference
from tests.linear_task import LINEAR, linear_data, linear_env

ENV = linear_env(LINEAR)
_, BATCH = linear_data(11, 8, 20)
HORIZON = BATCH.actions.shape[1]

# The M-step runs below compile E-steps and loops of updates (20-45 s each on 2 cores): the full suite
# runs them (slow); the fast tier keeps the two single-update tests.


def _loss_fn(posterior):
    """``-Q(q, phi)`` per trajectory per time step on ``BATCH``, written with the public ``expected_log_joint``."""

    def loss(dynamics):
        ssm = models.dynamics_ssm(dynamics, ENV)
        q = jax.vmap(lambda p, o, a: em.expected_log_joint(ssm, p, o, a))(posterior, BATCH.observations, BATCH.actions)
        return -jnp.mean(q) / (HORIZON + 1)

    return loss


def _posterior(dynamics, config, step=0):
    """The E-step without gated smoothing: EKS of every trajectory under ``Q_hat``."""
    noise = em.filter_noise(dynamics, config, jnp.asarray(step))
    ssm = models.dynamics_ssm(dynamics, ENV, noise=noise)
    return jax.vmap(lambda o, a: extended_kalman_smoother(ssm, o, a))(BATCH.observations, BATCH.actions)


# The E-step of iteration 0 uses the true model (prior-assisted) with its true noise:
# its posterior is exact, and F(q0, phi) is high for any phi that fits it. Iteration
# 1 filters with the learned model and Q_hat = 100 Q_phi: a posterior that follows the
# noisy observations, which lowers F. The Q gate compares phi' with phi on that
# posterior only and accepts the first M-step; the F gate compares with F(q0, phi).
_F_CONFIG = em.EMConfig(
    estimator="ekf", em_iterations=2, m_steps=5, learning_rate=3e-3, gate_smoothing=False, prior_steps=1,
    inflation="scale", noise_scale=100.0, noise_scale_decay=1.0, noise_offset=0.0, hidden=(8, 8),
)  # fmt: skip


@pytest.mark.slow
def test_first_m_step_after_an_e_step_is_gated_on_f():
    prior = reference.to_ssm(LINEAR, jnp.float32)
    one_iteration = dataclasses.replace(_F_CONFIG, em_iterations=1)
    state = em.em_init(jax.random.key(0), ENV, _F_CONFIG)
    step = lambda c: jax.jit(lambda s: em.model_learning_step(jax.random.key(1), s, BATCH, ENV, c, prior_ssm=prior))
    state_1, info_1 = step(one_iteration)(state)
    state_2, info_2 = step(_F_CONFIG)(state)
    assert int(info_1.em_iterations_run) == 1 and float(info_1.accept_rate) == 1.0, "iteration 0 must update"

    @jax.jit
    def gates(state_1, f_previous):
        """Iteration 1 by hand: its E-step, F before and after it, and both gates on its first M-step."""
        posterior = _posterior(state_1.dynamics, _F_CONFIG)
        entropy = jnp.mean(jax.vmap(gaussian_entropy)(posterior))
        loss_fn = _loss_fn(posterior)
        f_new = -loss_fn(state_1.dynamics) * (HORIZON + 1) + entropy  # F(q1, phi1)
        m0 = em.MStepState(state_1.dynamics, state_1.opt_state, state_1.step_scale, jnp.asarray(True), jnp.zeros(()))
        update = lambda **kw: em.gated_update(
            m0, loss_fn, em.dynamics_optimizer(_F_CONFIG), _F_CONFIG, jnp.asarray(True), HORIZON, **kw
        )[1]
        return f_new, update(), update(reference=f_previous - entropy)

    f_new, q_gate, f_gate = gates(state_1, info_1.elbo_after)
    # The E-step lowered F; the M-step raises Q on the new posterior but not F back
    # above F(q0, phi1).
    assert float(f_new) < float(info_1.elbo_after) - 10.0, (f_new, info_1.elbo_after)
    assert bool(q_gate.accepted) and float(q_gate.improvement) > 0.0
    assert not bool(f_gate.accepted) and float(f_gate.improvement) < -10.0
    # In the model-learning step iteration 1 ran, its first M-step was rejected, and
    # the batch ended with the model of iteration 0.
    assert int(info_2.em_iterations_run) == 2
    np.testing.assert_allclose(float(info_2.accept_rate), 5 / 6)
    for got, want in zip(jax.tree_util.tree_leaves(state_2.dynamics), jax.tree_util.tree_leaves(state_1.dynamics)):
        np.testing.assert_array_equal(got, want)
    # The step reports F at the last accepted pair, (q0, phi1), not the rejected F(q1, phi1).
    np.testing.assert_allclose(float(info_2.elbo_after), float(info_1.elbo_after), rtol=1e-5)
    assert float(state_2.step_scale) == 0.5


_BIG_STEP = em.EMConfig(estimator="ekf", m_steps=10, learning_rate=0.3, gate_tolerance=0.5, hidden=(16, 16))


@jax.jit
def _m_loop(key):
    """Gated M-steps with a step size far too large, on a fixed posterior."""
    dynamics = em.em_init(key, ENV, _BIG_STEP).dynamics
    optimizer = em.dynamics_optimizer(_BIG_STEP)
    posterior = _posterior(dynamics, _BIG_STEP)
    loss_fn = _loss_fn(posterior)
    m0 = em.MStepState(dynamics, optimizer.init(dynamics), jnp.ones(()), jnp.asarray(True), jnp.zeros(()))
    m, info = em.gated_m_steps(m0, loss_fn, optimizer, _BIG_STEP, jnp.asarray(True), HORIZON, jnp.zeros(()), False)
    q = lambda d: -loss_fn(d) * (HORIZON + 1)
    return info, m.step_scale, q(m.dynamics) - q(dynamics)


@pytest.mark.slow
def test_accepted_m_steps_never_lower_q_and_a_rejection_stops_and_halves():
    infos, scales, gains = jax.tree.map(np.asarray, jax.vmap(_m_loop)(jax.random.split(jax.random.key(3), 6)))
    eps = _BIG_STEP.gate_tolerance
    rejected_any = False
    for info, scale, gain in zip(zip(*infos), scales, gains):
        attempted, accepted, improvement, non_finite = (np.asarray(x) for x in info)
        assert not np.any(non_finite)
        assert np.all(improvement[accepted] >= -eps)
        assert np.all(improvement[attempted & ~accepted] < -eps)
        # The loop stops at the first rejection: attempts are a prefix, all accepted but the last.
        n = int(attempted.sum())
        assert np.all(attempted[:n]) and not np.any(attempted[n:]) and np.all(accepted[: n - 1])
        # The reported gains are the true ones: they add up to the change of Q.
        np.testing.assert_allclose(improvement[accepted].sum(), gain, rtol=1e-3, atol=1e-2)
        rejected_any |= not accepted[n - 1]
        # From scale 1: accepted updates keep it at 1, a rejection halves it.
        assert scale == (1.0 if accepted[n - 1] else 0.5)
    assert rejected_any, "the step size must be large enough for the gate to reject"


@pytest.mark.slow
def test_update_is_scaled_by_step_scale_which_grows_back():
    dynamics = em.em_init(jax.random.key(4), ENV, _BIG_STEP).dynamics
    optimizer = em.dynamics_optimizer(_BIG_STEP)
    loss_fn = _loss_fn(_posterior(dynamics, _BIG_STEP))

    @jax.jit
    def halved():
        m0 = em.MStepState(dynamics, optimizer.init(dynamics), jnp.asarray(0.5), jnp.asarray(True), jnp.zeros(()))
        new, info = em.gated_update(m0, loss_fn, optimizer, _BIG_STEP, jnp.asarray(False), HORIZON)
        full, _ = optimizer.update(jax.grad(loss_fn)(dynamics), optimizer.init(dynamics), dynamics)
        return new, info, full

    new, info, full = halved()
    assert bool(info.accepted)
    moved = jax.tree.map(lambda a, b: a - b, new.dynamics, dynamics)
    for got, want in zip(jax.tree_util.tree_leaves(moved), jax.tree_util.tree_leaves(full)):
        np.testing.assert_allclose(got, 0.5 * np.asarray(want), rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(float(new.step_scale), 0.625)


_GATE_K = em.EMConfig(estimator="ekf", em_iterations=1, m_steps=10, learning_rate=0.3, gate_steps=1, hidden=(16, 16))


@jax.jit
def _runs_at_step(step, keys, batches):
    def run(key, batch):
        state = em.em_init(key, ENV, _GATE_K)._replace(step=step)
        return em.model_learning_step(jax.random.fold_in(key, 1), state, batch, ENV, _GATE_K)[1]

    return jax.vmap(run)(keys, batches)


@pytest.mark.slow
def test_gate_steps_turns_gating_off_after_k_steps():
    keys = jax.random.split(jax.random.key(5), 6)
    batches = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[linear_data(int(i), 8, 20)[1] for i in range(6)])
    early = _runs_at_step(jnp.int32(0), keys, batches)
    late = _runs_at_step(jnp.int32(1), keys, batches)
    assert np.any(np.asarray(early.accept_rate) < 1.0)
    assert np.all(np.asarray(late.accept_rate) == 1.0)
    # Ungated, the same too-large steps lower Q.
    assert np.any(np.asarray(late.elbo_after - late.elbo_before) < -1.0)


def test_a_non_finite_candidate_is_rejected_even_ungated():
    dynamics = em.em_init(jax.random.key(6), ENV, _BIG_STEP).dynamics
    optimizer = em.dynamics_optimizer(_BIG_STEP)
    start = dynamics.chol_raw[0, 0]
    # Finite at the current parameters, NaN anywhere else.
    loss_fn = lambda d: jnp.sum(d.chol_raw**2) + jnp.where(d.chol_raw[0, 0] == start, 0.0, jnp.nan)
    m0 = em.MStepState(dynamics, optimizer.init(dynamics), jnp.ones(()), jnp.asarray(True), jnp.zeros(()))
    new, info = jax.jit(lambda m: em.gated_update(m, loss_fn, optimizer, _BIG_STEP, jnp.asarray(False), HORIZON))(m0)
    assert not bool(info.accepted) and not bool(new.running)
    np.testing.assert_array_equal(new.dynamics.chol_raw, dynamics.chol_raw)


def test_gate_rejects_an_update_that_lowers_q_and_takes_it_when_off():
    # One Adam step (size 0.3) overshoots the minimum of a steep quadratic in one network weight
    # 1e-3 away: the loss (-Q per step) rises from 1e-3 to about 1e2, so the gain is far below -eps.
    # Gated, the update is rejected (parameters kept, the step halved); ungated, it is taken.
    dynamics = em.em_init(jax.random.key(7), ENV, _BIG_STEP).dynamics
    optimizer = em.dynamics_optimizer(_BIG_STEP)
    weight = lambda d: jax.tree.leaves(d.net)[0].ravel()[0]
    start = weight(dynamics)
    loss_fn = lambda d: 1e3 * (weight(d) - start - 1e-3) ** 2
    m0 = em.MStepState(dynamics, optimizer.init(dynamics), jnp.ones(()), jnp.asarray(True), jnp.zeros(()))
    update = jax.jit(lambda m, gate: em.gated_update(m, loss_fn, optimizer, _BIG_STEP, gate, HORIZON))
    gated, info = update(m0, jnp.asarray(True))
    assert float(info.improvement) < -_BIG_STEP.gate_tolerance and not bool(info.accepted) and not bool(gated.running)
    chex.assert_trees_all_equal(gated.dynamics, dynamics)
    assert float(gated.step_scale) == 0.5
    taken, info = update(m0, jnp.asarray(False))
    assert bool(info.accepted) and abs(float(weight(taken.dynamics)) - float(start)) > 0.1


@pytest.mark.slow
def test_stochastic_m_steps_gate_on_the_same_draw():
    # A stochastic loss whose draw adds an offset of up to 100 nats: were phi and phi'
    # compared on different draws, the gains would be off by tens of nats and the
    # gate (eps 0.5) would reject about half the updates. On a common draw the offset
    # cancels and its gradient is zero, so the stochastic M-steps must retrace the
    # deterministic ones: same parameters, same gains, all accepted.
    config = dataclasses.replace(_BIG_STEP, learning_rate=1e-3)
    dynamics = em.em_init(jax.random.key(5), ENV, config).dynamics
    optimizer = em.dynamics_optimizer(config)
    loss_fn = _loss_fn(_posterior(dynamics, config))
    noisy = lambda d, key: loss_fn(d) + 100.0 * jax.random.uniform(key) / (HORIZON + 1)
    m0 = em.MStepState(dynamics, optimizer.init(dynamics), jnp.ones(()), jnp.asarray(True), jnp.zeros(()))
    run = lambda fn, key: em.gated_m_steps(m0, fn, optimizer, config, jnp.asarray(True), HORIZON, jnp.zeros(()),
                                           False, key=key)
    (m_det, info_det), (m_sto, info_sto) = jax.jit(lambda: (run(loss_fn, None), run(noisy, jax.random.key(6))))()
    assert np.all(np.asarray(info_sto.accepted)), "a common draw must cancel the offset"
    np.testing.assert_allclose(info_sto.improvement, info_det.improvement, rtol=1e-3, atol=1e-3)
    for got, want in zip(jax.tree.leaves(m_sto.dynamics), jax.tree.leaves(m_det.dynamics)):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)

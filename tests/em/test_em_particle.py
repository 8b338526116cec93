"""The particle E-step: evidence-gated smoothing with the true model, and ancestor tracing only.

The ELBO bound: for any posterior q, F(q) = log p(o) - KL(q || p(s | o)) <= log p(o).
A particle estimate of F has Monte Carlo error. For M draws from the exact posterior
of a linear-Gaussian model, log p(s, o) = log p(o) + log p(s | o) and -2 log p(s | o)
is chi-square with n = D (T+1) degrees of freedom up to a constant, so the Monte Carlo
Q has standard deviation sqrt(n / 2 / M). The Markov-chain entropy's log-determinants
are those of Wishart matrices with M-1-D degrees of freedom (tests/test_elbo_particle),
standard deviation 1/2 sqrt((T+1) sum_i trigamma((M-1-D-i)/2)) if the steps were
independent. The margin is Z = 4.5 times the root sum of squares of the two; the
entropy's finite-M bias is negative, so it only helps the bound.
"""

import dataclasses

import jax
import pytest
import jax.numpy as jnp
import numpy as np
from scipy import special

from embrl_jax import em
from embrl_jax.elbo import particle_entropy
from embrl_jax.filters.particle import bootstrap_particle_filter, trace_ancestors
from tests import reference
from tests.linear_task import LINEAR, linear_data, linear_env

Z = 4.5
NUM, HORIZON = 16, 20
_, BATCH = linear_data(21, NUM, HORIZON)
TRUE = reference.to_ssm(LINEAR, jnp.float32)
MARKOV = em.EMConfig(num_particles=256, num_smoothed=32)
MARGINAL = dataclasses.replace(MARKOV, entropy_estimator="marginal")

pytestmark = pytest.mark.slow  # the full suite runs it; the fast tier (-m 'not slow') does not


def _e_steps(config):
    keys = jax.random.split(jax.random.key(0), NUM)
    run = lambda k, o, a: em.e_step(k, TRUE, TRUE, o, a, config, jnp.asarray(True))
    return jax.jit(jax.vmap(run))(keys, BATCH.observations, BATCH.actions)


def test_particle_elbos_bound_the_likelihood_and_the_smoother_wins_with_the_true_model():
    out = jax.tree.map(np.asarray, _e_steps(MARKOV))
    obs, act = np.asarray(BATCH.observations, np.float64), np.asarray(BATCH.actions, np.float64)
    log_lik = np.array([reference.exact_log_likelihood(LINEAR, obs[i], act[i]) for i in range(NUM)])
    m, dim = MARKOV.num_smoothed, 2
    sd_q = np.sqrt(dim * (HORIZON + 1) / 2 / m)
    sd_h = 0.5 * np.sqrt((HORIZON + 1) * np.sum(special.polygamma(1, (m - 1 - dim - np.arange(dim)) / 2)))
    margin = Z * np.hypot(sd_q, sd_h)
    assert margin < 10.0, "the margin stays small next to the ELBOs' gap (below)"
    assert np.all(out.elbo_smoothed <= log_lik + margin), (out.elbo_smoothed - log_lik, margin)
    assert np.all(out.elbo_filtered <= log_lik + margin), (out.elbo_filtered - log_lik, margin)
    assert np.sum(out.used_smoothed) >= 0.75 * NUM, out.used_smoothed
    # The smoothed estimate is close to the likelihood: the smoother's paths are
    # near-exact posterior samples (a negative finite-M entropy bias aside).
    assert np.all(np.abs(out.elbo_smoothed - log_lik) < 3 * margin), out.elbo_smoothed - log_lik


def test_paper_plug_in_entropy_favours_the_filter():
    # The same E-step with the sum of marginal entropies (and the filter's weighted
    # marginals): it exceeds the joint entropy, the filter's the more, and the
    # smoothed candidate is rarely picked even with the true model.
    out = jax.tree.map(np.asarray, _e_steps(MARGINAL))
    assert np.sum(out.used_smoothed) <= 0.25 * NUM, out.used_smoothed
    # Both of its estimates exceed the likelihood, beyond the Monte Carlo margin (it is
    # not a lower bound): measured 11-16 nats (smoothed) and 20-27 (filtered) above.
    obs, act = np.asarray(BATCH.observations, np.float64), np.asarray(BATCH.actions, np.float64)
    log_lik = np.array([reference.exact_log_likelihood(LINEAR, obs[i], act[i]) for i in range(NUM)])
    assert np.mean(out.elbo_smoothed - log_lik) > 10.0 and np.mean(out.elbo_filtered - log_lik) > 10.0


_ANCESTORS = em.EMConfig(num_particles=64, num_smoothed=8, particle_smoother="ancestors")


@jax.jit
def _ancestors_only(key, observations, actions):
    out = em.e_step(key, TRUE, TRUE, observations, actions, _ANCESTORS, jnp.asarray(True))
    key_pf, key_trace, _ = jax.random.split(key, 3)
    pf = bootstrap_particle_filter(key_pf, TRUE, observations, actions, _ANCESTORS.num_particles)
    paths = trace_ancestors(key_trace, pf, _ANCESTORS.num_smoothed)
    config = dataclasses.replace(_ANCESTORS, particle_smoother="backward")
    backward = em.e_step(key, TRUE, TRUE, observations, actions, config, jnp.asarray(False))
    return out, paths, particle_entropy(paths), backward.posterior.trajectories


def test_particle_smoother_ancestors_uses_the_traced_paths():
    out, paths, entropy, backward = _ancestors_only(jax.random.key(1), BATCH.observations[0], BATCH.actions[0])
    np.testing.assert_array_equal(out.posterior.trajectories, paths)
    np.testing.assert_allclose(float(out.entropy), float(entropy), rtol=1e-6)
    assert not bool(out.used_smoothed)
    np.testing.assert_allclose(float(out.elbo), float(out.elbo_filtered))
    assert not np.allclose(backward, paths), "the backward smoother's paths differ"


def test_subsample_posterior_draws_distinct_paths_of_each_trajectory():
    paths = jax.random.normal(jax.random.key(7), (3, 8, 5, 2))
    picked = np.asarray(jax.jit(lambda k: em.subsample_posterior(k, em.ParticlePosterior(paths), 3))(
        jax.random.key(8)).trajectories)
    assert picked.shape == (3, 3, 5, 2)
    for b in range(3):
        index = [int(np.argmin(np.abs(np.asarray(paths[b]) - p).sum(axis=(1, 2)))) for p in picked[b]]
        np.testing.assert_array_equal(picked[b], np.asarray(paths[b])[index])  # each is one of row b's paths
        assert len(set(index)) == 3, "drawn without replacement"
    with pytest.raises(ValueError, match=r"EMConfig.m_step_samples must be a positive int"):
        em.EMConfig(m_step_samples=0)
    # As many draws as smoothed trajectories (or more) is the plain M-step on all of them.
    assert not em.EMConfig(num_smoothed=4, m_step_samples=8).subsamples
    assert em.EMConfig(num_smoothed=16, m_step_samples=8).subsamples
    assert not em.EMConfig(estimator="ekf", num_smoothed=16, m_step_samples=8).subsamples  # the EKF smoother has no draws


# ---------------------------------------------------------------------------
# The stochastic M-step (EMConfig.m_step_samples): the gate's guarantee on its own draw

_SUBSET = 8  # of MARKOV's 32 smoothed trajectories per batch trajectory
_ENV = linear_env(LINEAR)  # the linear task as a POMDP, for em_init
_STEPPY = em.EMConfig(learning_rate=0.3, gate_tolerance=0.5, hidden=(16, 16))  # a step size far too large


def _subset_q(dynamics, posterior, key):
    """Q on the draw ``key`` of ``_SUBSET`` paths per trajectory, nats per trajectory, by the public functions."""
    from embrl_jax import models

    subset = em.subsample_posterior(key, posterior, _SUBSET)
    ssm = models.dynamics_ssm(dynamics, _ENV)
    q = jax.vmap(lambda p, o, a: em.expected_log_joint(ssm, p, o, a))(subset, BATCH.observations, BATCH.actions)
    return jnp.mean(q)


@jax.jit
def _stochastic_updates(posterior, keys, scales, gate_on):
    """One gated update per (seed and draw, step scale) on the stochastic loss, as the particle M-step takes it."""
    optimizer = em.dynamics_optimizer(_STEPPY)

    def one(key, scale):
        key_init, key_draw, key_other = jax.random.split(key, 3)
        dynamics = em.em_init(key_init, _ENV, _STEPPY).dynamics
        m0 = em.MStepState(dynamics, optimizer.init(dynamics), scale, jnp.asarray(True), jnp.zeros(()))
        loss = lambda d: -_subset_q(d, posterior, key_draw) / (HORIZON + 1)
        new, info = em.gated_update(m0, loss, optimizer, _STEPPY, gate_on, HORIZON, carry_grads=False)
        gain = _subset_q(new.dynamics, posterior, key_draw) - _subset_q(dynamics, posterior, key_draw)
        gain_elsewhere = _subset_q(new.dynamics, posterior, key_other) - _subset_q(dynamics, posterior, key_draw)
        return info.accepted, gain, gain_elsewhere

    return jax.vmap(one)(keys, scales)


def test_an_accepted_stochastic_update_never_lowers_its_draws_q():
    # Recomputed outside the gate with the public expected_log_joint: on the draw the
    # update was gated on, an accepted update's gain is >= -eps; ungated, the same
    # steps lose far more. Compared across two draws (no common random numbers) the
    # "gain" is mostly the draws' difference, which the gate could not bound. Seen:
    # 21 of 24 accepted with gains of 1.4 to 256 nats; the three rejected would have
    # lost 6.9, 673 and 1216; another draw's Q was off by up to 7.4 nats.
    posterior = _e_steps(MARKOV).posterior
    keys = jax.random.split(jax.random.key(9), 24)
    scales = jnp.logspace(-3.0, 0.0, 24)  # Adam's first step times the scale: from tiny to far too large
    accepted, gain, elsewhere = (np.asarray(x) for x in _stochastic_updates(posterior, keys, scales, jnp.asarray(True)))
    _, gain_off, _ = (np.asarray(x) for x in _stochastic_updates(posterior, keys, scales, jnp.asarray(False)))
    eps = _STEPPY.gate_tolerance
    assert 0 < np.sum(accepted) < len(keys), accepted  # the gate has something to decide
    assert np.all(gain[accepted] >= -eps - 1e-3 * np.abs(gain[accepted]).max()), gain[accepted]
    np.testing.assert_array_equal(gain_off[accepted], gain[accepted])  # the same candidate, taken either way
    assert np.min(gain_off) < -10 * eps, gain_off  # the property can fail
    assert np.max(np.abs(elsewhere - gain)) > eps, "another draw's Q differs by more than the gate's eps"

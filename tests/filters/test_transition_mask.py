"""Episodes that end early: a ``transition_mask`` makes the filters, smoothers and ELBO see the cut episode.

An episode that ended at ``s_k`` keeps its fixed-length arrays and a mask
``True`` for ``t < k``. Whatever sits in the arrays after ``k`` (here: large
garbage observations and actions) must not matter: the posterior over
``s_{0:k}`` and the ELBO must be those of the data cut to length ``k``,
against the float64 NumPy Kalman/RTS reference on the cut data, and the
ELBO of the exact smoother must be the cut data's exact log-likelihood.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from embrl_jax import (
    backward_simulation_smoother,
    bootstrap_particle_filter,
    extended_kalman_filter,
    extended_kalman_smoother,
    gaussian_entropy,
    gaussian_expected_log_joint,
    particle_entropy,
    particle_expected_log_joint,
    trace_ancestors,
    weighted_particle_entropy,
)
from embrl_jax.elbo import particle_observation_terms
from tests import reference

T, K = 10, 6  # the episode ends at s_6: transitions 0..5 happened, 6..9 did not


def _problem(seed=0):
    rng = np.random.default_rng(seed)
    model = reference.random_linear_model(rng, state_dim=2, obs_dim=2, action_dim=1)
    actions = rng.normal(size=(T, 1))
    _, observations = reference.simulate(rng, model, actions)
    observations[2, 1] = np.nan  # a missing entry inside the episode stays missing
    padded_obs, padded_act = observations.copy(), actions.copy()
    padded_obs[K + 1 :] = 1e3 * rng.normal(size=padded_obs[K + 1 :].shape)  # what comes after must not matter
    padded_act[K:] = 50.0
    mask = np.arange(T) < K
    return model, (observations[: K + 1], actions[:K]), (padded_obs, padded_act, mask)


def test_gaussian_filter_smoother_and_elbo_of_an_ended_episode_are_the_cut_episodes(x64):
    model, (obs_k, act_k), (obs, act, mask) = _problem()
    ssm = reference.to_ssm(model)
    ref = reference.kalman_reference(model, obs_k, act_k)

    @jax.jit
    def run(obs, act, mask):
        """The masked filter and smoother, the masked ELBO's two terms, and the unmasked log-likelihood."""
        post = extended_kalman_smoother(ssm, obs, act, transition_mask=mask)
        terms = (gaussian_expected_log_joint(ssm, post, obs, act, mask), gaussian_entropy(post, mask))
        unmasked = extended_kalman_filter(ssm, obs, act).log_likelihood
        return extended_kalman_filter(ssm, obs, act, transition_mask=mask), post, terms, unmasked

    filt, post, (q, entropy), unmasked = run(obs, act, mask)
    cut = lambda r: r._replace(
        means=r.means[: K + 1], covs=r.covs[: K + 1], cross_covs=r.cross_covs[:K]
    )
    reference.assert_matches_kalman(cut(filt), cut(post), ref)
    # After the end nothing moves: every later state is s_k's.
    np.testing.assert_allclose(post.means[K:], np.broadcast_to(ref.smooth_means[K], (T + 1 - K, 2)), atol=1e-9)
    np.testing.assert_allclose(filt.covs[K:], np.broadcast_to(ref.filt_covs[K], (T + 1 - K, 2, 2)), atol=1e-9)
    # The exact smoother's ELBO is the cut data's exact log-likelihood (the bound is tight).
    exact = reference.exact_log_likelihood(model, obs_k, act_k)
    np.testing.assert_allclose(q + entropy, exact, rtol=1e-8)
    np.testing.assert_allclose(entropy, reference.exact_posterior_entropy(model, obs_k, act_k), rtol=1e-8)
    # Without the mask the padding is data, and the answer differs.
    assert abs(float(unmasked) - ref.log_likelihood) > 1.0


def test_particle_filter_freezes_after_the_end_and_smoothers_keep_each_path_there(x64):
    model, (obs_k, act_k), (obs, act, mask) = _problem(1)
    ssm = reference.to_ssm(model)
    pf = lambda key: bootstrap_particle_filter(key, ssm, obs, act, 256, ess_threshold=0.5,
                                               keep_transition_means=True, transition_mask=mask)  # fmt: skip

    @jax.jit
    def run(keys):
        """16 filters (for the Monte Carlo bound), and the three smoothers' paths on the first."""
        results = jax.vmap(pf)(keys)
        first = jax.tree.map(lambda x: x[0], results)
        paths = (
            backward_simulation_smoother(jax.random.fold_in(keys[0], 1), ssm, first, act, 32),
            backward_simulation_smoother(jax.random.fold_in(keys[0], 2), ssm, first, act, 32, method="mcmc"),
            trace_ancestors(jax.random.fold_in(keys[0], 3), first, 32),
        )
        return first, results.log_likelihood, paths

    result, lls, all_paths = run(jax.random.split(jax.random.key(0), 16))
    np.testing.assert_array_equal(result.particles[K:], np.broadcast_to(result.particles[K], (T + 1 - K, 256, 2)))
    np.testing.assert_array_equal(result.log_weights[K:], np.broadcast_to(result.log_weights[K], (T + 1 - K, 256)))
    np.testing.assert_array_equal(result.ancestors[K:], np.broadcast_to(np.arange(256), (T - K, 256)))
    np.testing.assert_array_equal(result.log_likelihood_increments[K + 1 :], 0.0)
    assert not np.any(result.resampled[K:])
    np.testing.assert_allclose(result.log_likelihood, np.sum(result.log_likelihood_increments[: K + 1]), rtol=1e-12)
    # Monte Carlo bound: over 16 runs, the mean estimate is within 4 standard errors of the cut data's exact
    # log-likelihood (plus the estimator's Jensen bias, about half its variance, below).
    lls = np.asarray(lls)
    exact = reference.exact_log_likelihood(model, obs_k, act_k)
    bias = 0.5 * np.var(lls)
    assert abs(np.mean(lls) + bias - exact) < 4 * np.std(lls) / np.sqrt(16) + 0.05, (np.mean(lls), exact)
    for paths in all_paths:
        np.testing.assert_array_equal(paths[:, K:], np.broadcast_to(paths[:, K : K + 1], (32, T + 1 - K, 2)))


def test_particle_elbo_terms_of_an_ended_episode_are_the_cut_episodes(x64):
    model, (obs_k, act_k), (obs, act, mask) = _problem(2)
    ssm = reference.to_ssm(model)
    rng = np.random.default_rng(3)
    paths = rng.normal(size=(64, T + 1, 2))
    paths[:, K + 1 :] = paths[:, K : K + 1]  # what a masked smoother returns: the state stays
    log_weights = rng.normal(size=64)
    particles, weights = rng.normal(size=(T + 1, 16, 2)), rng.normal(size=(T + 1, 16))
    density = lambda s, o: -0.5 * jnp.sum((o - s) ** 2)  # a custom observation density

    @jax.jit
    def terms(paths, obs, act, particles, weights, mask):
        """Every particle ELBO term, with the mask (or, with ``mask`` None, of the cut data)."""
        obs_terms = particle_observation_terms(ssm, paths, obs, density, transition_mask=mask)
        q = lambda **kw: particle_expected_log_joint(ssm, paths, obs, act, transition_mask=mask, **kw)
        return {
            "q": q(), "q_weighted": q(log_weights=log_weights), "observation_terms": obs_terms,
            "q_custom": q(observation_terms=obs_terms), "q_density": q(observation_log_prob=density),
            **{f"h_{name}": particle_entropy(paths, name, transition_mask=mask)
               for name in ("markov", "markov-plugin", "marginal")},
            "h_weighted": weighted_particle_entropy(particles, weights, transition_mask=mask),
        }  # fmt: skip

    masked = terms(paths, obs, act, particles, weights, mask)
    cut = terms(paths[:, : K + 1], obs_k, act_k, particles[: K + 1], weights[: K + 1], None)
    for name in masked:
        np.testing.assert_allclose(masked[name], cut[name], rtol=1e-10, err_msg=name)


def test_transition_mask_must_be_boolean_with_one_entry_per_action():
    model, _, (obs, act, mask) = _problem()
    ssm = reference.to_ssm(model, jnp.float32)
    with pytest.raises(ValueError, match=r"transition_mask must have shape \(T,\) = \(10,\)"):
        extended_kalman_filter(ssm, obs, act, transition_mask=mask[:-1])
    with pytest.raises(ValueError, match="transition_mask must be boolean"):
        bootstrap_particle_filter(jax.random.key(0), ssm, obs, act, 8, transition_mask=mask.astype(np.float32))
    with pytest.raises(ValueError, match=r"transition_mask must have shape \(T,\) = \(10,\)"):
        particle_entropy(np.zeros((4, T + 1, 2)), transition_mask=mask[:3])

"""Resampling schemes: unbiased offspring counts, variance ordering, degenerate weights."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from embrl_jax.filters import resampling

NUM_DRAWS = 20_000  # repeated resamplings per scheme
WEIGHTS = np.array([0.31, 0.02, 0.17, 0.0, 0.26, 0.005, 0.135, 0.1])  # one exact zero


@functools.partial(jax.jit, static_argnames=("scheme", "num_samples"))
def _offspring_counts(keys, log_weights, scheme, num_samples):
    """``(R, N)`` offspring counts of ``R`` independent resamplings."""

    def one(key):
        idx = resampling.resample(key, log_weights, num_samples, scheme)
        return jnp.zeros(log_weights.shape[0], jnp.int32).at[idx].add(1)

    return jax.vmap(one)(keys)


@pytest.fixture(scope="module")
def counts():
    keys = jax.random.split(jax.random.PRNGKey(0), NUM_DRAWS)
    # Unnormalized and shifted by a large constant: only ratios may matter.
    log_w = jnp.log(jnp.asarray(WEIGHTS, jnp.float32)) + 300.0
    return {s: np.asarray(_offspring_counts(keys, log_w, s, len(WEIGHTS))) for s in resampling.SCHEMES}


@pytest.mark.parametrize("scheme", resampling.SCHEMES)
def test_expected_offspring_counts_are_unbiased(counts, scheme):
    c = counts[scheme]
    n = len(WEIGHTS)
    assert np.all(c.sum(axis=1) == n)
    mean = c.mean(axis=0)
    # Standard error of a mean of R draws, with a floor for entries whose count
    # never varies (systematic with integer n w_i); float32 cumulative-sum
    # rounding shifts the expected counts by ~n * 1e-7, far below the floor.
    se = c.std(axis=0) / np.sqrt(NUM_DRAWS) + 1e-3
    np.testing.assert_array_less(np.abs(mean - n * WEIGHTS), 4.5 * se)
    assert np.all(c[:, 3] == 0), "a zero-weight particle was selected"


def test_systematic_and_stratified_have_lower_variance_than_multinomial(counts):
    n = len(WEIGHTS)
    var = {s: counts[s].var(axis=0).sum() for s in resampling.SCHEMES}
    # Multinomial: Var n_i = n w_i (1 - w_i) exactly; the sample variance of R
    # draws has relative standard error ~ sqrt(2 / R) ~ 1%.
    exact = n * np.sum(WEIGHTS * (1 - WEIGHTS))
    np.testing.assert_allclose(var["multinomial"], exact, rtol=0.05)
    assert var["systematic"] < 0.5 * var["multinomial"]
    assert var["stratified"] < 0.8 * var["multinomial"]


def test_systematic_counts_are_floor_or_ceil(counts):
    n_w = len(WEIGHTS) * WEIGHTS
    c = counts["systematic"]
    assert np.all((c >= np.floor(n_w) - 1e-9) & (c <= np.ceil(n_w) + 1e-9))


@pytest.mark.parametrize("scheme", resampling.SCHEMES)
def test_more_samples_than_particles_is_unbiased(scheme):
    keys = jax.random.split(jax.random.PRNGKey(1), 4000)
    w = np.array([0.5, 0.3, 0.2])
    c = np.asarray(_offspring_counts(keys, jnp.log(jnp.asarray(w, jnp.float32)), scheme, 10))
    assert np.all(c.sum(axis=1) == 10)
    se = c.std(axis=0) / np.sqrt(len(keys)) + 1e-3
    np.testing.assert_array_less(np.abs(c.mean(axis=0) - 10 * w), 4.5 * se)


@pytest.mark.parametrize("scheme", resampling.SCHEMES)
def test_degenerate_log_weights(scheme):
    key = jax.random.PRNGKey(2)
    # NaN and -inf entries are never selected; one finite entry takes everything.
    idx = resampling.resample(key, jnp.array([jnp.nan, -jnp.inf, -1e30, -jnp.inf]), 5, scheme)
    assert np.all(np.asarray(idx) == 2)
    # Nothing finite: uniform fallback, valid indices, no NaN.
    idx = np.asarray(resampling.resample(key, jnp.full(4, -jnp.inf), 4000, scheme))
    assert idx.min() >= 0 and idx.max() <= 3
    assert np.all(np.bincount(idx, minlength=4) > 800)
    # A single particle.
    assert np.asarray(resampling.resample(key, jnp.zeros(1), 3, scheme)).tolist() == [0, 0, 0]


def test_float64_weights(x64):
    idx = resampling.systematic(jax.random.PRNGKey(0), jnp.log(jnp.array([0.25, 0.75], jnp.float64)), 4)
    assert idx.dtype == jnp.int32
    assert np.asarray(idx).tolist() == [0, 1, 1, 1]


def test_effective_sample_size_and_normalization():
    assert float(resampling.effective_sample_size(jnp.zeros(10))) == pytest.approx(10.0, rel=1e-6)
    assert float(resampling.effective_sample_size(jnp.array([0.0, -jnp.inf, jnp.nan]))) == pytest.approx(1.0)
    w = np.array([0.5, 0.25, 0.25])
    # float32 log-weights near -100 are rounded to ~1e-5 absolute, so the weights to ~1e-5 relative.
    assert float(resampling.effective_sample_size(jnp.log(w) - 100.0)) == pytest.approx(1 / np.sum(w**2), rel=1e-4)
    normalized, log_sum = resampling.normalize_log_weights(jnp.array([1000.0, 1000.0]))
    np.testing.assert_allclose(np.asarray(normalized), np.log([0.5, 0.5]), rtol=1e-6)
    assert float(log_sum) == pytest.approx(1000.0 + np.log(2.0))


@pytest.mark.parametrize("num", [36, 37])  # blocks of 6 exactly; blocks of 7, the last one padded
def test_categorical_rows_matches_softmax(num):
    # Entry 5 has probability zero.
    rng = np.random.default_rng(0)
    probs = rng.dirichlet(np.full(num, 0.5))
    probs[5] = 0.0
    probs /= probs.sum()
    logits = jnp.broadcast_to(jnp.log(jnp.asarray(probs, jnp.float32)), (50, num))
    draws = jax.jit(jax.vmap(resampling.categorical_rows, in_axes=(0, None)))(
        jax.random.split(jax.random.PRNGKey(3), 400), logits
    )
    draws = np.asarray(draws).ravel()
    freq = np.bincount(draws, minlength=num) / draws.size
    assert freq[5] == 0.0
    # Binomial standard error of a frequency from 20000 draws.
    np.testing.assert_array_less(np.abs(freq - probs), 4.5 * np.sqrt(probs * (1 - probs) / draws.size) + 1e-4)
    # A row with no finite entry is uniform; NaN counts as -inf.
    row = resampling.categorical_rows(jax.random.PRNGKey(0), jnp.array([[jnp.nan, 0.0, -jnp.inf], [-jnp.inf] * 3]))
    assert int(row[0]) == 1 and 0 <= int(row[1]) <= 2


def test_bad_arguments_raise_naming_them():
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="scheme"):
        resampling.resample(key, jnp.zeros(3), 3, "residual")
    with pytest.raises(ValueError, match="num_samples"):
        resampling.systematic(key, jnp.zeros(3), 0)
    with pytest.raises(ValueError, match="log_weights"):
        resampling.multinomial(key, jnp.zeros((2, 3)), 3)

"""DreamerV3's building blocks against their formulas (float64 NumPy references)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from embrl_jax.dreamer import ops


def test_symlog_symexp_are_inverse_and_match_the_formula(x64):
    x = np.concatenate([-np.logspace(-6, 8, 30), [0.0], np.logspace(-6, 8, 30)])
    np.testing.assert_allclose(ops.symlog(x), np.sign(x) * np.log1p(np.abs(x)), rtol=1e-12)
    np.testing.assert_allclose(ops.symexp(ops.symlog(x)), x, rtol=1e-10)
    y = np.linspace(-15.0, 15.0, 31)
    np.testing.assert_allclose(ops.symlog(ops.symexp(y)), y, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("num_bins", [5, 6, 255])
def test_symexp_bins_are_symmetric_and_symexp_spaced(num_bins):
    bins = ops.symexp_bins(num_bins)
    assert bins.shape == (num_bins,)
    assert np.all(np.diff(bins) > 0)
    np.testing.assert_array_equal(bins, -bins[::-1])
    np.testing.assert_allclose(bins[-1], np.expm1(20.0), rtol=1e-6)
    if num_bins % 2:
        assert bins[num_bins // 2] == 0.0
        # Equally spaced in symlog space.
        np.testing.assert_allclose(np.diff(np.sign(bins) * np.log1p(np.abs(bins))), 40.0 / (num_bins - 1), rtol=1e-4)


def test_twohot_encode_puts_linear_weights_on_the_two_neighbouring_bins(x64):
    bins = np.array([-4.0, -1.0, 0.0, 2.0, 10.0])
    x = np.array([-4.0, -2.5, 0.0, 0.5, 2.0, 9.0, 10.0, -7.0, 30.0])
    weights = np.asarray(ops.twohot_encode(x, bins))
    want = np.zeros((len(x), 5))
    want[0, 0] = 1.0
    want[1, [0, 1]] = [0.5, 0.5]
    want[2, 2] = 1.0
    want[3, [2, 3]] = [0.75, 0.25]
    want[4, 3] = 1.0
    want[5, [3, 4]] = [1 / 8, 7 / 8]
    want[6, 4] = 1.0
    want[7, 0] = 1.0  # below the grid: all on the first bin
    want[8, 4] = 1.0  # above: all on the last
    np.testing.assert_allclose(weights, want, atol=1e-12)


def test_twohot_round_trip_and_expected_value(x64):
    bins = ops.symexp_bins(255)
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(size=20), 100.0 * rng.normal(size=20), [0.0, 1.0, -1.0, 1e5]])
    weights = ops.twohot_encode(x, bins)
    np.testing.assert_allclose(np.sum(weights, -1), 1.0, rtol=1e-12)
    assert np.all(np.sum(np.asarray(weights) > 0, -1) <= 2)
    # The expected bin of the encoding is the value itself ...
    np.testing.assert_allclose(np.asarray(weights) @ bins.astype(np.float64), x, rtol=1e-6, atol=1e-9)
    # ... and twohot_mean decodes logits that put exactly that distribution.
    logits = jnp.log(jnp.maximum(weights, 1e-300))
    np.testing.assert_allclose(ops.twohot_mean(logits, bins), x, rtol=1e-6, atol=1e-9)
    # The loss is the cross-entropy against the encoding.
    logits = jnp.asarray(rng.normal(size=(len(x), 255)))
    want = -np.sum(np.asarray(weights) * np.asarray(jax.nn.log_softmax(logits, -1)), -1)
    np.testing.assert_allclose(ops.twohot_loss(logits, x, bins), want, rtol=1e-12)


def test_twohot_mean_is_exactly_zero_for_uniform_logits():
    for num_bins in (5, 6, 255):
        assert float(ops.twohot_mean(jnp.zeros((3, num_bins)), ops.symexp_bins(num_bins))[0]) == 0.0


def _kl(p, q):
    return float(np.sum(p * np.log(p / q)))


def test_kl_balancing_and_free_nats_on_hand_computed_categoricals(x64):
    # Two latents of three classes; the logits are log-probabilities.
    post = np.array([[0.7, 0.2, 0.1], [0.1, 0.1, 0.8]])
    prior = np.array([[0.2, 0.5, 0.3], [0.3, 0.3, 0.4]])
    kl = _kl(post[0], prior[0]) + _kl(post[1], prior[1])
    # 0.7 ln 3.5 + 0.2 ln 0.4 + 0.1 ln(1/3) + 0.2 ln(1/3) + 0.8 ln 2, about 0.7322 nats.
    np.testing.assert_allclose(kl, 0.7 * np.log(3.5) + 0.2 * np.log(0.4) + 0.3 * np.log(1 / 3) + 0.8 * np.log(2.0))
    dyn, rep = ops.kl_balance_losses(jnp.log(post), jnp.log(prior), free_nats=0.0, unimix=0.0)
    np.testing.assert_allclose([dyn, rep], [kl, kl], rtol=1e-12)
    # Free nats clip each term after the sum over latents: 0.73 < 1.
    dyn, rep = ops.kl_balance_losses(jnp.log(post), jnp.log(prior), free_nats=1.0, unimix=0.0)
    np.testing.assert_allclose([dyn, rep], [1.0, 1.0])
    dyn, rep = ops.kl_balance_losses(jnp.log(post), jnp.log(prior), free_nats=0.5, unimix=0.0)
    np.testing.assert_allclose([dyn, rep], [kl, kl], rtol=1e-12)
    # The uniform mixture is applied to both distributions before the KL.
    mix = lambda p: 0.99 * p + 0.01 / 3  # noqa: E731
    kl_mix = _kl(mix(post[0]), mix(prior[0])) + _kl(mix(post[1]), mix(prior[1]))
    dyn, _ = ops.kl_balance_losses(jnp.log(post), jnp.log(prior), free_nats=0.0, unimix=0.01)
    np.testing.assert_allclose(dyn, kl_mix, rtol=1e-12)


def test_kl_balancing_routes_gradients(x64):
    post = jnp.log(jnp.array([[0.7, 0.2, 0.1]]))
    prior = jnp.log(jnp.array([[0.2, 0.5, 0.3]]))
    terms = lambda q, p, nats: ops.kl_balance_losses(q, p, nats, 0.0)  # noqa: E731
    d_dyn = jax.grad(lambda q, p: terms(q, p, 0.0)[0], argnums=(0, 1))(post, prior)
    d_rep = jax.grad(lambda q, p: terms(q, p, 0.0)[1], argnums=(0, 1))(post, prior)
    # dyn trains only the prior, rep only the posterior.
    np.testing.assert_array_equal(d_dyn[0], 0.0)
    assert np.abs(d_dyn[1]).max() > 1e-3
    np.testing.assert_array_equal(d_rep[1], 0.0)
    assert np.abs(d_rep[0]).max() > 1e-3
    # d KL(q || p) / d logits_p = p - q (softmax logits).
    np.testing.assert_allclose(d_dyn[1], jnp.exp(prior) - jnp.exp(post), atol=1e-12)
    # Below the free nats neither term has a gradient.
    d_clipped = jax.grad(lambda q, p: sum(terms(q, p, 1.0)), argnums=(0, 1))(post, prior)
    np.testing.assert_array_equal(d_clipped[0], 0.0)
    np.testing.assert_array_equal(d_clipped[1], 0.0)


def test_straight_through_onehot_sample_has_softmax_gradients(x64):
    logits = jnp.array([[0.3, -1.0, 2.0, 0.1]])
    weights = jnp.array([[1.0, -2.0, 0.5, 3.0]])
    key = jax.random.PRNGKey(0)
    sample = ops.sample_onehot(key, logits)
    np.testing.assert_allclose(np.sort(np.asarray(sample)[0]), [0.0, 0.0, 0.0, 1.0], atol=1e-12)
    grad = jax.grad(lambda z: jnp.sum(ops.sample_onehot(key, z) * weights))(logits)
    want = jax.grad(lambda z: jnp.sum(jax.nn.softmax(z, -1) * weights))(logits)
    np.testing.assert_allclose(grad, want, rtol=1e-12)


def test_lambda_return_matches_a_direct_loop(x64):
    rng = np.random.default_rng(1)
    batch, length, disc, lam = 3, 9, 0.97, 0.95
    reward = rng.normal(size=(batch, length))
    boot = rng.normal(size=(batch, length))
    term = rng.random((batch, length)) < 0.15
    last = (rng.random((batch, length)) < 0.15) | term
    got = ops.lambda_return(jnp.asarray(last), jnp.asarray(term), jnp.asarray(reward), jnp.asarray(boot), disc, lam)
    want = np.zeros((batch, length - 1))
    for b in range(batch):
        ret = boot[b, -1]
        for t in reversed(range(length - 1)):
            g = disc * (1.0 - term[b, t + 1])
            lam_t = lam * (1.0 - last[b, t + 1])
            ret = reward[b, t + 1] + g * ((1.0 - lam_t) * boot[b, t + 1] + lam_t * ret)
            want[b, t] = ret
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # lambda = 1, no flags, discount 1: the plain sum of rewards plus the last value.
    flags = jnp.zeros((1, 4))
    rewards, values = jnp.array([[9.0, 1.0, 2.0, 3.0]]), jnp.array([[0.0, 0.0, 0.0, 5.0]])
    ones = ops.lambda_return(flags, flags, rewards, values, 1.0, 1.0)
    np.testing.assert_allclose(ones, [[11.0, 10.0, 8.0]])


def test_percentile_normalizer(x64):
    rate = 0.01
    state = ops.percentile_norm_init()
    rng = np.random.default_rng(2)
    low = high = 0.0
    for _ in range(3):
        x = 50.0 * rng.normal(size=(16, 15))
        state = ops.percentile_norm_update(state, jnp.asarray(x), rate, 5.0, 95.0)
        low = (1 - rate) * low + rate * np.percentile(x, 5.0)
        high = (1 - rate) * high + rate * np.percentile(x, 95.0)
    np.testing.assert_allclose([state.low, state.high], [low, high], rtol=1e-12)
    offset, scale = ops.percentile_norm_stats(state, 1.0)
    # Three EMA steps from zero: the range is about 3% of the data's (~165), above the floor of 1.
    assert high - low > 1.0
    np.testing.assert_allclose([offset, scale], [low, high - low], rtol=1e-12)
    # A narrow range is not blown up: the scale is max(1, range).
    narrow = ops.percentile_norm_update(ops.percentile_norm_init(), jnp.linspace(0.0, 0.1, 100), 1.0)
    np.testing.assert_allclose(ops.percentile_norm_stats(narrow, 1.0)[1], 1.0)

"""The DreamerV3 optimizer against a NumPy transcription of its update."""

import jax.numpy as jnp
import numpy as np
import optax

from embrl_jax.dreamer import dreamer_optimizer


def _reference(params, grads_seq, lr, agc, eps, beta1, beta2, warmup, pmin=1e-3):
    """Float64 NumPy: AGC per tensor, RMS scaling, momentum, warm-up; returns the parameters after each step."""
    params = {k: np.array(v, np.float64) for k, v in params.items()}
    nu = {k: np.zeros_like(v) for k, v in params.items()}
    mu = {k: np.zeros_like(v) for k, v in params.items()}
    history = []
    for n, grads in enumerate(grads_seq, start=1):
        rate = lr * min(1.0, (n - 1) / warmup) if warmup else lr
        for k in params:
            g = np.array(grads[k], np.float64)
            limit = agc * max(pmin, np.linalg.norm(params[k]))
            g = g / max(1.0, np.linalg.norm(g) / limit)
            nu[k] = beta2 * nu[k] + (1 - beta2) * g**2
            u = g / (np.sqrt(nu[k] / (1 - beta2**n)) + eps)
            mu[k] = beta1 * mu[k] + (1 - beta1) * u
            params[k] = params[k] - rate * mu[k] / (1 - beta1**n)
        history.append({k: v.copy() for k, v in params.items()})
    return history


def test_dreamer_optimizer_matches_numpy_transcription(x64):
    rng = np.random.default_rng(0)
    params = {"kernel": rng.normal(size=(3, 2)), "bias": np.zeros(2)}
    # Large gradients on the kernel (clipped by AGC), small ones on the zero bias
    # (clipped against the floor pmin), and a sign change between steps.
    grads_seq = [
        {"kernel": 10.0 * rng.normal(size=(3, 2)), "bias": 1e-4 * rng.normal(size=2)} for _ in range(6)
    ]
    settings = dict(lr=0.05, agc=0.3, eps=1e-20, beta1=0.9, beta2=0.999, warmup=3)
    want = _reference(params, grads_seq, **settings)
    opt = dreamer_optimizer(
        learning_rate=settings["lr"],
        agc=settings["agc"],
        eps=settings["eps"],
        beta1=settings["beta1"],
        beta2=settings["beta2"],
        warmup=settings["warmup"],
    )
    current = {k: jnp.asarray(v) for k, v in params.items()}
    state = opt.init(current)
    for step, grads in enumerate(grads_seq):
        updates, state = opt.update({k: jnp.asarray(v) for k, v in grads.items()}, state, current)
        current = optax.apply_updates(current, updates)
        for k in params:
            np.testing.assert_allclose(current[k], want[step][k], rtol=1e-10, atol=1e-14)
    assert int(state.count) == len(grads_seq)
    # The first step's rate is zero (linear warm-up from 0).
    np.testing.assert_allclose(want[0]["kernel"], params["kernel"])


def test_dreamer_optimizer_without_clipping_or_warmup_is_laprop(x64):
    opt = dreamer_optimizer(learning_rate=0.1, agc=0.0, warmup=0)
    params = {"w": jnp.array([1.0, 2.0])}
    grads = {"w": jnp.array([3.0, -0.5])}
    updates, _ = opt.update(grads, opt.init(params), params)
    # First step: bias-corrected RMS is |g|, bias-corrected momentum is g / |g|.
    np.testing.assert_allclose(updates["w"], [-0.1, 0.1], rtol=1e-12)

"""EKS speed against dynamax (batched, MLP dynamics) and filterpy (single linear trajectory).

    python benchmarks/filters.py [--repeats 20]

Setup (the issue's): B = 64 trajectories, T = 200, state 4, observation 2,
dynamics ``s' = s + MLP([s, a])`` with a 5 -> 64 -> 64 -> 4 tanh MLP, float32,
``jax.jit`` of ``jax.vmap`` over trajectories. Both libraries get the identical
model and data; the script checks their smoothed means agree before timing.
Compile time is reported separately; run times are medians of interleaved
repeats. Needs the ``bench`` extra (``pip install -e ".[bench]"``).
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.timing import block, compile_seconds, interleaved_medians, machine
from embrl_jax import GaussianSSM, extended_kalman_smoother, sample_trajectory

B, T, D, O, A, H = 64, 200, 4, 2, 1, 64


def mlp_model(seed=0):
    rng = np.random.default_rng(seed)
    sizes = [D + A, H, H, D]
    params = [
        (jnp.asarray(rng.normal(size=(m, n)) / np.sqrt(m), jnp.float32), jnp.zeros(n, jnp.float32))
        for m, n in zip(sizes[:-1], sizes[1:])
    ]

    def net(s, a):
        x = jnp.concatenate([s, a])
        for i, (w, b) in enumerate(params):
            x = x @ w + b
            if i < len(params) - 1:
                x = jnp.tanh(x)
        return s + 0.1 * x

    def obs(s):
        return jnp.stack([s[0], jnp.sin(s[1])])

    return GaussianSSM(
        transition_fn=net,
        observation_fn=obs,
        transition_cov=0.01 * jnp.eye(D),
        observation_cov=0.1 * jnp.eye(O),
        init_mean=jnp.zeros(D),
        init_cov=0.1 * jnp.eye(D),
    )


def bench_dynamax(ssm, observations, actions, repeats):
    from dynamax.nonlinear_gaussian_ssm import ParamsNLGSSM
    from dynamax.nonlinear_gaussian_ssm import extended_kalman_smoother as dynamax_eks

    params = ParamsNLGSSM(
        initial_mean=ssm.init_mean,
        initial_covariance=ssm.init_cov,
        dynamics_function=ssm.transition_fn,  # dynamax feeds inputs[t + 1] into the step t -> t + 1
        dynamics_covariance=ssm.transition_cov,
        emission_function=lambda s, u: ssm.observation_fn(s),
        emission_covariance=ssm.observation_cov,
    )
    inputs = jnp.concatenate([jnp.zeros((B, 1, A)), actions], axis=1)  # (B, T+1, A)
    ours = jax.jit(jax.vmap(lambda o, a: extended_kalman_smoother(ssm, o, a)))
    theirs = jax.jit(jax.vmap(lambda o, u: dynamax_eks(params, o, inputs=u)))
    c_ours, ours_c = compile_seconds(ours, observations, actions)
    c_theirs, theirs_c = compile_seconds(theirs, observations, inputs)
    a, b = block(ours_c(observations, actions)), block(theirs_c(observations, inputs))
    np.testing.assert_allclose(a.means, b.smoothed_means, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(a.covs, b.smoothed_covariances, rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(a.log_likelihood, b.marginal_loglik, rtol=1e-4)
    med = interleaved_medians(
        {"ours": lambda: ours_c(observations, actions), "dynamax": lambda: theirs_c(observations, inputs)}, repeats
    )
    return [
        ("embrl_jax EKS (jit, vmap B=64)", c_ours, med["ours"]),
        ("dynamax extended_kalman_smoother (jit, vmap B=64)", c_theirs, med["dynamax"]),
    ]


def bench_filterpy(repeats):
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(1)
    a_mat = 0.9 * np.linalg.qr(rng.normal(size=(D, D)))[0]
    c_mat = rng.normal(size=(O, D))
    q, r = 0.01 * np.eye(D), 0.1 * np.eye(O)
    ssm = GaussianSSM(
        transition_fn=lambda s, a: jnp.asarray(a_mat, jnp.float32) @ s,
        observation_fn=lambda s: jnp.asarray(c_mat, jnp.float32) @ s,
        transition_cov=jnp.asarray(q, jnp.float32),
        observation_cov=jnp.asarray(r, jnp.float32),
        init_mean=jnp.zeros(D),
        init_cov=jnp.eye(D),
    )
    actions = jnp.zeros((T, A))
    obs = sample_trajectory(jax.random.key(0), ssm, actions).observations
    obs_np = np.asarray(obs, np.float64)

    def filterpy_eks():
        kf = KalmanFilter(dim_x=D, dim_z=O)
        kf.F, kf.H, kf.Q, kf.R = a_mat, c_mat, q, r
        kf.x, kf.P = np.zeros(D), np.eye(D)
        # filterpy predicts before each update; our prior is at t = 0, so update first.
        kf.update(obs_np[0])
        # It then smooths T of our T+1 steps, which slightly favours it.
        means, covs, _, _ = kf.batch_filter(obs_np[1:])
        return kf.rts_smoother(means, covs)

    ours = jax.jit(lambda o, a: extended_kalman_smoother(ssm, o, a))
    c_ours, ours_c = compile_seconds(ours, obs, actions)
    med = interleaved_medians({"ours": lambda: ours_c(obs, actions), "filterpy": filterpy_eks}, repeats)
    return [
        ("embrl_jax EKS, linear model, 1 trajectory (jit)", c_ours, med["ours"]),
        ("filterpy KalmanFilter batch_filter + rts_smoother (NumPy)", 0.0, med["filterpy"]),
    ]


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    ssm = mlp_model()
    actions = 0.5 * jax.random.normal(jax.random.key(1), (B, T, A))
    keys = jax.random.split(jax.random.key(2), B)
    observations = jax.jit(jax.vmap(lambda k, a: sample_trajectory(k, ssm, a).observations))(keys, actions)
    rows = bench_dynamax(ssm, observations, actions, args.repeats)
    rows_fp = bench_filterpy(args.repeats)
    print(f"machine: {machine()}; median of {args.repeats} interleaved repeats\n")
    print("| implementation | compile (s) | run (ms) | ratio to embrl_jax |")
    print("|---|---|---|---|")
    for group in (rows, rows_fp):
        base = group[0][2]
        for name, comp, run in group:
            print(f"| {name} | {comp:.2f} | {1e3 * run:.2f} | {run / base:.2f}x |")


if __name__ == "__main__":
    main()

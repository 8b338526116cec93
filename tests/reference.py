"""Independent float64 NumPy references for linear-Gaussian state-space models.

Written from the textbook Kalman filter / RTS smoother (Särkkä, "Bayesian
Filtering and Smoothing", ch. 4 and 8) with explicit matrix inverses, on
purpose sharing no code with ``embrl_jax``. Missing observations are handled by
selecting the observed sub-vector.

Model: ``s_{t+1} = A s_t + B a_t + c + v``, ``v ~ N(0, Q)``;
``o_t = C s_t + d + w``, ``w ~ N(0, R)``; ``s_0 ~ N(m0, P0)``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class LinearModel(NamedTuple):
    A: np.ndarray  # (D, D)
    B: np.ndarray  # (D, A)
    c: np.ndarray  # (D,)
    C: np.ndarray  # (O, D)
    d: np.ndarray  # (O,)
    Q: np.ndarray  # (D, D)
    R: np.ndarray  # (O, O)
    m0: np.ndarray  # (D,)
    P0: np.ndarray  # (D, D)


def _random_spd(rng, n, scale):
    m = rng.normal(size=(n, n))
    return scale * (m @ m.T / n + 0.5 * np.eye(n))


def random_linear_model(rng: np.random.Generator, state_dim=3, obs_dim=2, action_dim=1) -> LinearModel:
    """A random stable linear-Gaussian model (spectral radius 0.9) with offsets."""
    a = rng.normal(size=(state_dim, state_dim))
    a = 0.9 * a / np.max(np.abs(np.linalg.eigvals(a)))
    return LinearModel(
        A=a,
        B=rng.normal(size=(state_dim, action_dim)),
        c=0.3 * rng.normal(size=state_dim),
        C=rng.normal(size=(obs_dim, state_dim)),
        d=0.3 * rng.normal(size=obs_dim),
        Q=_random_spd(rng, state_dim, 0.2),
        R=_random_spd(rng, obs_dim, 0.5),
        m0=rng.normal(size=state_dim),
        P0=_random_spd(rng, state_dim, 1.0),
    )


def simulate(rng: np.random.Generator, model: LinearModel, actions: np.ndarray):
    """Samples ``states (T+1, D)`` and ``observations (T+1, O)``."""
    T = actions.shape[0]
    s = rng.multivariate_normal(model.m0, model.P0)
    states = [s]
    for t in range(T):
        s = model.A @ s + model.B @ actions[t] + model.c + rng.multivariate_normal(np.zeros(len(s)), model.Q)
        states.append(s)
    states = np.array(states)
    noise = rng.multivariate_normal(np.zeros(model.R.shape[0]), model.R, size=T + 1)
    return states, states @ model.C.T + model.d + noise


def _log_normal(x, mean, cov):
    diff = x - mean
    _, logdet = np.linalg.slogdet(cov)
    return -0.5 * (diff @ np.linalg.inv(cov) @ diff + logdet + len(x) * np.log(2 * np.pi))


class KalmanReference(NamedTuple):
    filt_means: np.ndarray  # (T+1, D)
    filt_covs: np.ndarray  # (T+1, D, D)
    filt_cross: np.ndarray  # (T, D, D) Cov(s_{t+1}, s_t | o_{0:t+1})
    smooth_means: np.ndarray  # (T+1, D)
    smooth_covs: np.ndarray  # (T+1, D, D)
    smooth_cross: np.ndarray  # (T, D, D) Cov(s_{t+1}, s_t | o_{0:T})
    log_likelihood: float


def kalman_reference(model: LinearModel, observations: np.ndarray, actions: np.ndarray) -> KalmanReference:
    """Kalman filter + RTS smoother in float64; NaN observation entries are missing."""
    T = actions.shape[0]
    D = model.A.shape[0]
    fm, fP, cross = [], [], []
    pred_m, pred_P = [], []
    ll = 0.0
    m, P = model.m0.copy(), model.P0.copy()
    prev_P = None
    for t in range(T + 1):
        if t > 0:
            m = model.A @ fm[-1] + model.B @ actions[t - 1] + model.c
            P = model.A @ fP[-1] @ model.A.T + model.Q
            pred_m.append(m)
            pred_P.append(P)
            prev_P = fP[-1]
        obs = observations[t]
        idx = np.where(~np.isnan(obs))[0]
        if len(idx):
            C = model.C[idx]
            S = C @ P @ C.T + model.R[np.ix_(idx, idx)]
            K = P @ C.T @ np.linalg.inv(S)
            y = obs[idx] - (C @ m + model.d[idx])
            ll += _log_normal(y, np.zeros(len(idx)), S)
            m = m + K @ y
            IKC = np.eye(D) - K @ C
            P_new = P - K @ C @ P
        else:
            IKC = np.eye(D)
            P_new = P
        if t > 0:
            cross.append(IKC @ model.A @ prev_P)
        fm.append(m)
        fP.append(P_new)
    sm, sP = [None] * (T + 1), [None] * (T + 1)
    scross = [None] * T
    sm[T], sP[T] = fm[T], fP[T]
    for t in range(T - 1, -1, -1):
        G = fP[t] @ model.A.T @ np.linalg.inv(pred_P[t])
        sm[t] = fm[t] + G @ (sm[t + 1] - pred_m[t])
        sP[t] = fP[t] + G @ (sP[t + 1] - pred_P[t]) @ G.T
        scross[t] = sP[t + 1] @ G.T
    return KalmanReference(
        np.array(fm), np.array(fP), np.array(cross), np.array(sm), np.array(sP), np.array(scross), float(ll)
    )


def gated_observations(model: LinearModel, observations: np.ndarray, actions: np.ndarray, threshold: float):
    """The innovation gate in float64: ``(observations with gated rows NaN, gated (T+1,) bool)``.

    A Kalman filter that, at each step, computes ``d^2 = y^T S^{-1} y`` over the
    observed entries and skips the update (the row becomes missing) when
    ``d^2 > threshold``; ``kalman_reference`` on the returned observations then
    gives the gated filter and smoother.
    """
    observations = np.array(observations, np.float64)
    gated = np.zeros(len(observations), bool)
    m, P = model.m0.copy(), model.P0.copy()
    for t in range(len(observations)):
        if t > 0:
            m = model.A @ m + model.B @ actions[t - 1] + model.c
            P = model.A @ P @ model.A.T + model.Q
        idx = np.where(~np.isnan(observations[t]))[0]
        if not len(idx):
            continue
        C = model.C[idx]
        S = C @ P @ C.T + model.R[np.ix_(idx, idx)]
        y = observations[t, idx] - (C @ m + model.d[idx])
        if y @ np.linalg.inv(S) @ y > threshold:
            gated[t] = True
            observations[t] = np.nan
            continue
        K = P @ C.T @ np.linalg.inv(S)
        m, P = m + K @ y, P - K @ C @ P
    return observations, gated


def _stacked(model: LinearModel, observations: np.ndarray, actions: np.ndarray):
    """Joint Gaussian of all states and all observed entries, built without recursion.

    Every state is an affine map of ``z = (s_0, v_0, ..., v_{T-1})``; returns the
    state maps, offsets and ``Cov(z)``, and the observed rows, means, values and
    noise blocks.
    """
    T = actions.shape[0]
    D = model.A.shape[0]
    n = D * (T + 1)
    maps = [np.zeros((D, n))]
    maps[0][:, :D] = np.eye(D)
    offsets = [model.m0.copy()]
    for t in range(T):
        M = model.A @ maps[-1]
        M[:, D * (t + 1) : D * (t + 2)] += np.eye(D)
        maps.append(M)
        offsets.append(model.A @ offsets[-1] + model.B @ actions[t] + model.c)
    cov_z = np.zeros((n, n))
    cov_z[:D, :D] = model.P0
    for t in range(T):
        cov_z[D * (t + 1) : D * (t + 2), D * (t + 1) : D * (t + 2)] = model.Q
    rows, means, values, blocks = [], [], [], []
    for t in range(T + 1):
        idx = np.where(~np.isnan(observations[t]))[0]
        if not len(idx):
            continue
        rows.append(model.C[idx] @ maps[t])
        means.append(model.C[idx] @ offsets[t] + model.d[idx])
        values.append(observations[t, idx])
        blocks.append(model.R[np.ix_(idx, idx)])
    from scipy.linalg import block_diag

    S = np.concatenate(maps)  # states = S z + offsets
    H = np.concatenate(rows)
    obs_cov = H @ cov_z @ H.T + block_diag(*blocks)
    return S, np.concatenate(offsets), cov_z, H, np.concatenate(means), np.concatenate(values), obs_cov


def exact_log_likelihood(model: LinearModel, observations: np.ndarray, actions: np.ndarray) -> float:
    """``log p(o_{0:T} | a)`` from the joint Gaussian of all observations (no recursion)."""
    _, _, _, _, mean, values, cov = _stacked(model, observations, actions)
    return float(_log_normal(values, mean, cov))


def exact_posterior(model: LinearModel, observations: np.ndarray, actions: np.ndarray):
    """Mean ``(T+1, D)`` and dense covariance ``((T+1) D, (T+1) D)`` of ``p(s_{0:T} | o_{0:T}, a)``."""
    S, offsets, cov_z, H, means, values, obs_cov = _stacked(model, observations, actions)
    cross = S @ cov_z @ H.T
    gain = cross @ np.linalg.inv(obs_cov)
    mean = offsets + gain @ (values - means)
    cov = S @ cov_z @ S.T - gain @ cross.T
    return mean.reshape(-1, model.A.shape[0]), 0.5 * (cov + cov.T)


def exact_posterior_entropy(model: LinearModel, observations: np.ndarray, actions: np.ndarray) -> float:
    """Entropy of ``p(s_{0:T} | o_{0:T}, a)`` from the dense joint posterior covariance."""
    S, _, cov_z, H, _, _, obs_cov = _stacked(model, observations, actions)
    cov_s = S @ cov_z @ S.T
    cross = S @ cov_z @ H.T
    post = cov_s - cross @ np.linalg.inv(obs_cov) @ cross.T
    _, logdet = np.linalg.slogdet(post)
    return float(0.5 * (post.shape[0] * (1 + np.log(2 * np.pi)) + logdet))


def to_ssm(model: LinearModel, dtype=None):
    """The same model as an ``embrl_jax.GaussianSSM`` (arrays in ``dtype``)."""
    import jax.numpy as jnp

    from embrl_jax import GaussianSSM

    dtype = dtype or jnp.float64
    A, B, c, C, d = (jnp.asarray(x, dtype) for x in (model.A, model.B, model.c, model.C, model.d))
    return GaussianSSM(
        transition_fn=lambda s, a: A @ s + B @ a + c,
        observation_fn=lambda s: C @ s + d,
        transition_cov=jnp.asarray(model.Q, dtype),
        observation_cov=jnp.asarray(model.R, dtype),
        init_mean=jnp.asarray(model.m0, dtype),
        init_cov=jnp.asarray(model.P0, dtype),
    )


def assert_matches_kalman(filt, post, ref: KalmanReference, rtol: float = 1e-6, atol: float = 1e-9) -> None:
    """The EKF's filtered and the EKS's smoothed moments (with lag-one covariances) and log-likelihood equal ``ref``.

    The default tolerances: float64 round-off on O(1) quantities is ~1e-13; 1e-6 is the spec.
    """
    np.testing.assert_allclose(filt.means, ref.filt_means, rtol=rtol, atol=atol)
    np.testing.assert_allclose(filt.covs, ref.filt_covs, rtol=rtol, atol=atol)
    np.testing.assert_allclose(filt.cross_covs, ref.filt_cross, rtol=rtol, atol=atol)
    np.testing.assert_allclose(post.means, ref.smooth_means, rtol=rtol, atol=atol)
    np.testing.assert_allclose(post.covs, ref.smooth_covs, rtol=rtol, atol=atol)
    np.testing.assert_allclose(post.cross_covs, ref.smooth_cross, rtol=rtol, atol=atol)
    np.testing.assert_allclose(post.log_likelihood, ref.log_likelihood, rtol=rtol)

"""Extended Kalman filter and Rauch-Tung-Striebel smoother.

Model (``docs/design.md``): ``s_{t+1} = f(s_t, a_t) + v``, ``v ~ N(0, Q)``;
``o_t = g(s_t) + w``, ``w ~ N(0, R)``; ``s_0 ~ N(mu0, Sigma0)``.

Filter, for ``t = 0..T`` (the prior at ``t = 0`` is ``N(mu0, Sigma0)``)::

    predict   m^-_{t+1} = f(m_t, a_t)           F_t = df/ds (m_t, a_t)
              P^-_{t+1} = F_t P_t F_t^T + Q
    update    y = o - g(m^-)    H = dg/ds (m^-)    S = H P^- H^T + R
              K = P^- H^T S^{-1}                   (Cholesky solve)
              m = m^- + K y
              P = (I - K H) P^- (I - K H)^T + K R K^T     (Joseph form)
              log p(o_t | o_{0:t-1}) = log N(y; 0, S)

The filtered lag-one covariance is ``Cov(s_{t+1}, s_t | o_{0:t+1}) =
(I - K_{t+1} H_{t+1}) F_t P_t``. The smoother runs backward from ``t = T-1``
reusing the filter's Jacobians ``F_t`` and predictions::

    G_t   = P_t F_t^T (P^-_{t+1})^{-1}
    m^s_t = m_t + G_t (m^s_{t+1} - m^-_{t+1})
    P^s_t = P_t + G_t (P^s_{t+1} - P^-_{t+1}) G_t^T
    Cov(s_{t+1}, s_t | o_{0:T}) = P^s_{t+1} G_t^T

NaN entries of an observation are not observed: their rows of ``H`` and
entries of ``y`` are zeroed and ``R`` is padded with an identity there, which
gives exactly the update and log-likelihood of the observed sub-vector (a row
of NaN: prediction only). For a linear-Gaussian model all of this is the exact
Kalman filter and RTS smoother.

Outlier gate (``outlier_threshold``, off by default: ``None`` runs the
filter above unchanged). With a threshold ``c``, each update first computes
the squared Mahalanobis distance of the innovation under the predicted
observation density ``N(g(m^-), S)``, over the observed entries::

    d^2 = y^T S^{-1} y          (d^2 ~ chi^2_k under the model, k observed entries)

and if ``d^2 > c``, or ``d^2`` is NaN (an ``inf`` entry gives ``inf`` or
NaN), the observation is *gated*: it is replaced by a row of NaN, so the
step is prediction only exactly as a missing observation (``m = m^-``,
``P = P^-``, ``I - K H = I``) and adds nothing to the log-likelihood. ``log_likelihood`` is then the
density of the observations that passed the gate, ``log p(o_{t not gated} |
a)``: it jumps where an observation crosses the threshold, and two runs that
gated different steps score different data. The gate is a hard decision (no
gradient flows through it). At ``c = 25`` a clean 2-D observation is gated
with probability ``exp(-12.5) ~ 4e-6`` (chi-square tail) when the filter is
consistent; the results count the gated steps (``gated``, ``num_gated``). An
overconfident filter (a misspecified model whose ``S`` is too small) gates
clean observations too, and while it gates it only predicts, until ``P^-``
has grown enough to accept an observation again.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from embrl_jax import checks, linalg
from embrl_jax.ssm import (
    GaussianSSM,
    check_ssm,
    check_trajectory,
    check_transition_mask,
    check_values,
    masked_observation_cov,
    missing_log_norm,
    observation_mask,
    where_step,
)


class GaussianBelief(NamedTuple):
    """The filter's belief at one time step, ``N(mean, cov)``."""

    mean: jax.Array  # (D,)
    cov: jax.Array  # (D, D)


class GaussianFilterResult(NamedTuple):
    """Output of ``extended_kalman_filter``.

    ``means``, ``covs``, ``cross_covs``, ``log_likelihood`` and ``num_gated``
    are the public contract; the predictions and Jacobians are the filter's
    intermediate quantities, kept so the smoother need not recompute them;
    ``gated`` says which steps the outlier gate treated as missing.
    """

    means: jax.Array  # (T+1, D) E[s_t | o_{0:t}]
    covs: jax.Array  # (T+1, D, D) Cov(s_t | o_{0:t})
    cross_covs: jax.Array  # (T, D, D) Cov(s_{t+1}, s_t | o_{0:t+1})
    log_likelihood: jax.Array  # () log p(o_{0:T} | a) under the linearization
    predicted_means: jax.Array  # (T, D) f(m_t, a_t)
    predicted_covs: jax.Array  # (T, D, D) F_t P_t F_t^T + Q
    transition_jacobians: jax.Array  # (T, D, D) F_t
    gated: jax.Array  # (T+1,) bool, o_t gated as an outlier (all False without outlier_threshold)
    num_gated: jax.Array  # () int32, sum of gated
    transition_mask: jax.Array | None = None  # (T,) bool, the steps that happened (None: all)


class GaussianPosterior(NamedTuple):
    """Smoothed marginals and lag-one covariances, ``q(s_{0:T})`` as a Gaussian Markov chain.

    ``num_gated`` defaults to 0 for a posterior built from the first four
    fields alone (e.g. from a filter result: pass its ``num_gated`` to keep
    the count).
    """

    means: jax.Array  # (T+1, D) E[s_t | o_{0:T}]
    covs: jax.Array  # (T+1, D, D) Cov(s_t | o_{0:T})
    cross_covs: jax.Array  # (T, D, D) Cov(s_{t+1}, s_t | o_{0:T})
    log_likelihood: jax.Array  # () the filter's log p(o_{0:T} | a) (of the observations not gated)
    num_gated: jax.Array = np.int32(0)  # () int32, observations the filter gated as outliers
    transition_mask: jax.Array | None = None  # (T,) bool, the steps that happened (None: all)


def linearize(fn, *args):
    """Returns ``(fn(*args), d fn / d args[0])`` from one forward-mode pass."""
    jac, value = jax.jacfwd(lambda x: (fn(x, *args[1:]),) * 2, has_aux=True)(args[0])
    return value, jac


def _predict(ssm: GaussianSSM, mean, cov, action):
    """Prediction step: returns ``(m^-, P^-, F)``."""
    pred_mean, jac = linearize(ssm.transition_fn, mean, action)
    pred_cov = linalg.symmetrize(linalg.mm(linalg.mm(jac, cov), jac.T) + ssm.transition_cov)
    return pred_mean, pred_cov, jac


class _Innovation(NamedTuple):
    """The predicted observation density at ``m^-``, restricted to the observed entries."""

    innovation: jax.Array  # (O,) y = o - g(m^-), 0 where unobserved
    jacobian: jax.Array  # (O, D) H, rows of unobserved entries 0
    obs_cov: jax.Array  # (O, O) R, padded with an identity where unobserved
    jac_cov: jax.Array  # (O, D) H P^-
    chol_s: jax.Array  # (O, O) Cholesky factor of S = H P^- H^T + R
    mask: jax.Array  # (O,) 1.0 where observed


def _innovation(ssm: GaussianSSM, mean, cov, observation) -> _Innovation:
    """The innovation of ``observation`` and its covariance under the prior ``N(mean, cov)``."""
    filled, mask = observation_mask(observation)
    pred_obs, jac = linearize(ssm.observation_fn, mean)
    jac = jac * mask[:, None]
    innovation = (filled - pred_obs) * mask
    obs_cov = masked_observation_cov(ssm.observation_cov, mask)
    jac_cov = linalg.mm(jac, cov)
    chol_s = linalg.cholesky(linalg.mm(jac_cov, jac.T) + obs_cov)
    return _Innovation(innovation, jac, obs_cov, jac_cov, chol_s, mask)


def _gate(ssm: GaussianSSM, mean, cov, observation, outlier_threshold: float | None):
    """The outlier gate: returns ``(observation, gated ())``, the observation a row of NaN where gated."""
    if outlier_threshold is None:
        return observation, jnp.asarray(False)
    inn = _innovation(ssm, mean, cov, observation)
    distance = jnp.sum(linalg.solve_lower_vec(inn.chol_s, inn.innovation) ** 2)  # y^T S^{-1} y
    gated = ~(distance <= outlier_threshold)  # NaN (an inf entry) is gated too
    return jnp.where(gated, jnp.nan, observation), gated


def _update(ssm: GaussianSSM, mean, cov, observation, outlier_threshold: float | None = None):
    """Update step: returns ``(m, P, log p(o | past), I - K H, gated)``."""
    observation, gated = _gate(ssm, mean, cov, observation, outlier_threshold)
    inn = _innovation(ssm, mean, cov, observation)
    gain = linalg.cho_solve(inn.chol_s, inn.jac_cov).T  # K = P H^T S^{-1}
    eye = jnp.eye(mean.shape[-1], dtype=cov.dtype)
    a = eye - linalg.mm(gain, inn.jacobian)
    new_mean = mean + linalg.mv(gain, inn.innovation)
    new_cov = linalg.symmetrize(
        linalg.mm(linalg.mm(a, cov), a.T) + linalg.mm(linalg.mm(gain, inn.obs_cov), gain.T)
    )
    log_lik = linalg.mvn_log_prob(inn.innovation, jnp.zeros_like(inn.innovation), inn.chol_s) - missing_log_norm(
        inn.mask
    )
    return new_mean, new_cov, log_lik, a, gated


class _StepOut(NamedTuple):
    belief: GaussianBelief
    pred_mean: jax.Array  # (D,)
    pred_cov: jax.Array  # (D, D)
    jacobian: jax.Array  # (D, D)
    cross_cov: jax.Array  # (D, D)
    log_lik: jax.Array  # ()
    gated: jax.Array  # () bool


def _ekf_step(ssm: GaussianSSM, belief: GaussianBelief, action, observation, outlier_threshold=None) -> _StepOut:
    """One predict + update; the single step shared by the online and offline filters."""
    pred_mean, pred_cov, jac = _predict(ssm, belief.mean, belief.cov, action)
    mean, cov, log_lik, a, gated = _update(ssm, pred_mean, pred_cov, observation, outlier_threshold)
    cross = linalg.mm(linalg.mm(a, jac), belief.cov)
    return _StepOut(GaussianBelief(mean, cov), pred_mean, pred_cov, jac, cross, log_lik, gated)


def _no_step(belief: GaussianBelief) -> _StepOut:
    """A step that did not happen (``transition_mask``): the belief stays, ``F = I``, nothing is observed."""
    eye = jnp.eye(belief.mean.shape[-1], dtype=belief.cov.dtype)
    zero = jnp.zeros((), belief.cov.dtype)
    return _StepOut(belief, belief.mean, belief.cov, eye, belief.cov, zero, jnp.asarray(False))


def _check_outlier_threshold(outlier_threshold) -> float | None:
    """``outlier_threshold`` as a ``float`` (or ``None``); ``ValueError`` naming it unless finite and ``> 0``."""
    return checks.optional_positive_number("outlier_threshold", outlier_threshold)


def _common_dtype(ssm: GaussianSSM, *arrays):
    return jnp.result_type(ssm.init_mean, ssm.init_cov, ssm.transition_cov, ssm.observation_cov, *arrays)


def _check_step(ssm: GaussianSSM, belief: GaussianBelief | None, action, observation, outlier_threshold) -> None:
    """Shapes, and (outside ``jit``) values: ``ssm.check_values`` on the observation and the action."""
    _check_step_shapes(ssm, belief, action, observation)
    check_values("observation", observation, allow_infinite=outlier_threshold is not None)
    if action is not None:
        check_values("action", action, allow_nan=False)


def _check_step_shapes(ssm: GaussianSSM, belief: GaussianBelief | None, action, observation) -> None:
    dim = ssm.state_dim
    if belief is not None and (tuple(np.shape(belief.mean)) != (dim,) or tuple(np.shape(belief.cov)) != (dim, dim)):
        raise ValueError(
            f"belief must have mean ({dim},) and cov ({dim}, {dim}), got mean "
            f"{tuple(np.shape(belief.mean))} and cov {tuple(np.shape(belief.cov))}"
        )
    if action is not None and len(np.shape(action)) != 1:
        raise ValueError(f"action must have shape (A,), got {tuple(np.shape(action))}")
    if tuple(np.shape(observation)) != (ssm.obs_dim,):
        raise ValueError(f"observation must have shape ({ssm.obs_dim},), got {tuple(np.shape(observation))}")


def ekf_init(ssm: GaussianSSM, observation: ArrayLike, outlier_threshold: float | None = None) -> GaussianBelief:
    """Belief at ``t = 0``: the prior ``N(mu0, Sigma0)`` updated with ``o_0``.

    Args:
      ssm: the model.
      observation: ``(O,)``, NaN entries unobserved.
      outlier_threshold: ``None`` or the squared Mahalanobis distance of the
        innovation above which ``o_0`` is treated as missing (module
        docstring); static.

    Returns:
      ``GaussianBelief(mean (D,), cov (D, D))``.
    """
    outlier_threshold = _check_outlier_threshold(outlier_threshold)
    check_ssm(ssm)
    _check_step(ssm, None, None, observation, outlier_threshold)
    dtype = _common_dtype(ssm, observation)
    mean, cov, _, _, _ = _update(
        ssm,
        jnp.asarray(ssm.init_mean, dtype),
        jnp.asarray(ssm.init_cov, dtype),
        jnp.asarray(observation, dtype),
        outlier_threshold,
    )
    return GaussianBelief(mean, cov)


def ekf_step(
    ssm: GaussianSSM,
    belief: GaussianBelief,
    action: ArrayLike,
    observation: ArrayLike,
    outlier_threshold: float | None = None,
) -> GaussianBelief:
    """Advances a belief by one action and one observation (predict, then update).

    The same step as ``extended_kalman_filter``'s; with the same
    ``outlier_threshold`` the two agree step by step.

    Args:
      ssm: the model.
      belief: belief at ``t``.
      action: ``(A,)``, the action ``a_t`` leading to ``s_{t+1}``.
      observation: ``(O,)``, ``o_{t+1}``; NaN entries unobserved.
      outlier_threshold: ``None`` or the gate's threshold on ``d^2`` (module
        docstring); static. A gated step returns the prediction.

    Returns:
      the belief at ``t + 1``.

    >>> import jax.numpy as jnp
    >>> from embrl_jax import GaussianSSM, ekf_init, ekf_step
    >>> ssm = GaussianSSM(lambda s, a: s + a, lambda s: s, jnp.eye(1), jnp.eye(1),
    ...                   jnp.zeros(1), jnp.eye(1))
    >>> b = ekf_step(ssm, ekf_init(ssm, jnp.ones(1)), jnp.ones(1), jnp.full(1, 2.0))
    >>> round(float(b.mean[0]), 3)  # prior N(0, 1), o_0 = 1, a_0 = 1, o_1 = 2
    1.8
    """
    outlier_threshold = _check_outlier_threshold(outlier_threshold)
    _check_step(ssm, belief, action, observation, outlier_threshold)
    dtype = _common_dtype(ssm, belief.mean, observation)
    belief = GaussianBelief(jnp.asarray(belief.mean, dtype), jnp.asarray(belief.cov, dtype))
    return _ekf_step(ssm, belief, jnp.asarray(action), jnp.asarray(observation, dtype), outlier_threshold).belief


def extended_kalman_filter(
    ssm: GaussianSSM,
    observations: ArrayLike,
    actions: ArrayLike,
    outlier_threshold: float | None = None,
    transition_mask: ArrayLike | None = None,
) -> GaussianFilterResult:
    """Runs the EKF over a trajectory (one ``lax.scan``).

    Args:
      ssm: the model.
      observations: ``(T+1, O)``; NaN entries are unobserved.
      actions: ``(T, A)``.
      outlier_threshold: ``None`` (the textbook filter) or a positive float:
        an observation whose innovation has squared Mahalanobis distance
        ``y^T S^{-1} y`` above it is treated as missing (module docstring);
        static (e.g. 25.0).
      transition_mask: optional ``(T,)`` bool, ``False`` where step ``t``
        did not happen (an episode that ended): the belief stays as it was,
        ``o_{t+1}`` is ignored and the step adds nothing to the
        log-likelihood (``embrl_jax.ssm``); the result carries it, so the
        smoother honours it too.

    Returns:
      ``GaussianFilterResult`` with filtered ``means (T+1, D)``, ``covs (T+1,
      D, D)``, ``cross_covs (T, D, D) = Cov(s_{t+1}, s_t | o_{0:t+1})``,
      ``log_likelihood ()`` (of the observations not gated), the predictions
      and Jacobians, ``gated (T+1,)`` and ``num_gated ()``.

    Raises:
      ValueError: on inconsistent shapes, invalid covariances or an
        ``outlier_threshold`` that is not ``None`` or a finite number ``> 0``
        (at trace time).

    >>> import jax.numpy as jnp
    >>> from embrl_jax import GaussianSSM, extended_kalman_filter
    >>> ssm = GaussianSSM(lambda s, a: s, lambda s: s, 0.01 * jnp.eye(1), 0.01 * jnp.eye(1),
    ...                   jnp.zeros(1), jnp.eye(1))
    >>> glitched = jnp.zeros((6, 1)).at[3].set(100.0)  # 1000 standard deviations off
    >>> filt = extended_kalman_filter(ssm, glitched, jnp.zeros((5, 1)), outlier_threshold=25.0)
    >>> int(filt.num_gated), [bool(g) for g in filt.gated]
    (1, [False, False, False, True, False, False])
    """
    outlier_threshold = _check_outlier_threshold(outlier_threshold)
    check_trajectory(ssm, observations, actions, allow_infinite=outlier_threshold is not None)
    transition_mask = check_transition_mask(transition_mask, np.shape(actions)[0])
    dtype = _common_dtype(ssm, observations)
    observations = jnp.asarray(observations, dtype)
    actions = jnp.asarray(actions)
    mean0, cov0, log_lik0, _, gated0 = _update(
        ssm, jnp.asarray(ssm.init_mean, dtype), jnp.asarray(ssm.init_cov, dtype), observations[0], outlier_threshold
    )

    def _step(belief, inputs):
        """EKF predict + update for one time step."""
        action, observation, happened = inputs
        out = _ekf_step(ssm, belief, action, observation, outlier_threshold)
        if happened is not None:
            out = where_step(happened, out, _no_step(belief))
        return out.belief, out

    inputs = (actions, observations[1:], transition_mask)
    _, outs = jax.lax.scan(_step, GaussianBelief(mean0, cov0), inputs)
    gated = jnp.concatenate([gated0[None], outs.gated])
    return GaussianFilterResult(
        means=jnp.concatenate([mean0[None], outs.belief.mean]),
        covs=jnp.concatenate([cov0[None], outs.belief.cov]),
        cross_covs=outs.cross_cov,
        log_likelihood=log_lik0 + jnp.sum(outs.log_lik),
        predicted_means=outs.pred_mean,
        predicted_covs=outs.pred_cov,
        transition_jacobians=outs.jacobian,
        gated=gated,
        num_gated=jnp.sum(gated, dtype=jnp.int32),
        transition_mask=transition_mask,
    )


def rts_smoother(filtered: GaussianFilterResult) -> GaussianPosterior:
    """The backward (RTS) pass over a filter result, reusing its Jacobians.

    Args:
      filtered: output of ``extended_kalman_filter``.

    Returns:
      ``GaussianPosterior`` with smoothed ``means (T+1, D)``, ``covs (T+1, D,
      D)``, ``cross_covs (T, D, D) = Cov(s_{t+1}, s_t | o_{0:T})``, and the
      filter's ``log_likelihood``, ``num_gated`` and ``transition_mask``. A
      gated step was prediction only in the filter, so the smoother treats
      it as missing; a step that did not happen leaves the smoothed state
      where it is (``s_t = s_{t+1}``).
    """

    def _step(carry, inputs):
        """RTS backward step from t+1 to t."""
        next_mean, next_cov = carry
        mean, cov, pred_mean, pred_cov, jac, happened = inputs
        gain = linalg.cho_solve(linalg.cholesky(pred_cov), linalg.mm(jac, cov)).T  # G = P F^T (P^-)^{-1}
        smooth_mean = mean + linalg.mv(gain, next_mean - pred_mean)
        smooth_cov = linalg.symmetrize(cov + linalg.mm(linalg.mm(gain, next_cov - pred_cov), gain.T))
        cross = linalg.mm(next_cov, gain.T)
        if happened is not None:  # no step: s_t = s_{t+1}, so Cov(s_{t+1}, s_t) = Cov(s_{t+1})
            smooth_mean, smooth_cov, cross = where_step(happened, (smooth_mean, smooth_cov, cross),
                                                        (next_mean, next_cov, next_cov))
        return (smooth_mean, smooth_cov), (smooth_mean, smooth_cov, cross)

    last = (filtered.means[-1], filtered.covs[-1])
    inputs = (
        filtered.means[:-1],
        filtered.covs[:-1],
        filtered.predicted_means,
        filtered.predicted_covs,
        filtered.transition_jacobians,
        getattr(filtered, "transition_mask", None),
    )
    _, (means, covs, cross) = jax.lax.scan(_step, last, inputs, reverse=True)
    return GaussianPosterior(
        means=jnp.concatenate([means, last[0][None]]),
        covs=jnp.concatenate([covs, last[1][None]]),
        cross_covs=cross,
        log_likelihood=filtered.log_likelihood,
        num_gated=filtered.num_gated,
        transition_mask=getattr(filtered, "transition_mask", None),
    )


def extended_kalman_smoother(
    ssm: GaussianSSM,
    observations: ArrayLike,
    actions: ArrayLike,
    outlier_threshold: float | None = None,
    transition_mask: ArrayLike | None = None,
) -> GaussianPosterior:
    """Extended Kalman (RTS) smoother: the EKF forward, one backward ``lax.scan``.

    Args:
      ssm: the model.
      observations: ``(T+1, O)``; NaN entries are unobserved.
      actions: ``(T, A)``.
      outlier_threshold: ``None`` or the filter's outlier gate (see
        ``extended_kalman_filter``); a gated observation is missing for the
        smoother too.
      transition_mask: optional ``(T,)`` bool, the steps that happened (see
        ``extended_kalman_filter``).

    Returns:
      ``GaussianPosterior`` with ``means (T+1, D)``, ``covs (T+1, D, D)``,
      ``cross_covs (T, D, D) = Cov(s_{t+1}, s_t | o_{0:T})`` and the filter's
      ``log_likelihood ()`` and ``num_gated ()``.

    >>> import jax, jax.numpy as jnp
    >>> from embrl_jax import GaussianSSM, extended_kalman_smoother
    >>> ssm = GaussianSSM(lambda s, a: 0.9 * s + a, lambda s: s, 0.1 * jnp.eye(1),
    ...                   jnp.eye(1), jnp.zeros(1), jnp.eye(1))
    >>> post = jax.jit(lambda o, a: extended_kalman_smoother(ssm, o, a))(
    ...     jnp.ones((11, 1)), jnp.zeros((10, 1)))
    >>> post.means.shape, post.cross_covs.shape
    ((11, 1), (10, 1, 1))
    """
    return rts_smoother(extended_kalman_filter(ssm, observations, actions, outlier_threshold, transition_mask))


def sample_gaussian_posterior(key: jax.Array, posterior, num_samples: int) -> jax.Array:
    """Draws trajectories from a Gaussian Markov-chain posterior.

    ``q(s_{0:T}) = N(s_0; m_0, P_0) prod_t N(s_{t+1}; m_{t+1} + C_t P_t^{-1}
    (s_t - m_t), P_{t+1} - C_t P_t^{-1} C_t^T)`` with ``C_t = Cov(s_{t+1},
    s_t)``; the marginals of these samples are the posterior's.

    Args:
      key: PRNG key.
      posterior: a ``GaussianPosterior`` or ``GaussianFilterResult``.
      num_samples: ``M``.

    Returns:
      ``(M, T+1, D)`` samples.
    """
    means, covs, cross = posterior.means, posterior.covs, posterior.cross_covs
    dim = means.shape[-1]
    noise = jax.random.normal(key, (means.shape[0], num_samples, dim), means.dtype)
    chol0 = linalg.cholesky(covs[0])
    s0 = means[0][None] + noise[0] @ chol0.T

    def _step(state, inputs):
        """Draws s_{t+1} | s_t for all samples."""
        mean, cov, next_mean, next_cov, c, eps = inputs
        chol = linalg.cholesky(cov)
        gain = linalg.cho_solve(chol, c.T).T  # C P^{-1}
        cond_cov = next_cov - gain @ c.T
        nxt = next_mean[None] + (state - mean[None]) @ gain.T + eps @ linalg.cholesky(cond_cov).T
        return nxt, nxt

    _, rest = jax.lax.scan(_step, s0, (means[:-1], covs[:-1], means[1:], covs[1:], cross, noise[1:]))
    return jnp.swapaxes(jnp.concatenate([s0[None], rest]), 0, 1)

"""The bootstrap particle filter, offline and online (``pf_init``, ``pf_step``).

Model (``docs/design.md``): ``s_{t+1} = f(s_t, a_t) + v``, ``v ~ N(0, Q)``;
``o_t ~ p(o_t | s_t)`` (by default ``N(g(s_t), R)``); ``s_0 ~ N(mu0, Sigma0)``.

Filter (the bootstrap proposal is the transition), with ``N`` particles and
normalized log-weights ``log w_t`` (``logsumexp = 0``)::

    t = 0     s_0^i ~ N(mu0, Sigma0),    log W_0^i = -log N + log p(o_0 | s_0^i)
    t -> t+1  if ESS_t < ess_threshold * N (always for ess_threshold = 1):
                  a^i ~ w_t (resampling scheme),  log v^i = -log N
              else
                  a^i = i,                        log v^i = log w_t^i
              s_{t+1}^i = f(s_t^{a^i}, a_t) + Q^{1/2} eps^i
              log W_{t+1}^i = log v^i + log p(o_{t+1} | s_{t+1}^i)
    log p^(o_t | o_{0:t-1}) = logsumexp_i log W_t^i,   log w_t = log W_t - logsumexp(log W_t)
    log p^(o_{0:T}) = sum_t log p^(o_t | o_{0:t-1})

``ESS = 1 / sum_i w_i^2``. ``exp(log p^)`` is an unbiased estimate of
``p(o_{0:T} | a)`` with each resampling scheme and with adaptive resampling
(because ``log v`` carries the unresampled weights forward); ``log p^`` itself
is biased low by about half its variance (Jensen). All weights stay in log
space with the maximum subtracted, so no weight underflows for being small.

Observations: with the Gaussian density, NaN entries are not observed and the
density of the observed sub-vector is used (``ssm.observation_mask``); a row
of NaN adds nothing (prediction only). A custom ``observation_log_prob(state,
observation) -> ()`` replaces the Gaussian one; an observation may then be any
array (only the leading axis ``T+1`` is fixed) and a step whose observation is
all NaN skips the update.

Degenerate weights (documented behaviour, never NaN):

* a NaN log-density counts as ``-inf``: that particle gets weight zero and is
  never resampled;
* if some particles have log-density ``+inf``, they share the weight equally
  and the step's log-likelihood increment is ``+inf``;
* if no particle has a finite log-weight (every density zero, e.g. a gated
  custom density rejecting an outlier), the update is skipped: the weights
  stay those before it (uniform after a resampling) and the increment is
  ``-inf`` -- the particles' estimate of ``p(o_t | o_{0:t-1})`` is zero. The
  total ``log_likelihood`` is then ``-inf`` (also if another step was ``+inf``);
* ``N = 1`` is a single importance-weighted path: log-weights are 0, ancestors
  0, the log-likelihood is ``sum_t log p(o_t | s_t)`` along that path.

An observation far in the tail but of finite log-density (an outlier under a
Gaussian) is not degenerate: the max-subtracted weights stay well defined and
the increment is the (very negative) log-sum; the weights collapse onto the
particles nearest the outlier.

Outlier gate (``outlier_threshold``, off by default: ``None`` runs the filter
above unchanged). The particles have no single innovation covariance, so the
gate is the EKF's test with the particles' moments: the predictive density of
``o_t`` is the mixture ``sum_i v^i N(g(s_t^i), R)`` (``v`` the weights before
the update: uniform after a resampling, and ``1 / N`` at ``t = 0``), whose
mean and covariance are exactly::

    o^ = sum_i v^i g(s_t^i)       S = sum_i v^i (g(s_t^i) - o^)(g(s_t^i) - o^)^T + R
    d^2 = (o_t - o^)^T S^{-1} (o_t - o^)      (over the observed entries)

and ``o_t`` is gated when ``d^2 > outlier_threshold`` (or ``d^2`` is NaN, e.g.
an ``inf`` entry): it is replaced by a row of NaN, so the step adds nothing
(weights as before the update, increment 0), exactly as a missing
observation. Particles with a non-finite ``g(s^i)`` (weight zero in the update
anyway) are left out of the moments. For a linear-Gaussian model ``S`` tends
to the Kalman filter's ``H P^- H^T + R`` as ``N`` grows, so one threshold means
the same for both filters. The gate needs the Gaussian observation model
(``ssm.observation_fn``, ``observation_cov``): with a custom
``observation_log_prob`` it is not supported and raises (a custom density can
bound its own tail). ``log_likelihood`` is then the estimate of the density of
the observations that passed the gate.

The gate trusts the cloud's spread. A degenerate cloud (tiny ``Q``, few
particles) underestimates ``S`` and gates clean observations, and a gated
step only predicts, so the filter can go on gating until the spread has
grown: on the occluded cart-pole's true model (``Q = 1e-6 I``, ``R = 1e-4
I``, 41 steps, threshold 25) ``N = 256`` gated 21 and 32 clean steps on two
of three keys (its ESS fell to 1-4), ``N = 2048`` none. Check ``num_gated``
on clean data before relying on the gate with few particles.

Gradients: ``jax.grad`` of ``log_likelihood`` with respect to the model's
parameters. The particles are reparameterized (``s' = f(s^a) + Q^{1/2}
eps``), so gradients flow through ``f``, ``Q^{1/2}``, ``g`` and ``R``; the
ancestor indices are discrete and carry none. Resampling by itself would
then drop the dependence of the selection on the weights, and the gradient
is biased by a term that does not shrink with ``N`` (on a 2-state
linear-Gaussian model, T = 50, N = 1024, it was -42.9 against the exact
score -9.34). With ``stop_gradient_resampling`` (the default) a resampled
particle keeps its ancestor's weight as ``w / stop_gradient(w)`` -- 1 in
value, the weight's gradient in the backward pass (Scibior & Wood, 2021,
"Differentiable particle filtering without modifying the forward pass") --
and the gradient becomes ``sum_i w_T^i sum_t grad log p(o_t | s_t^{(i)})``
along each final particle's ancestral path (the reparameterized path's
``s_t`` depending on the parameters through ``f`` and ``Q``): the
path-space Fisher-identity estimate of the score, consistent as ``N`` grows
(with the ``O(1/N)`` bias and the path degeneracy of any filter-based path
estimate). The forward pass is the same, bit for bit.

Batching: particles are vectorized inside; batch trajectories with
``jax.vmap`` (keys, observations and actions along a leading ``B`` axis).

Keys: ``bootstrap_particle_filter(key, ...)`` splits ``key_init, key_steps =
jax.random.split(key)`` and uses ``jax.random.split(key_steps, T)[t]`` for the
step ``t -> t+1``; ``pf_init(key_init, ...)`` followed by ``pf_step`` with
those step keys runs the same code (one internal step function) and gives the
same particles.

Length: about 680 lines, a sixth of them this docstring. The offline filter
and the online ``pf_init``/``pf_step`` share one step function with its gate,
degenerate-weight handling and argument checks, so that they give the same
particles for the same keys; split apart they would each need the others'
private pieces.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from embrl_jax import checks, linalg
from embrl_jax.filters import resampling as resampling_lib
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

ObservationLogProb = Callable[[jax.Array, Any], jax.Array]
"""``(state (D,), observation) -> ()`` log-density of one observation."""


class ParticleBelief(NamedTuple):
    """Weighted particles at one time step, ``p(s_t | o_{0:t}) ~ sum_i w_i delta(s - s^i)``."""

    particles: jax.Array  # (N, D)
    log_weights: jax.Array  # (N,) normalized: logsumexp = 0


class ParticleFilterResult(NamedTuple):
    """Output of ``bootstrap_particle_filter``.

    The first four fields are the public contract; ``transition_means`` is
    an optional input of ``backward_simulation_smoother``; the others are
    diagnostics.
    """

    particles: jax.Array  # (T+1, N, D) s_t^i; particles[t] with log_weights[t] targets p(s_t | o_{0:t})
    log_weights: jax.Array  # (T+1, N) normalized log w_t^i
    ancestors: jax.Array  # (T, N) int32; particles[t+1, i] descends from particles[t, ancestors[t, i]]
    log_likelihood: jax.Array  # () log p^(o_{0:T} | a)
    log_likelihood_increments: jax.Array  # (T+1,) log p^(o_t | o_{0:t-1})
    ess: jax.Array  # (T+1,) effective sample size of log_weights[t]
    resampled: jax.Array  # (T,) bool, whether the step t -> t+1 resampled
    gated: jax.Array  # (T+1,) bool, o_t gated as an outlier (all False without outlier_threshold)
    num_gated: jax.Array  # () int32, sum of gated
    # (T, N, D) f(particles[t, j], actions[t]), the filter model's transition means (NaN or inf where f
    # is, e.g. at particles of weight zero); only with keep_transition_means (None otherwise).
    # backward_simulation_smoother uses them in place of f: a result whose particles are replaced
    # must drop them (``_replace(transition_means=None)``).
    transition_means: jax.Array | None = None
    # (T,) bool, the steps that happened (``transition_mask``; None: all). At a step that did not, the
    # particles and weights stay, the ancestors are the identity and the increment is 0; the smoothers
    # keep each path's particle there.
    transition_mask: jax.Array | None = None


# ---------------------------------------------------------------------------
# Argument checks (trace time; they raise ValueError naming the argument)


def _check_threshold(ess_threshold) -> float:
    try:
        value = float(ess_threshold)
    except (TypeError, jax.errors.ConcretizationTypeError):
        raise ValueError(
            f"ess_threshold must be a Python float in [0, 1] (it is static), got {ess_threshold!r}"
        ) from None
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"ess_threshold must be in [0, 1], got {ess_threshold!r}")
    return value


def _check_log_prob_arg(observation_log_prob) -> None:
    if observation_log_prob is not None and not callable(observation_log_prob):
        raise ValueError(f"observation_log_prob must be callable or None, got {observation_log_prob!r}")


def _check_filter_options(resampling, ess_threshold, observation_log_prob) -> float:
    resampling_lib.check_scheme("resampling", resampling)
    _check_log_prob_arg(observation_log_prob)
    return _check_threshold(ess_threshold)


def _check_outlier_threshold(outlier_threshold, observation_log_prob) -> float | None:
    outlier_threshold = checks.optional_positive_number("outlier_threshold", outlier_threshold)
    if outlier_threshold is not None and observation_log_prob is not None:
        raise ValueError(
            "outlier_threshold needs the Gaussian observation model (ssm.observation_fn, observation_cov); "
            "it is not supported with a custom observation_log_prob"
        )
    return outlier_threshold


def _check_log_prob_output(observation_log_prob, dim: int, dtype, observation) -> None:
    state = jax.ShapeDtypeStruct((dim,), dtype)
    out = jax.eval_shape(observation_log_prob, state, observation)
    if tuple(np.shape(out)) != ():
        raise ValueError(
            f"observation_log_prob must return a scalar log-density for one state and one observation, "
            f"got shape {tuple(np.shape(out))}"
        )


def _filter_dtype(ssm: GaussianSSM, observations, custom: bool):
    arrays = [ssm.init_mean, ssm.init_cov, ssm.transition_cov]
    if not custom:
        # The model's and the data's precision together, as in the Kalman filter.
        arrays += [ssm.observation_cov, observations]
    dtype = jnp.result_type(*arrays)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    return dtype


def _cast(ssm: GaussianSSM, dtype, custom: bool) -> GaussianSSM:
    cast = {
        "init_mean": jnp.asarray(ssm.init_mean, dtype),
        "init_cov": jnp.asarray(ssm.init_cov, dtype),
        "transition_cov": jnp.asarray(ssm.transition_cov, dtype),
    }
    if not custom:
        cast["observation_cov"] = jnp.asarray(ssm.observation_cov, dtype)
    return ssm._replace(**cast)


# ---------------------------------------------------------------------------
# The filter's building blocks


def _observation_log_likelihoods(ssm: GaussianSSM, particles, observation, observation_log_prob) -> jax.Array:
    """``log p(o | s^i)`` for every particle, ``(N,)``; 0 where nothing is observed."""
    if observation_log_prob is None:
        filled, mask = observation_mask(observation)
        chol = linalg.cholesky(masked_observation_cov(ssm.observation_cov, mask))

        def _one(state):
            return linalg.mvn_log_prob(filled, ssm.observation_fn(state) * mask, chol)

        # With every entry missing this is exactly 0 for every particle.
        return jax.vmap(_one)(particles) - missing_log_norm(mask)
    log_probs = jax.vmap(observation_log_prob, in_axes=(0, None))(particles, observation)
    log_probs = jnp.asarray(log_probs, particles.dtype)
    observation = jnp.asarray(observation)
    if jnp.issubdtype(observation.dtype, jnp.floating):
        log_probs = jnp.where(jnp.all(jnp.isnan(observation)), jnp.zeros_like(log_probs), log_probs)
    return log_probs


def _gate(ssm: GaussianSSM, particles, prior_log_weights, observation, outlier_threshold: float | None):
    """The outlier gate (module docstring): returns ``(observation, gated ())``, a row of NaN where gated."""
    if outlier_threshold is None:
        return observation, jnp.asarray(False)
    filled, mask = observation_mask(observation)
    predicted = jax.vmap(ssm.observation_fn)(particles)  # (N, O)
    finite = jnp.all(jnp.isfinite(predicted), axis=-1)
    mean, cov = particle_moments(predicted, jnp.where(finite, prior_log_weights, -jnp.inf))
    chol = linalg.cholesky(masked_observation_cov(cov + ssm.observation_cov, mask))
    distance = jnp.sum(linalg.solve_lower_vec(chol, (filled - mean) * mask) ** 2)
    gated = ~(distance <= outlier_threshold)  # NaN (an inf entry, no finite particle) is gated too
    return jnp.where(gated, jnp.nan, observation), gated


def _reweight(prior_log_weights, log_likelihoods) -> tuple[jax.Array, jax.Array]:
    """Multiplies normalized weights by likelihoods; returns ``(normalized log w, log-likelihood increment)``.

    Implements the degenerate-case rules of the module docstring.
    """
    log_w = resampling_lib.sanitize_log_weights(prior_log_weights + log_likelihoods)
    infinite = log_w == jnp.inf
    any_infinite = jnp.any(infinite)
    log_w = jnp.where(any_infinite, jnp.where(infinite, 0.0, -jnp.inf), log_w)
    top = jnp.max(log_w)
    any_finite = jnp.isfinite(top)
    # Nothing survived the update: keep the weights from before it.
    log_w = jnp.where(any_finite, log_w, prior_log_weights)
    normalized, log_sum = resampling_lib.normalize_log_weights(log_w)
    increment = jnp.where(any_infinite, jnp.inf, jnp.where(any_finite, log_sum, -jnp.inf))
    return normalized, increment.astype(normalized.dtype)


def _propagate(key, ssm: GaussianSSM, particles, ancestors, action) -> tuple[jax.Array, jax.Array]:
    """``s'^i = f(s^{a^i}, a) + Q^{1/2} eps^i``; returns ``(s' (N, D), f(s^j, a) (N, D))``.

    ``f`` is evaluated once per particle before the ancestors are gathered
    (the same ``N`` evaluations as after), so the backward kernel can reuse
    the means instead of evaluating ``f`` on every particle again.
    """
    chol_q = linalg.cholesky(ssm.transition_cov)
    means = jax.vmap(ssm.transition_fn, in_axes=(0, None))(particles, action)
    noise = jax.random.normal(key, particles.shape, particles.dtype)
    return means[ancestors] + linalg.mm(noise, chol_q.T), means


def _select_ancestors(key, log_weights, scheme: str, ess_threshold: float, stop_gradient: bool = True):
    """Resampling decision: returns ``(ancestors (N,), prior log v (N,), resampled ())``.

    With ``stop_gradient`` a resampled particle's ``log v^i = -log N + log
    w^{a^i} - stop_gradient(log w^{a^i})``: the same value (the difference is
    exactly 0; a non-finite ``log w`` adds nothing), and the gradient of the
    ancestor's log-weight (module docstring, gradients).
    """
    num = log_weights.shape[0]
    identity = jnp.arange(num, dtype=jnp.int32)
    if ess_threshold == 0.0:
        return identity, log_weights, jnp.asarray(False)
    indices = resampling_lib.resample(key, jax.lax.stop_gradient(log_weights), num, scheme)
    uniform = resampling_lib.uniform_log_weights(num, log_weights.dtype)
    if stop_gradient:
        chosen = log_weights[indices]
        finite = jnp.isfinite(chosen)
        safe = jnp.where(finite, chosen, 0.0)
        uniform = uniform + jnp.where(finite, safe - jax.lax.stop_gradient(safe), 0.0)
    if ess_threshold >= 1.0:
        return indices, uniform, jnp.asarray(True)
    # Under vmap a lax.cond would run both branches anyway; a select is simpler.
    do = resampling_lib.effective_sample_size(log_weights) < ess_threshold * num
    return jnp.where(do, indices, identity), jnp.where(do, uniform, log_weights), do


class _StepOut(NamedTuple):
    belief: ParticleBelief
    ancestors: jax.Array  # (N,)
    log_likelihood: jax.Array  # ()
    ess: jax.Array  # ()
    resampled: jax.Array  # ()
    gated: jax.Array  # ()
    transition_means: jax.Array | None = None  # (N, D) f(s_t^j, a_t) of the particles before the step


def _pf_initial(
    key, ssm: GaussianSSM, observation, num_particles: int, observation_log_prob, outlier_threshold=None
) -> _StepOut:
    """Prior draw and first update at ``t = 0``."""
    dtype = ssm.init_mean.dtype
    chol_0 = linalg.cholesky(ssm.init_cov)
    noise = jax.random.normal(key, (num_particles, ssm.state_dim), dtype)
    particles = ssm.init_mean[None, :] + linalg.mm(noise, chol_0.T)
    prior_log_weights = resampling_lib.uniform_log_weights(num_particles, dtype)
    observation, gated = _gate(ssm, particles, prior_log_weights, observation, outlier_threshold)
    log_lik = _observation_log_likelihoods(ssm, particles, observation, observation_log_prob)
    log_weights, increment = _reweight(prior_log_weights, log_lik)
    return _StepOut(
        ParticleBelief(particles, log_weights),
        jnp.arange(num_particles, dtype=jnp.int32),
        increment,
        resampling_lib.effective_sample_size(log_weights),
        jnp.asarray(False),
        gated,
    )


def _pf_step(
    key,
    ssm: GaussianSSM,
    belief: ParticleBelief,
    action,
    observation,
    scheme,
    ess_threshold,
    observation_log_prob,
    outlier_threshold=None,
    stop_gradient_resampling=True,
) -> _StepOut:
    """Resample, propagate, gate, reweight: the single step shared by the online and offline filters."""
    key_resample, key_propagate = jax.random.split(key)
    ancestors, prior_log_weights, resampled = _select_ancestors(
        key_resample, belief.log_weights, scheme, ess_threshold, stop_gradient_resampling
    )
    particles, means = _propagate(key_propagate, ssm, belief.particles, ancestors, action)
    observation, gated = _gate(ssm, particles, prior_log_weights, observation, outlier_threshold)
    log_lik = _observation_log_likelihoods(ssm, particles, observation, observation_log_prob)
    log_weights, increment = _reweight(prior_log_weights, log_lik)
    return _StepOut(
        ParticleBelief(particles, log_weights),
        ancestors,
        increment,
        resampling_lib.effective_sample_size(log_weights),
        resampled,
        gated,
        means,
    )


def _no_step(belief: ParticleBelief, transition_means) -> _StepOut:
    """A step that did not happen (``transition_mask``): particles and weights stay, nothing is observed."""
    num = belief.log_weights.shape[0]
    return _StepOut(
        belief,
        jnp.arange(num, dtype=jnp.int32),
        jnp.zeros((), belief.log_weights.dtype),
        resampling_lib.effective_sample_size(belief.log_weights),
        jnp.asarray(False),
        jnp.asarray(False),
        None if transition_means is None else belief.particles,
    )


def _total_log_likelihood(increments: jax.Array) -> jax.Array:
    # -inf (a zero estimate at some step) dominates, also over a +inf step.
    return jnp.where(jnp.any(increments == -jnp.inf), -jnp.inf, jnp.sum(increments))


# ---------------------------------------------------------------------------
# Offline filter


def bootstrap_particle_filter(
    key: jax.Array,
    ssm: GaussianSSM,
    observations: ArrayLike,
    actions: ArrayLike,
    num_particles: int,
    resampling: str = "systematic",
    ess_threshold: float = 1.0,
    observation_log_prob: ObservationLogProb | None = None,
    outlier_threshold: float | None = None,
    keep_transition_means: bool = False,
    stop_gradient_resampling: bool = True,
    transition_mask: ArrayLike | None = None,
) -> ParticleFilterResult:
    """Runs a bootstrap particle filter over a trajectory (one ``lax.scan``).

    The algorithm, the log-likelihood estimate and the handling of missing
    observations and degenerate weights are in the module docstring.

    Args:
      key: PRNG key (split into one key for the prior draw and one per step).
      ssm: the model; with ``observation_log_prob`` its ``observation_fn`` and
        ``observation_cov`` are not used.
      observations: ``(T+1, O)``, NaN entries unobserved; with
        ``observation_log_prob`` any ``(T+1, ...)`` array.
      actions: ``(T, A)``.
      num_particles: ``N`` (static).
      resampling: ``"systematic"``, ``"stratified"`` or ``"multinomial"``.
      ess_threshold: static, in ``[0, 1]``: resample before step ``t -> t+1``
        when ``ESS_t < ess_threshold * N``; ``1.0`` resamples at every step and
        ``0.0`` never (sequential importance sampling).
      observation_log_prob: optional ``(state (D,), observation) -> ()``
        replacing the Gaussian observation density.
      outlier_threshold: ``None`` (no gate) or a positive float, static: an
        observation whose squared Mahalanobis distance from the particles'
        predicted observation mean, under their predicted covariance plus
        ``R``, exceeds it is treated as missing (module docstring). Not
        supported with ``observation_log_prob``.
      keep_transition_means: static; with True the result carries
        ``transition_means (T, N, D)``, the ``f(s_t^j, a_t)`` the filter
        computed for every particle (about the memory of ``particles``), so
        that ``backward_simulation_smoother`` need not evaluate ``f`` on the
        particles again. False leaves the field ``None``.
      stop_gradient_resampling: static; True (the default) makes
        ``jax.grad`` of ``log_likelihood`` a consistent estimate of the score
        ``d log p(o | a) / d theta`` (module docstring, gradients) with the
        same forward pass; False lets gradients flow only through the
        resampled particles, which is biased and does not improve with ``N``.
      transition_mask: optional ``(T,)`` bool, ``False`` where step ``t``
        did not happen (an episode that ended, ``embrl_jax.ssm``): the
        particles and weights stay, ``o_{t+1}`` is ignored, the ancestors are
        the identity and the increment is 0. The result carries it, so the
        smoothers honour it too.

    Returns:
      ``ParticleFilterResult`` with ``particles (T+1, N, D)``, normalized
      ``log_weights (T+1, N)``, ``ancestors (T, N)``, ``log_likelihood ()``,
      ``log_likelihood_increments (T+1,)``, ``ess (T+1,)``,
      ``resampled (T,)``, ``gated (T+1,)``, ``num_gated ()`` and
      ``transition_means (T, N, D)`` (None unless kept).

    Raises:
      ValueError: naming the argument, on inconsistent shapes, an invalid
        covariance, ``num_particles < 1``, an unknown ``resampling``, an
        ``ess_threshold`` outside ``[0, 1]``, or an ``outlier_threshold``
        that is not ``None`` or a finite number ``> 0`` or comes with
        ``observation_log_prob`` (all at trace time).

    >>> import jax, jax.numpy as jnp
    >>> from embrl_jax import GaussianSSM, bootstrap_particle_filter
    >>> ssm = GaussianSSM(lambda s, a: 0.9 * s + a, lambda s: s, 0.1 * jnp.eye(1),
    ...                   jnp.eye(1), jnp.zeros(1), jnp.eye(1))
    >>> result = jax.jit(lambda k, o, a: bootstrap_particle_filter(k, ssm, o, a, 256))(
    ...     jax.random.key(0), jnp.ones((11, 1)), jnp.zeros((10, 1)))
    >>> result.particles.shape, result.ancestors.shape, result.log_likelihood.shape
    ((11, 256, 1), (10, 256), ())
    """
    num_particles = checks.positive_int("num_particles", num_particles)
    ess_threshold = _check_filter_options(resampling, ess_threshold, observation_log_prob)
    outlier_threshold = _check_outlier_threshold(outlier_threshold, observation_log_prob)
    keep_transition_means = checks.boolean("keep_transition_means", keep_transition_means)
    stop_gradient_resampling = checks.boolean("stop_gradient_resampling", stop_gradient_resampling)
    custom = observation_log_prob is not None
    check_trajectory(ssm, observations, actions, check_observation=not custom,
                     allow_infinite=outlier_threshold is not None)
    transition_mask = check_transition_mask(transition_mask, np.shape(actions)[0])
    dtype = _filter_dtype(ssm, observations, custom)
    ssm = _cast(ssm, dtype, custom)
    observations = jnp.asarray(observations, dtype) if not custom else jnp.asarray(observations)
    actions = jnp.asarray(actions)
    if custom:
        _check_log_prob_output(observation_log_prob, ssm.state_dim, dtype, observations[0])

    key_init, key_steps = jax.random.split(key)
    first = _pf_initial(key_init, ssm, observations[0], num_particles, observation_log_prob, outlier_threshold)
    step_keys = jax.random.split(key_steps, actions.shape[0])
    options = (resampling, ess_threshold, observation_log_prob, outlier_threshold, stop_gradient_resampling)

    def _step(belief: ParticleBelief, inputs):
        """Advances the weighted particles from t to t+1."""
        key_t, action, observation, happened = inputs
        out = _pf_step(key_t, ssm, belief, action, observation, *options)
        out = out if keep_transition_means else out._replace(transition_means=None)
        if happened is not None:
            out = where_step(happened, out, _no_step(belief, out.transition_means))
        return out.belief, out

    _, outs = jax.lax.scan(_step, first.belief, (step_keys, actions, observations[1:], transition_mask))
    increments = jnp.concatenate([first.log_likelihood[None], outs.log_likelihood])
    gated = jnp.concatenate([first.gated[None], outs.gated])
    return ParticleFilterResult(
        particles=jnp.concatenate([first.belief.particles[None], outs.belief.particles]),
        log_weights=jnp.concatenate([first.belief.log_weights[None], outs.belief.log_weights]),
        ancestors=outs.ancestors,
        log_likelihood=_total_log_likelihood(increments),
        log_likelihood_increments=increments,
        ess=jnp.concatenate([first.ess[None], outs.ess]),
        resampled=outs.resampled,
        gated=gated,
        num_gated=jnp.sum(gated, dtype=jnp.int32),
        transition_means=outs.transition_means if keep_transition_means else None,
        transition_mask=transition_mask,
    )


# ---------------------------------------------------------------------------
# Online filter


def _check_belief(ssm: GaussianSSM, belief: ParticleBelief) -> None:
    p_shape = tuple(np.shape(belief.particles))
    w_shape = tuple(np.shape(belief.log_weights))
    if len(p_shape) != 2 or p_shape[1] != ssm.state_dim or w_shape != p_shape[:1]:
        raise ValueError(
            f"belief must have particles (N, {ssm.state_dim}) and log_weights (N,), got particles "
            f"{p_shape} and log_weights {w_shape}"
        )


def _check_observation(ssm: GaussianSSM, observation, custom: bool, outlier_threshold: float | None) -> None:
    if custom:
        return
    if tuple(np.shape(observation)) != (ssm.obs_dim,):
        raise ValueError(f"observation must have shape ({ssm.obs_dim},), got {tuple(np.shape(observation))}")
    check_values("observation", observation, allow_infinite=outlier_threshold is not None)


def pf_init(
    key: jax.Array,
    ssm: GaussianSSM,
    observation: ArrayLike,
    num_particles: int,
    observation_log_prob: ObservationLogProb | None = None,
    outlier_threshold: float | None = None,
) -> ParticleBelief:
    """Belief at ``t = 0``: ``N`` prior draws weighted by ``p(o_0 | s)``.

    The offline filter's first step is this function (see the module
    docstring on keys).

    Args:
      key: PRNG key.
      ssm: the model.
      observation: ``(O,)`` with NaN entries unobserved (any array with
        ``observation_log_prob``).
      num_particles: ``N`` (static).
      observation_log_prob: optional custom observation log-density.
      outlier_threshold: ``None`` or the outlier gate's threshold (see
        ``bootstrap_particle_filter``); a gated ``o_0`` leaves the prior
        draws uniformly weighted.

    Returns:
      ``ParticleBelief(particles (N, D), log_weights (N,))``.
    """
    num_particles = checks.positive_int("num_particles", num_particles)
    _check_log_prob_arg(observation_log_prob)
    outlier_threshold = _check_outlier_threshold(outlier_threshold, observation_log_prob)
    custom = observation_log_prob is not None
    check_ssm(ssm, check_observation=not custom)
    _check_observation(ssm, observation, custom, outlier_threshold)
    dtype = _filter_dtype(ssm, observation, custom)
    ssm = _cast(ssm, dtype, custom)
    observation = jnp.asarray(observation, dtype) if not custom else jnp.asarray(observation)
    if custom:
        _check_log_prob_output(observation_log_prob, ssm.state_dim, dtype, observation)
    return _pf_initial(key, ssm, observation, num_particles, observation_log_prob, outlier_threshold).belief


def pf_step(
    key: jax.Array,
    ssm: GaussianSSM,
    belief: ParticleBelief,
    action: ArrayLike,
    observation: ArrayLike,
    resampling: str = "systematic",
    ess_threshold: float = 1.0,
    observation_log_prob: ObservationLogProb | None = None,
    outlier_threshold: float | None = None,
    stop_gradient_resampling: bool = True,
) -> ParticleBelief:
    """Advances a particle belief by one action and one observation.

    The same step as ``bootstrap_particle_filter``'s (resample if the ESS is
    below ``ess_threshold * N``, propagate through the transition, gate an
    outlier if asked, reweight by the observation density); with the filter's
    per-step keys and options the two agree.

    Args:
      key: PRNG key.
      ssm: the model.
      belief: the belief at ``t``.
      action: ``(A,)``, the action ``a_t`` leading to ``s_{t+1}``.
      observation: ``o_{t+1}``, ``(O,)`` with NaN entries unobserved (any
        array with ``observation_log_prob``).
      resampling: resampling scheme name.
      ess_threshold: static, in ``[0, 1]`` (see ``bootstrap_particle_filter``).
      observation_log_prob: optional custom observation log-density.
      outlier_threshold: ``None`` or the outlier gate's threshold (see
        ``bootstrap_particle_filter``); a gated step only resamples and
        propagates.
      stop_gradient_resampling: static (see ``bootstrap_particle_filter``).

    Returns:
      the belief at ``t + 1``.

    >>> import jax, jax.numpy as jnp
    >>> from embrl_jax import GaussianSSM, pf_init, pf_step
    >>> ssm = GaussianSSM(lambda s, a: s + a, lambda s: s, jnp.eye(1), jnp.eye(1),
    ...                   jnp.zeros(1), jnp.eye(1))
    >>> key_init, key_step = jax.random.split(jax.random.key(0))
    >>> belief = jax.jit(lambda k: pf_init(k, ssm, jnp.ones(1), 100))(key_init)
    >>> belief = jax.jit(lambda k, b: pf_step(k, ssm, b, jnp.ones(1), jnp.full(1, 2.0)))(key_step, belief)
    >>> belief.particles.shape, belief.log_weights.shape
    ((100, 1), (100,))
    """
    ess_threshold = _check_filter_options(resampling, ess_threshold, observation_log_prob)
    outlier_threshold = _check_outlier_threshold(outlier_threshold, observation_log_prob)
    custom = observation_log_prob is not None
    if len(np.shape(action)) != 1:
        raise ValueError(f"action must have shape (A,), got {tuple(np.shape(action))}")
    check_values("action", action, allow_nan=False)
    check_ssm(ssm, action_dim=np.shape(action)[0], check_observation=not custom)
    _check_belief(ssm, belief)
    _check_observation(ssm, observation, custom, outlier_threshold)
    dtype = _filter_dtype(ssm, observation, custom)
    ssm = _cast(ssm, dtype, custom)
    observation = jnp.asarray(observation, dtype) if not custom else jnp.asarray(observation)
    if custom:
        _check_log_prob_output(observation_log_prob, ssm.state_dim, dtype, observation)
    belief = ParticleBelief(jnp.asarray(belief.particles, dtype), jnp.asarray(belief.log_weights, dtype))
    stop_gradient_resampling = checks.boolean("stop_gradient_resampling", stop_gradient_resampling)
    options = (resampling, ess_threshold, observation_log_prob, outlier_threshold, stop_gradient_resampling)
    out = _pf_step(key, ssm, belief, jnp.asarray(action), observation, *options)
    return out.belief


def particle_moments(particles: ArrayLike, log_weights: ArrayLike) -> tuple[jax.Array, jax.Array]:
    """Weighted mean and covariance ``mu = sum_i w_i s^i``, ``Sigma = sum_i w_i (s^i - mu)(s^i - mu)^T``.

    Particles of weight zero are ignored even when they are not finite.

    Args:
      particles: ``(..., N, D)``.
      log_weights: ``(..., N)``, normalized or not.

    Returns:
      ``(mean (..., D), cov (..., D, D))``.
    """
    particles = jnp.asarray(particles)
    normalized, _ = resampling_lib.normalize_log_weights(log_weights)
    weights = jnp.exp(normalized).astype(particles.dtype)
    x = jnp.where(weights[..., None] > 0, particles, jnp.zeros_like(particles))
    mean = jnp.einsum("...n,...nd->...d", weights, x)
    centered = jnp.where(weights[..., None] > 0, x - mean[..., None, :], jnp.zeros_like(x))
    cov = jnp.einsum("...n,...nd,...ne->...de", weights, centered, centered)
    return mean, linalg.symmetrize(cov)


__all__ = [
    "ObservationLogProb",
    "ParticleBelief",
    "ParticleFilterResult",
    "bootstrap_particle_filter",
    "particle_moments",
    "pf_init",
    "pf_step",
]

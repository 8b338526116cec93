"""Every setting of a run, in one place: the method list, ``EMConfig``, ``PPOConfig`` and ``TrainConfig``.

The configs are frozen dataclasses (hashable, static under ``jit``),
validated on construction with a message that names the field. Each field is
documented once, in its class's ``Attributes:`` section, with the reason for
its default; the ``embrl`` command's flag help is read from there. Every
default is our choice (the paper publishes none of them); the measurements
behind several of them are in ``experiments/README.md``.

``EMConfig()`` is the model-learning module's plain defaults (the paper's
maximum-likelihood EM with a strict gate); a training run uses the named
presets ``TRAIN_EM`` and ``TRAIN_PPO``, which say where they differ and why.
``DreamerConfig`` lives with the DreamerV3 baseline (``embrl_jax.dreamer``).

Length: over 500 lines because every setting and the measurement behind
each non-obvious default live here, next to the field they justify; the
code is the four dataclasses and their checks.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

from embrl_jax import checks
from embrl_jax.dreamer.config import DreamerConfig

class MethodFacts(NamedTuple):
    """What the library needs to know of a method besides its code (``METHOD_FACTS``)."""

    kind: str  # its family, which embrl_jax.learners maps to a constructor: "embrl", "po", "tsr", "or",
    # "ror", "true-model" or "dreamerv3"
    estimator: str = "pf"  # the E-step's estimator (EMConfig.estimator) of TrainConfig.em_config
    prior: int | None = None  # the task's prior model the method uses, env.prior_ssm(prior)
    execution: str = "pf"  # the online filter its policy acts through by default ("pf" or "ekf")


METHOD_FACTS: dict[str, MethodFacts] = {
    "p-embrl": MethodFacts("embrl"),
    "ek-embrl": MethodFacts("embrl", estimator="ekf", execution="ekf"),
    "ek-embrl-1": MethodFacts("embrl", estimator="ekf", prior=1, execution="ekf"),
    "ek-embrl-2": MethodFacts("embrl", estimator="ekf", prior=2, execution="ekf"),
    "po-1": MethodFacts("po", prior=1, execution="ekf"),
    "po-2": MethodFacts("po", prior=2, execution="ekf"),
    "tsr": MethodFacts("tsr"),
    "or": MethodFacts("or"),
    "ror": MethodFacts("ror"),
    "true-model": MethodFacts("true-model"),
    "dreamerv3": MethodFacts("dreamerv3"),
}
"""Every method a ``TrainConfig`` can name -> its facts; the one place they are stated.

``embrl_jax.learners`` builds each method's implementation from its
``kind``; ``TrainConfig.em_config`` reads its ``estimator`` and ``prior``.
"""

METHODS = tuple(METHOD_FACTS)
"""Every method a ``TrainConfig`` can name (the keys of ``METHOD_FACTS``)."""

ESTIMATORS = ("pf", "ekf")
PARTICLE_SMOOTHERS = ("backward", "ancestors")
INFLATIONS = ("offset", "scale")
ENTROPY_ESTIMATORS = ("markov", "markov-plugin", "marginal")  # embrl_jax.elbo.particle_entropy
RESAMPLING = ("systematic", "stratified", "multinomial")
EXECUTION_FILTERS = ("default", "pf", "ekf")
POLICY_UPDATES = ("outer_step", "model_step")
PRIOR_METHODS = tuple(name for name, f in METHOD_FACTS.items() if f.kind == "embrl" and f.prior is not None)
"""The EMBRL methods whose first E-steps use a prior model (§V-F)."""
PRIOR_STEPS = 25
"""Model-learning steps whose first E-step per batch uses the prior model in ``ek-embrl-k`` when
``EMConfig.prior_steps`` is 0. Our choice: half of the default run's 50 model-learning steps, enough
for the network to fit the prior's states before its own take over (§V-F: "during the early stages
of training")."""


def _number(value) -> float | None:
    """``value`` as a float, or None if it is no number or NaN."""
    return float(value) if checks.is_number(value) and not math.isnan(float(value)) else None


def _positive(where: str, value, allow_inf: bool = False) -> None:
    x = _number(value)
    if x is None or x <= 0 or (x == math.inf and not allow_inf):
        raise ValueError(f"{where} must be positive{'' if allow_inf else ' and finite'}, got {value!r}")


def _nonnegative(where: str, value) -> None:
    x = _number(value)
    if x is None or x < 0 or x == math.inf:
        raise ValueError(f"{where} must be >= 0 and finite, got {value!r}")


def _unit(where: str, value) -> None:
    """A rate or fraction in ``(0, 1]``."""
    x = _number(value)
    if x is None or not 0.0 < x <= 1.0:
        raise ValueError(f"{where} must be in (0, 1], got {value!r}")


def _widths(where: str, value) -> None:
    if not isinstance(value, tuple) or not value or not all(checks.is_int(h) and h >= 1 for h in value):
        raise ValueError(f"{where} must be a non-empty tuple of positive ints, got {value!r}")


def _factors(where: str, value) -> None:
    """A non-empty tuple of positive, finite factors that holds 1.0 (the current value is a candidate)."""
    ok = isinstance(value, tuple) and value and all(_number(x) is not None and 0 < x < math.inf for x in value)
    if not ok:
        raise ValueError(f"{where} must be a non-empty tuple of positive, finite numbers, got {value!r}")
    if 1.0 not in value:
        raise ValueError(f"{where} must hold 1.0 (keeping the current value), got {value!r}")


@dataclasses.dataclass(frozen=True)
class EMConfig:
    """Model-learning settings (``embrl_jax.em``).

    Attributes:
      estimator: "pf" (P-EMBRL: bootstrap PF + particle smoother) or "ekf" (EK-EMBRL: EKF + RTS smoother).
      num_particles: PF particles N; 256 suffices for D <= 6 at R = I and keeps an E-step cheap on a CPU.
      num_smoothed: smoothed trajectories M per trajectory; 32 makes Q's Monte Carlo error small next to its gains.
      particle_smoother: "backward" (backward simulation, exact O(N M) kernel) or "ancestors" (ancestor tracing).
      resampling: PF resampling scheme ("systematic", "stratified", "multinomial"); systematic has the least variance.
      ess_threshold: the PF resamples when ESS < threshold * N; 1.0 (always) is the bootstrap filter of the paper.
      em_iterations: EM iterations per batch; 3, since the posterior moves little after the first E-steps.
      m_steps: gradient steps per EM iteration; 20 is a partial (generalized EM) M-step the gate rarely rejects.
      m_step_samples: smoothed trajectories per batch trajectory each particle M-step draws (None, or >= M: all M).
      learning_rate: Adam step of the dynamics network; 1e-3, as larger steps overshoot once Q_phi is small.
      noise_learning_rate: Adam step of chol_raw (log-std diagonal); 1e-3, faster settles no better under EM.
      weight_decay: AdamW decay of the dynamics network (MAP-EM); 0, the paper's maximum-likelihood EM.
      max_grad_norm: global-norm clip; 10 bounds the steps an early, poor posterior's residuals would give.
      hidden: hidden widths of the residual MLP; (64, 64) fits every task's dynamics.
      angle_features: the learned networks see the task's angle coordinates as (sin, cos); TRAIN_EM turns it on.
      init_noise: initial Q_phi diagonal; 0.01, ten times the tasks' noise, so early E-steps follow the data.
      min_noise: floor on the learned Q_phi diagonal (variance); keeps the filter's noise from collapsing (§VIII).
      known_noise: fix Q_phi to the task's transition covariance (Fig. 1f); False learns it, as the paper does.
      inflation: "offset" (Q_hat = Q_phi + d_k I) or "scale" (Q_hat = s_k Q_phi); the offset does not compound.
      noise_offset: the offset d_0; 1e-3, about the tasks' transition noise.
      noise_offset_decay: d_k = d_0 decay^k after k model-learning steps; 0.9 makes it negligible after ~40 steps.
      noise_scale: the scale s_0 of scale inflation, s_k = 1 + (s_0 - 1) decay^k; 4, the paper's order of magnitude.
      noise_scale_decay: the scale's decay per model-learning step; 0.98.
      noise_search: factors c tried on Q_phi at the start of each model-learning step; the one whose learned model
        gives the batch the highest filter log-likelihood is kept (an ECME step); must hold 1.0. None: off (paper).
      gate_updates: evidence-gated optimization (§V-B); off is plain EM.
      gate_tolerance: the gate's eps in nats per trajectory; 0, the strict gate of the paper.
      gate_steps: gate only during the first K model-learning steps; None gates always.
      gate_smoothing: evidence-gated smoothing (§V-C); off always uses the smoother.
      gate_smoothing_steps: select only during the first K model-learning steps; 10, as §V-C suggests.
      entropy_estimator: the particle E-step's H(q): "markov" (Gaussian Markov-chain fit, Wishart bias-corrected),
        "markov-plugin" (the same without the correction, the default before it) or "marginal" (paper's).
      prior_steps: the first E-step per batch uses the prior model during the first K model-learning steps (§V-F).
      reward_steps: Adam steps on the reward model per model-learning step, where the reward is learned.
      reward_learning_rate: their step size; 3e-3 fits the reward MLP within those 50 steps.
      outlier_threshold: the E-step's and the policy's filters' gate on the innovation's squared Mahalanobis distance, 25 say; None: off.

    How the gates read (our reading of points the paper leaves open): the
    first M-step after an E-step is accepted iff F(q', phi') - F(q, phi) >=
    -eps, (q, phi) the previous posteriors and parameters on this batch;
    later M-steps on the same q' iff Q(q', phi') - Q(q', phi) >= -eps (the
    entropy is fixed); the first EM iteration of a batch has no previous F,
    so its first M-step is gated on Q. Both compare batch means of the
    per-trajectory values.
    """

    estimator: str = "pf"
    num_particles: int = 256
    num_smoothed: int = 32
    particle_smoother: str = "backward"
    resampling: str = "systematic"
    ess_threshold: float = 1.0
    em_iterations: int = 3
    m_steps: int = 20
    m_step_samples: int | None = None
    learning_rate: float = 1e-3
    noise_learning_rate: float = 1e-3
    weight_decay: float = 0.0
    max_grad_norm: float = 10.0
    hidden: tuple[int, ...] = (64, 64)
    angle_features: bool = False
    init_noise: float = 0.01
    min_noise: float = 1e-6
    known_noise: bool = False
    inflation: str = "offset"
    noise_offset: float = 1e-3
    noise_offset_decay: float = 0.9
    noise_scale: float = 4.0
    noise_scale_decay: float = 0.98
    noise_search: tuple[float, ...] | None = None
    gate_updates: bool = True
    gate_tolerance: float = 0.0
    gate_steps: int | None = None
    gate_smoothing: bool = True
    gate_smoothing_steps: int | None = 10
    entropy_estimator: str = "markov"
    prior_steps: int = 0
    reward_steps: int = 50
    reward_learning_rate: float = 3e-3
    outlier_threshold: float | None = None

    def __post_init__(self):
        for name, allowed in (
            ("estimator", ESTIMATORS),
            ("particle_smoother", PARTICLE_SMOOTHERS),
            ("inflation", INFLATIONS),
            ("entropy_estimator", ENTROPY_ESTIMATORS),
            ("resampling", RESAMPLING),
        ):
            checks.choice(f"EMConfig.{name}", getattr(self, name), allowed)
        for name in ("known_noise", "gate_updates", "gate_smoothing", "angle_features"):
            checks.boolean(f"EMConfig.{name}", getattr(self, name))
        for name in ("num_particles", "num_smoothed", "em_iterations", "m_steps"):
            checks.positive_int(f"EMConfig.{name}", getattr(self, name))
        for name in ("reward_steps", "prior_steps"):
            checks.int_at_least(f"EMConfig.{name}", getattr(self, name), 0)
        if self.m_step_samples is not None:
            checks.positive_int("EMConfig.m_step_samples", self.m_step_samples)
        for name in ("gate_steps", "gate_smoothing_steps"):
            if getattr(self, name) is not None:
                checks.int_at_least(f"EMConfig.{name}", getattr(self, name), 0)
        for name in ("learning_rate", "noise_learning_rate", "max_grad_norm", "init_noise", "min_noise",
                     "reward_learning_rate"):
            _positive(f"EMConfig.{name}", getattr(self, name))
        for name in ("weight_decay", "noise_offset", "gate_tolerance"):
            _nonnegative(f"EMConfig.{name}", getattr(self, name))
        for name in ("ess_threshold", "noise_offset_decay", "noise_scale_decay"):
            _unit(f"EMConfig.{name}", getattr(self, name))
        if _number(self.noise_scale) is None or not 1.0 <= self.noise_scale < math.inf:
            raise ValueError(f"EMConfig.noise_scale must be >= 1 and finite, got {self.noise_scale!r}")
        _widths("EMConfig.hidden", self.hidden)
        checks.optional_positive_number("EMConfig.outlier_threshold", self.outlier_threshold)
        if self.noise_search is not None:
            _factors("EMConfig.noise_search", self.noise_search)

    @property
    def subsamples(self) -> bool:
        """Whether the M-steps draw subsets of the smoothed trajectories (the particle E-step's only)."""
        return self.estimator == "pf" and self.m_step_samples is not None and self.m_step_samples < self.num_smoothed


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO settings (``embrl_jax.ppo``), tuned to learn small continuous-control tasks in a few 100k model steps.

    Attributes:
      num_envs: parallel episodes; model steps are cheap, so 64 gives low-variance gradients.
      rollout_length: steps per rollout; with auto-reset 64 need not divide the horizon.
      num_updates: rollouts + SGD phases per ppo_train call; 100 is 409,600 steps at the defaults.
      num_epochs: passes over each rollout; more than 4 overfits the stale advantages.
      num_minibatches: minibatches per epoch; 16 gives 256-sample minibatches, 64 gradient steps per rollout.
      learning_rate: Adam step size; 2e-3, as 3e-4 learns too slowly with few steps and a decaying rate.
      anneal_lr: linear decay of the rate over each call, which settles the policy at the end.
      gamma: discount; 0.99 is an effective horizon of ~100 steps, the tasks' horizons.
      gae_lambda: GAE's lambda; 0.95, the usual bias/variance trade-off.
      clip_eps: PPO's trust region on the probability ratio; 0.2.
      value_clip_eps: value clip in return units (inf: none); 10, as 0.2 freezes a critic of O(10-100) returns.
      vf_coef: value loss weight; 0.5 sets the critic's share of the clipped gradient norm.
      ent_coef: entropy bonus; 0, since the learned log-std explores on its own in continuous control.
      action_bound_coef: weight of the penalty on the policy mean beyond the action box (ppo.action_bound_loss); 0: off.
      max_grad_norm: global-norm clip; 0.5 guards against outlier returns in a learned model.
      hidden_sizes: tanh MLP widths of policy and critic; (64, 64) suffices for low-dimensional states.
      init_log_std: initial log-std; -0.5 (std ~0.6) explores [-1, 1] actions without saturating the clip.
      min_log_std: floor on the policy's log-std, kept by projecting after every gradient step (None: off); a policy
        whose exploration collapses early stops improving even in an accurate model.
      angle_features: the policy and critic see the angle coordinates of their input as (sin, cos); TRAIN_PPO turns it on.
      normalize_observations: running standardization of inputs; off, as task states are O(1) and heavy-tailed.
      normalize_advantages: per-minibatch standardization, which makes the rate independent of reward scale.
    """

    num_envs: int = 64
    rollout_length: int = 64
    num_updates: int = 100
    num_epochs: int = 4
    num_minibatches: int = 16
    learning_rate: float = 2e-3
    anneal_lr: bool = True
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    value_clip_eps: float = 10.0
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    action_bound_coef: float = 0.0
    max_grad_norm: float = 0.5
    hidden_sizes: tuple[int, ...] = (64, 64)
    init_log_std: float = -0.5
    min_log_std: float | None = None
    angle_features: bool = False
    normalize_observations: bool = False
    normalize_advantages: bool = True

    def __post_init__(self):
        for name in ("num_envs", "rollout_length", "num_updates", "num_epochs", "num_minibatches"):
            checks.positive_int(f"PPOConfig.{name}", getattr(self, name))
        for name in ("learning_rate", "clip_eps", "max_grad_norm"):
            _positive(f"PPOConfig.{name}", getattr(self, name))
        _positive("PPOConfig.value_clip_eps", self.value_clip_eps, allow_inf=True)
        for name in ("gamma", "gae_lambda"):
            checks.number_in(f"PPOConfig.{name}", getattr(self, name), 0.0, 1.0)
        for name in ("vf_coef", "ent_coef", "action_bound_coef"):
            _nonnegative(f"PPOConfig.{name}", getattr(self, name))
        checks.number_in("PPOConfig.init_log_std", self.init_log_std, -math.inf, math.inf, True, True)
        if self.min_log_std is not None:
            checks.number_in("PPOConfig.min_log_std", self.min_log_std, -math.inf, math.inf, True, True)
            if self.min_log_std > self.init_log_std:
                raise ValueError(f"PPOConfig.min_log_std ({self.min_log_std}) must be <= init_log_std "
                                 f"({self.init_log_std})")
        for name in ("anneal_lr", "angle_features", "normalize_observations", "normalize_advantages"):
            checks.boolean(f"PPOConfig.{name}", getattr(self, name))
        _widths("PPOConfig.hidden_sizes", self.hidden_sizes)
        if self.batch_size % self.num_minibatches:
            raise ValueError(
                f"PPOConfig.num_minibatches ({self.num_minibatches}) must divide num_envs * rollout_length "
                f"= {self.batch_size}"
            )

    @property
    def batch_size(self) -> int:
        """Transitions per rollout, ``num_envs * rollout_length``."""
        return self.num_envs * self.rollout_length

    @property
    def minibatch_size(self) -> int:
        """Transitions per gradient step."""
        return self.batch_size // self.num_minibatches

    @property
    def total_steps(self) -> int:
        """MDP steps taken by one ``ppo_train`` call."""
        return self.batch_size * self.num_updates


TRAIN_EM = EMConfig(gate_tolerance=1.0, m_step_samples=8, angle_features=True, noise_search=(0.5, 1.0, 2.0))
"""``TrainConfig().em``: ``EMConfig()`` with four changes for training runs, the same for every method.

- ``gate_tolerance=1.0`` nat per trajectory: Adam's steps oscillate by about
  that much near a fit, and a strict gate rejects them and stalls learning
  (§V-B suggests such a tolerance);
- ``m_step_samples=8``: each particle M-step's gradient and gate use 8 of
  the 32 smoothed trajectories per batch trajectory (a fresh draw per update,
  both Q values of the gate on the same draw). On pendulum it made a P-EMBRL
  model-learning step 3.6x cheaper at the same held-out one-step error
  (0.0415 ± 0.0070 against 0.0405 ± 0.0061 with all 32, 3 seeds;
  ``python -m experiments.m_step_samples``). EK-EMBRL's closed-form Q and
  the regression learners are unaffected.
- ``angle_features=True``: every learned network (the dynamics MLP, OR's
  observation model, ROR's LSTM and head) sees the task's angle coordinates
  as ``(sin, cos)``; with ``TRAIN_PPO``'s ``angle_features`` the policy and
  critic do too. The tasks' headings and joint angles are unwrapped, and a
  policy that turns keeps driving them out of the range the networks were
  fit on. Measured with ``TRAIN_PPO.angle_features`` on (5 seeds, seeds
  ``split(key(0), 5)``, the old default's Fig. 1 runs as the reference):
  on two_link_arm TSR's final returns went from -17.0, -34.4, -40.8, -10.8,
  -10.5 to -10.7, -10.5, -9.2, -10.8, -10.2, its held-out one-step error at
  step 10 to 0.0011 on every seed (the old seeds 1 and 2 grew to 0.04 and
  0.14 on fresh data as their arms left the fitted angles); on diff_drive
  EK-EMBRL with the model's embedding alone gave -36, -85, -51, -107, -41
  (one seed still spinning in place), with the policy's alone -77, -88, -46,
  -66, -35, with both -64, -66, -68, -87, -60, and with neither (the old
  default) -109, -90, -46, -69, -115. The paper's plain MLP is
  ``EMConfig()``'s default, or ``--set em.angle_features=false``.
- ``noise_search=(0.5, 1.0, 2.0)``: at the start of each model-learning
  step an ECME step (``em.searched_noise``) keeps whichever of ``Q_phi / 2``,
  ``Q_phi`` and ``2 Q_phi`` gives the batch the highest filter
  log-likelihood. Only the EMBRL methods have an E-step, so TSR, OR and ROR
  are unchanged. Why: EM moves ``Q_phi`` a few per cent per iteration when
  the observations are much noisier than the dynamics, so P-EMBRL's model
  trained for most of a run with a noise several times the truth, and its
  policy lagged TSR's by about three outer steps (Fig. 1 b-d at the former
  default: P-EMBRL's held-out one-step error at outer step 1 was 3-8x
  TSR's). Measured on diff_drive, P-EMBRL, 3 seeds (``embrl train --env
  diff_drive --seeds 3 [--em-noise-search none]``, ``metrics.csv``'s
  ``noise_variance`` and ``heldout_model_error``): without the search the mean
  ``Q_phi`` diagonal was 0.011-0.012 after outer step 1, 0.007-0.010 after
  step 3 and 0.0020-0.0025 after step 10 (the task's is 0.001), the held-out
  one-step error 0.008-0.016 after step 1, 0.002-0.004 after step 4 and
  0.0012-0.0015 after step 10; with it ``Q_phi`` was 0.0010-0.0043 after
  step 1 and 0.0006-0.0016 after step 4, the held-out error 0.0023-0.0038,
  0.0011-0.0012 and 0.0010-0.0012 (TSR's 0.0010). Selected by the model's
  likelihood, not by returns (final returns -35.1, -36.6, -57.8 against
  -33.3, -61.5, -46.5 without; TSR's mean -34). Its cost: three filter
  passes per batch and model-learning step; a 5-seed P-EMBRL pendulum run
  (``embrl train --seeds 5 --compilation-cache none``) took 314 s with it and
  283 s without (+11%), one right after the other on the same 2-core
  machine. ``None`` is the paper's EM.

No weight decay (``weight_decay=0``, the paper's maximum-likelihood
M-step). A decay of 3 on the dynamics network was the default until every
Fig. 1 panel had run both ways (5 seeds each): the decay helped EK-EMBRL on
nonlinear_nav and diff_drive (on diff_drive 3 of 5 seeds reached TSR's
return with it, 1 without) and ROR on pendulum to lidar_nav, but not
P-EMBRL, whose final returns without it were level on pendulum and higher
on the four other panels, and with it P-EMBRL's claim of the paper (at
least 0.8 of TSR, above OR and ROR) held on 2 of its 4 tasks instead of 4;
on the occluded cart-pole it broke TSR with the known Q. No value favours
every method, so the paper's recipe is the default and ``weight_decay=3``
an option (``experiments/README.md``, "Weight decay").
"""

TRAIN_PPO = PPOConfig(num_updates=20, angle_features=True)
"""``TrainConfig().ppo``: 20 updates (82k model steps) per outer step, warm-started, so that 10 outer
steps give PPO about as many updates as it needs on the true pendulum; and the policy and critic see
the angle coordinates of their input as ``(sin, cos)`` (``angle_features``).

Why the angles: a policy of the raw, unwrapped heading that starts turning in place (the first
outer step's model, fit to 8 random episodes, can make that look good) drives the heading to tens
of radians, where its tanh MLP saturates to the same output, so it keeps turning whatever the model
now says. This was the old default's "PPO stalls in an accurate model" failure: lidar_nav TSR seed 4
and diff_drive EK-EMBRL seeds 0 and 4 turned in place at full wheel speed for the whole run (their
evaluation actions were at a bound 97-100% of the time, return at the stand-still level). With the
embedding, lidar_nav TSR's five seeds ended at -111, -116, -113, -121, -135 (before: -146, -123,
-120, -116, -183) and no diff_drive EK-EMBRL seed turned in place (the numbers are at
``TRAIN_EM``). ``--set ppo.angle_features=false`` is the plain MLP.

``action_bound_coef`` stays 0: a penalty of 1 on the mean beyond the action box kept the means in
it but freed neither the lidar_nav seed nor the two diff_drive seeds above (same seeds, without the
angle embedding), so it is an option, not a default.
"""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Settings of one run of Algorithm 1 (``embrl_jax.train``), sized for a CPU.

    Attributes:
      method: a name in METHODS (p-embrl, ek-embrl, ek-embrl-1/2, po-1/2, tsr, or, ror, true-model, dreamerv3).
      num_outer_steps: outer iterations of Algorithm 1; 10 learns pendulum with every state-space method.
      trajectories_per_step: real episodes collected per outer step; 8, so 10 outer steps see 80 episodes.
      buffer_capacity: trajectories kept, oldest overwritten; 128 holds every episode a default run collects.
      batch_size: trajectories per model-learning batch; 16 keeps a P-EMBRL E-step cheap.
      model_steps: model-learning steps per outer step; 5, so the model keeps up with the new data.
      exploration_cov: variance of the action noise while collecting; 0.2, the paper's.
      eval_episodes: deterministic episodes per evaluation; 8 gives a usable mean at little cost.
      execution_particles: particles of the online PF the policy runs through; 256, as the E-step's.
      execution_filter: the policy's online filter: "default" (the method's own), "pf" or "ekf" (Fig. 1f's TSR).
      policy_updates: where PPO runs: "model_step" (after each model step, Algorithm 1 line 16) or "outer_step".
      em: model-learning settings, TRAIN_EM by default (its estimator and prior steps follow the method).
      ppo: PPO settings per outer step (warm-started each time), TRAIN_PPO by default.
      dreamer: DreamerV3's settings (method dreamerv3); the real-data budget fields are this config's.

    The methods: "ek-embrl-k" is EK-EMBRL whose first E-step per batch uses
    the task's ``prior_ssm(k)`` during the first ``em.prior_steps``
    model-learning steps (``PRIOR_STEPS`` when that is 0); "po-k" learns
    nothing: its policy trains in ``prior_ssm(k)``'s MDP and runs through an
    EKF on it; "true-model" uses the task's true model, an upper reference;
    "dreamerv3" brings its own loop. The default execution filter is a PF
    for p-embrl, tsr and true-model and an EKF for the EK-EMBRL and PO
    methods; methods that act on observations (or, ror, dreamerv3) take only
    "default". ``policy_updates="model_step"`` runs ``ppo.num_updates /
    model_steps`` updates after each model-learning step, the same total as
    one call of ``ppo.num_updates`` after all of them (``"outer_step"``).
    The paper's placement is the default: on pendulum (5 seeds, ``python -m
    experiments.compare --set policy_updates=...``) it gave TSR 87.7 ± 8.6
    and P-EMBRL 81.9 ± 9.4 against 83.9 ± 16.9 and 76.5 ± 18.3 with one PPO
    call per outer step, at the same P-EMBRL wall time (886 s against 883 s;
    TSR's 162 s against 89 s).
    """

    method: str = "p-embrl"
    num_outer_steps: int = 10
    trajectories_per_step: int = 8
    buffer_capacity: int = 128
    batch_size: int = 16
    model_steps: int = 5
    exploration_cov: float = 0.2
    eval_episodes: int = 8
    execution_particles: int = 256
    execution_filter: str = "default"
    policy_updates: str = "model_step"
    em: EMConfig = TRAIN_EM
    ppo: PPOConfig = TRAIN_PPO
    dreamer: DreamerConfig = dataclasses.field(default_factory=DreamerConfig)

    def __post_init__(self):
        checks.choice("TrainConfig.method", self.method, METHODS)
        for name in (
            "num_outer_steps",
            "trajectories_per_step",
            "buffer_capacity",
            "batch_size",
            "model_steps",
            "eval_episodes",
            "execution_particles",
        ):
            checks.positive_int(f"TrainConfig.{name}", getattr(self, name))
        _nonnegative("TrainConfig.exploration_cov", self.exploration_cov)
        if self.batch_size > self.buffer_capacity:
            raise ValueError(
                f"TrainConfig.batch_size ({self.batch_size}) must not exceed buffer_capacity ({self.buffer_capacity})"
            )
        checks.choice("TrainConfig.execution_filter", self.execution_filter, EXECUTION_FILTERS)
        checks.choice("TrainConfig.policy_updates", self.policy_updates, POLICY_UPDATES)
        for name, cls in (("em", EMConfig), ("ppo", PPOConfig), ("dreamer", DreamerConfig)):
            if not isinstance(getattr(self, name), cls):
                article = "an" if cls.__name__[0] in "AEIOU" else "a"
                raise ValueError(f"TrainConfig.{name} must be {article} {cls.__name__}, got {type(getattr(self, name)).__name__}")
        if self.policy_updates == "model_step" and self.ppo.num_updates % self.model_steps:
            raise ValueError(
                f"TrainConfig.policy_updates='model_step' splits ppo.num_updates ({self.ppo.num_updates}) over "
                f"model_steps ({self.model_steps}): it must divide evenly"
            )
        if self.em.prior_steps > 0 and self.method not in PRIOR_METHODS:
            raise ValueError(
                f"EMConfig.prior_steps > 0 needs a method with a prior model {PRIOR_METHODS}, got {self.method!r}"
            )

    @property
    def em_config(self) -> EMConfig:
        """The model-learning settings the method implies: its estimator, and its prior steps."""
        estimator = METHOD_FACTS[self.method].estimator
        prior_steps = self.em.prior_steps or (PRIOR_STEPS if self.method in PRIOR_METHODS else 0)
        return dataclasses.replace(self.em, estimator=estimator, prior_steps=prior_steps)


__all__ = ["METHODS", "METHOD_FACTS", "PRIOR_STEPS", "MethodFacts", "TRAIN_EM", "TRAIN_PPO", "EMConfig", "PPOConfig", "TrainConfig"]

"""EMBRL model learning: E-step, evidence gating, M-step (paper §IV-VI, Algorithm 1 lines 7-15).

One concept per module: ``fit`` (the model's state, initialization,
optimizer and noise), ``estep``, ``mstep``, ``step`` (the model-learning step
below) and ``reward`` (the reward model); this package re-exports their
public names.

One *model-learning step* takes a batch of B trajectories and runs up to
``em_iterations`` EM iterations on it::

    for i in EM iterations:                       # while the batch is active
        E-step: filter (and smoother) with the inflated noise Q_hat (§V-A);
                per trajectory, keep the posterior (filtered or smoothed)
                with the higher ELBO under the learned Q_phi (§V-C)
        for j in M-steps:                         # while this iteration is active
            phi' = optax step on -Q(q', phi)       # q' this iteration's posterior
            j == 0: accept iff F(q', phi') - F(q, phi) >= -eps (§V-B), (q, phi)
                    the previous iteration's posterior and final parameters
            j > 0:  accept iff Q(q', phi') - Q(q', phi) >= -eps (H(q') is fixed)
            on rejection: j == 0 (right after an E-step) ends the batch;
                          j > 0 (after accepted updates) goes to the next E-step

``gated_update`` (one step, ``MStepState`` -> ``MStepState, MStepInfo``) and
``gated_m_steps`` (the loop on one posterior) are the M-step; the EM
iterations are a scan over them. All of it is masked ``lax.scan``/``lax.cond``
(no Python control flow on traced values), so a step jit-compiles once and
vmaps over seeds (``jax.vmap``).

Our reading of two points the paper leaves open, both documented in
``EMConfig``: gating compares batch means of the per-trajectory ``F`` and
``Q`` (nats per trajectory), and "the first EM iteration on each batch is
always performed" means the first E-step and the first gated M-step always
run; with no previous F on the batch that M-step is gated on Q (a rejection
then leaves the model unchanged and ends the batch).

Faults (not in the paper): with ``EMConfig.outlier_threshold`` the E-step's
filters gate outlying observations, and ``Q`` treats a gated observation as
missing (``EMInfo.num_gated``). A trajectory whose posterior or ELBO is not
finite is left out of every batch mean of the iteration (``EMInfo.num_dropped``)
instead of making them NaN; since the valid set can change between E-steps,
the F gate then compares means over different trajectories. No step writes a
non-finite parameter: such a candidate is rejected, gated or not
(``EMInfo.num_non_finite``); the regression steps drop trajectories with an
``inf`` and take an optimizer step only where it stays finite.

Also here: prior-assisted E-steps (§V-F) and reward-model learning on
posterior means. The baselines' regression step (TSR on true states, OR on
observations) on the same model class and optimizer is
``embrl_jax.learners.regression.regression_step``; the one-step error of a
learned model is ``embrl_jax.metrics.one_step_error``.
"""

from embrl_jax.config import EMConfig
from embrl_jax.em.estep import (
    EStep,
    EStepOut,
    ParticlePosterior,
    e_step,
    expected_log_joint,
    make_e_step,
    scored_observations,
)
from embrl_jax.em.fit import (
    Batch,
    EMState,
    all_finite,
    dynamics_optimizer,
    em_init,
    em_init_parametric,
    filter_noise,
    finite_trajectories,
    keep_finite,
    model_angle_dims,
    noise_floor,
)
from embrl_jax.em.mstep import MStepInfo, MStepState, gated_m_steps, gated_update
from embrl_jax.em.reward import faulty_trajectories, fit_reward, transition_rows
from embrl_jax.em.step import EMInfo, batch_log_likelihood, model_learning_step, searched_noise, subsample_posterior

__all__ = [
    "Batch",
    "EMConfig",
    "EMInfo",
    "EMState",
    "EStep",
    "EStepOut",
    "MStepInfo",
    "MStepState",
    "ParticlePosterior",
    "all_finite",
    "batch_log_likelihood",
    "dynamics_optimizer",
    "e_step",
    "em_init",
    "em_init_parametric",
    "expected_log_joint",
    "faulty_trajectories",
    "filter_noise",
    "finite_trajectories",
    "fit_reward",
    "gated_m_steps",
    "gated_update",
    "keep_finite",
    "make_e_step",
    "model_angle_dims",
    "model_learning_step",
    "noise_floor",
    "scored_observations",
    "searched_noise",
    "subsample_posterior",
    "transition_rows",
]

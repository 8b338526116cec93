"""How good a model each learner gets from random-action data, step by step.

    python -m experiments.model_error [--env diff_drive] [--method ek-embrl] [--steps 40]
        [--trajectories 32] [--batch 16] [--weight-decay 3] [--every 5] [--angle-features]

Samples ``--trajectories`` random-action training trajectories (seed 0) and
as many held-out ones (seed 99), runs ``--steps`` model-learning steps on
random batches as one jitted ``lax.scan``, and prints the one-step error of
the learned mean map against the noise-free true transition on the held-out
states every ``--every`` steps, then the learned ``Q_phi`` diagonal and the
EKF log-likelihood per trajectory of the training and held-out data under the
learned model and under the true model.

Methods: ``ek-embrl``, ``p-embrl``, ``tsr``, ``or`` (as in ``train.py``) and
``oracle``: EK-EMBRL's M-step on E-steps run with the *true* model (one E-step
per batch through ``prior_ssm``), which separates the M-step from the
posterior EM feeds it.

What we measured on diff_drive (2 CPU cores; 32 trajectories, batches of 16,
``EMConfig(gate_tolerance=1)`` otherwise default):

- ``--method ek-embrl --weight-decay 3 --steps 40``: error 9.3e-4 at step 5,
  2.3e-4 at step 40; Q_phi 3e-3 (true 1e-3); training log-likelihood -46.5
  against the true model's -45.6, so EM stops short of the true model.
- ``--weight-decay 0``: 1.8e-3 at step 5, rising to 8.7e-3 at step 40; the
  training log-likelihood passes the true model's (-41.2) and the held-out
  one falls to -65.3 (true model -48.3): overfitting through the states.
- ``--method tsr --weight-decay 3``: 3.2e-5 after 40 steps; without
  weight decay 1.3e-4 at 20 steps and 2.1e-4 at 40 (TSR overfits too).
- ``--method oracle --weight-decay 3 --steps 30``: 2.1e-5, TSR's level: the
  M-step is not what limits EK-EMBRL, its own posteriors are.
- ``--batch 32 --steps 150``: best 1.4e-4 near step 100, then rising again.
- ``--trajectories 96 --steps 60``: the same plateau, 2.6e-4 (TSR 4.0e-5);
  with ``--weight-decay 0`` 1.4e-3, training log-likelihood -47.03 against
  the true model's -47.08 but held-out -52.37 against -47.38: three times the
  data does not stop the overfitting.
- Without effect on the ~2.5e-4 plateau: 10 EM iterations per batch, 100
  M-steps per iteration, learning rate 3e-4 or 3e-3, hidden (32, 32), weight
  decay 10, starting Q_phi at the true noise. Worse: a fixed noise offset
  (``noise_offset_decay 1``) and the scale inflation, which compounds.
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import envs
from embrl_jax import em, metrics, models
from embrl_jax.filters.kalman import extended_kalman_filter
from embrl_jax.rollout import random_rollouts
from embrl_jax.learners import regression
from experiments import positive_int

METHODS = ("ek-embrl", "p-embrl", "tsr", "or", "oracle")


def sample(env, num: int, seed: int):
    """``num`` uniformly-random-action trajectories of ``env``."""
    return jax.jit(random_rollouts, static_argnums=(0, 2))(env, jax.random.key(seed), num)


def learn(env, method: str, config: em.EMConfig, train, test, clean, steps: int, batch_size: int):
    """``steps`` model-learning steps; returns ``(EMState, errors (steps,), q_diag (steps, D))``."""
    num = train.actions.shape[0]
    prior = env.true_ssm() if method == "oracle" else None
    state_dim = env.obs_dim if method == "or" else env.state_dim

    def _step(state, key):
        """One model-learning step on a random batch, then the held-out error."""
        key_batch, key_step = jax.random.split(key)
        idx = jax.random.choice(key_batch, num, (batch_size,), replace=False)
        if method in ("tsr", "or"):
            inputs = train.states if method == "tsr" else train.observations
            state, info = regression.regression_step(key_step, state, inputs[idx], train.actions[idx], train.rewards[idx], config, False)
        else:
            batch = em.Batch(train.observations[idx], train.actions[idx], train.rewards[idx])
            state, info = em.model_learning_step(key_step, state, batch, env, config, prior_ssm=prior)
        return state, (metrics.one_step_error(state.dynamics, test.states, test.actions, clean), info.q_diag)

    @jax.jit
    def run(key):
        state = em.em_init(jax.random.key(1), env, config, state_dim=state_dim)
        return jax.lax.scan(_step, state, jax.random.split(key, steps))

    state, (errors, q_diag) = run(jax.random.key(1))
    return state, np.asarray(errors), np.asarray(q_diag)


def log_likelihood(ssm, data) -> float:
    """Mean EKF log-likelihood per trajectory."""
    values = jax.jit(jax.vmap(lambda o, a: extended_kalman_filter(ssm, o, a).log_likelihood))(data.observations, data.actions)
    return float(jnp.mean(values))


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="diff_drive")
    parser.add_argument("--method", default="ek-embrl", choices=METHODS)
    parser.add_argument("--steps", type=positive_int, default=40)
    parser.add_argument("--trajectories", type=positive_int, default=32)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--weight-decay", type=float, default=3.0)
    parser.add_argument("--every", type=positive_int, default=5)
    parser.add_argument("--angle-features", action="store_true", help="EMConfig.angle_features: angles as (sin, cos)")
    args = parser.parse_args()
    if args.weight_decay < 0:
        parser.error(f"--weight-decay must be >= 0, got {args.weight_decay}")
    if not 0 < args.batch <= args.trajectories:
        parser.error(f"--batch must be in [1, --trajectories = {args.trajectories}], got {args.batch}")
    try:
        env = envs.make(args.env)
    except ValueError as error:
        parser.error(str(error))
    if args.method == "or" and env.obs_dim != env.state_dim:
        parser.error(f"--method or needs observations the size of the state; {args.env}'s are not")
    estimator = "pf" if args.method == "p-embrl" else "ekf"
    config = em.EMConfig(estimator=estimator, gate_tolerance=1.0, weight_decay=args.weight_decay,
                         angle_features=args.angle_features)
    if args.method == "oracle":
        config = dataclasses.replace(config, prior_steps=10**9, em_iterations=1, m_steps=60)
    train, test = sample(env, args.trajectories, 0), sample(env, args.trajectories, 99)
    clean = jax.vmap(jax.vmap(env.true_ssm().transition_fn))(test.states[:, :-1], test.actions)
    state, errors, q_diag = learn(env, args.method, config, train, test, clean, args.steps, args.batch)
    print(f"{args.method} on {args.env}: {args.trajectories} trajectories, batches of {args.batch}, "
          f"weight decay {args.weight_decay}, angle features {args.angle_features}")
    for step in range(args.every, args.steps + 1, args.every):
        print(f"step {step:4d}  held-out one-step error {errors[step - 1]:.2e}")
    print("learned Q_phi diagonal", np.array2string(q_diag[-1], precision=5))
    print("true Q diagonal       ", np.array2string(np.diagonal(np.asarray(env.true_ssm().transition_cov)), precision=5))
    if args.method != "or":
        learned = models.dynamics_ssm(state.dynamics, env)
        for name, data in (("training", train), ("held-out", test)):
            print(
                f"{name} log-likelihood per trajectory: learned {log_likelihood(learned, data):.2f},"
                f" true model {log_likelihood(env.true_ssm(), data):.2f}"
            )


if __name__ == "__main__":
    main()

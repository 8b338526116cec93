"""How close to TSR a model learned from observations can get on diff_drive.

    python -m experiments.efficiency [--trajectories 32] [--datasets 8]
        [--transition-noise 1e-3] [--fit-steps 3000] [--seed 7]

TSR regresses on the true states; every other learner sees only noisy
observations, so its model is worse by however much information the
observation noise destroys. This experiment measures that loss for the best
possible learner from observations on a model class where it can be
computed: the true ``diff_drive`` kinematics with their two constants
(``max_wheel_speed`` and ``wheel_base``) unknown.

For each of ``--datasets`` data sets of ``--trajectories`` random-action
trajectories (and as many held-out ones), it fits the two constants (log
scale, Adam, full batch) twice, from the same start:

- TSR: the one-step squared error on the true states;
- ML: the EKF log-likelihood of the observations, with the true ``Q``, ``R``
  and initial state. Maximum likelihood is asymptotically efficient, so no
  estimator from the observations does much better.

It prints the held-out one-step error of each fit against the noise-free
transition (the metric of ``experiments.model_error`` and
``tests/em/test_em_tasks.py``) and the ratio ML / TSR.

A neural network is not this two-parameter model: its error also has
approximation and optimization parts, which the noise does not scale. The
ratio is a reference point for a learner whose error is dominated by the
noise in its data, as TSR's network is on diff_drive (3e-5 with weight
decay 3, well below the transition noise 1e-3).

What we measured (2 CPU cores):

- ``--transition-noise 1e-3`` (the task's default; ``R = 0.1 I``): TSR
  3.9e-7, ML 5.0e-6, ratio 12.8 (median per data set 7.5). EK-EMBRL's network
  is 7-9x TSR's (``experiments.model_error``), inside this range.
- ``--transition-noise 1e-2``: TSR 3.5e-6, ML 1.3e-5, ratio 3.7 (median 4.4).

So on diff_drive "within 2x of TSR's error against the noise-free
transition" is more than maximum likelihood with the true model class
achieves. Against the true next states (noise included) EK-EMBRL's model is
within 1.4x of TSR's (tests/em/test_em_tasks.py).
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
import optax

import envs
from envs import body_velocity_step
from envs.diff_drive import wheel_kinematics
from embrl_jax.filters.kalman import extended_kalman_filter
from embrl_jax.rollout import random_rollouts
from experiments import positive_int


def kinematics(env, log_constants: jax.Array, state: jax.Array, action: jax.Array) -> jax.Array:
    """``diff_drive``'s noise-free transition with ``exp(log_constants) = (max_wheel_speed, wheel_base)``."""
    speed, turn_rate = wheel_kinematics(action, jnp.exp(log_constants[0]), jnp.exp(log_constants[1]))
    return body_velocity_step(state, speed, jnp.zeros_like(speed), turn_rate, env.dt)


def _predict(env, log_constants, data):
    return jax.vmap(jax.vmap(lambda s, a: kinematics(env, log_constants, s, a)))(data.states[:, :-1], data.actions)


def tsr_loss(env, log_constants, data) -> jax.Array:
    """One-step squared error on the true states."""
    return jnp.mean((data.states[:, 1:] - _predict(env, log_constants, data)) ** 2)


def ml_loss(env, log_constants, data) -> jax.Array:
    """Negative EKF log-likelihood of the observations per trajectory (true ``Q``, ``R``, initial state)."""
    ssm = env.true_ssm()._replace(transition_fn=lambda s, a: kinematics(env, log_constants, s, a))
    log_lik = jax.vmap(lambda o, a: extended_kalman_filter(ssm, o, a).log_likelihood)(data.observations, data.actions)
    return -jnp.mean(log_lik)


def fit(loss, data, start: jax.Array, steps: int, learning_rate: float = 3e-3) -> jax.Array:
    """``steps`` full-batch Adam steps on ``loss(log_constants, data)`` from ``start``."""
    optimizer = optax.adam(learning_rate)

    def _step(carry, _):
        """One Adam step."""
        params, opt_state = carry
        updates, opt_state = optimizer.update(jax.grad(loss)(params, data), opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), None

    (params, _), _ = jax.lax.scan(_step, (start, optimizer.init(start)), None, length=steps)
    return params


def trial(env, key: jax.Array, num_trajectories: int, fit_steps: int):
    """Both fits on one data set; ``(held-out error TSR, held-out error ML, constants TSR, constants ML)``."""
    key_train, key_test = jax.random.split(key)
    train, test = random_rollouts(env, key_train, num_trajectories), random_rollouts(env, key_test, num_trajectories)
    truth = jnp.log(jnp.asarray([env.max_wheel_speed, env.wheel_base]))
    start = truth + 0.3  # both fits start 35% off
    clean = jax.vmap(jax.vmap(env.true_ssm().transition_fn))(test.states[:, :-1], test.actions)
    error = lambda p: jnp.mean((_predict(env, p, test) - clean) ** 2)
    fitted_tsr = fit(lambda p, d: tsr_loss(env, p, d), train, start, fit_steps)
    fitted_ml = fit(lambda p, d: ml_loss(env, p, d), train, start, fit_steps)
    return error(fitted_tsr), error(fitted_ml), jnp.exp(fitted_tsr), jnp.exp(fitted_ml)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trajectories", type=positive_int, default=32)
    parser.add_argument("--datasets", type=positive_int, default=8)
    parser.add_argument("--transition-noise", type=float, default=1e-3)
    parser.add_argument("--fit-steps", type=positive_int, default=3000)
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    if not args.transition_noise > 0:
        parser.error(f"--transition-noise must be positive, got {args.transition_noise}")
    env = envs.make("diff_drive", transition_noise=args.transition_noise)
    run = jax.jit(lambda k: trial(env, k, args.trajectories, args.fit_steps))
    errors = []
    print(f"diff_drive, Q = {args.transition_noise:g} I, R = {env.obs_noise:g} I: {args.trajectories} trajectories per data set")
    print("data set  TSR error  ML error  ratio  TSR (speed, base)  ML (speed, base)")
    for index, key in enumerate(jax.random.split(jax.random.key(args.seed), args.datasets)):
        err_tsr, err_ml, const_tsr, const_ml = jax.device_get(run(key))
        errors.append((float(err_tsr), float(err_ml)))
        print(
            f"{index:8d}  {err_tsr:9.2e}  {err_ml:8.2e}  {err_ml / err_tsr:5.1f}"
            f"  ({const_tsr[0]:.3f}, {const_tsr[1]:.3f})     ({const_ml[0]:.3f}, {const_ml[1]:.3f})"
        )
    tsr, ml = np.asarray(errors).T
    print(
        f"mean: TSR {tsr.mean():.2e}, ML {ml.mean():.2e}, ratio {ml.mean() / tsr.mean():.1f}"
        f" (median per data set {np.median(ml / tsr):.1f}); true (speed, base) = ({env.max_wheel_speed}, {env.wheel_base})"
    )


if __name__ == "__main__":
    main()

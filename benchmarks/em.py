"""Time per EMBRL model-learning step on pendulum, both estimators, and its scaling in N and T.

    python -m benchmarks.em [--repeats 5] [--only ratio|scaling|parts]

One model-learning step = ``em_iterations`` E-steps (filter + smoother +
gated selection on B trajectories) and ``m_steps`` gated M-steps each
(defaults of ``EMConfig``: 3 x 20). Setup of the main row: B = 16
trajectories, T = 100, N = 500 particles (M = 32 smoothed trajectories),
pendulum. Compile time is reported separately; run time is the median of
repeats of the jitted step.

The first table is the cost of P-EMBRL against TSR's regression step on the
same batch (B = 16, T = 100, the training run's N = 256 and M = 32, the
same number of gradient steps), with the M-step using all M smoothed
trajectories or a subset of ``m_step_samples`` each (``EMConfig``); the
steps are timed interleaved, so the ratios hold on a loaded machine.

``--only parts`` splits the training loop's P-EMBRL step (``TRAIN_EM``: N =
256, M = 32, M-steps on 8 of the 32; B = 16, T = 100) into its E-step (the
bootstrap filter, then the backward-simulation smoother, then both
candidates' ELBOs), timed interleaved with the whole step, and the filter and
smoother once more with the smoother evaluating the dynamics network on every
particle again instead of reusing the filter's ``f(s_t^j, a_t)`` (what the
E-step did before ``keep_transition_means``); the M-steps' share
is the step less ``em_iterations`` E-steps (the E-steps of later iterations
run on other models, at about the same cost).

``--only landmark`` times the same step on ``landmark_nav`` (Table 3's task,
whose observation density solves a data association per state), its
E-step, and the density alone at the E-step filter's number of states.
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp

import envs
from benchmarks.timing import compile_seconds, interleaved_medians, machine
from embrl_jax import em, models
from embrl_jax.config import TRAIN_EM
from embrl_jax.filters.particle import backward_simulation_smoother, bootstrap_particle_filter
from embrl_jax.offline import collect_dataset
from embrl_jax.rollout import rollout
from embrl_jax.learners import regression


def _rollouts(env, num, horizon):
    """``num`` random-action episodes of ``horizon`` steps (a ``TaskTrajectory`` with true states)."""
    policy = lambda k, o, t: jax.random.uniform(k, (1,), minval=-1.0, maxval=1.0)
    return jax.jit(jax.vmap(lambda k: rollout(k, env, policy, horizon=horizon)))(jax.random.split(jax.random.key(0), num))


def _data(env, num, horizon):
    data = _rollouts(env, num, horizon)
    return em.Batch(data.observations, data.actions, data.rewards)


def time_step(estimator, num_particles, horizon, repeats, batch_size=16):
    env = envs.make("pendulum")
    batch = _data(env, batch_size, horizon)
    config = em.EMConfig(estimator=estimator, num_particles=num_particles, gate_tolerance=1.0)
    state = em.em_init(jax.random.key(1), env, config)
    step = jax.jit(lambda k, s: em.model_learning_step(k, s, batch, env, config))
    key = jax.random.key(2)
    compile_s, compiled = compile_seconds(step, key, state)
    run = interleaved_medians({"step": lambda: compiled(key, state)}, repeats)["step"]
    return compile_s, run


def ratio_table(repeats: int, samples=(None, 16, 8, 4)) -> None:
    """P-EMBRL steps (all M, and subsets of the M-step samples) against TSR's regression step, interleaved."""
    env = envs.make("pendulum")
    episodes = _rollouts(env, 16, 100)
    data = em.Batch(episodes.observations, episodes.actions, episodes.rewards)
    base = em.EMConfig(num_particles=256, gate_tolerance=1.0, weight_decay=3.0)
    key = jax.random.key(2)
    fns, compile_times = {}, {}
    state = em.em_init(jax.random.key(1), env, base)
    tsr = jax.jit(lambda k, s: regression.regression_step(k, s, episodes.states, data.actions, data.rewards, base, False))
    compile_times["tsr"], compiled = compile_seconds(tsr, key, state)
    fns["tsr"] = lambda c=compiled: c(key, state)
    for k in samples:
        config = dataclasses.replace(base, m_step_samples=k)
        step = jax.jit(lambda key_, s, c=config: em.model_learning_step(key_, s, data, env, c))
        name = f"p-embrl, M-step on {config.num_smoothed if k is None else k} of {config.num_smoothed}"
        compile_times[name], compiled = compile_seconds(step, key, state)
        fns[name] = lambda c=compiled: c(key, state)
    medians = interleaved_medians(fns, repeats)
    print("| step | compile (s) | step (s) | / TSR |")
    print("|---|---|---|---|")
    for name, run in medians.items():
        print(f"| {name} | {compile_times[name]:.1f} | {run:.3f} | {run / medians['tsr']:.1f} |", flush=True)
    print()


def parts_table(repeats: int) -> None:
    """The training loop's P-EMBRL step and its E-step's parts on one batch, interleaved."""
    env = envs.make("pendulum")
    data = _data(env, 16, 100)
    config = TRAIN_EM
    state = em.em_init(jax.random.key(1), env, config)
    ssm = models.dynamics_ssm(state.dynamics, env)
    selected = jnp.asarray(True)

    def pf(k, o, a, keep=True):  # as the E-step runs it: keeping f(s_t^j, a_t) for the backward kernel
        return bootstrap_particle_filter(k, ssm, o, a, config.num_particles, config.resampling, config.ess_threshold,
                                         keep_transition_means=keep)

    def per_trajectory(fn):
        return lambda key: jax.vmap(fn)(jax.random.split(key, data.actions.shape[0]), data.observations, data.actions)

    parts = {
        "model-learning step": lambda k: em.model_learning_step(k, state, data, env, config),
        "one E-step (16 trajectories)": per_trajectory(lambda k, o, a: em.e_step(k, ssm, ssm, o, a, config, selected)),
        "E-step part: the bootstrap filter": per_trajectory(lambda k, o, a: pf(k, o, a).log_likelihood),
        "E-step part: filter + backward simulation": per_trajectory(
            lambda k, o, a: backward_simulation_smoother(k, ssm, pf(k, o, a), a, config.num_smoothed)
        ),
        "the same, the smoother evaluating f again": per_trajectory(
            lambda k, o, a: backward_simulation_smoother(k, ssm, pf(k, o, a, keep=False), a, config.num_smoothed)
        ),
    }
    medians = _parts_rows(parts, f"part (N = {config.num_particles}, M = {config.num_smoothed})", repeats)
    rest = medians["model-learning step"] - config.em_iterations * medians["one E-step (16 trajectories)"]
    print(f"| M-steps and the rest (step - {config.em_iterations} E-steps) | | {rest:.3f} |", flush=True)
    print()


def landmark_table(repeats: int) -> None:
    """The training loop's P-EMBRL step on ``landmark_nav`` (data association in the observation density), interleaved.

    B = 16 pink-noise walks of T = 60 steps (Table 3's data,
    ``embrl_jax.offline.collect_dataset``), ``TRAIN_EM``. Every evaluation of
    the task's density solves one assignment (``envs.assignment``) per state.
    """
    env = envs.make("landmark_nav")
    walks = collect_dataset(jax.random.key(0), env, 16, jnp.array([0.7, 0.0, 0.0]), 0.2)
    data = em.Batch(walks.observations, walks.actions, walks.rewards)
    config = TRAIN_EM
    state = em.em_init(jax.random.key(1), env, config)
    ssm = models.dynamics_ssm(state.dynamics, env)
    density = env.observation_log_prob
    # A filter's cloud stand-in: 256 states around each true state (5 cm, 3 degrees).
    spread = jnp.array([0.05, 0.05, 0.05])
    clouds = walks.states[:, :, None, :] + spread * jax.random.normal(jax.random.key(3), walks.states.shape[:2] + (256, 3))
    parts = {
        "model-learning step": lambda k: em.model_learning_step(k, state, data, env, config),
        "one E-step (16 trajectories)": lambda k: jax.vmap(
            lambda k_, o, a: em.e_step(k_, ssm, ssm, o, a, config, jnp.asarray(True), density)
        )(jax.random.split(k, 16), data.observations, data.actions),
        "the density at 256 states near each true one (16 x 61 x 256 assignments)": lambda k: jax.vmap(
            jax.vmap(jax.vmap(density, in_axes=(0, None)))
        )(clouds, data.observations),
    }
    _parts_rows(parts, f"landmark_nav part (N = {config.num_particles}, M = {config.num_smoothed})", repeats)
    print()


def _parts_rows(parts: dict, title: str, repeats: int) -> dict:
    """Compiles each ``part(key)``, times them interleaved, prints the table's rows; returns the medians."""
    key, fns, compile_times = jax.random.key(2), {}, {}
    for name, fn in parts.items():
        compile_times[name], compiled = compile_seconds(jax.jit(fn), key)
        fns[name] = lambda c=compiled: c(key)
    medians = interleaved_medians(fns, repeats)
    print(f"| {title} | compile (s) | run (s) |")
    print("|---|---|---|")
    for name, run in medians.items():
        print(f"| {name} | {compile_times[name]:.1f} | {run:.3f} |", flush=True)
    return medians


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--only", choices=("ratio", "scaling", "parts", "landmark"), default=None)
    args = parser.parse_args()
    print(f"machine: {machine()}; B = 16 trajectories, median of {args.repeats} repeats\n")
    if args.only == "landmark":
        landmark_table(args.repeats)
        return
    if args.only in (None, "parts"):
        parts_table(args.repeats)
    if args.only == "parts":
        return
    if args.only != "scaling":
        ratio_table(args.repeats)
    if args.only == "ratio":
        return
    rows = [
        ("ek-embrl (EKF + RTS)", "ekf", 500, 100),
        ("p-embrl (BPF + backward simulation)", "pf", 500, 100),
        ("p-embrl", "pf", 250, 100),
        ("p-embrl", "pf", 1000, 100),
        ("p-embrl", "pf", 500, 50),
        ("p-embrl", "pf", 500, 200),
        ("ek-embrl", "ekf", 500, 200),
    ]
    print("| estimator | N | T | compile (s) | step (s) |")
    print("|---|---|---|---|---|")
    for name, estimator, n, t in rows:
        compile_s, run = time_step(estimator, n, t, args.repeats)
        n_text = str(n) if estimator == "pf" else "-"
        print(f"| {name} | {n_text} | {t} | {compile_s:.1f} | {run:.3f} |", flush=True)


if __name__ == "__main__":
    main()

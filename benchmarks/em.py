"""Time per EMBRL model-learning step on pendulum, both estimators, and its scaling in N and T.

    python -m benchmarks.em [--repeats 5]

One model-learning step = ``em_iterations`` E-steps (filter + smoother +
gated selection on B trajectories) and ``m_steps`` gated M-steps each
(defaults of ``EMConfig``: 3 x 20). Setup of the main row: B = 16
trajectories, T = 100, N = 500 particles (M = 32 smoothed trajectories),
pendulum. Compile time is reported separately; run time is the median of
repeats of the jitted step.
"""

from __future__ import annotations

import argparse

import jax

import envs
from benchmarks.timing import compile_seconds, interleaved_medians, machine
from embrl_jax import em
from embrl_jax.rollout import rollout


def _data(env, num, horizon):
    policy = lambda k, o, t: jax.random.uniform(k, (1,), minval=-1.0, maxval=1.0)
    data = jax.jit(jax.vmap(lambda k: rollout(k, env, policy, horizon=horizon)))(
        jax.random.split(jax.random.key(0), num)
    )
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


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    rows = [
        ("ek-embrl (EKF + RTS)", "ekf", 500, 100),
        ("p-embrl (BPF + backward simulation)", "pf", 500, 100),
        ("p-embrl", "pf", 250, 100),
        ("p-embrl", "pf", 1000, 100),
        ("p-embrl", "pf", 500, 50),
        ("p-embrl", "pf", 500, 200),
        ("ek-embrl", "ekf", 500, 200),
    ]
    print(f"machine: {machine()}; B = 16 trajectories, median of {args.repeats} repeats\n")
    print("| estimator | N | T | compile (s) | step (s) |")
    print("|---|---|---|---|---|")
    for name, estimator, n, t in rows:
        compile_s, run = time_step(estimator, n, t, args.repeats)
        n_text = str(n) if estimator == "pf" else "-"
        print(f"| {name} | {n_text} | {t} | {compile_s:.1f} | {run:.3f} |", flush=True)


if __name__ == "__main__":
    main()

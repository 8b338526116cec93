"""P-EMBRL's stochastic M-step: model quality and cost against the number of smoothed trajectories it draws.

    python -m experiments.m_step_samples [--samples none,8,4] [--seeds 3] [--steps 10] [--env pendulum]

For each ``EMConfig.m_step_samples`` K (``none``: all M = 32 smoothed
trajectories per batch trajectory, the full Monte Carlo Q), every seed runs
``--steps`` P-EMBRL model-learning steps with ``TrainConfig``'s model-learning
settings (``config.TRAIN_EM``) on random batches of 16 from 32 random-action
episodes, all seeds in one ``jax.vmap``, and reports the held-out one-step
error on true states (32 other episodes; against the noise-free next state
``f(s, a)`` and against the observed next state), the last ELBO and the
wall time of the jitted run (compile excluded, reported apart). TSR's
regression on the same batches is the reference for both error and time.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import numpy as np

import envs
from benchmarks.timing import machine
from embrl_jax import em, metrics
from embrl_jax.config import TRAIN_EM
from embrl_jax.rollout import rollout
from embrl_jax.stats import mean_interval
from embrl_jax.learners import regression


def _episodes(env, num: int, seed: int):
    policy = lambda k, o, t: jax.random.uniform(k, (env.action_dim,), minval=-1.0, maxval=1.0)
    return jax.jit(jax.vmap(lambda k: rollout(k, env, policy)))(jax.random.split(jax.random.key(seed), num))


def _learner(env, data, config, steps: int, tsr: bool):
    """``key -> (EMState, EMInfo (steps,))``: ``steps`` model-learning steps on random batches of 16."""

    def _step(state, key):
        """One model-learning step on a random batch."""
        key_batch, key_step = jax.random.split(key)
        idx = jax.random.choice(key_batch, data.actions.shape[0], (16,), replace=False)
        if tsr:
            return regression.regression_step(key_step, state, data.states[idx], data.actions[idx], data.rewards[idx],
                                      config, False)
        batch = em.Batch(data.observations[idx], data.actions[idx], data.rewards[idx])
        return em.model_learning_step(key_step, state, batch, env, config)

    def run(key):
        key_init, key_steps = jax.random.split(key)
        return jax.lax.scan(_step, em.em_init(key_init, env, config), jax.random.split(key_steps, steps))

    return run


def _measure(env, train, test, config, steps, seeds, tsr=False):
    run = jax.jit(jax.vmap(_learner(env, train, config, steps, tsr)))
    keys = jax.random.split(jax.random.key(1), seeds)
    start = time.perf_counter()
    compiled = run.lower(keys).compile()
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    states, infos = jax.block_until_ready(compiled(keys))
    seconds = time.perf_counter() - start
    clean_next = jax.vmap(jax.vmap(env.true_ssm().transition_fn))(test.states[:, :-1], test.actions)
    error = jax.vmap(lambda d: metrics.one_step_error(d, test.states, test.actions, clean_next))(states.dynamics)
    noisy = jax.vmap(lambda d: metrics.one_step_error(d, test.states, test.actions))(states.dynamics)
    return np.asarray(error), np.asarray(noisy), np.asarray(infos.elbo_after[:, -1]), compile_s, seconds


def _samples(text: str):
    return [None if s.strip().lower() == "none" else int(s) for s in text.split(",")]


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="pendulum")
    parser.add_argument("--samples", type=_samples, default=_samples("none,8,4"))
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=10)
    args = parser.parse_args()
    env = envs.make(args.env)
    train, test = _episodes(env, 32, 0), _episodes(env, 32, 99)
    base = dataclasses.replace(TRAIN_EM, estimator="pf")
    print(f"machine: {machine()}; {args.env}, {args.steps} model-learning steps, {args.seeds} seeds (vmapped)\n")
    print("| learner | one-step error vs f(s,a) (mean ± 95% CI) | vs observed s' | last ELBO | compile (s) | run (s) |")
    print("|---|---|---|---|---|---|")
    rows = [("tsr", base, True)] + [
        (f"p-embrl, M-step on {base.num_smoothed if k is None else k} of {base.num_smoothed}",
         dataclasses.replace(base, m_step_samples=k), False)
        for k in args.samples
    ]
    for name, config, tsr in rows:
        error, noisy, elbo, compile_s, seconds = _measure(env, train, test, config, args.steps, args.seeds, tsr)
        (m, h), (mn, hn) = mean_interval(error), mean_interval(noisy)
        elbo_text = "-" if tsr else f"{np.mean(elbo):.1f}"
        print(f"| {name} | {m:.4f} ± {h:.4f} | {mn:.4f} ± {hn:.4f} | {elbo_text} | {compile_s:.1f} | {seconds:.1f} |",
              flush=True)


if __name__ == "__main__":
    main()

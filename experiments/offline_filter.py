"""Table 3 diagnostics: is an offline run's failure on the true system its policy's, or its online filter's?

    python -m experiments.offline_filter [--method p-embrl] [--dataset 4] [--run-ids 0,1,2,3,4]
        [--set FIELD=VALUE]... [table3's budget flags]

Trains ``experiments.table3``'s runs ``--run-ids`` of ``--method`` on
dataset ``--dataset`` again (the same data, keys and configuration, vmapped
as table3 vmaps them), then runs every learned policy on the true system
once more, with the same evaluation key, through four filters:

- ``own``: the run's own online filter (the learned model with ``Q_hat``),
  which is what Table 3 scores;
- ``Q x10``, ``Q x100``: the learned mean map with the learned noise
  ``Q_phi`` scaled by 10 and by 100 (a filter that trusts the model less);
- ``true model``: the task's true model (``env.true_ssm()``, the ``true-model``
  learner's filter), the same filter kind and particle count.

Prints, per run, the total reward and the filter's squared estimation
error (mean over episodes, steps and state entries, as ``runs.csv``'s
``estimation_error``) under each filter, and the learned ``Q_phi``'s diagonal
next to the task's. A policy that fails through ``own`` and succeeds
through ``true model`` was good and its filter lost the state. Writes
nothing.

With all of table3's runs (the default ``--run-ids``) the ``table3`` and
``own`` columns are table3's ``runs.csv`` rows on the machine that made
them (dataset 4 of P-EMBRL at the default: all five runs to the 2-3 digits
printed then). A subset is another vmap width, which rounds differently,
and the runs diverge: dataset 4's runs 0, 1, 4 of P-EMBRL at the default,
vmapped 3 wide, returned 0.20, 1.11, 0.01 against 1.56, -1.48, -2.00 in
``results/table3/runs.csv``.
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import envs
from embrl_jax import models
from embrl_jax.learners import make_learner
from embrl_jax.offline import make_offline
from embrl_jax.train import estimation_error, policy_episodes
from experiments import table3

SCALES = (10.0, 100.0)


def _scaled_noise(dynamics: models.DynamicsParams, scale: float) -> models.DynamicsParams:
    """The same mean map with ``Q_phi`` multiplied by ``scale`` (``L -> sqrt(scale) L``)."""
    raw = dynamics.chol_raw
    lower = jnp.tril(raw, -1) * jnp.sqrt(scale)
    diag = jnp.diagonal(raw, axis1=-2, axis2=-1) + 0.5 * jnp.log(scale)
    return dynamics.replace(chol_raw=lower + jnp.diag(diag))


def _index(text: str) -> int:
    """An ``argparse`` type: one index ``>= 0``."""
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _indices(text: str) -> list[int]:
    """An ``argparse`` type: distinct comma-separated indices ``>= 0``."""
    ids = [_index(t) for t in text.split(",")]
    if len(set(ids)) != len(ids):
        raise argparse.ArgumentTypeError(f"repeats an index: {text}")
    return ids


def diagnose(args) -> dict[str, np.ndarray]:
    """``{filter name: (runs, 2) [return, estimation error]}`` plus ``"q_diag"``: ``(runs, D)``."""
    env = envs.make(table3.TASK)
    config = table3.config(args, args.method)
    ids = args.run_ids
    data = table3.make_dataset(env, env, args.dataset, args.trajectories)
    keys = table3.run_keys(args.dataset, max(ids) + 1)[jnp.asarray(ids)]
    states, metrics = jax.jit(jax.vmap(make_offline(env, config), in_axes=(0, None)))(keys, data)
    learner = make_learner(env, config)
    truth = make_learner(env, dataclasses.replace(config, method="true-model"))
    episodes = config.eval_episodes

    def evaluate(executor, model, policy, key):
        """make_offline's evaluation (its key, episodes and filter): mean return, squared estimation error."""
        evals = policy_episodes(jax.random.split(key, 5)[4], env, executor, model, policy, episodes)
        return jnp.stack([jnp.mean(jnp.sum(evals.rewards, axis=-1)), estimation_error(executor, evals)])

    def all_filters(state, key):
        model, policy = state.model, state.policy
        out = {"own": evaluate(learner, model, policy, key)}
        for scale in SCALES:
            scaled = model._replace(dynamics=_scaled_noise(model.dynamics, scale))
            out[f"Q x{scale:g}"] = evaluate(learner, scaled, policy, key)
        out["true model"] = evaluate(truth, truth.init(key), policy, key)
        return out

    results = jax.jit(jax.vmap(all_filters))(states, keys)
    results = {name: np.asarray(v) for name, v in results.items()}
    results["table3"] = np.stack([np.mean(np.asarray(metrics.returns), -1), np.asarray(metrics.estimation_error)], -1)
    results["q_diag"] = np.asarray(jax.vmap(lambda d: jnp.diagonal(models.noise_cov(d)))(states.model.dynamics))
    results["ids"] = np.asarray(ids)
    return results


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--method", default="p-embrl", choices=("p-embrl", "ek-embrl", "tsr"))
    parser.add_argument("--dataset", type=_index, default=4, help="table3's dataset index (>= 0)")
    parser.add_argument("--run-ids", type=_indices, default="0,1,2,3,4", help="comma-separated run indices of table3's dataset")
    table3.add_arguments(parser)
    args = parser.parse_args(argv)
    results = diagnose(args)
    names = ["table3", "own", *(f"Q x{s:g}" for s in SCALES), "true model"]
    print("| run | " + " | ".join(f"{n}: return, est. error" for n in names) + " | learned Q diag |")
    print("|---|" + "---|" * (len(names) + 1))
    for i, run in enumerate(results["ids"]):
        cells = [f"{results[n][i, 0]:.4f}, {results[n][i, 1]:.4g}" for n in names]
        q = ", ".join(f"{x:.2e}" for x in results["q_diag"][i])
        print(f"| {run} | " + " | ".join(cells) + f" | {q} |")
    true_q = np.diagonal(np.asarray(envs.make(table3.TASK).true_ssm().transition_cov))
    print("true Q diag:", ", ".join(f"{x:.2e}" for x in true_q))
    return results


if __name__ == "__main__":
    main()

"""A fixed-seed fingerprint of every method, to show that a refactor changed no result.

    python -m experiments.fingerprint OUT.json              # record
    python -m experiments.fingerprint OUT.json --check REF  # record and compare with REF; exit 1 on a difference

Trains each method once, two vmapped seeds, on a tiny budget (the suite's
``TINY`` sizes: 2 outer steps, 16 particles, 8-unit networks) on a 10-step
pendulum, and the prior-model methods (EK-EMBRL with a prior, PO) on a
5-step occluded cart-pole, and writes every ``Metrics`` field of every seed
and outer step as the exact float (``float.hex``) with the parameters' hash.
Two trees give the same file exactly when they compute the same numbers on
this machine: record one before a refactor and ``--check`` it after. Float
rounding differs between CPUs (and XLA versions), so a fingerprint compares
only with one made on the same machine and versions, which the file records.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import platform
import sys

import jax
import numpy as np

import envs
from embrl_jax import em, ppo
from embrl_jax.train import TrainConfig, make_train

TINY = TrainConfig(
    num_outer_steps=2, trajectories_per_step=2, buffer_capacity=4, batch_size=2, model_steps=1, eval_episodes=2,
    execution_particles=16,
    em=em.EMConfig(num_particles=16, num_smoothed=4, em_iterations=1, m_steps=2, hidden=(8, 8)),
    ppo=ppo.PPOConfig(num_envs=4, rollout_length=8, num_updates=2, num_epochs=1, num_minibatches=2, hidden_sizes=(8,)),
)  # fmt: skip
# (task name, task arguments, methods)
RUNS = (
    ("pendulum", {"horizon": 10}, ("tsr", "or", "ror", "p-embrl", "ek-embrl", "true-model", "dreamerv3")),
    ("occluded_cartpole", {"horizon": 5}, ("ek-embrl-1", "po-1")),
)


def _digest(tree) -> str:
    hasher = hashlib.sha256()
    for leaf in jax.tree.leaves(tree):
        if hasattr(leaf, "dtype") and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        hasher.update(np.asarray(leaf).tobytes())
    return hasher.hexdigest()


def fingerprint(task: str, task_args: dict, method: str) -> dict:
    """``{field: [[float.hex, ...] per outer step] per seed, "state": hash}`` of one tiny two-seed run."""
    env = envs.make(task, **task_args)
    train = make_train(env, dataclasses.replace(TINY, method=method))
    state, metrics = jax.jit(jax.vmap(train))(jax.random.split(jax.random.key(0), 2))
    out = {name: np.asarray(value, np.float64).tolist() for name, value in metrics._asdict().items()}
    out = {name: [[float(v).hex() for v in np.ravel(seed)] for seed in values] for name, values in out.items()}
    out["state"] = _digest(state)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out")
    parser.add_argument("--check", metavar="REF", help="a fingerprint to compare with")
    parser.add_argument("--methods", help="comma-separated subset")
    args = parser.parse_args(argv)
    chosen = set(args.methods.split(",")) if args.methods else None
    record = {"machine": {"processor": platform.processor() or platform.machine(), "jax": jax.__version__,
                          "python": platform.python_version()}, "runs": {}}  # fmt: skip
    for task, task_args, methods in RUNS:
        for method in methods:
            if chosen is None or method in chosen:
                record["runs"][f"{task}/{method}"] = fingerprint(task, task_args, method)
                with open(args.out, "w") as f:  # after each run, so that an error keeps the ones done
                    json.dump(record, f, indent=1)
                print(f"{task}/{method}: done", flush=True)
    if not args.check:
        return 0
    with open(args.check) as f:
        reference = json.load(f)
    differences = compare(record, reference)
    for line in differences:
        print(line)
    if record["machine"] != reference["machine"]:
        print(f"note: recorded on {reference['machine']}, this is {record['machine']}")
    print("identical" if not differences else f"{len(differences)} of {len(record['runs'])} runs differ")
    return 1 if differences else 0


def compare(record: dict, reference: dict) -> list[str]:
    """``"task/method: differs in field, ..."`` for each run of ``record`` not exactly as in ``reference``."""
    out = []
    for name, runs in record["runs"].items():
        if name not in reference["runs"]:
            out.append(f"{name}: not in the reference")
        elif reference["runs"][name] != runs:
            fields = [k for k, v in runs.items() if reference["runs"][name].get(k) != v]
            out.append(f"{name}: differs in {', '.join(fields)}")
    return out


if __name__ == "__main__":
    sys.exit(main())

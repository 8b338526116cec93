"""A controller that knows the model: LQR on the true dynamics linearized at the goal, acting through an EKF.

    python -m experiments.lqr_reference --env brax_inverted_pendulum --out results/brax_ip/reference.json

The reference row of a panel whose task ends its episodes (``results/brax_ip``):
what a policy that knows the true model reaches through a filter that knows
it too, against which the learners' returns read. The gain is the
infinite-horizon discrete LQR of ``f`` linearized at ``s* = init_mean``,
``a* = 0`` (Riccati iteration to convergence), with state cost ``I`` and
action cost ``r I`` (our choices: ``r = 0.1``); the action is ``clip(-K
(x - s*))`` with ``x`` the EKF's belief mean on ``true_ssm()`` (and, for
the upper line, the true state). Episodes are the task's own: they end at
``terminal``.
"""

from __future__ import annotations

import argparse
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

import envs
from benchmarks.timing import machine
from embrl_jax import rollout
from embrl_jax.filters import online
from experiments import commit

ACTION_COST = 0.1  # r: our choice; the state cost is the identity


def lqr_gain(a: np.ndarray, b: np.ndarray, action_cost: float = ACTION_COST, iterations: int = 10_000) -> np.ndarray:
    """``K (A, D)`` of the discrete infinite-horizon LQR ``x' = a x + b u``, cost ``x^T x + action_cost u^T u``."""
    q, r = np.eye(a.shape[0]), action_cost * np.eye(b.shape[1])
    p = q.copy()
    for _ in range(iterations):
        gain = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        nxt = q + a.T @ p @ (a - b @ gain)
        if np.allclose(nxt, p, rtol=1e-12, atol=1e-12):
            break
        p = nxt
    return np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)


def reference(env, episodes: int, key: jax.Array) -> dict:
    """Mean return (and steps before each episode ended) of the LQR through an EKF and on the true state."""
    ssm = env.true_ssm()
    goal = np.asarray(env.init_mean, np.float64)
    zero = jnp.zeros(env.action_dim, ssm.init_mean.dtype)
    a = np.asarray(jax.jacobian(ssm.transition_fn, argnums=0)(ssm.init_mean, zero), np.float64)
    b = np.asarray(jax.jacobian(ssm.transition_fn, argnums=1)(ssm.init_mean, zero), np.float64)
    gain = jnp.asarray(lqr_gain(a, b), ssm.init_mean.dtype)
    policy = lambda k, x, t: -gain @ (x - jnp.asarray(goal, x.dtype))
    out = {}
    for name, feedback in (("ekf", False), ("state", True)):
        run = lambda k: rollout.run_policy(k, env, policy, online.ekf(ssm), state_feedback=feedback)
        ex = jax.jit(jax.vmap(run))(jax.random.split(key, episodes))
        returns = np.asarray(jnp.sum(ex.rewards, axis=-1), np.float64)
        steps = (np.asarray(jnp.sum(ex.transition_mask, axis=-1)) if ex.transition_mask is not None
                 else np.full(episodes, env.horizon))  # fmt: skip
        out[name] = {"return_mean": float(returns.mean()), "return_std": float(returns.std(ddof=1)),
                     "steps_mean": float(steps.mean()), "episodes": episodes}  # fmt: skip
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="brax_inverted_pendulum")
    parser.add_argument("--episodes", type=int, default=64)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    env = envs.make(args.env)
    record = {
        "env": args.env,
        "controller": f"LQR at init_mean (state cost I, action cost {ACTION_COST} I) on the true model",
        **reference(env, args.episodes, jax.random.key(args.seed)),
        "command": f"python -m experiments.lqr_reference --env {args.env} --episodes {args.episodes} "
                   f"--seed {args.seed} --out {args.out}",
        "machine": machine(),
        "commit": commit(),
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(record, f, indent=2)
    print(json.dumps(record, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""A controller that knows the model: LQR on the true dynamics linearized at the goal, acting through an EKF.

    python -m experiments.lqr_reference --env brax_inverted_pendulum --state-cost 0.1,10,0.1,1 \
        --out results/brax_ip/reference.json

The reference row of a panel whose task ends its episodes (``results/brax_ip``):
what a policy that knows the true model reaches through a filter that knows
it too, against which the learners' returns read. The gain is the
infinite-horizon discrete LQR of ``f`` linearized at ``s* = init_mean``,
``a* = 0`` (Riccati iteration to convergence), with state cost
``diag(--state-cost)`` (default ``I``) and action cost ``r I``; the action is ``clip(-K (x - s*))`` with ``x`` the
EKF's belief mean on ``true_ssm()`` (and, for the upper line, the true
state). Each ``r`` of ``ACTION_COSTS`` is run on the same episodes (one
compile: the gain is an argument) and the reference is the best of them
through the EKF; every one is recorded. Episodes are the task's own: they
end at ``terminal``.
"""

from __future__ import annotations

import argparse
import functools
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

import envs
from benchmarks.timing import machine
from embrl_jax import rollout
from embrl_jax.filters import online
from experiments import command_line, commit

ACTION_COSTS = (0.01, 0.1, 1.0, 10.0)  # r, our choices; the state cost is the identity


def lqr_gain(a: np.ndarray, b: np.ndarray, state_cost: np.ndarray, action_cost: float, iterations: int = 10_000):
    """``K (A, D)`` of the discrete infinite-horizon LQR ``x' = a x + b u``.

    The cost per step is ``x^T diag(state_cost) x + action_cost u^T u``.
    """
    q, r = np.diag(state_cost), action_cost * np.eye(b.shape[1])
    p = q.copy()
    for _ in range(iterations):
        gain = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        nxt = q + a.T @ p @ (a - b @ gain)
        if np.allclose(nxt, p, rtol=1e-12, atol=1e-12):
            break
        p = nxt
    return np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)


def reference(env, episodes: int, key: jax.Array, state_cost: np.ndarray) -> dict:
    """Per action cost, the mean return (and steps before the end) of the LQR through an EKF and on the true state."""
    ssm = env.true_ssm()
    goal = jnp.asarray(env.init_mean)
    zero = jnp.zeros(env.action_dim, ssm.init_mean.dtype)
    a = np.asarray(jax.jacobian(ssm.transition_fn, argnums=0)(ssm.init_mean, zero), np.float64)
    b = np.asarray(jax.jacobian(ssm.transition_fn, argnums=1)(ssm.init_mean, zero), np.float64)
    keys = jax.random.split(key, episodes)

    @functools.partial(jax.jit, static_argnums=1)
    def run(gain, feedback):
        """The episodes under ``-gain (x - s*)``, on the EKF's mean or (``feedback``) the true state."""
        policy = lambda k, x, t: -gain @ (x - goal)
        one = lambda k: rollout.run_policy(k, env, policy, online.ekf(ssm), state_feedback=feedback)
        ex = jax.vmap(one)(keys)
        ended = ex.transition_mask if ex.transition_mask is not None else jnp.ones(ex.rewards.shape, bool)
        return jnp.sum(ex.rewards, axis=-1), jnp.sum(ended, axis=-1)

    rows = []
    for cost in ACTION_COSTS:
        gain = jnp.asarray(lqr_gain(a, b, state_cost, cost), ssm.init_mean.dtype)
        row = {"action_cost": cost}
        for name, feedback in (("ekf", False), ("state", True)):
            returns, steps = (np.asarray(v, np.float64) for v in run(gain, feedback))
            row[name] = {"return_mean": float(returns.mean()), "return_std": float(returns.std(ddof=1)),
                         "steps_mean": float(steps.mean()), "episodes": episodes}  # fmt: skip
        rows.append(row)
        print(f"action cost {cost}: EKF {row['ekf']['return_mean']:.1f}, true state {row['state']['return_mean']:.1f}",
              flush=True)
    best = max(rows, key=lambda r: r["ekf"]["return_mean"])
    return {"action_cost": best["action_cost"], "ekf": best["ekf"], "state": best["state"], "sweep": rows}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="brax_inverted_pendulum")
    parser.add_argument("--episodes", type=int, default=64)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--state-cost", default=None, help="comma-separated diagonal of the state cost (default: ones)")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    env = envs.make(args.env)
    state_cost = (np.ones(env.state_dim) if args.state_cost is None
                  else np.asarray([float(v) for v in args.state_cost.split(",")]))  # fmt: skip
    if state_cost.shape != (env.state_dim,) or np.any(state_cost < 0):
        raise SystemExit(f"--state-cost needs {env.state_dim} values >= 0, got {args.state_cost!r}")
    record = {
        "env": args.env,
        **(found := reference(env, args.episodes, jax.random.key(args.seed), state_cost)),
        "controller": f"LQR at init_mean on the true model, state cost "
                      f"diag({', '.join(f'{c:g}' for c in state_cost)}), action cost {found['action_cost']:g} I "
                      f"(the best through the EKF of {', '.join(map(str, ACTION_COSTS))})",
        "command": command_line("lqr_reference", argv),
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

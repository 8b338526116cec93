"""Wall time of whole training runs, seed scaling, and PPO throughput inside the learned model.

    python -m benchmarks.train [--method p-embrl] [--env pendulum] [--seeds 8] [--repeats 1]

Times ``jax.jit(jax.vmap(make_train(env, config)))`` with the default
``TrainConfig`` for 1 seed and for ``--seeds`` seeds (compile time apart), and
one ``ppo_train`` call of the default PPO settings in a learned-model MDP
(environment steps per second).
"""

from __future__ import annotations

import argparse
import time

import jax

import envs
from benchmarks._util import block, compile_seconds, interleaved_medians, machine
from embrl_jax import em, models, ppo
from embrl_jax.train import TrainConfig, make_train


def time_run(env, config, seeds, repeats):
    keys = jax.random.split(jax.random.key(0), seeds)
    run = jax.jit(jax.vmap(make_train(env, config)))
    compile_s, compiled = compile_seconds(run, keys)
    return compile_s, interleaved_medians({"run": lambda: compiled(keys)}, repeats)["run"]


def ppo_throughput(env, config, repeats):
    model = em.em_init(jax.random.key(1), env, config.em_config)
    ssm = models.dynamics_ssm(model.dynamics, env)
    mdp = ppo.mdp_from_ssm(ssm, env.reward, env.horizon, env.action_low, env.action_high)
    state = ppo.ppo_init(jax.random.key(2), config.ppo, env.state_dim, env.action_dim)
    step = jax.jit(lambda k, s: ppo.ppo_train(k, s, mdp, config.ppo))
    key = jax.random.key(3)
    compile_s, compiled = compile_seconds(step, key, state)
    block(compiled(key, state))
    seconds = interleaved_medians({"ppo": lambda: compiled(key, state)}, repeats)["ppo"]
    return compile_s, config.ppo.total_steps / seconds


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--method", default="p-embrl")
    parser.add_argument("--env", default="pendulum")
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    env = envs.make(args.env)
    config = TrainConfig(method=args.method)
    print(f"machine: {machine()}; {args.method} on {args.env}, {config.num_outer_steps} outer steps\n")
    print("| what | compile (s) | run (s) |")
    print("|---|---|---|", flush=True)
    cp, sps = ppo_throughput(env, config, max(args.repeats, 3))
    print(f"| one ppo_train call ({config.ppo.total_steps} model steps) | {cp:.1f} | {sps:,.0f} steps/s |", flush=True)
    c1, t1 = time_run(env, config, 1, args.repeats)
    print(f"| 1 seed | {c1:.1f} | {t1:.1f} |", flush=True)
    cn, tn = time_run(env, config, args.seeds, args.repeats)
    print(f"| {args.seeds} seeds (vmap) | {cn:.1f} | {tn:.1f} ({tn / t1:.2f}x of 1 seed) |", flush=True)


if __name__ == "__main__":
    main()

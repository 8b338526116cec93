"""The ``embrl`` command.

    embrl train [--env pendulum] [--method p-embrl] [--seeds 1] [--outer-steps N]
    embrl envs

``train`` runs Algorithm 1 (``embrl_jax.train.make_train``) with the default
``TrainConfig`` of the method, all seeds in one ``jax.vmap``, and prints one
line per outer step (real environment steps, evaluation return mean over
seeds, model and estimation errors). Bad input exits with code 2 and a
one-line message.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        self.exit(2, f"embrl: error: {message}\n")


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="embrl", description="EMBRL: model-based RL under partial observability.")
    sub = parser.add_subparsers(dest="command", required=True)
    train = sub.add_parser("train", help="train a policy on a task")
    train.add_argument("--env", default="pendulum", help="task name (see `embrl envs`)")
    train.add_argument("--method", default="p-embrl", help="p-embrl, ek-embrl, tsr or or")
    train.add_argument("--seeds", type=int, default=1, help="number of seeds, run vmapped")
    train.add_argument("--outer-steps", type=int, default=None, help="outer steps (default: the config's)")
    train.add_argument("--seed", type=int, default=0, help="base PRNG seed")
    sub.add_parser("envs", help="list the tasks")
    return parser


def _fail(message: str) -> int:
    print(f"embrl: error: {message}", file=sys.stderr)
    return 2


def _envs() -> int:
    import envs

    print(f"{'task':20s} {'state':>5s} {'obs':>5s} {'action':>6s} {'horizon':>7s}  reward known")
    for name in envs.names():
        env = envs.make(name)
        print(f"{name:20s} {env.state_dim:5d} {env.obs_dim:5d} {env.action_dim:6d} {env.horizon:7d}  {env.reward_known}")
    return 0


def _train(args) -> int:
    import jax
    import numpy as np

    import envs
    from embrl_jax.train import METHODS, TrainConfig, make_train

    if args.env not in envs.names():
        return _fail(f"unknown task {args.env!r}; known tasks: {', '.join(envs.names())}")
    if args.method not in METHODS:
        return _fail(f"unknown method {args.method!r}; known methods: {', '.join(METHODS)}")
    if args.seeds <= 0:
        return _fail(f"--seeds must be positive, got {args.seeds}")
    if args.outer_steps is not None and args.outer_steps <= 0:
        return _fail(f"--outer-steps must be positive, got {args.outer_steps}")
    env = envs.make(args.env)
    config = TrainConfig(method=args.method)
    if args.outer_steps is not None:
        config = dataclasses.replace(config, num_outer_steps=args.outer_steps)
    print(f"embrl train: {args.method} on {args.env}, {args.seeds} seed(s), {config.num_outer_steps} outer steps", flush=True)
    train = make_train(env, config)
    keys = jax.random.split(jax.random.key(args.seed), args.seeds)
    init = jax.jit(jax.vmap(train.init))
    chunk = jax.jit(jax.vmap(lambda s: train.chunk(s, 1)))
    state = init(keys)
    start = time.perf_counter()
    print(f"{'step':>4s} {'env steps':>9s} {'eval return':>11s} {'model err':>9s} {'est. err':>8s} {'elapsed':>8s}")
    for step in range(config.num_outer_steps):
        state, metrics = chunk(state)
        m = jax.tree_util.tree_map(lambda x: np.asarray(x)[:, 0], metrics)
        print(
            f"{step + 1:4d} {int(m.env_steps[0]):9d} {np.mean(m.eval_return):11.2f} "
            f"{np.nanmean(m.model_error):9.4f} {np.nanmean(m.estimation_error):8.4f} {time.perf_counter() - start:7.0f}s",
            flush=True,
        )
    return 0


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "envs":
        return _envs()
    return _train(args)


if __name__ == "__main__":
    sys.exit(main())

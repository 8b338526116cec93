"""Wall time of whole training runs, seed scaling, and PPO throughput inside the learned model.

    python -m benchmarks.train [--method p-embrl] [--env pendulum] [--seeds 8] [--repeats 1] [--parts-only]

Times ``jax.jit(jax.vmap(make_train(env, config)))`` with the default
``TrainConfig`` for 1 seed and for ``--seeds`` seeds (compile time apart), and
one ``ppo_train`` call of the default PPO settings in a learned-model MDP
(environment steps per second). First, the same seed scaling for the two
parts a run spends its time in: one model-learning step and one ``ppo_train``
call, each vmapped over 1 and ``--seeds`` seeds.
"""

from __future__ import annotations

import argparse

import jax

import envs
from benchmarks.timing import block, compile_seconds, interleaved_medians, machine
from embrl_jax import ppo
from embrl_jax.learners import make_learner
from embrl_jax.rollout import random_rollouts
from embrl_jax.train import TrainConfig, make_train


def time_run(env, config, seeds, repeats):
    keys = jax.random.split(jax.random.key(0), seeds)
    run = jax.jit(jax.vmap(make_train(env, config)))
    compile_s, compiled = compile_seconds(run, keys)
    return compile_s, interleaved_medians({"run": lambda: compiled(keys)}, repeats)["run"]


def ppo_throughput(env, config, repeats):
    learner = make_learner(env, config)
    mdp = learner.mdp(learner.init(jax.random.key(1)))
    state = ppo.ppo_init(jax.random.key(2), config.ppo, learner.policy_dim, env.action_dim, learner.policy_angle_dims)
    step = jax.jit(lambda k, s: ppo.ppo_train(k, s, mdp, config.ppo))
    key = jax.random.key(3)
    compile_s, compiled = compile_seconds(step, key, state)
    block(compiled(key, state))
    seconds = interleaved_medians({"ppo": lambda: compiled(key, state)}, repeats)["ppo"]
    return compile_s, config.ppo.total_steps / seconds


def part_scaling(env, config, seeds, repeats):
    """Seconds of one model-learning step and one ``ppo_train`` call, plain and vmapped over 1 and ``seeds`` seeds.

    Both go through the method's learner (``embrl_jax.learners``), as the
    training loop does: the model step is its ``step`` on a batch of
    random-action trajectories (for TSR a regression on the true states, for
    P-EMBRL the EM step), the PPO call runs in the ``mdp`` of a freshly
    initialized model. Returns ``{part: (t_plain, t1, tn)}``: one seed without
    vmap, one seed under vmap, ``seeds`` seeds under vmap.
    """
    data = random_rollouts(env, jax.random.key(4), config.batch_size)
    learner = make_learner(env, config)

    def model_step(key):
        return learner.step(jax.random.fold_in(key, 1), learner.init(key), data)

    def ppo_call(key):
        policy = ppo.ppo_init(key, config.ppo, learner.policy_dim, env.action_dim, learner.policy_angle_dims)
        return ppo.ppo_train(jax.random.fold_in(key, 1), policy, learner.mdp(learner.init(key)), config.ppo)

    out = {}
    for name, fn in (("model-learning step", model_step), ("ppo_train call", ppo_call)):
        # Unvmapped, a gated M-step or EM iteration that lax.cond skips costs
        # nothing; under vmap every seed runs every step (cond becomes select).
        timed = {"plain": (jax.jit(fn), jax.random.key(0))}
        for n in (1, seeds):
            timed[n] = (jax.jit(jax.vmap(fn)), jax.random.split(jax.random.key(0), n))
        calls = {}
        for n, (jitted, arg) in timed.items():
            _, compiled = compile_seconds(jitted, arg)
            block(compiled(arg))
            calls[n] = lambda c=compiled, a=arg: c(a)
        medians = interleaved_medians(calls, repeats)
        out[name] = (medians["plain"], medians[1], medians[seeds])
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--method", default="p-embrl")
    parser.add_argument("--env", default="pendulum")
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--parts-only", action="store_true", help="only the per-part seed scaling (minutes, not an hour)")
    args = parser.parse_args()
    if args.seeds < 1 or args.repeats < 1:
        parser.error(f"--seeds and --repeats must be >= 1, got {args.seeds} and {args.repeats}")
    env = envs.make(args.env)
    config = TrainConfig(method=args.method)
    print(f"machine: {machine()}; {args.method} on {args.env}, {config.num_outer_steps} outer steps\n")
    print("| part | 1 seed, no vmap (s) | 1 seed, vmap (s) | %d seeds, vmap (s) | ratio to 1 seed, vmap |" % args.seeds)
    print("|---|---|---|---|---|", flush=True)
    for name, (t0, t1, tn) in part_scaling(env, config, args.seeds, max(args.repeats, 3)).items():
        print(f"| one {name} | {t0:.3f} | {t1:.3f} | {tn:.3f} | {tn / t1:.2f}x |", flush=True)
    if args.parts_only:
        return
    print("\n| what | compile (s) | run (s) |")
    print("|---|---|---|", flush=True)
    cp, sps = ppo_throughput(env, config, max(args.repeats, 3))
    print(f"| one ppo_train call ({config.ppo.total_steps} model steps) | {cp:.1f} | {sps:,.0f} steps/s |", flush=True)
    c1, t1 = time_run(env, config, 1, args.repeats)
    print(f"| 1 seed | {c1:.1f} | {t1:.1f} |", flush=True)
    cn, tn = time_run(env, config, args.seeds, args.repeats)
    print(f"| {args.seeds} seeds (vmap) | {cn:.1f} | {tn:.1f} ({tn / t1:.2f}x of 1 seed) |", flush=True)


if __name__ == "__main__":
    main()

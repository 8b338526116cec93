"""DreamerV3's cost on pendulum: one training update and the whole loop's environment steps per second.

    python -m benchmarks.dreamer [--repeats 3] [--seeds 1,8] [--outer-steps 2]

With the default ``DreamerConfig`` (our CPU preset: deter 256, units 64,
batch 16 x 32, imagination horizon 15) on ``envs.make("pendulum")``:

* **update**: one ``dreamer.agent.update`` (world model + actor + critic
  gradient step and the slow critic's EMA) on a replayed batch, for 1 seed
  and for S seeds vmapped (S agents, S batches, one call);
* **loop**: ``Trainer.chunk`` of ``--outer-steps`` outer steps (collect one
  episode per seed through ``rollout.run_policy``, the scheduled updates —
  ``train_ratio`` 256 makes 50 per 100-step episode — and an evaluation of 4
  episodes), reported as real environment steps per second over all seeds.

Compile time is reported apart; run times are medians of interleaved
repeats, so the 1-seed and S-seed rows share the machine's load.
"""

from __future__ import annotations

import argparse

import jax

import envs
from benchmarks.timing import compile_seconds, interleaved_medians, machine
from embrl_jax.dreamer import DreamerConfig, agent, make_dreamer_trainer, sample_steps


def _prepared(trainer, config, seeds: int):
    """``seeds`` trainer states after one outer step (the replay holds an episode), and a batch for each."""
    keys = jax.random.split(jax.random.key(0), seeds)
    states, _ = jax.jit(jax.vmap(lambda k: trainer.chunk(trainer.init(k), 1)))(keys)
    batch_keys = jax.random.split(jax.random.key(1), seeds)
    steps = jax.jit(jax.vmap(lambda k, b: sample_steps(k, b, config.batch_size, config.batch_length)))(
        batch_keys, states.buffer
    )
    return states, steps


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seeds", default="1,8")
    parser.add_argument("--outer-steps", type=int, default=2)
    args = parser.parse_args()
    env = envs.make("pendulum")
    config = DreamerConfig()
    trainer = make_dreamer_trainer(env, config)
    seed_counts = [int(s) for s in args.seeds.split(",")]
    fns, compile_s, env_steps = {}, {}, {}
    for seeds in seed_counts:
        states, steps = _prepared(trainer, config, seeds)
        keys = jax.random.split(jax.random.key(2), seeds)
        update = jax.jit(jax.vmap(lambda k, a, s: agent.update(k, a, s, config)))
        compile_s[("update", seeds)], fn = compile_seconds(update, keys, states.agent, steps)
        fns[("update", seeds)] = lambda fn=fn, k=keys, a=states.agent, s=steps: fn(k, a, s)
        loop = jax.jit(jax.vmap(lambda s: trainer.chunk(s, args.outer_steps)))
        compile_s[("loop", seeds)], fn = compile_seconds(loop, states)
        fns[("loop", seeds)] = lambda fn=fn, s=states: fn(s)
        env_steps[seeds] = seeds * args.outer_steps * config.trajectories_per_step * int(env.horizon)
    runs = interleaved_medians(fns, args.repeats)
    print(f"machine: {machine()}; pendulum, DreamerConfig() defaults, median of {args.repeats} repeats\n")
    print("| what | seeds | compile (s) | run (s) | per seed (s) | env steps / s (all seeds) |")
    print("|---|---|---|---|---|---|")
    for (what, seeds), run in runs.items():
        rate = f"{env_steps[seeds] / run:.1f}" if what == "loop" else "-"
        label = "one update" if what == "update" else f"{args.outer_steps} outer steps"
        print(f"| {label} | {seeds} | {compile_s[(what, seeds)]:.1f} | {run:.3f} | {run / seeds:.3f} | {rate} |",
              flush=True)


if __name__ == "__main__":
    main()

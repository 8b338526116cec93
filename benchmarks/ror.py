"""Time per ROR model-learning step and PPO call beside OR's, on occluded_cartpole (B = 16, T = 100).

    python -m benchmarks.ror [--repeats 5] [--tasks occluded_cartpole,pendulum]

One model-learning step is ``em_iterations * m_steps`` (3 x 20, the
defaults) optimizer steps for both: OR's on its feed-forward one-step MSE,
ROR's on the LSTM's, backpropagated through whole episodes; with the
``TrainConfig`` defaults (hidden (64, 64): ROR's LSTM has 64 units), plus the
reward fit where the task's reward must be learned (neither fits one on
occluded_cartpole, whose reward is a function of the observed ``x, theta``).
Compile time is reported
separately; run time is the median of interleaved repeats of the jitted step;
the ratio is ROR's time over OR's in the same run. The PPO row is one
``ppo_train`` call of ``TrainConfig().ppo`` (20 updates of 64 x 64 model
steps) inside each learner's model MDP, from the learner's initial model:
the recurrent MDP steps the LSTM at every model step.

Measured (x86_64, 2 cores, jax 0.10.2 on cpu, nothing else running, 3 repeats)::

    | task              | what                    | compile (s) | run (s) | ROR / OR |
    | occluded_cartpole | or model-learning step  | 1.7         | 0.051   | 1        |
    | occluded_cartpole | or PPO call             | 3.5         | 0.574   | 1        |
    | occluded_cartpole | ror model-learning step | 3.2         | 0.492   | 9.6      |
    | occluded_cartpole | ror PPO call            | 4.1         | 0.993   | 1.7      |

The LSTM's 100 sequential steps, forward and backward, cost the 10x of the
model step; the recurrent MDP steps the LSTM at every PPO model step.
"""

from __future__ import annotations

import argparse

import jax

import envs
from benchmarks.timing import compile_seconds, interleaved_medians, machine
from embrl_jax import ppo
from embrl_jax.learners import make_learner
from embrl_jax.rollout import random_rollouts
from embrl_jax.train import TrainConfig


def time_steps(task: str, repeats: int, batch_size: int = 16, horizon: int = 100) -> dict:
    """``{method: (compile s, step s)}`` for OR and ROR on ``task``."""
    env = envs.make(task, horizon=horizon)
    batch = jax.jit(lambda k: random_rollouts(env, k, batch_size))(jax.random.key(0))
    key = jax.random.key(2)
    compiled, compile_s = {}, {}
    for method in ("or", "ror"):
        config = TrainConfig(method=method)
        learner = make_learner(env, config)
        state = learner.init(jax.random.key(1))
        compile_s[method], fn = compile_seconds(jax.jit(learner.step), key, state, batch)
        compiled[method] = (lambda fn=fn, s=state: fn(key, s, batch))
        policy = ppo.ppo_init(jax.random.key(3), config.ppo, learner.policy_dim, env.action_dim, learner.policy_angle_dims)
        train_ppo = jax.jit(lambda k, p, s, lr=learner, c=config: ppo.ppo_train(k, p, lr.mdp(s), c.ppo))
        compile_s[f"{method} ppo"], fn = compile_seconds(train_ppo, key, policy, state)
        compiled[f"{method} ppo"] = (lambda fn=fn, p=policy, s=state: fn(key, p, s))
    runs = interleaved_medians(compiled, repeats)
    return {m: (compile_s[m], runs[m]) for m in compiled}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--tasks", default="occluded_cartpole")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    print(f"machine: {machine()}; B = 16, T = 100, 60 optimizer steps per model step, median of {args.repeats}\n")
    print("| task | what | compile (s) | run (s) | ROR / OR |")
    print("|---|---|---|---|---|")
    for task in [t.strip() for t in args.tasks.split(",") if t.strip()]:
        rows = time_steps(task, args.repeats)
        for name, (compile_s, run) in rows.items():
            method, _, part = name.partition(" ")
            what = f"{method} {'PPO call' if part else 'model-learning step'}"
            ratio = run / rows[name.replace("ror", "or", 1)][1]
            ratio_text = f"{ratio:.1f}" if method == "ror" else "1"
            print(f"| {task} | {what} | {compile_s:.1f} | {run:.3f} | {ratio_text} |", flush=True)


if __name__ == "__main__":
    main()

"""Simulation throughput of the task suite: environment steps per second with vmapped copies.

One environment step is ``transition`` + ``observe`` + ``reward`` with a
uniformly random action (what data collection costs, before any filter or
policy). Each task is timed as one jitted ``lax.scan`` of ``--num-steps``
steps over ``--num-envs`` vmapped copies; compile time is reported
separately, the run time is the median of ``--repeats`` calls (interleaved
across tasks), each ended by ``block_until_ready``.

As a peer, brax's own ``inverted_pendulum`` (``env.step`` under brax's
``VmapWrapper``) is timed in the same run next to the brax -> POMDP adapter
of the same environment and the native ``occluded_cartpole`` (the same
physical system written directly in JAX), reported as ratios.

Run from the repository root::

    python -m benchmarks.envs               # all tasks and the brax rows
    python -m benchmarks.envs --no-brax     # native tasks only

It prints a markdown table.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import sys
import warnings
from pathlib import Path

if __package__ in (None, ""):
    # Run as a file, this folder would come first on the path and its own name
    # would shadow the ``envs`` package; put the repository root there instead.
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import jax
import jax.numpy as jnp

import envs
from benchmarks.timing import compile_seconds, interleaved_medians, machine


def _task_step_fn(env, num_envs: int, num_steps: int):
    """``key -> final states``: ``num_steps`` vmapped steps of ``env`` with random actions."""
    low, high = jnp.asarray(env.action_low), jnp.asarray(env.action_high)

    def _one(key, state):
        key_action, key_trans, key_obs = jax.random.split(key, 3)
        action = jax.random.uniform(key_action, low.shape, minval=low, maxval=high)
        nxt = env.transition(key_trans, state, action)
        obs = env.observe(key_obs, nxt)
        reward = env.reward(state, action, nxt)
        return nxt, obs, reward

    def _step(carry, key):
        """One step of every copy."""
        states, total = carry
        nxt, obs, reward = jax.vmap(_one)(jax.random.split(key, num_envs), states)
        # Reduce the observation so it is not dead code.
        total = total + reward + jnp.nansum(obs.reshape(num_envs, -1), axis=-1)
        return (nxt, total), None

    def run(key):
        key_init, key_steps = jax.random.split(key)
        states = jax.vmap(env.init)(jax.random.split(key_init, num_envs))
        carry = (states, jnp.zeros(num_envs, states.dtype))
        (states, total), _ = jax.lax.scan(_step, carry, jax.random.split(key_steps, num_steps))
        return states, total

    return jax.jit(run)


def _brax_native_step_fn(name: str, num_envs: int, num_steps: int):
    """``key -> final states``: brax's own vmapped ``env.step`` with random actions."""
    from brax.envs.wrappers.training import VmapWrapper

    from envs.brax_interop import load_brax_env

    env = VmapWrapper(load_brax_env(name, "generalized"))

    def _step(state, key):
        """One step of every copy."""
        action = jax.random.uniform(key, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
        return env.step(state, action), None

    def run(key):
        key_reset, key_steps = jax.random.split(key)
        state = env.reset(jax.random.split(key_reset, num_envs))
        state, _ = jax.lax.scan(_step, state, jax.random.split(key_steps, num_steps))
        return state.pipeline_state.q, state.reward

    return jax.jit(run)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, default=4096)
    parser.add_argument("--num-steps", type=int, default=20, help="steps per timed call")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-brax", action="store_true", help="skip the brax rows")
    args = parser.parse_args(argv)

    # name -> (state dim, observation shape, jitted run)
    cases = {}
    for name in envs.names():
        env = envs.make(name)
        obs = "x".join(map(str, env.obs_shape))
        cases[name] = (env.state_dim, obs, _task_step_fn(env, args.num_envs, args.num_steps))
    native_name = "brax inverted_pendulum, native env.step (peer)"
    if not args.no_brax:
        warnings.filterwarnings("ignore", message="Brax System")
        # brax prints notices about optional backends on import; keep stdout the table.
        with contextlib.redirect_stdout(sys.stderr):
            from envs.brax_interop import from_brax

        for name in ("inverted_pendulum", "reacher"):
            task = from_brax(name)
            cases[f"brax:{name} (adapter)"] = (
                task.state_dim,
                str(task.obs_dim),
                _task_step_fn(task, args.num_envs, args.num_steps),
            )
        cases[native_name] = (4, "4", _brax_native_step_fn("inverted_pendulum", args.num_envs, args.num_steps))

    key = jax.random.key(0)
    compile_s, compiled = {}, {}
    for name, (_, _, fn) in cases.items():
        compile_s[name], compiled[name] = compile_seconds(fn, key)
        jax.block_until_ready(compiled[name](key))  # warm-up
        print(f"# {name}: compiled in {compile_s[name]:.2f} s", file=sys.stderr, flush=True)
    run_s = interleaved_medians({name: functools.partial(fn, key) for name, fn in compiled.items()}, args.repeats)

    steps = args.num_envs * args.num_steps
    print(f"Environment steps per second, {args.num_envs} vmapped copies, {args.num_steps} steps per call, "
          f"median of {args.repeats}; compile time separate.\n")
    print(f"Machine: {machine()}.\n")
    print("| task | D | observation | compile (s) | steps/s | us per env step |")
    print("|---|---:|---|---:|---:|---:|")
    for name, (dim, obs, _) in cases.items():
        per_step = run_s[name] / steps
        print(f"| {name} | {dim} | {obs} | {compile_s[name]:.2f} | {1 / per_step:,.0f} | {1e6 * per_step:.3f} |")
    if native_name in run_s:
        native = run_s[native_name]
        print()
        print("Time per step relative to brax's native inverted_pendulum step (< 1 is faster):")
        print(f"- brax -> POMDP adapter of inverted_pendulum: {run_s['brax:inverted_pendulum (adapter)'] / native:.2f}")
        print(f"- occluded_cartpole (the same system in plain JAX, RK4): {run_s['occluded_cartpole'] / native:.3f}")


if __name__ == "__main__":
    main()

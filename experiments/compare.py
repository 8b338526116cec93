"""Final evaluation return of each method on one task, over vmapped seeds.

    python -m experiments.compare --env pendulum --methods p-embrl,or,tsr --seeds 5 [--outer-steps N]
        [--set policy_updates=model_step --set em.m_step_samples=8 --out FILE]

Each method runs ``make_train`` with its default ``TrainConfig`` (our
choices, see ``embrl_jax/train.py``), all seeds in one ``jax.vmap``. Prints a
markdown table: mean final return with a 95% Student-t interval, the score
normalized as (method - random) / (TSR - random) when TSR is among the
methods, and wall time. Writes ``--out`` (default
``results/compare/<env>.json``): the command, the machine, the random return
and each method's per-seed results, after each method. It resumes: methods
already in the file (for the same seeds and outer steps) are kept and not
run again, so a killed run continues with the next method, and a later
``--methods`` adds methods to the same table. ``--set FIELD=VALUE``
(repeatable; ``em.`` and ``ppo.`` for the nested configs, values as on the
``embrl`` command line) changes a ``TrainConfig`` setting for every method
alike; the settings are part of the file's setup, so runs with other
settings need their own ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import jax
import numpy as np

import envs
from benchmarks.timing import machine
from embrl_jax.stats import mean_interval
from embrl_jax.rollout import random_return
from embrl_jax.train import TrainConfig, make_train
from experiments import command_line, parse_settings, with_settings


def interval(values):
    """Mean and 95% Student-t half-width over seeds (NaN half-width for one seed)."""
    mean, half = mean_interval(values)
    return float(mean), float(half) if len(values) > 1 else float("nan")


def read_results(path: str, setup: dict) -> dict:
    """The results already in ``path`` for the same setup (empty if none; an error if the setup differs)."""
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        data = json.load(f)
    if data.get("setup") != setup:
        raise SystemExit(f"{path} holds results for {data.get('setup')}, not {setup}: pass another --out")
    return data


def write_results(path: str, data: dict) -> None:
    """``data`` as JSON at ``path``, written to a temporary file first so that a killed run leaves the old one."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path + ".tmp", "w") as f:
        json.dump(data, f, indent=1)
    os.replace(path + ".tmp", path)


def method_config(method: str, overrides: dict, outer_steps: int | None) -> TrainConfig:
    """``TrainConfig(method=method)`` with the ``--set`` settings (``experiments.parse_settings``) and outer steps."""
    config = with_settings(TrainConfig(method=method), overrides)
    return dataclasses.replace(config, num_outer_steps=outer_steps) if outer_steps else config


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="pendulum")
    parser.add_argument("--methods", default="p-embrl,or,tsr")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--outer-steps", type=int, default=None)
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="a TrainConfig setting for every method (repeatable), e.g. em.m_step_samples=8")
    parser.add_argument("--out", default=None, help="JSON file (default results/compare/<env>.json)")
    args = parser.parse_args()
    overrides = parse_settings(args.set)
    if overrides and not args.out:
        raise SystemExit("--set changes the setup: pass an --out for its results")
    out = args.out or os.path.join("results", "compare", f"{args.env}.json")
    command = command_line("compare")
    setup = {"env": args.env, "seeds": args.seeds, "outer_steps": args.outer_steps}
    if overrides:
        setup["settings"] = sorted(args.set)
    previous = read_results(out, setup)
    env = envs.make(args.env)
    keys = jax.random.split(jax.random.key(0), args.seeds)
    rand = float(random_return(env, jax.random.key(123), 64))
    results = previous.get("results", {})
    record = {"setup": setup, "commands": previous.get("commands", []) + [command], "machine": machine()}
    for method in args.methods.split(","):
        if method in results:
            print(f"{method}: kept from {out}", flush=True)
            continue
        config = method_config(method, overrides, args.outer_steps)
        start = time.perf_counter()
        _, metrics = jax.jit(jax.vmap(make_train(env, config)))(keys)
        final = np.asarray(metrics.eval_return)[:, -1]
        results[method] = {
            "final_returns": final.tolist(),
            "curve_mean": np.asarray(metrics.eval_return).mean(0).tolist(),
            "model_error": np.asarray(metrics.model_error)[:, -1].tolist(),
            "estimation_error": np.asarray(metrics.estimation_error)[:, -1].tolist(),
            "env_steps": int(np.asarray(metrics.env_steps)[0, -1]),
            "seconds": time.perf_counter() - start,
        }
        print(method, results[method], flush=True)
        write_results(out, {**record, "random_return": rand, "results": results})
    tsr = np.mean(results["tsr"]["final_returns"]) if "tsr" in results else None
    print(f"\n{args.env}: {args.seeds} seeds, random policy return {rand:.1f}; machine: {machine()}\n")
    print("| method | final return (mean ± 95% CI) | normalized | model error | estimation error | wall (s, all seeds) |")
    print("|---|---|---|---|---|---|")
    for method, r in results.items():
        mean, half = interval(r["final_returns"])
        norm = f"{(mean - rand) / (tsr - rand):.2f}" if tsr is not None and tsr != rand else "-"
        print(
            f"| {method} | {mean:.1f} ± {half:.1f} | {norm} | {np.nanmean(r['model_error']):.4f} | "
            f"{np.nanmean(r['estimation_error']):.3f} | {r['seconds']:.0f} |"
        )


if __name__ == "__main__":
    main()

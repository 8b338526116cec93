"""Tracing, lowering and compiling the default ``embrl train``'s program, with the persistent cache cold and warm.

    python -m benchmarks.compile [--env pendulum] [--method p-embrl] [--repeats 3]

The program is the one ``embrl train`` compiles by default (one seed,
``TrainConfig(method=...)``, one outer step per chunk): ``jax.jit(jax.vmap(
lambda s: trainer.chunk(s, 1)))`` of ``make_trainer(env, config)``, the
driver's chunk (``embrl_jax.cli.driver.execute``). Each measurement runs in
a fresh interpreter, so nothing is cached in memory; it times
``jitted.trace(state)``, ``.lower()`` and ``.compile()`` apart. Three cases:
``off`` (no persistent cache), ``cold`` (an empty cache folder: compiles
and writes the executable) and ``warm`` (the folder a cold run filled: loads
it). The table gives the median over ``--repeats`` fresh interpreters per
case, in seconds, and the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap

import numpy as np

from benchmarks.timing import machine

_CHILD = textwrap.dedent(
    """
    import json, sys, time
    import jax
    from embrl_jax.cli.command import enable_compilation_cache
    enable_compilation_cache(sys.argv[3])
    import envs
    from embrl_jax.train import TrainConfig, make_trainer
    trainer = make_trainer(envs.make(sys.argv[1]), TrainConfig(method=sys.argv[2]))
    state = jax.jit(lambda: jax.vmap(trainer.init)(jax.random.split(jax.random.key(0), 1)))()
    chunk = jax.jit(jax.vmap(lambda s: trainer.chunk(s, 1)))
    t0 = time.perf_counter(); traced = chunk.trace(state)
    t1 = time.perf_counter(); lowered = traced.lower()
    t2 = time.perf_counter(); lowered.compile()
    t3 = time.perf_counter()
    print("TIMES", json.dumps({"trace": t1 - t0, "lower": t2 - t1, "compile": t3 - t2}))
    """
)


def _measure(env: str, method: str, cache: str) -> dict:
    environ = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR",)}
    out = subprocess.run([sys.executable, "-c", _CHILD, env, method, cache], env=environ,
                         capture_output=True, text=True, check=True)  # fmt: skip
    return json.loads(out.stdout.split("TIMES ")[1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="pendulum")
    parser.add_argument("--method", default="p-embrl")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    runs: dict[str, list[dict]] = {"off": [], "cold": [], "warm": []}
    for _ in range(args.repeats):
        runs["off"].append(_measure(args.env, args.method, "none"))
        with tempfile.TemporaryDirectory() as folder:
            runs["cold"].append(_measure(args.env, args.method, folder))
            runs["warm"].append(_measure(args.env, args.method, folder))
    print(f"`embrl train --env {args.env} --method {args.method}`'s chunk, median of {args.repeats} fresh interpreters")
    print(f"({machine()}):\n")
    print("| cache | trace s | lower s | compile s |")
    print("|---|---|---|---|")
    for case, times in runs.items():
        med = {k: float(np.median([t[k] for t in times])) for k in ("trace", "lower", "compile")}
        print(f"| {case} | {med['trace']:.2f} | {med['lower']:.2f} | {med['compile']:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

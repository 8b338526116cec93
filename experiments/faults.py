"""Learning through a glitching sensor: the training loop with and without the outlier gate (issue 18).

    python -m experiments.faults [--env pendulum] [--methods ek-embrl,p-embrl] [--seeds 5]
        [--glitch-rate 0.02] [--threshold 25] [--set FIELD=VALUE]... [--out results/faults]

For each method, four runs of ``make_train`` with ``TrainConfig``'s defaults
(changed for every run by ``--set``, as in ``experiments.compare``; the
settings are part of the setup, so they need an ``--out`` of their own)
(all seeds in one ``jax.vmap``, the same keys in every run): the clean task
and the task with a glitching sensor (``glitching``: each reading is
replaced by ``GLITCH_VALUE`` in every entry with probability
``--glitch-rate``, during data collection and evaluation alike), each with
``EMConfig.outlier_threshold`` off and at ``--threshold`` (which gates the
E-step's filters and the online filter the policy runs through). Writes
``OUT/runs.json`` after each run (it resumes: runs already there for the same
setup are kept), ``OUT/summary.md`` (final return mean with its 95% Student-t
interval, observations gated and trajectories dropped over the run, wall time)
and ``OUT/figure.png`` (evaluation return against real environment steps, one
panel per method).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from benchmarks.timing import machine
from embrl_jax.cli.plots import Curve, draw_curves
from embrl_jax.train import make_train
from experiments import command_line, parse_settings
from experiments.compare import method_config, read_results, write_results, interval

GLITCH_VALUE = 100.0  # far outside every task's observation range: a stuck or overflowing sensor


def glitching(env, rate: float, value: float = GLITCH_VALUE):
    """``env`` with a sensor that returns ``value`` in every entry with probability ``rate`` per reading."""
    base = type(env)

    @dataclasses.dataclass(frozen=True)
    class Glitching(base):
        glitch_rate: float = rate

        def observe(self, key, state):
            key_sensor, key_glitch = jax.random.split(key)
            observation = base.observe(self, key_sensor, state)
            glitch = jax.random.uniform(key_glitch) < self.glitch_rate
            return jnp.where(glitch, jnp.full_like(observation, value), observation)

    Glitching.__name__ = Glitching.__qualname__ = f"Glitching{base.__name__}"
    fields = {f.name: getattr(env, f.name) for f in dataclasses.fields(env) if f.init}
    return Glitching(**fields)


RUNS = (("clean", None), ("glitching", None), ("glitching", "gate"), ("clean", "gate"))


def _label(sensor: str, gate: str | None) -> str:
    return f"{sensor}, {'gate' if gate else 'no gate'}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="pendulum")
    parser.add_argument("--methods", default="ek-embrl,p-embrl")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--glitch-rate", type=float, default=0.02)
    parser.add_argument("--threshold", type=float, default=25.0)
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="a TrainConfig setting for every run (repeatable), e.g. em.weight_decay=3")
    parser.add_argument("--out", default=None, help="results folder (default results/faults)")
    args = parser.parse_args(argv)
    overrides = parse_settings(args.set)
    if overrides and not args.out:
        raise SystemExit("--set changes the setup: pass an --out for its results")
    if args.seeds < 1 or not 0.0 < args.glitch_rate < 1.0 or not args.threshold > 0.0:
        raise SystemExit("--seeds must be positive, --glitch-rate in (0, 1) and --threshold > 0")
    out = args.out or os.path.join("results", "faults")
    path = os.path.join(out, "runs.json")
    setup = {"env": args.env, "seeds": args.seeds, "glitch_rate": args.glitch_rate, "threshold": args.threshold,
             "glitch_value": GLITCH_VALUE}
    if overrides:
        setup["settings"] = sorted(args.set)
    previous = read_results(path, setup)
    command = command_line("faults", argv)
    record = {"setup": setup, "commands": [*previous.get("commands", []), command], "machine": machine()}
    results = previous.get("results", {})
    clean = envs.make(args.env)
    tasks = {"clean": clean, "glitching": glitching(clean, args.glitch_rate)}
    keys = jax.random.split(jax.random.key(0), args.seeds)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for method in methods:
        for sensor, gate in RUNS:
            name = f"{method}/{_label(sensor, gate)}"
            if name in results:
                print(f"{name}: kept", flush=True)
                continue
            config = method_config(method, overrides, None)
            threshold = args.threshold if gate else None
            config = dataclasses.replace(config, em=dataclasses.replace(config.em, outlier_threshold=threshold))
            start = time.perf_counter()
            _, metrics = jax.jit(jax.vmap(make_train(tasks[sensor], config)))(keys)
            returns = np.asarray(metrics.eval_return)
            results[name] = {
                "returns": returns.tolist(),
                "env_steps": np.asarray(metrics.env_steps)[0].tolist(),
                "num_gated": np.asarray(metrics.num_gated).sum(axis=1).tolist(),
                "num_dropped": np.asarray(metrics.num_dropped).sum(axis=1).tolist(),
                "seconds": time.perf_counter() - start,
            }
            print(name, f"final {interval(returns[:, -1])}", flush=True)
            write_results(path, {**record, "results": results})
    write_summary(out, setup, record, results, methods)
    return 0


def write_summary(out: str, setup: dict, record: dict, results: dict, methods: list[str]) -> None:
    lines = [
        f"{setup['env']}, {setup['seeds']} seeds, glitch rate {setup['glitch_rate']} (readings set to "
        f"{setup['glitch_value']:g}), gate threshold {setup['threshold']:g}; {record['machine']}",
        "",
        "| method | sensor, gate | final return (mean ± 95% CI) | observations gated (per seed, whole run) | "
        "trajectories dropped | wall (s, all seeds) |",
        "|---|---|---|---|---|---|",
    ]
    for method in methods:
        for sensor, gate in RUNS:
            r = results.get(f"{method}/{_label(sensor, gate)}")
            if r is None:
                continue
            mean, half = interval(np.asarray(r["returns"])[:, -1])
            lines.append(f"| {method} | {_label(sensor, gate)} | {mean:.1f} ± {half:.1f} | "
                         f"{np.mean(r['num_gated']):.0f} | {np.sum(r['num_dropped']):.0f} | {r['seconds']:.0f} |")
    with open(os.path.join(out, "summary.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    shown = [m for m in methods if any(k.startswith(m + "/") for k in results)]
    if not shown:
        return
    fig = Figure(figsize=(4.5 * len(shown), 3.6), dpi=150, layout="constrained")
    FigureCanvasAgg(fig)
    for ax, method in zip(np.atleast_1d(fig.subplots(1, len(shown))), shown):
        curves = [Curve(_label(s, g), setup["env"], np.asarray(r["env_steps"]), np.asarray(r["returns"]))
                  for s, g in RUNS if (r := results.get(f"{method}/{_label(s, g)}"))]
        draw_curves(ax, curves)
        ax.set_title(method, fontsize=9)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("evaluation return")
        ax.legend(fontsize=7, frameon=False)
    fig.savefig(os.path.join(out, "figure.png"))


if __name__ == "__main__":
    sys.exit(main())

"""Table 3: offline landmark navigation, the paper's real-robot protocol (§VII-C) in simulation.

    python -m experiments.table3 [--methods p-embrl,tsr,or,ror] [--datasets 5] [--runs 5] [--seeds N]
        [--prealign] [--holdout K] [--model-steps 50] [--ppo-updates 200] [--set FIELD=VALUE]...
        [--out results/table3]

Protocol. ``--datasets`` datasets (dataset ``d`` from key ``fold_in(key(0),
d)``), each ``--trajectories`` (50) episodes of ``--horizon`` (60) steps on
``landmark_nav``, collected by a fixed forward-walking policy perturbed with
pink noise: ``a_t = (0.7, 0, 0) + sqrt(0.2) n_t``, ``n`` unit-variance ``1/f``
noise per action coordinate (``embrl_jax.offline``). The forward command
0.7 walks about 2.9 m in 60 steps, past the goal's distance (2.7 m), and the
noise variance is the paper's exploration covariance 0.2; the pink noise's
slow drift makes the walks fan out around the obstacle (final lateral
spread about 1.3 m). Every method then learns offline from one dataset
(``embrl_jax.offline.make_offline``: its learner's model-learning steps on
batches of the dataset, PPO in the learned model after each, no further data),
``--runs`` runs per dataset (run ``r`` from key ``fold_in(fold_in(key(1), d),
r)``, the same for every method), all runs of a (dataset, method) block in one
``jax.vmap``. Each learned policy runs ``eval_episodes`` (8) deterministic
episodes on the true system through the method's online filter (P-EMBRL and
TSR: a particle filter with maximum-likelihood data association on the raw
detections; OR and ROR: the encoded detections); its return is their mean
total reward.

Budget (the same for every method; ``embrl_jax.offline``): 50 model-learning
steps on batches of 16 and 200 PPO updates (4 after each model-learning
step), the totals of a default ``TrainConfig`` run (10 outer steps of 5
model-learning steps and 20 PPO updates), every other setting
``TrainConfig``'s default. The dataset's 50 episodes are about the 80 a
default online run collects.

``--prealign`` (off by default) is the paper's pre-processing: every
detection of the dataset is labelled with the landmark it matches at the
true state (the simulation's on-board localization; ``envs.landmark_aligned``)
and models learn with known correspondences. Only P-EMBRL's learning uses
the labels (its E-step's observation density); TSR learns from the states,
and OR and ROR regress an encoding of the set of detections that the labels
do not change, so their rows are the unaligned ones, recomputed. Policies
always run on the raw sensor.

Writes to ``--out`` (default ``results/table3``, ``results/table3/prealigned``
with ``--prealign``): ``runs.csv`` (one row per dataset, run and method:
``dataset, run, method, return, wall``, then the filter's estimation error,
the one-step model error on the dataset's true states, the final ELBO,
accepted-update fraction, smoothed fraction, last PPO return, the
``commit`` of the code that ran it and the ``selected_step``: the
model-learning steps behind the model the policy used, all of them unless
``--holdout K`` early-stops on each dataset's last K trajectories, which
every method then does not learn from), ``steps.csv``
(per model-learning step: ELBO, accepted fraction, smoothed fraction),
``summary.csv`` (per method: mean, 95% Student-t half-width, median, min,
max of the returns over all runs, the normalized score (mean - random) /
(TSR - random) (empty where TSR is not above random), the mean smoothed
fraction and the wall seconds, plus a ``random`` row of 64 uniformly
random-action episodes), ``table.md`` and
``setup.json`` (the setup, each method's config, the commands, and
every machine that trained rows into the folder, the latest as
``machine``; a resume with nothing left to train adds none). ``wall``
is a block's seconds (compilation included in a method's first block)
divided by its runs. After each block the files are rewritten;
a rerun skips the blocks already there, so a killed run resumes; a different
setup or config needs another ``--out``.

``--set FIELD=VALUE`` (repeatable, needs ``--out``) changes a ``TrainConfig``
setting for every method, as in ``experiments.reproduce``; the protocol's
own settings (model steps, PPO updates, evaluation episodes, PPO after
each model-learning step) are refused there and keep their flags. The
results made with the former weight decay of 3 resume with ``--set
em.weight_decay=3 --out results/table3/wd3`` (``results/table3/wd3/prealigned``
with ``--prealign``, ``results/ablation`` for the ablation): their stored
configs are then this command's.

``--seeds N`` is N trials per method, ``N / datasets`` runs per dataset
(``--seeds 30`` is the paper's trial count on a GPU). ``--tiny`` shrinks
networks, particles and PPO batches for smoke tests.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import re
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from benchmarks.timing import machine
from embrl_jax import ppo
from embrl_jax.config import TRAIN_EM, TrainConfig
from embrl_jax.offline import OFFLINE_MODEL_STEPS, OFFLINE_PPO_UPDATES, collect_dataset, make_offline, offline_config
from embrl_jax.rollout import random_rollouts
from embrl_jax.stats import mean_interval
from envs.landmark_aligned import aligned, prealign
from experiments import command_line, commit, parse_settings, positive_int, with_settings

TASK = "landmark_nav"
METHODS = ("p-embrl", "tsr", "or", "ror")
REFERENCE = "tsr"  # the normalization's 1
NUM_TRAJECTORIES = 50  # n, the paper's
BASE_ACTION = (0.7, 0.0, 0.0)  # walk forward (normalized command)
NOISE_COV = 0.2  # variance of the pink action noise, the paper's exploration covariance
RANDOM_EPISODES = 64
SMOOTHING_METHODS = ("p-embrl", "ek-embrl", "ek-embrl-1", "ek-embrl-2")  # learners with a filter/smoother choice

RUN_COLUMNS = (
    "dataset", "run", "method", "return", "wall",
    "estimation_error", "model_error", "elbo", "accept_rate", "smoothed_fraction", "ppo_return", "commit",
    "selected_step",
)  # fmt: skip
STEP_COLUMNS = ("dataset", "run", "method", "step", "elbo", "accept_rate", "smoothed_fraction")
SUMMARY_COLUMNS = (
    "method", "n", "mean", "ci95", "median", "min", "max", "normalized", "smoothed_fraction", "wall",
)  # fmt: skip


def tiny_overrides() -> dict:
    """``TrainConfig`` fields of ``--tiny``: small networks, particles and PPO batches (smoke tests only)."""
    return dict(
        batch_size=2,
        eval_episodes=2,
        execution_particles=16,
        em=dataclasses.replace(TRAIN_EM, num_particles=16, num_smoothed=4, em_iterations=1, m_steps=2, hidden=(8,)),
        ppo=ppo.PPOConfig(num_envs=4, rollout_length=8, num_epochs=1, num_minibatches=2, hidden_sizes=(8,)),
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags ``table3`` and ``ablation`` share: trials, the protocol's sizes, the budget, the output."""
    parser.add_argument("--datasets", type=positive_int, default=5)
    parser.add_argument("--runs", type=positive_int, default=5, help="runs per dataset")
    parser.add_argument("--seeds", type=positive_int, default=None,
                        help="trials per method, split evenly over the datasets (sets --runs)")
    parser.add_argument("--prealign", action="store_true", help="learn from detections aligned at the true state")
    parser.add_argument("--trajectories", type=positive_int, default=NUM_TRAJECTORIES, help="n per dataset")
    parser.add_argument("--horizon", type=positive_int, default=None, help="T (default: the task's 60)")
    parser.add_argument("--model-steps", type=positive_int, default=OFFLINE_MODEL_STEPS)
    parser.add_argument("--ppo-updates", type=positive_int, default=OFFLINE_PPO_UPDATES)
    parser.add_argument("--eval-episodes", type=positive_int, default=None, help="default: TrainConfig's 8")
    parser.add_argument("--holdout", type=int, default=0, metavar="K",
                        help="hold out each dataset's last K trajectories and early-stop on them "
                        "(embrl_jax.offline.make_offline's holdout; default 0: learn from all)")
    parser.add_argument("--tiny", action="store_true", help="tiny networks and particles (smoke tests)")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="a TrainConfig setting for every method (repeatable), e.g. em.weight_decay=3; needs --out")
    parser.add_argument("--out", default=None)


def trials(args) -> tuple[int, int]:
    """``(datasets, runs per dataset)`` from the flags."""
    if args.seeds is None:
        return args.datasets, args.runs
    if args.seeds % args.datasets:
        raise SystemExit(f"--seeds {args.seeds} must be a multiple of --datasets {args.datasets}")
    return args.datasets, args.seeds // args.datasets


# Settings the protocol fixes or its own flags set, refused by --set.
_PROTOCOL_SETTINGS = {"model_steps": "--model-steps", "policy_updates": None, "ppo.num_updates": "--ppo-updates",
                      "eval_episodes": "--eval-episodes"}  # fmt: skip


def settings(args) -> dict:
    """``--set``'s settings (``experiments.parse_settings``); exits on one the protocol fixes, and without ``--out``."""
    parsed = parse_settings(args.set)
    for name in parsed:
        if name in _PROTOCOL_SETTINGS:
            flag = _PROTOCOL_SETTINGS[name]
            raise SystemExit(f"--set {name}: fixed by the protocol" + (f"; use {flag}" if flag else ""))
    if parsed and not args.out:
        raise SystemExit("--set changes the setup: pass an --out for its results")
    return parsed


def config(args, method: str, **em_changes) -> TrainConfig:
    """The offline ``TrainConfig`` of ``method`` at the flags' budget and ``--set``'s settings, then ``em_changes``
    (an ablation arm's)."""
    overrides = tiny_overrides() if args.tiny else {}
    if args.eval_episodes is not None:
        overrides["eval_episodes"] = args.eval_episodes
    base = with_settings(offline_config(method, args.model_steps, args.ppo_updates, **overrides), settings(args))
    return dataclasses.replace(base, em=dataclasses.replace(base.em, **em_changes)) if em_changes else base


def _setup(args, runs: int) -> dict:
    holdout = {"holdout": args.holdout} if args.holdout else {}  # absent at 0, as the records before it were made
    return holdout | {
        "task": TASK,
        "horizon": args.horizon,
        "trajectories": args.trajectories,
        "base_action": list(BASE_ACTION),
        "noise_cov": NOISE_COV,
        "model_steps": args.model_steps,
        "ppo_updates": args.ppo_updates,
        "eval_episodes": args.eval_episodes,
        "runs": runs,
        "prealign": args.prealign,
        "tiny": args.tiny,
    }


def _read_csv(path: str) -> list[dict]:
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _write_csv(path: str, columns, rows: list[dict]) -> None:
    with open(path + ".tmp", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(columns))
        writer.writeheader()
        writer.writerows(rows)
    os.replace(path + ".tmp", path)


def _write_json(path: str, data: dict) -> None:
    with open(path + ".tmp", "w") as f:
        json.dump(data, f, indent=1)
    os.replace(path + ".tmp", path)


def config_text(config, stored: str) -> str:
    """``repr(config)`` without the fields that ``stored``, an earlier version's repr, does not name and that
    hold their default (a field added since, at its default, leaves an earlier run's config what it was).

    Nested dataclasses are treated alike; any other difference still shows.
    """
    if not dataclasses.is_dataclass(config):
        return repr(config)
    parts = []
    for field in dataclasses.fields(config):
        if not field.repr:
            continue
        value = getattr(config, field.name)
        if field.default is not dataclasses.MISSING:
            default = field.default
        elif field.default_factory is not dataclasses.MISSING:
            default = field.default_factory()
        else:
            default = dataclasses.MISSING
        if value == default and not re.search(rf"\b{field.name}=", stored):
            continue
        parts.append(f"{field.name}={config_text(value, stored)}")
    return f"{type(config).__qualname__}({', '.join(parts)})"


def _open_record(out: str, setup: dict, configs: dict, command: str) -> dict:
    """``setup.json``'s record with this command added; exits when the folder holds another setup or config."""
    path = os.path.join(out, "setup.json")
    record = {"setup": setup, "configs": {}, "commands": []}
    if os.path.exists(path):
        with open(path) as f:
            record = json.load(f)
        if record["setup"] != setup:
            raise SystemExit(f"{path} holds results for {record['setup']}, not {setup}: pass another --out")
    for name, config in configs.items():
        stored = record["configs"].get(name)
        if stored is not None and stored != config_text(config, stored):
            raise SystemExit(f"{path} holds {name!r} with another config: pass another --out")
        record["configs"][name] = repr(config)
    if command not in record["commands"]:  # a resumed run lists its command once
        record["commands"].append(command)
    record.setdefault("machines", [record["machine"]] if "machine" in record else [])
    return record


def _note_machine(record: dict) -> None:
    """Adds this machine to ``record``'s machines; called for each block trained, so a resume with none left adds none.

    ``machines`` lists every machine that ran rows into the folder, in order
    (the same code can round differently on another); ``machine`` is the last.
    """
    here = machine()
    if here not in record["machines"]:
        record["machines"].append(here)
    record["machine"] = here


def choice_steps(config: TrainConfig) -> int:
    """The first model-learning steps a run's smoothed fraction is averaged over; 0 for learners without a smoother.

    With evidence-gated smoothing (§V-C) the steps in which the gate chooses
    between filter and smoother; without it all steps (the fraction is 1).
    """
    if config.method not in SMOOTHING_METHODS:
        return 0
    limit = config.em.gate_smoothing_steps if config.em.gate_smoothing else None
    return config.model_steps if limit is None else min(limit, config.model_steps)


def _block_rows(
    dataset: int, name: str, config: TrainConfig, metrics, wall: float, code: str | None
) -> tuple[list, list]:
    """``runs.csv`` and ``steps.csv`` rows of one (dataset, method) block's vmapped metrics; ``code``: its commit."""
    m = jax.tree.map(np.asarray, metrics)
    window = choice_steps(config)
    runs, steps = [], []
    for r in range(m.returns.shape[0]):
        fraction = float(np.mean(m.smoothed_fraction[r, :window])) if window else math.nan
        runs.append({
            "dataset": dataset, "run": r, "method": name, "return": float(np.mean(m.returns[r])),
            "wall": wall / m.returns.shape[0], "estimation_error": float(m.estimation_error[r]),
            "model_error": float(m.model_error[r]), "elbo": float(m.elbo[r, -1]),
            "accept_rate": float(np.mean(m.accept_rate[r])), "smoothed_fraction": fraction,
            "ppo_return": float(m.ppo_return[r]), "commit": code or "unknown",
            "selected_step": int(m.selected_step[r]),
        })  # fmt: skip
        for s in range(m.elbo.shape[1]):
            steps.append({
                "dataset": dataset, "run": r, "method": name, "step": s, "elbo": float(m.elbo[r, s]),
                "accept_rate": float(m.accept_rate[r, s]), "smoothed_fraction": float(m.smoothed_fraction[r, s]),
            })  # fmt: skip
    return runs, steps


def summarize(rows: list[dict], random_returns: np.ndarray, reference: str = REFERENCE) -> list[dict]:
    """``summary.csv``'s rows: per method (in order of appearance), then ``random``."""
    rand = float(np.mean(random_returns))
    by_method: dict[str, list[dict]] = {}
    for row in rows:
        by_method.setdefault(row["method"], []).append(row)
    ref = by_method.get(reference)
    ref_mean = float(np.mean([float(r["return"]) for r in ref])) if ref else math.nan
    scale = ref_mean - rand

    def stats(name, values, fraction, wall):
        mean, half = mean_interval(values)
        return {
            "method": name, "n": len(values), "mean": float(mean), "ci95": float(half) if len(values) > 1 else math.nan,
            "median": float(np.median(values)), "min": float(np.min(values)), "max": float(np.max(values)),
            "normalized": (float(mean) - rand) / scale if scale > 0 else math.nan,  # none where TSR <= random
            "smoothed_fraction": fraction, "wall": wall,
        }  # fmt: skip

    out = []
    for name, group in by_method.items():
        fractions = [float(r["smoothed_fraction"]) for r in group]
        fraction = float(np.mean(fractions)) if not all(math.isnan(f) for f in fractions) else math.nan
        out.append(stats(name, [float(r["return"]) for r in group], fraction, sum(float(r["wall"]) for r in group)))
    out.append(stats("random", np.asarray(random_returns, np.float64), math.nan, math.nan))
    return out


def markdown(summary: list[dict], title: str, notes: list[str]) -> str:
    """The summary as a markdown table (the paper's Table 3 columns, then ours)."""
    lines = [f"# {title}", "", *notes, "",
             "| method | mean ± 95% CI | median | min | max | normalized | smoothed fraction | wall (s) |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    fmt = lambda x, p=2: "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{p}f}"
    for s in summary:
        lines.append(
            f"| {s['method']} | {fmt(s['mean'])} ± {fmt(s['ci95'])} | {fmt(s['median'])} | {fmt(s['min'])} | "
            f"{fmt(s['max'])} | {fmt(s['normalized'])} | {fmt(s['smoothed_fraction'])} | {fmt(s['wall'], 0)} |"
        )
    return "\n".join(lines) + "\n"


def make_dataset(env, learn_env, index: int, num: int):
    """Dataset ``index``: ``num`` episodes of ``env`` under the base policy (prealigned for ``learn_env`` if it differs)."""
    data = jax.jit(lambda k: collect_dataset(k, env, num, BASE_ACTION, NOISE_COV))(jax.random.fold_in(jax.random.key(0), index))
    return data if learn_env is env else jax.jit(lambda d: prealign(learn_env, d))(data)


def run_keys(dataset: int, runs: int) -> jax.Array:
    """``(runs,)`` keys of the runs on ``dataset``, the same for every method."""
    base = jax.random.fold_in(jax.random.key(1), dataset)
    return jnp.stack([jax.random.fold_in(base, r) for r in range(runs)])


def _done(rows: list[dict], dataset: int, name: str, runs: int) -> bool:
    have = {int(r["run"]) for r in rows if int(r["dataset"]) == dataset and r["method"] == name}
    return have >= set(range(runs))


def run(args, arms: dict[str, TrainConfig], title: str, default_out: str, command: str) -> list[dict]:
    """Runs every missing (dataset, arm) block and rewrites the result files after each; returns the summary.

    Args:
      args: the parsed ``add_arguments`` flags.
      arms: name -> offline ``TrainConfig`` (the ``method`` column is the name).
      title: the heading of ``table.md``.
      default_out: the output folder without ``--out``.
      command: the command line, recorded in ``setup.json``.
    """
    num_datasets, runs = trials(args)
    out = args.out or default_out
    os.makedirs(out, exist_ok=True)
    code = commit()  # before this run writes into the folder (a committed results folder would read as -dirty)
    record = _open_record(out, _setup(args, runs), arms, command)
    _write_json(os.path.join(out, "setup.json"), record)
    env = envs.make(TASK) if args.horizon is None else envs.make(TASK, horizon=args.horizon)
    learn_env = aligned(env) if args.prealign else env
    random_returns = np.asarray(jax.jit(lambda k: jnp.sum(random_rollouts(env, k, RANDOM_EPISODES).rewards, -1))(
        jax.random.key(123)))
    paths = {name: os.path.join(out, name) for name in ("runs.csv", "steps.csv", "summary.csv", "table.md")}
    rows, steps = _read_csv(paths["runs.csv"]), _read_csv(paths["steps.csv"])
    compiled = {}
    for d in range(num_datasets):
        data = None
        for name, cfg in arms.items():
            if _done(rows, d, name, runs):
                continue
            _note_machine(record)  # before the block writes rows
            _write_json(os.path.join(out, "setup.json"), record)
            data = make_dataset(env, learn_env, d, args.trajectories) if data is None else data
            if name not in compiled:
                offline = make_offline(env, cfg, learn_env, holdout=args.holdout)
                compiled[name] = jax.jit(jax.vmap(offline, in_axes=(0, None)))
            start = time.perf_counter()
            _, metrics = compiled[name](run_keys(d, runs), data)
            metrics = jax.block_until_ready(metrics)
            wall = time.perf_counter() - start
            new_runs, new_steps = _block_rows(d, name, cfg, metrics, wall, code)
            keep = lambda r: not (int(r["dataset"]) == d and r["method"] == name)
            rows = [r for r in rows if keep(r)] + new_runs
            steps = [r for r in steps if keep(r)] + new_steps
            _write_csv(paths["runs.csv"], RUN_COLUMNS, rows)
            _write_csv(paths["steps.csv"], STEP_COLUMNS, steps)
            summary = summarize(rows, random_returns)
            _write_csv(paths["summary.csv"], SUMMARY_COLUMNS, summary)
            print(f"dataset {d} {name}: returns {[round(r['return'], 3) for r in new_runs]} ({wall:.0f} s)", flush=True)
    summary = summarize(rows, random_returns)
    _write_csv(paths["summary.csv"], SUMMARY_COLUMNS, summary)
    commits = ", ".join(dict.fromkeys(r.get("commit") or "unknown" for r in rows))
    notes = [
        f"`{c}`" for c in record["commands"]
    ] + [f"Commits that produced the runs (`runs.csv`'s `commit`): {commits}."] + [
        f"{num_datasets} datasets x {runs} runs; {args.trajectories} trajectories of {env.horizon} steps per dataset; "
        f"{args.model_steps} model-learning steps, {args.ppo_updates} PPO updates; prealign={args.prealign}; "
        f"random: {RANDOM_EPISODES} uniformly random-action episodes. Machines: {'; '.join(record['machines'])}.",
    ]
    with open(paths["table.md"], "w") as f:
        f.write(markdown(summary, title, notes))
    return summary


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--methods", default=",".join(METHODS))
    add_arguments(parser)
    args = parser.parse_args(argv)
    methods = args.methods.split(",")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise SystemExit(f"--methods: unknown {unknown}; Table 3's are {METHODS}")
    arms = {m: config(args, m) for m in methods}
    default_out = os.path.join("results", "table3", "prealigned" if args.prealign else "")
    command = command_line("table3", argv)
    title = "Table 3 (simulated): total reward on landmark_nav" + (", pre-aligned detections" if args.prealign else "")
    summary = run(args, arms, title, default_out.rstrip(os.sep), command)
    print(markdown(summary, title, []))
    return summary


if __name__ == "__main__":
    main()

"""The paper's Fig. 1, one entry per panel, trained in ``embrl`` run folders and summarized under ``results/``.

    python -m experiments.reproduce ENTRY [--seeds 5] [--outer-steps N] [--methods M1,M2,...]
        [--set FIELD=VALUE]... [--env-arg NAME=VALUE]... [--out results] [--runs runs/reproduce]

Entries (``PANELS``): ``fig1a`` pendulum, ``fig1b`` nonlinear_nav,
``fig1c`` diff_drive, ``fig1d`` lidar_nav (learned reward; no EK-EMBRL, whose
observation model there is discontinuous), ``fig1e`` two_link_arm, each with
TSR, P-EMBRL, EK-EMBRL, OR, ROR and DreamerV3; ``fig1f`` occluded_cartpole
with known Q: TSR through an EKF, EK-EMBRL from scratch, EK-EMBRL-1/2,
PO-1/2, OR and ROR. ``fig1`` (``FIGURES``) runs a to e and lays their five
panels out in one figure.

Each method of a panel is one ``embrl train`` run folder,
``RUNS/<panel>/<method>/`` (config.json, metrics.csv, checkpoints; see
``embrl_jax.cli.runs``), trained through the command itself
(``embrl_jax.cli.main``), all seeds vmapped in one program and sharded over
the devices. Rerunning the command continues: a finished method (its
config.json equal to what the entry asks for, metrics.csv complete) is kept
without compiling anything, an unfinished one resumes from its last
checkpoint (``embrl train --resume``), a method the table gained since runs
from scratch. A run folder with other settings (other seeds, ``--set``, task
constants) is an error: pass another ``--runs``. ``--outer-steps`` may grow
a finished run (it resumes to the new count). Run folders are not
committed, but the results folder is: a method with no run folder whose
finished curve the results folder holds, recorded there under the same
setup, is kept from it (``committed_runs``) and not trained again, so a
method added to a panel joins the committed ones (delete its
``metrics/<method>.csv`` to train it again).

After each method, ``OUT/<panel>/`` is rewritten from the finished run
folders: ``metrics/<method>.csv`` (the run's metrics.csv), ``summary.csv``
(``SUMMARY_COLUMNS``: per method the final evaluation return over seeds,
mean with its 95% Student-t half-width, median, min and max, the normalized
score (method - random) / (TSR - random) with its 95% Fieller interval, the
wall time of the invocations that trained it, compilation included, from
the run folder's ``sessions.json``, and the machine), ``figure.png`` (evaluation return against real
environment steps, mean and 95% t-interval over seeds, the random policy's
return dashed) and ``setup.json`` (the commands, the commits that trained the
runs, from their ``sessions.json``, the settings of every method, the random
return). ``fig1`` also writes
``OUT/fig1/summary.csv`` (all five panels' rows) and ``OUT/fig1/figure.png``.

Every method runs ``TrainConfig``'s defaults (our choices, see
``embrl_jax/config.py``), identical across methods; the table names the
only per-method settings, those of the paper's Fig. 1f setup. ``--set
FIELD=VALUE`` (``em.`` and ``ppo.`` for the nested configs, values as on the
``embrl`` command line) and ``--env-arg NAME=VALUE`` (a task constant)
change every method of the entry alike; with either, pass an ``--out`` (and
a ``--runs``) of their own. ``--methods`` runs a subset of the entry's
methods (the summary still lists every finished one). The random-policy
return is ``embrl_jax.rollout.random_return`` with key 123 and 64 episodes on
each panel's task, as in ``experiments.compare``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import shutil
import sys
import time
import typing

import jax
import numpy as np

import envs
from benchmarks.timing import machine
from embrl_jax import cli, rollout
from embrl_jax.cli import flags, plans, plots, runs
from embrl_jax.stats import mean_interval, t_quantile
from embrl_jax.train import TrainConfig
from experiments import command_line, commit, parse_settings, with_settings

SEEDS = 5  # the minimum on a 2-core CPU; the paper runs 30 (--seeds 30, for a GPU)
RANDOM_KEY, RANDOM_EPISODES = 123, 64  # as experiments.compare


class Panel(typing.NamedTuple):
    """One panel of Fig. 1: a task, its methods and the settings they run with."""

    task: str
    title: str
    methods: tuple[str, ...]
    # {FIELD: value} for every method of the panel alike (a per-task setting all methods share). Only
    # Fig. 1f sets one; elsewhere TrainConfig's defaults (our choices) hold for every task alike.
    settings: dict = {}
    # {method: {FIELD: value}}: only where the paper's setup differs between methods (Fig. 1f).
    method_settings: dict = {}


_A_TO_E = ("tsr", "p-embrl", "ek-embrl", "or", "ror", "dreamerv3")
_KNOWN_Q = {"em.known_noise": True}
PANELS: dict[str, Panel] = {
    "fig1a": Panel("pendulum", "(a) pendulum, R = I", _A_TO_E),
    "fig1b": Panel("nonlinear_nav", "(b) nonlinear navigation, R = I", _A_TO_E),
    "fig1c": Panel("diff_drive", "(c) differential drive, R = 0.1 I", _A_TO_E),
    # The task's reward_known = False: every learner learns a reward model (OR/ROR on observations, TSR on
    # true states, P-EMBRL on posterior means). EK-EMBRL is left out: the LiDAR model is discontinuous.
    "fig1d": Panel("lidar_nav", "(d) LiDAR navigation, learned reward", tuple(m for m in _A_TO_E if m != "ek-embrl")),
    "fig1e": Panel("two_link_arm", "(e) two-link arm, R = 0.1 I", _A_TO_E),
    "fig1f": Panel(
        "occluded_cartpole",
        "(f) occluded cart-pole, known Q",
        ("tsr", "ek-embrl", "ek-embrl-1", "ek-embrl-2", "po-1", "po-2", "or", "ror"),
        # Every learned network sees the pole angle as (sin, cos): the cart-pole's data spin the pole round
        # (theta over +-10 rad), and a plain MLP of the unwrapped angle cannot fit the dynamics there
        # (TSR's one-step error on random-action data after 50 model-learning steps: 0.116, and 0.0030
        # with the embedding; experiments/README.md, "Angle features").
        settings={"em.angle_features": True},
        method_settings={
            # The paper's Fig. 1f: TSR's policy runs through an EKF, and the transition noise is known, which
            # concerns the methods that learn a model of the hidden state. PO-1/2 use their prior model's noise;
            # OR's and ROR's model state is the observation (x, theta), for which the task's Q is no noise
            # (both refuse known_noise).
            "tsr": {"execution_filter": "ekf", **_KNOWN_Q},
            "ek-embrl": _KNOWN_Q,
            "ek-embrl-1": _KNOWN_Q,
            "ek-embrl-2": _KNOWN_Q,
        },
    ),
    # Not in the paper: a brax task whose episodes end (brax's inverted pendulum with its velocities hidden;
    # the episode ends when the pole leans past 0.2 rad and the return counts the steps it stayed up). The
    # shared defaults for every method; true-model (the true model's MDP and filter) is the reference that
    # knows the model. DreamerV3 is not in it: it took tasks whose episodes end only after these runs (its
    # Fig. 1 runs cost 45-100 minutes a panel on 2 cores); add it here when it is run.
    "brax_ip": Panel(
        "brax_inverted_pendulum", "brax inverted pendulum, velocities hidden",
        ("tsr", "p-embrl", "ek-embrl", "or", "ror", "true-model"),
    ),
}
FIGURES: dict[str, tuple[str, ...]] = {"fig1": ("fig1a", "fig1b", "fig1c", "fig1d", "fig1e")}
COLORS = {m: f"C{i}" for i, m in enumerate(
    ("tsr", "p-embrl", "ek-embrl", "or", "ror", "dreamerv3", "ek-embrl-1", "ek-embrl-2", "po-1", "po-2"))}
SUMMARY_COLUMNS = (
    "entry", "task", "method", "seeds", "outer_steps", "env_steps",
    "final_mean", "final_ci95", "final_median", "final_min", "final_max",
    "random_return", "normalized", "normalized_low", "normalized_high", "wall_s", "machine",
)  # fmt: skip
SESSIONS = "sessions.json"  # in a run folder: the wall time of each invocation that trained it


# --------------------------------------------------------------- statistics


def normalized_score(values, tsr, random: float) -> tuple[float, float, float]:
    """``(mean(values) - random) / (mean(tsr) - random)`` and its 95% Fieller interval ``(low, high)``.

    Fieller's interval for a ratio ``a / b`` of two independent sample means
    holds the ``R`` with ``(a - R b)^2 <= t^2 (var_a + R^2 var_b)`` (``var``:
    squared standard errors), with ``t`` Student's 0.975 quantile at
    ``min(n_a, n_b) - 1`` degrees of freedom (conservative next to Welch's).
    The random return is taken as exact (64 episodes). Where TSR's margin over
    random is not significant the set is unbounded: the bounds are NaN.

    >>> score, low, high = normalized_score([5.0, 6.0, 7.0], [10.0, 11.0, 12.0], 1.0)
    >>> round(score, 3), round(low, 3), round(high, 3)
    (0.5, 0.244, 0.821)
    """
    values, tsr = np.asarray(values, np.float64), np.asarray(tsr, np.float64)
    a, b = values.mean() - random, tsr.mean() - random
    score = float(a / b) if b != 0 else math.nan
    n = min(len(values), len(tsr))
    if n < 2:
        return score, math.nan, math.nan
    var_a, var_b = values.var(ddof=1) / len(values), tsr.var(ddof=1) / len(tsr)
    t2 = t_quantile(n - 1) ** 2
    quad, lin, const = b * b - t2 * var_b, -2.0 * a * b, a * a - t2 * var_a
    if quad <= 0:
        return score, math.nan, math.nan
    root = math.sqrt(max(lin * lin - 4.0 * quad * const, 0.0))  # = 2t sqrt(a^2 var_b + quad var_a) >= 0
    return score, float((-lin - root) / (2.0 * quad)), float((-lin + root) / (2.0 * quad))


# ---------------------------------------------------------------- settings


def parse_env_args(task: str, pairs: list[str]) -> dict:
    """``["horizon=10"]`` -> ``{"horizon": 10}``, typed by the task's annotations (as ``embrl --env-arg``)."""
    try:
        return plans.env_kwargs(task, pairs)
    except runs.RunError as err:
        raise SystemExit(f"--env-arg: {err}") from None


def method_config(panel: Panel, method: str, overrides: dict, outer_steps: int | None):
    """The ``TrainConfig`` a panel's method runs with: defaults, the panel's settings, then ``overrides``.

    As ``embrl train`` records it: ``em`` carries the estimator the method implies.
    """
    merged = {**panel.settings, **panel.method_settings.get(method, {}), **overrides}
    if outer_steps is not None:
        merged["num_outer_steps"] = outer_steps
    config = with_settings(TrainConfig(method=method), merged, method)
    return dataclasses.replace(config, em=config.em_config)


def setting_values(config) -> dict:
    """``{FIELD: value}`` of every setting of ``config``, from the flags' table."""
    out = {}
    for s in flags.settings():
        value = config
        for part in s.path:
            value = getattr(value, part)
        out[".".join(s.path)] = value
    return out


def changed_settings(config) -> list[str]:
    """``FIELD=VALUE`` of each setting that differs from ``TrainConfig(method=config.method)``'s."""
    base = TrainConfig(method=config.method)
    base = setting_values(dataclasses.replace(base, em=base.em_config))
    return [f"{k}={flags.format_value(v)}" for k, v in setting_values(config).items() if v != base[k]]


def _train_flags(config) -> list[str]:
    """``embrl train`` flags that give ``config`` (the method's estimator and the method itself left out)."""
    argv, hints = [], {".".join(s.path): s.flag for s in flags.settings()}
    for pair in changed_settings(config):
        name, _, text = pair.partition("=")
        if name != "em.estimator":
            argv += [hints[name], text]
    return argv


# ---------------------------------------------------------------- run folders


def _differences(directory: str, task: str, env, seeds: int, config) -> list[str]:
    """What differs between a run folder and the run asked for (outer steps aside: a resume may change them)."""
    try:
        stored = runs.read_run(directory)
    except ValueError as err:  # RunError, or the config classes' validation
        raise SystemExit(f"reproduce: {err}") from None
    diff = []
    if stored.env != task:
        diff.append(f"task {stored.env}")
    elif runs.env_constants(runs.make_env(stored.env, stored.env_constants)) != runs.env_constants(env):
        diff.append("task constants")
    if stored.seeds != seeds or stored.seed != 0:
        diff.append(f"seeds {stored.seeds} (seed {stored.seed})")
    have, want = setting_values(stored.config), setting_values(config)
    diff += [f"{k}={have[k]!r} (asked: {want[k]!r})" for k in have if k != "num_outer_steps" and have[k] != want[k]]
    return diff


def _sessions(directory: str) -> list[dict]:
    try:
        with open(os.path.join(directory, SESSIONS)) as f:
            return json.load(f)["sessions"]
    except (OSError, ValueError, KeyError):
        return []


def _write_sessions(directory: str, sessions: list[dict]) -> None:
    os.makedirs(directory, exist_ok=True)
    runs.write_json(os.path.join(directory, SESSIONS), {"sessions": sessions})


def _close_killed(directory: str, sessions: list[dict]) -> list[dict]:
    """A session that never recorded its end was killed: it counts up to metrics.csv's last write."""
    metrics = os.path.join(directory, runs.METRICS)
    for s in sessions:
        if s.get("seconds") is None:
            end = os.path.getmtime(metrics) if os.path.exists(metrics) else s["start"]
            s.update(seconds=max(0.0, end - s["start"]), killed=True)
    return sessions


def _done_steps(directory: str, seeds: int) -> int:
    path = os.path.join(directory, runs.METRICS)
    return runs.complete_through(runs.read_metrics(path), seeds) if os.path.exists(path) else 0


def run_method(directory: str, task: str, env_args: dict, env, seeds: int, config) -> tuple[int, str]:
    """Trains (or continues, or keeps) one method's run folder; ``(exit code, what happened)``."""
    fresh = not os.path.isfile(os.path.join(directory, runs.CONFIG))
    if not fresh:
        diff = _differences(directory, task, env, seeds, config)
        if diff:
            raise SystemExit(f"{directory} holds a run with other settings ({'; '.join(diff)}): pass another --runs")
        steps = config.num_outer_steps
        if runs.read_run(directory).config.num_outer_steps == steps and _done_steps(directory, seeds) >= steps:
            return 0, "kept"
        argv = ["train", "--resume", directory, "--num-outer-steps", str(config.num_outer_steps)]
    else:
        constants = [item for k, v in env_args.items() for item in ("--env-arg", f"{k}={flags.format_value(v)}")]
        argv = ["train", "--env", task, *constants, "--seeds", str(seeds), "--method", config.method,
                *_train_flags(config), "--out", directory]
    sessions = _close_killed(directory, _sessions(directory))
    start = time.time()
    session = {"start": start, "seconds": None, "from_step": 0 if fresh else _done_steps(directory, seeds),
               "machine": machine(), "commit": commit()}
    _write_sessions(directory, [*sessions, session])
    code = cli.main(argv)
    session.update(seconds=time.time() - start, to_step=_done_steps(directory, seeds), exit_code=code)
    _write_sessions(directory, [*sessions, session])
    return code, "trained" if fresh else "resumed"


# ------------------------------------------------------------------ results


class Finished(typing.NamedTuple):
    method: str
    directory: str | None  # the run folder; None for a run kept from the committed results (committed_runs)
    curve: typing.Any  # cli.plots.Curve over every outer step
    seconds: float
    machines: str
    commits: tuple[str, ...] = ()  # the code that trained it, one per distinct invocation (sessions.json)


def finished_runs(runs_root: str, name: str, panel: Panel, env, seeds: int, configs: dict) -> list[Finished]:
    """The panel's run folders that match the settings asked for and have every outer step (table order)."""
    out = []
    for method in panel.methods:
        directory = os.path.join(runs_root, name, method)
        if not os.path.isfile(os.path.join(directory, runs.CONFIG)):
            continue
        steps = configs[method].num_outer_steps
        other = _differences(directory, panel.task, env, seeds, configs[method])
        if other or runs.read_run(directory).config.num_outer_steps != steps:
            print(f"reproduce: {directory} has other settings; left out of the results", file=sys.stderr)
            continue
        curve = plots.load_curve(directory)
        if curve.returns.shape[1] < steps:
            continue
        sessions = _sessions(directory)
        seconds = float(sum(s.get("seconds") or 0.0 for s in sessions))
        machines = "; ".join(dict.fromkeys(s.get("machine", "") for s in sessions)) or "unknown"
        commits = tuple(dict.fromkeys(s.get("commit") or "unknown" for s in sessions))
        out.append(Finished(method, directory, curve, seconds, machines, commits))
    return out


def committed_runs(out: str, name: str, panel: Panel, setup: dict, seeds: int, steps: dict) -> dict[str, Finished]:
    """The finished methods of the results folder ``OUT/<panel>/`` as committed, where its setup is this one.

    A results folder keeps each method's metrics.csv, wall time, machine and
    training commits, but not its run folder (``runs/`` is not committed).
    Read before the folder is rewritten, they let a method that is added to
    a panel (e.g. with ``--methods dreamerv3``) join the methods trained in
    earlier sessions without training those again. Only a folder whose
    setup.json records the same setup (task, constants, seeds, every
    setting that differs from ``TrainConfig``'s defaults, the random
    return) is used, and only methods with all ``steps[method]`` outer steps.
    """
    folder = os.path.join(out, name)
    try:
        with open(os.path.join(folder, "setup.json")) as f:
            record = json.load(f)
        with open(os.path.join(folder, "summary.csv"), newline="") as f:
            summary = {row["method"]: row for row in csv.DictReader(f)}
    except (OSError, ValueError):
        return {}
    if record.get("setup") != json.loads(json.dumps(setup)):
        return {}
    kept = {}
    for method in panel.methods:
        path = os.path.join(folder, "metrics", f"{method}.csv")
        if method not in summary or not os.path.isfile(path):
            continue
        curve = plots.metrics_curve(path, seeds, method, panel.task)
        if curve.returns.shape[1] < steps[method]:
            continue
        row = summary[method]
        commits = tuple(record.get("trained_at", {}).get(method, ())) or ("unknown",)
        kept[method] = Finished(method, None, curve, float(row["wall_s"] or 0.0), row["machine"] or "unknown", commits)
    return kept


def summary_rows(name: str, panel: Panel, done: list[Finished], random: float) -> list[dict]:
    """One ``SUMMARY_COLUMNS`` row per finished method.

    The normalized columns are empty without a finished TSR run, and where
    TSR's mean is not above the random return (the ratio would then invert
    the methods' order).
    """
    tsr = next((f.curve.returns[:, -1] for f in done if f.method == "tsr"), None)
    if tsr is not None and not tsr.mean() > random:
        tsr = None
    rows = []
    for f in done:
        finals = f.curve.returns[:, -1]
        mean, half = interval(finals)
        if tsr is None:
            score = low = high = ""
        elif f.method == "tsr":
            score, low, high = 1.0, "", ""  # the reference itself
        else:
            score, low, high = normalized_score(finals, tsr, random)
        rows.append(dict(
            entry=name, task=panel.task, method=f.method, seeds=len(finals), outer_steps=f.curve.returns.shape[1],
            env_steps=int(f.curve.env_steps[-1]), final_mean=mean, final_ci95=half, final_median=np.median(finals),
            final_min=finals.min(), final_max=finals.max(), random_return=random, normalized=score,
            normalized_low=low, normalized_high=high, wall_s=round(f.seconds, 1), machine=f.machines,
        ))  # fmt: skip
    return rows


def interval(values) -> tuple[float, float]:
    """Mean and 95% Student-t half-width over seeds (NaN half-width for one seed)."""
    mean, half = mean_interval(values)
    return float(mean), (float(half) if len(values) > 1 else math.nan)


def _cell(value) -> str:
    if isinstance(value, (float, np.floating)):
        return "" if math.isnan(value) else f"{float(value):.6g}"
    return str(value)


def write_summary(path: str, rows: list[dict]) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path + ".tmp", "w", newline="") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(SUMMARY_COLUMNS)
        writer.writerows([[_cell(r[c]) for c in SUMMARY_COLUMNS] for r in rows])
    os.replace(path + ".tmp", path)


def draw_panel(ax, panel: Panel, done: list[Finished], random: float) -> None:
    """One panel: each method's return against real environment steps (mean, 95% band), random dashed."""
    plots.draw_curves(ax, [f.curve._replace(label=f.method) for f in done], [COLORS.get(f.method, "k") for f in done])
    ax.axhline(random, color="0.5", ls="--", lw=1.0, label="random")
    ax.set_title(panel.title, fontsize=9)
    ax.set_xlabel("environment steps")
    ax.grid(alpha=0.3, lw=0.5)
    ax.spines[["top", "right"]].set_visible(False)
    ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))


def plot_panels(panels: list[tuple[Panel, list[Finished], float]], path: str) -> None:
    """Panels side by side with one legend of every method they show; ``path`` is a PNG."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.0 * len(panels) + 1.0, 3.8), dpi=150, layout="constrained")
    FigureCanvasAgg(fig)
    axes = np.atleast_1d(fig.subplots(1, len(panels)))
    handles = {}
    for ax, (panel, done, random) in zip(axes, panels):
        draw_panel(ax, panel, done, random)
        for handle, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label.split(" (")[0], handle)
    axes[0].set_ylabel("evaluation return")
    seeds = sorted({f.curve.returns.shape[0] for _, done, _ in panels for f in done})
    fig.suptitle(f"mean and 95% Student-t interval over {', '.join(map(str, seeds)) or 'no'} seeds", fontsize=9)
    columns = min(len(handles), 4 * len(panels))
    fig.legend(list(handles.values()), list(handles), loc="outside lower center", ncol=columns, frameon=False,
               fontsize=8)
    tmp = f"{path}.tmp.png"
    fig.savefig(tmp)
    os.replace(tmp, path)


def write_panel(out: str, name: str, panel: Panel, done: list[Finished], random: float, record: dict) -> list[dict]:
    """``OUT/<panel>/``: metrics/<method>.csv, summary.csv, figure.png, setup.json; returns the summary rows."""
    folder = os.path.join(out, name)
    metrics = os.path.join(folder, "metrics")
    os.makedirs(metrics, exist_ok=True)
    kept = {f"{f.method}.csv" for f in done}
    for stale in set(os.listdir(metrics)) - kept:
        os.remove(os.path.join(metrics, stale))
    for f in done:
        if f.directory is not None:  # a run kept from the committed results has its file there already
            shutil.copyfile(os.path.join(f.directory, runs.METRICS), os.path.join(metrics, f"{f.method}.csv"))
    rows = summary_rows(name, panel, done, random)
    write_summary(os.path.join(folder, "summary.csv"), rows)
    plot_panels([(panel, done, random)], os.path.join(folder, "figure.png"))
    runs.write_json(os.path.join(folder, "setup.json"), {**record, **trained_at(done)})
    return rows


def trained_at(done: list[Finished]) -> dict:
    """setup.json's ``commit`` (every commit that trained a shown run) and ``trained_at`` (per method).

    The commit is the training code's, from the run folders' sessions.json, not the one that writes the
    results folder: a rerun that keeps every run changes nothing there.
    """
    per_method = {f.method: list(f.commits) for f in done}
    every = list(dict.fromkeys(c for commits in per_method.values() for c in commits))
    return {"commit": "; ".join(every) or None, "trained_at": per_method}


def _record(folder: str, setup: dict, command: str) -> dict:
    """setup.json's content: the setup, and the commands that made this folder (reset when the setup changes)."""
    try:
        with open(os.path.join(folder, "setup.json")) as f:
            previous = json.load(f)
    except (OSError, ValueError):
        previous = {}
    commands = previous.get("commands", []) if previous.get("setup") == setup else []
    if command not in commands:
        commands = [*commands, command]
    return {"setup": setup, "commands": commands}


def random_return(runs_root: str, name: str, env) -> float:
    """The random policy's return on a panel's task (cached beside its run folders for the same constants)."""
    path = os.path.join(runs_root, name, "random.json")
    spec = {"env_constants": runs.env_constants(env), "key": RANDOM_KEY, "episodes": RANDOM_EPISODES}
    try:
        with open(path) as f:
            cached = json.load(f)
        if cached["spec"] == json.loads(json.dumps(spec)):
            return float(cached["return"])
    except (OSError, ValueError, KeyError):
        pass
    value = float(rollout.random_return(env, jax.random.key(RANDOM_KEY), RANDOM_EPISODES))
    os.makedirs(os.path.dirname(path), exist_ok=True)
    runs.write_json(path, {"spec": spec, "return": value})
    return value


# ---------------------------------------------------------------------- main


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("entry", choices=[*PANELS, *FIGURES])
    parser.add_argument("--seeds", type=int, default=SEEDS, help=f"seeds per method, vmapped (default {SEEDS})")
    parser.add_argument("--outer-steps", type=int, default=None, help="TrainConfig.num_outer_steps (default 10)")
    parser.add_argument("--methods", default=None, help="comma-separated subset of the entry's methods")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="a TrainConfig setting for every method (repeatable), e.g. ppo.num_updates=10")
    parser.add_argument("--env-arg", action="append", default=[], metavar="NAME=VALUE",
                        help="a task constant for every panel (repeatable), e.g. horizon=20")
    parser.add_argument("--out", default=None, help="results folder (default results)")
    parser.add_argument("--runs", default=os.path.join("runs", "reproduce"),
                        help="root of the run folders, RUNS/<panel>/<method>/ (default runs/reproduce)")
    return parser


def _selected(args, names: list[str]) -> dict[str, tuple[str, ...]]:
    """The methods to train in each panel of the entry."""
    if args.methods is None:
        return {name: PANELS[name].methods for name in names}
    wanted = [m.strip() for m in args.methods.split(",") if m.strip()]
    known = {m for name in names for m in PANELS[name].methods}
    unknown = [m for m in wanted if m not in known]
    if unknown or not wanted:
        raise SystemExit(f"--methods {args.methods!r}: {args.entry} runs {', '.join(sorted(known))}")
    return {name: tuple(m for m in PANELS[name].methods if m in wanted) for name in names}


def run_panel(args, name: str, methods: tuple[str, ...], overrides: dict, out: str, command: str):
    """Trains the panel's selected methods and rewrites its results after each; ``(exit code, panel results)``."""
    panel = PANELS[name]
    env_args = parse_env_args(panel.task, args.env_arg)
    env = envs.make(panel.task, **env_args)
    configs = {m: method_config(panel, m, overrides, args.outer_steps) for m in panel.methods}
    changed = {m: changed_settings(c) for m, c in configs.items()}
    shared = [pair for pair in changed[panel.methods[0]] if all(pair in c for c in changed.values())]
    setup = {
        "entry": name, "task": panel.task, "env_args": {k: flags.format_value(v) for k, v in env_args.items()},
        "seeds": args.seeds, "settings": shared,
        "method_settings": {m: [pair for pair in c if pair not in shared] for m, c in changed.items()},
        "random_return": {"key": RANDOM_KEY, "episodes": RANDOM_EPISODES},
    }  # fmt: skip
    random = random_return(args.runs, name, env)
    setup["random_return"]["value"] = random
    record = _record(os.path.join(out, name), setup, command)
    steps = {m: c.num_outer_steps for m, c in configs.items()}
    committed = committed_runs(out, name, panel, setup, args.seeds, steps)

    def refresh():
        """The results folder rewritten from the finished run folders, and the committed runs of methods without one."""
        trained = {f.method: f for f in finished_runs(args.runs, name, panel, env, args.seeds, configs)}
        done = [trained.get(m) or committed[m] for m in panel.methods if m in trained or m in committed]
        return done, write_panel(out, name, panel, done, random, record)

    code, written = 0, None
    for method in methods:
        directory = os.path.join(args.runs, name, method)
        if method in committed and not os.path.isfile(os.path.join(directory, runs.CONFIG)):
            print(f"reproduce: {name} {method}: kept from {os.path.join(out, name)}", flush=True)
            continue
        code, what = run_method(directory, panel.task, env_args, env, args.seeds, configs[method])
        print(f"reproduce: {name} {method}: {what} ({directory})", flush=True)
        if code:
            break
        if what != "kept":
            written = refresh()
    done, rows = written or refresh()
    return code, (panel, done, random, rows)


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.seeds < 1:
        raise SystemExit(f"--seeds must be positive, got {args.seeds}")
    overrides = parse_settings(args.set)
    if (overrides or args.env_arg) and not args.out:
        raise SystemExit("--set and --env-arg change the setup: pass an --out (and a --runs) for its results")
    out = args.out or "results"
    names = list(FIGURES.get(args.entry, (args.entry,)))
    command = command_line("reproduce", argv)
    panels, code = [], 0
    for name, methods in _selected(args, names).items():
        code, result = run_panel(args, name, methods, overrides, out, command)
        panels.append(result)
        if code:
            return code
    if args.entry in FIGURES:
        folder = os.path.join(out, args.entry)
        write_summary(os.path.join(folder, "summary.csv"), [r for *_, rows in panels for r in rows])
        plot_panels([p[:3] for p in panels], os.path.join(folder, "figure.png"))
        setup = {"entry": args.entry, "panels": names, "seeds": args.seeds, "outer_steps": args.outer_steps,
                 "settings": sorted(args.set), "env_args": sorted(args.env_arg)}
        every = "; ".join(dict.fromkeys(c for _, finished, *_ in panels for f in finished for c in f.commits))
        per_panel = {name: trained_at(finished)["trained_at"] for name, (_, finished, *_) in zip(names, panels)}
        runs.write_json(os.path.join(folder, "setup.json"),
                        {**_record(folder, setup, command), "commit": every or None, "trained_at": per_panel})
    for *_, rows in panels:
        for r in rows:
            print(f"{r['entry']} " + ", ".join(f"{c}={_cell(r[c])}" for c in SUMMARY_COLUMNS[2:16]), flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
